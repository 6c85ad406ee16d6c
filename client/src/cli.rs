//! The `zmpc-agent` command line.

use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::agent::{self, AgentOptions, Mode, PlantSpec};
use crate::policy::Policy;
use crate::{load, output, scenario, simulate};

/// The zmpc edge agent.
#[derive(Debug, Parser)]
#[command(name = "zmpc-agent", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Runs a scenario closed loop offline: the nonlinear plant (5)–(6) by RK4, the
    /// controller in process.
    Simulate(SimulateArgs),
    /// Runs the edge agent: a plant closed loop against the controller on a zmpc server.
    Run(RunArgs),
    /// Runs many simulated carts from one process against a server, and reports the
    /// round-trip statistics (with --baseline, also against a trivial zenoh echo peer).
    Load(LoadArgs),
    /// A trivial zenoh peer that answers step queries and measurements with a Command of
    /// the usual size, without a controller: the baseline of `load`.
    Echo(EchoArgs),
}

/// Arguments of `zmpc-agent load`.
#[derive(Debug, clap::Args)]
pub struct LoadArgs {
    /// Zenoh endpoint of the server.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// Number of carts, each on its own session `load-{i}`.
    #[arg(long, default_value_t = 1)]
    pub sessions: usize,
    /// Control rate in Hz.
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Duration of the run in seconds.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// How measurements reach the server.
    #[arg(long, value_enum, default_value = "stream")]
    pub mode: Mode,
    /// Also run the identical traffic against a `zmpc-agent echo` peer started for it.
    #[arg(long)]
    pub baseline: bool,
    /// The server's pid, to report its CPU and memory from /proc.
    #[arg(long = "server-pid")]
    pub server_pid: Option<u32>,
    /// Opt-in low-latency mode for the carts and the echo peer (zenoh's low-latency
    /// transport with QoS off); against the server, in effect with `zmpc-server
    /// --low-latency`.
    #[arg(long = "low-latency")]
    pub low_latency: bool,
    /// Key prefix of the service.
    #[arg(long, default_value = "zmpc")]
    pub prefix: String,
    /// Also print the reports as one JSON line (prefixed `json `), for scripts.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `zmpc-agent echo`.
#[derive(Debug, clap::Args)]
pub struct EchoArgs {
    /// Zenoh endpoint to listen on (an embedded router, like the server's).
    #[arg(long, default_value = "tcp/127.0.0.1:7448")]
    pub listen: Vec<String>,
    /// Key prefix to answer under.
    #[arg(long, default_value = "zmpc")]
    pub prefix: String,
    /// The control rate the replies are sized for (nc of the load configuration).
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Zenoh's low-latency transport with QoS off (see `load --low-latency`).
    #[arg(long = "low-latency")]
    pub low_latency: bool,
}

impl LoadArgs {
    fn options(&self, connect: Vec<String>, echo: bool, pid: Option<u32>) -> anyhow::Result<load::LoadOptions> {
        anyhow::ensure!(
            self.sessions >= 1 && self.sessions <= 100_000,
            "--sessions must be between 1 and 100000"
        );
        anyhow::ensure!(
            self.rate.is_finite() && self.rate > 0.0 && self.rate <= 10_000.0,
            "--rate must be in (0, 10000] Hz"
        );
        anyhow::ensure!(
            self.duration.is_finite() && self.duration > 0.0,
            "--duration must be positive"
        );
        Ok(load::LoadOptions {
            connect,
            prefix: self.prefix.clone(),
            sessions: self.sessions,
            rate_hz: self.rate,
            duration: std::time::Duration::from_secs_f64(self.duration),
            mode: self.mode,
            echo,
            server_pid: pid,
            low_latency: self.low_latency,
        })
    }
}

/// `zmpc-agent load`: the run against the server, then, with --baseline, against an
/// echo peer started for it, and the ratios.
fn run_load(args: &LoadArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let server = runtime.block_on(load::run(&args.options(
        args.connect.clone(),
        false,
        args.server_pid,
    )?))?;
    println!(
        "load               {} sessions at {} Hz for {} s, {:?} mode, against the server",
        args.sessions, args.rate, args.duration, args.mode
    );
    println!("{server}");
    if !args.baseline {
        if args.json {
            println!("json {}", serde_json::json!({"server": server.to_json()}));
        }
        return Ok(());
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut echo = std::process::Command::new(std::env::current_exe()?)
        .args([
            "echo",
            "--listen",
            &endpoint,
            "--prefix",
            &args.prefix,
            "--rate",
            &args.rate.to_string(),
        ])
        .args(args.low_latency.then_some("--low-latency"))
        .stdout(std::process::Stdio::piped())
        .spawn()?;
    let mut ready = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(
            echo.stdout
                .take()
                .ok_or_else(|| anyhow::anyhow!("echo has no stdout"))?,
        ),
        &mut ready,
    )?;
    anyhow::ensure!(ready.contains("echo ready"), "the echo peer did not start: {ready:?}");
    let baseline = runtime.block_on(load::run(&args.options(vec![endpoint], true, Some(echo.id()))?));
    let _ = echo.kill();
    let _ = echo.wait();
    let baseline = baseline?;
    println!("baseline           the same traffic against a zenoh echo peer (no controller)");
    println!("{baseline}");
    for (label, p) in [("p50", 0.5), ("p99", 0.99)] {
        if let (Some(ours), Some(raw)) = (server.round_trip_us(p), baseline.round_trip_us(p)) {
            println!("ratio {label}          {:.2}× the raw zenoh round trip", ours / raw);
        }
    }
    if args.json {
        println!(
            "json {}",
            serde_json::json!({"server": server.to_json(), "baseline": baseline.to_json()})
        );
    }
    Ok(())
}

/// The endpoint of a server's embedded router on this machine, the default of `run`.
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";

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
    /// when the server runs with --low-latency too (docs/benchmarks.md).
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
    /// How measurements reach the server.
    #[arg(long, value_enum, default_value = "stream")]
    pub mode: Mode,
    /// Pace samples by the wall clock (otherwise as fast as replies come).
    #[arg(long)]
    pub realtime: bool,
    /// Deadline for each command, in ms (default 0.5·ts).
    #[arg(long = "deadline-ms")]
    pub deadline_ms: Option<f64>,
    /// The plant: `sim` (the scenario's, simulated) or `exec:CMD` (a bridge process
    /// speaking JSON lines; see docs/protocol.md).
    #[arg(long, default_value = "sim")]
    pub plant: String,
    /// Key prefix of the service.
    #[arg(long, default_value = "zmpc")]
    pub prefix: String,
    /// What to do with late and lost Commands (see docs/reliability.md).
    #[arg(long, value_enum, default_value = "two-stage")]
    pub policy: Policy,
    /// Where to write the trajectory CSV.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A directory to write SVG figures into.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

impl RunArgs {
    /// Validates the raw arguments into the agent's options.
    pub fn options(&self) -> anyhow::Result<AgentOptions> {
        let scenario = scenario::load(&self.scenario)?;
        let config = match &self.config {
            Some(path) => {
                let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
                Some(
                    zmpc_proto::decode_json(&bytes, usize::MAX)
                        .with_context(|| format!("config {}", path.display()))?,
                )
            }
            None => None,
        };
        let plant = match self.plant.as_str() {
            "sim" => PlantSpec::Simulated,
            other => match other.strip_prefix("exec:") {
                Some(command) if !command.trim().is_empty() => PlantSpec::Exec(command.to_string()),
                _ => anyhow::bail!("--plant must be `sim` or `exec:CMD`, got {other:?}"),
            },
        };
        let deadline = match self.deadline_ms {
            Some(ms) if ms.is_finite() && ms > 0.0 => Some(std::time::Duration::from_secs_f64(ms / 1e3)),
            Some(ms) => anyhow::bail!("--deadline-ms must be positive, got {ms}"),
            None => None,
        };
        zmpc_proto::validate_session_id(&self.session)?;
        Ok(AgentOptions {
            connect: if self.connect.is_empty() && self.zenoh_config.is_none() {
                vec![DEFAULT_CONNECT.to_string()]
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
        })
    }
}

/// Arguments of `zmpc-agent simulate`.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// A built-in scenario (paper-unconstrained, paper-constrained, paper-bounded) or
    /// the path of a scenario JSON file.
    #[arg(long)]
    pub scenario: String,
    /// Where to write the trajectory CSV.
    #[arg(long)]
    pub out: PathBuf,
    /// A directory to write SVG figures into (position, angle, force, cost).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// Parses the process arguments and runs the command.
pub fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Simulate(args) => run_simulate(&args),
        Command::Run(args) => {
            let options = args.options()?;
            let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            let report = runtime.block_on(agent::run(&options))?;
            println!("session            {} ({:?} mode)", options.session_id, options.mode);
            println!("{report}");
            write_outputs(
                &report.trajectory,
                args.out.as_deref(),
                args.plot.as_deref(),
                &options.session_id,
            )
        }
        Command::Load(args) => run_load(&args),
        Command::Echo(args) => {
            let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            let ctrl_c = async {
                let _ = tokio::signal::ctrl_c().await;
            };
            let options = load::EchoOptions {
                listen: args.listen.clone(),
                prefix: args.prefix.clone(),
                rate_hz: args.rate,
                low_latency: args.low_latency,
            };
            let ready = || println!("echo ready on {:?}", options.listen);
            Ok(runtime.block_on(load::echo(&options, ready, ctrl_c))?)
        }
    }
}

/// Writes the CSV and the figures, when asked for, and says where.
pub fn write_outputs(
    trajectory: &simulate::Trajectory,
    out: Option<&std::path::Path>,
    plot: Option<&std::path::Path>,
    title: &str,
) -> anyhow::Result<()> {
    if let Some(out) = out {
        let file = File::create(out).with_context(|| format!("cannot create {}", out.display()))?;
        output::write_csv(trajectory, BufWriter::new(file))
            .with_context(|| format!("cannot write {}", out.display()))?;
        println!("trajectory         {}", out.display());
    }
    if let Some(dir) = plot {
        for path in output::write_figures(trajectory, dir, title)? {
            println!("figure             {}", path.display());
        }
    }
    Ok(())
}

/// `zmpc-agent simulate`: writes the CSV and figures and prints a summary.
pub fn run_simulate(args: &SimulateArgs) -> anyhow::Result<()> {
    let scenario = scenario::load(&args.scenario)?;
    let trajectory = simulate::simulate(&scenario)?;
    let file = File::create(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    output::write_csv(&trajectory, BufWriter::new(file))
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!("scenario           {}", args.scenario);
    println!("{}", simulate::Summary::of(&trajectory));
    println!("trajectory         {}", args.out.display());
    if let Some(dir) = &args.plot {
        let title = scenario_title(&args.scenario);
        for path in output::write_figures(&trajectory, dir, &title)? {
            println!("figure             {}", path.display());
        }
    }
    Ok(())
}

fn scenario_title(name_or_path: &str) -> String {
    PathBuf::from(name_or_path)
        .file_stem()
        .map_or_else(|| name_or_path.to_string(), |stem| stem.to_string_lossy().into_owned())
}
