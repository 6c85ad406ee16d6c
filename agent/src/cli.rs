//! The `zmpc-agent` command line.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand};
use zmpc_client::{DEFAULT_ENDPOINT, LinkMode, Policy};

use zmpc_ros2::TopicName;

use crate::agent::{self, AgentOptions, PlantSpec};
use crate::ros2::Ros2Options;
use crate::{output, scenario, simulate};

/// The zmpc edge agent.
#[derive(Debug, Parser)]
#[command(name = "zmpc-agent", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: AgentCommand,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum AgentCommand {
    /// Runs a scenario closed loop offline: the nonlinear plant (5)–(6) by RK4, the
    /// controller in process.
    Simulate(SimulateArgs),
    /// Runs the edge agent: a plant closed loop against the controller on a zmpc server.
    Run(Box<RunArgs>),
    /// Re-runs a recording's Measurements through an offline controller, with the
    /// recorded config or a new one, and reports where the forces differ.
    Replay(ReplayArgs),
    /// Identifies a recording's plant (the cart's physical parameters, or a discrete
    /// linear model) and its sensors' noise, and writes the session config with them.
    Identify(IdentifyArgs),
}

/// Arguments of `zmpc-agent identify`.
#[derive(Debug, clap::Args)]
pub struct IdentifyArgs {
    /// The recording: from `GET /api/v1/sessions/{id}/recording`, `run --record` or
    /// `simulate --record`.
    #[arg(value_name = "RECORDING.mcap")]
    pub file: PathBuf,
    /// The model: the cart's parameters of eq. (5)–(6), or a discrete (A, B) of the
    /// recording's order. Default: the recorded plant's kind.
    #[arg(long, value_enum)]
    pub plant: Option<crate::identify::PlantKind>,
    /// The cart's parameters held at the recorded config's values.
    #[arg(long, value_delimiter = ',', default_value = "gravity,length")]
    pub fix: Vec<String>,
    /// Where to write the recorded session config with the identified plant and
    /// measurement noise.
    #[arg(long, value_name = "config.json")]
    pub out: Option<PathBuf>,
    /// Where to draw the measured against the simulated trajectories. Default: beside
    /// --out, with the extension .svg.
    #[arg(long, value_name = "FILE.svg")]
    pub plot: Option<PathBuf>,
    /// Samples per shooting window. Default: one second's worth.
    #[arg(long)]
    pub window: Option<usize>,
    /// RK4 steps per sample of the cart's model.
    #[arg(long, default_value_t = 10)]
    pub substeps: usize,
}

/// Arguments of `zmpc-agent replay`.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording: from `GET /api/v1/sessions/{id}/recording` or `run --record`.
    #[arg(value_name = "FILE.mcap")]
    pub file: PathBuf,
    /// A controller configuration JSON file to replay with instead of the recorded one.
    #[arg(long, value_name = "NEW.json")]
    pub config: Option<PathBuf>,
    /// Where to write `seq,u_recorded,u_replayed,difference`, a row per sample.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The largest |Δu| not counted as a difference.
    #[arg(long, default_value_t = 1e-9)]
    pub tolerance: f64,
}

/// Arguments of `zmpc-agent run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Zenoh endpoint of the server or a router (repeatable). Default:
    /// tcp/127.0.0.1:7447, unless a --zenoh-config file sets connect endpoints.
    #[arg(long)]
    pub connect: Vec<String>,
    /// A zenoh configuration file (JSON5): credentials, TLS (see
    /// deploy/agent-cart-1.json5). The agent always runs in client mode.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Opt-in low-latency mode: zenoh's low-latency transport with QoS off, in effect
    /// when the server runs with --low-latency too (docs/benchmarks-analysis.md).
    #[arg(long = "low-latency")]
    pub low_latency: bool,
    /// The session id to configure and drive, [A-Za-z0-9_-]{1,64}.
    #[arg(long)]
    pub session: String,
    /// A controller configuration JSON file; replaces the scenario's `session`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A built-in scenario or a scenario JSON file.
    #[arg(long, default_value = "paper-constrained")]
    pub scenario: String,
    /// How measurements reach the server: `stream` or `query`.
    #[arg(long, default_value = "stream")]
    pub mode: LinkMode,
    /// Pace samples by the wall clock (otherwise as fast as replies come); implied by
    /// `--plant ros2`.
    #[arg(long)]
    pub realtime: bool,
    /// Deadline for each command, in ms (default 0.5·ts).
    #[arg(long = "deadline-ms")]
    pub deadline_ms: Option<f64>,
    /// The plant: `sim` (the scenario's, simulated), `exec:CMD` (a bridge process
    /// speaking JSON lines; see docs/protocol.md) or `ros2` (a ROS 2 robot through
    /// rmw_zenoh, paced by the wall clock; see docs/ros2.md).
    #[arg(long, default_value = "sim")]
    pub plant: String,
    /// With `--plant ros2`: the ROS domain id.
    #[arg(long = "ros-domain", default_value_t = 0)]
    pub ros_domain: u32,
    /// With `--plant ros2`: the sensor_msgs/msg/JointState topic (an absolute name).
    #[arg(long = "joint-states", default_value = "/joint_states")]
    pub joint_states: String,
    /// With `--plant ros2`: the joints whose position and velocity make the state, in
    /// its order.
    #[arg(long, value_delimiter = ',', default_value = "slider_to_cart,pendulum_joint")]
    pub joints: Vec<String>,
    /// With `--plant ros2`: the std_msgs/msg/Float64MultiArray topic the force is
    /// published on.
    #[arg(long = "command-topic", default_value = "/effort_controller/commands")]
    pub command_topic: String,
    /// With `--plant ros2`: a std_msgs/msg/Float64MultiArray topic whose newest message
    /// (one number per output) is the set-point, replacing the scenario's schedule.
    #[arg(long = "reference-topic")]
    pub reference_topic: Option<String>,
    /// Key prefix of the service.
    #[arg(long, default_value = "zmpc")]
    pub prefix: String,
    /// What to do with late and lost Commands: `hold-last`, `two-stage`, `compensated`
    /// or `server-compensated` (see docs/reliability.md).
    #[arg(long, default_value = "two-stage")]
    pub policy: Policy,
    /// Measured-outputs mode: the states the edge reads, by name (`x,theta`) or index
    /// (`0,2`); the server estimates the others. Replaces the scenario's `measurement`,
    /// and gives the session a Kalman filter on them if its config has no estimator.
    #[arg(long, value_delimiter = ',')]
    pub measure: Vec<String>,
    /// The quantisation step of each measured state, in its unit (`2e-5,0.0015`).
    #[arg(long, value_delimiter = ',', requires = "measure")]
    pub quantise: Vec<f64>,
    /// The standard deviation of Gaussian noise on each measured state.
    #[arg(long, value_delimiter = ',', requires = "measure")]
    pub noise: Vec<f64>,
    /// The seed of the measurement noise.
    #[arg(long, default_value_t = 0, requires = "measure")]
    pub seed: u64,
    /// Where to write the trajectory CSV.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A directory to write SVG figures into.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Where to record the run as MCAP: the Measurements sent, the Commands received,
    /// and the plant's true state when it is simulated (docs/recording.md).
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// A pseudo-random binary force of ±AMPLITUDE N added to the controller's
    /// (`prbs:AMPLITUDE`) and reported in `u_applied`, so that a recording identifies
    /// the plant; replaces the scenario's `excite`.
    #[arg(long, value_name = "prbs:AMPLITUDE")]
    pub excite: Option<zmpc_proto::Excitation>,
}

impl RunArgs {
    /// Validates the raw arguments into the agent's options.
    pub fn options(&self) -> anyhow::Result<AgentOptions> {
        let mut scenario = scenario::load(&self.scenario)?;
        if !self.measure.is_empty() {
            let names = crate::simulate::state_names(&scenario.session.plant);
            let measured = self
                .measure
                .iter()
                .map(|name| {
                    names
                        .iter()
                        .position(|candidate| candidate == name.trim())
                        .or_else(|| name.trim().parse().ok())
                        .with_context(|| {
                            format!(
                                "--measure: {name:?} is neither a state name ({}) nor an index",
                                names.join(", ")
                            )
                        })
                })
                .collect::<anyhow::Result<Vec<usize>>>()?;
            let per_state = |values: &[f64]| (!values.is_empty()).then(|| values.to_vec());
            scenario.measurement = Some(zmpc_proto::MeasurementModel {
                measured,
                quantise: per_state(&self.quantise),
                noise: per_state(&self.noise),
                seed: self.seed,
            });
        }
        if self.excite.is_some() {
            scenario.excite = self.excite;
        }
        let config = self.config.as_deref().map(read_config).transpose()?;
        let plant = match self.plant.as_str() {
            "sim" => PlantSpec::Simulated,
            "ros2" => PlantSpec::Ros2(self.ros2_options()?),
            other => match other.strip_prefix("exec:") {
                Some(command) if !command.trim().is_empty() => PlantSpec::Exec(command.to_string()),
                _ => anyhow::bail!("--plant must be `sim`, `exec:CMD` or `ros2`, got {other:?}"),
            },
        };
        if self.reference_topic.is_some() && !matches!(plant, PlantSpec::Ros2(_)) {
            anyhow::bail!("--reference-topic needs --plant ros2");
        }
        let deadline = match self.deadline_ms {
            Some(ms) if ms.is_finite() && ms > 0.0 => Some(std::time::Duration::from_secs_f64(ms / 1e3)),
            Some(ms) => anyhow::bail!("--deadline-ms must be positive, got {ms}"),
            None => None,
        };
        zmpc_proto::validate_session_id(&self.session)?;
        Ok(AgentOptions {
            connect: if self.connect.is_empty() && self.zenoh_config.is_none() {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                self.connect.clone()
            },
            zenoh_config: self.zenoh_config.clone(),
            low_latency: self.low_latency,
            prefix: self.prefix.clone(),
            session_id: self.session.clone(),
            scenario,
            config,
            mode: self.mode,
            realtime: self.realtime,
            deadline,
            plant,
            policy: self.policy,
            loop_started: None,
            record: self.record.clone(),
        })
    }
}

impl RunArgs {
    /// The ROS 2 plant's topics and joints.
    fn ros2_options(&self) -> anyhow::Result<Ros2Options> {
        let topic = |flag: &str, name: &str| TopicName::new(name).with_context(|| format!("--{flag}"));
        let joints: Vec<String> = self.joints.iter().map(|joint| joint.trim().to_string()).collect();
        if joints.iter().any(String::is_empty) {
            anyhow::bail!("--joints: a joint name is empty");
        }
        Ok(Ros2Options {
            domain: self.ros_domain,
            joint_states: topic("joint-states", &self.joint_states)?,
            joints,
            command_topic: topic("command-topic", &self.command_topic)?,
            reference_topic: self
                .reference_topic
                .as_deref()
                .map(|name| topic("reference-topic", name))
                .transpose()?,
        })
    }
}

/// Arguments of `zmpc-agent simulate`.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// A built-in scenario (paper-unconstrained, paper-constrained, paper-bounded,
    /// swing-up) or the path of a scenario JSON file.
    #[arg(long)]
    pub scenario: String,
    /// Where to write the trajectory CSV; without it, only the summary and the figures.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A directory to write SVG figures into (position, angle, force, cost).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// A pseudo-random binary force of ±AMPLITUDE N added to the controller's
    /// (`prbs:AMPLITUDE`), so that the run identifies the plant; replaces the
    /// scenario's `excite`.
    #[arg(long, value_name = "prbs:AMPLITUDE")]
    pub excite: Option<zmpc_proto::Excitation>,
    /// Where to record the run as MCAP, as `run --record` does, stamped with the
    /// simulated time.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
}

/// Logs to stderr, filtered by `RUST_LOG` (default `warn`: the fallbacks, dropped
/// messages and configuration warnings of a run).
fn init_logging() {
    use tracing_subscriber::EnvFilter;
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn")))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// Parses the process arguments and runs the command.
pub fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        AgentCommand::Simulate(args) => run_simulate(&args),
        AgentCommand::Replay(args) => run_replay(&args),
        AgentCommand::Identify(args) => run_identify(&args),
        AgentCommand::Run(args) => {
            init_logging();
            let options = args.options()?;
            let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            let report = runtime.block_on(agent::run(&options))?;
            println!("session            {} ({} mode)", options.session_id, options.mode);
            println!("{report}");
            print_outputs(&output::write_outputs(
                &report.trajectory,
                args.out.as_deref(),
                args.plot.as_deref(),
                &options.session_id,
            )?);
            Ok(())
        }
    }
}

/// `zmpc-agent replay`: prints what differs and writes the comparison if asked.
pub fn run_replay(args: &ReplayArgs) -> anyhow::Result<()> {
    let recording = read_recording(&args.file)?;
    let config = args.config.as_deref().map(read_config).transpose()?;
    let report = crate::replay::replay(&recording, config.as_ref(), args.tolerance)?;
    println!("recording          {}", args.file.display());
    println!(
        "config             {}",
        args.config
            .as_ref()
            .map_or("recorded".to_string(), |path| path.display().to_string())
    );
    println!("{report}");
    if let Some(out) = &args.out {
        let file = std::fs::File::create(out).with_context(|| format!("cannot create {}", out.display()))?;
        report.write_csv(std::io::BufWriter::new(file))?;
        println!("comparison         {}", out.display());
    }
    Ok(())
}

/// `zmpc-agent identify`: prints the parameters and the fit, writes the config and the figure.
pub fn run_identify(args: &IdentifyArgs) -> anyhow::Result<()> {
    let recording = read_recording(&args.file)?;
    let options = crate::identify::IdentifyOptions {
        plant: args.plant,
        cart: zmpc_identify::CartOptions {
            fixed: args.fix.clone(),
            window: args.window,
            substeps: args.substeps,
        },
    };
    let identified =
        crate::identify::identify(&recording, &options).with_context(|| format!("{}", args.file.display()))?;
    println!("recording          {}", args.file.display());
    println!("{}", identified.identification);
    if let Some(out) = &args.out {
        let mut text = serde_json::to_string_pretty(&identified.config())?;
        text.push('\n');
        std::fs::write(out, text).with_context(|| format!("cannot write {}", out.display()))?;
        println!("config             {}", out.display());
    }
    if let Some(plot) = args
        .plot
        .clone()
        .or_else(|| args.out.as_ref().map(|out| out.with_extension("svg")))
    {
        crate::identify::write_figure(&identified, &plot)
            .map_err(|reason| anyhow::anyhow!("figure {}: {reason}", plot.display()))?;
        println!("figure             {}", plot.display());
    }
    Ok(())
}

/// An MCAP recording file.
fn read_recording(path: &Path) -> anyhow::Result<zmpc_recording::Recording> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    zmpc_recording::Recording::from_mcap(&bytes).with_context(|| format!("{}", path.display()))
}

/// A SessionConfig JSON file.
fn read_config(path: &Path) -> anyhow::Result<zmpc_proto::SessionConfig> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    zmpc_proto::decode_json(&bytes, usize::MAX).with_context(|| format!("config {}", path.display()))
}

/// Says where the outputs of a run went.
pub fn print_outputs(written: &output::WrittenOutputs) {
    if let Some(csv) = &written.csv {
        println!("trajectory         {}", csv.display());
    }
    for figure in &written.figures {
        println!("figure             {}", figure.display());
    }
}

/// `zmpc-agent simulate`: writes the CSV and figures and prints a summary.
pub fn run_simulate(args: &SimulateArgs) -> anyhow::Result<()> {
    let mut scenario = scenario::load(&args.scenario)?;
    if args.excite.is_some() {
        scenario.excite = args.excite;
    }
    let (trajectory, recording) = match &args.record {
        Some(_) => {
            let (trajectory, recording) = simulate::simulate_recorded(&scenario)?;
            (trajectory, Some(recording))
        }
        None => (simulate::simulate(&scenario)?, None),
    };
    let title = scenario_title(&args.scenario);
    let written = output::write_outputs(&trajectory, args.out.as_deref(), args.plot.as_deref(), &title)
        .with_context(|| format!("scenario {}", args.scenario))?;
    println!("scenario           {}", args.scenario);
    println!("{}", simulate::Summary::of(&trajectory));
    print_outputs(&written);
    if let (Some(path), Some(recording)) = (&args.record, recording) {
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        recording
            .write_mcap(std::io::BufWriter::new(file))
            .with_context(|| format!("recording {}", path.display()))?
            .into_inner()
            .map_err(|error| anyhow::anyhow!("recording {}: {}", path.display(), error.error()))?
            .sync_all()?;
        println!("recording          {}", path.display());
    }
    Ok(())
}

fn scenario_title(name_or_path: &str) -> String {
    Path::new(name_or_path)
        .file_stem()
        .map_or_else(|| name_or_path.to_string(), |stem| stem.to_string_lossy().into_owned())
}
