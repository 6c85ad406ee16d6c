//! The edge agent: runs a plant closed loop against the controller on the server.
//!
//! Each sample it measures the plant, sends the Measurement (by query or on the stream)
//! and applies what its [`Policy`] decides (`zmpc_client::EdgePolicy`). The default, two-stage,
//! waits for the Command up to a deadline (default 0.5·ts); on a timeout or an error it
//! falls back in two stages: the next element of the last command's `u_plan`, then,
//! once that is used up, the local gain law from the SessionInfo. A command that
//! arrives after its deadline is never applied. `server-compensated` asks for the
//! Command of a later sample (Measurement `lead`) when the round trip exceeds a period.
//! Every Measurement reports the force actually applied in `u_applied`, so the server's
//! controller stays in sync.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use hdrhistogram::Histogram;
use tokio::sync::{Notify, mpsc};
use zmpc_client::{Client, ClientError, EdgePolicy, LinkMode, MAX_LEAD, Policy, SessionLink, StreamReply};
use zmpc_control::{ReferenceSchedule, SimulatedPlant};
use zmpc_proto::{Command, ConfigChange, ConfigEvent, Scenario, SessionConfig, SessionInfo};
use zmpc_recording::{McapWriter, unix_ns};

use crate::plant::{ExecBridge, Plant, PlantError};
use crate::ros2::{self, Ros2Cart, Ros2Counts, Ros2Options};
use crate::scenario::{self, ScenarioError};
use crate::simulate::{OutputMap, Trajectory, state_names};
use sample_loop::{LoopSetup, SampleLoop};

mod sample_loop;

/// Commands queued between the link and the loop.
const REPLY_QUEUE: usize = 256;
/// How long a ROS 2 robot may take to publish its first valid JointState.
const FIRST_READING_TIMEOUT: Duration = Duration::from_secs(10);

/// Which plant the agent drives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PlantSpec {
    /// The scenario's plant, simulated.
    Simulated,
    /// A bridge process (`--plant exec:CMD`).
    Exec(String),
    /// A ROS 2 robot through rmw_zenoh (`--plant ros2`); paced by the wall clock.
    Ros2(Ros2Options),
}

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    /// Zenoh endpoints of the server or a router.
    pub connect: Vec<String>,
    /// A zenoh configuration file (credentials, TLS); `connect`, when not empty,
    /// replaces its endpoints.
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh's low-latency transport (`--low-latency`; the server must ask for it too).
    pub low_latency: bool,
    /// The service's key prefix.
    pub prefix: String,
    /// The session to configure and drive.
    pub session_id: String,
    /// The scenario: initial state, steps, reference; its `session` is the controller
    /// config unless `config` overrides it.
    pub scenario: Scenario,
    /// A controller config that replaces the scenario's.
    pub config: Option<SessionConfig>,
    /// Stream or query.
    pub mode: LinkMode,
    /// Pace samples by the wall clock.
    pub realtime: bool,
    /// Wait at most this long for each Command (default 0.5·ts).
    pub deadline: Option<Duration>,
    /// The plant.
    pub plant: PlantSpec,
    /// What to do with late and lost Commands.
    pub policy: Policy,
    /// Notified once connected and configured, as the first sample is taken.
    pub loop_started: Option<Arc<Notify>>,
    /// Where to record the run as MCAP (`--record`): the Measurements sent, the
    /// Commands received and, for a simulated plant, its true state.
    pub record: Option<PathBuf>,
}

impl AgentOptions {
    /// A run of `scenario` on session `session_id` through `connect`, with the defaults
    /// of `zmpc-agent run`: prefix `zmpc`, the scenario's config, stream mode, not in
    /// real time, a deadline of 0.5·ts, the simulated plant, the two-stage policy.
    pub fn new(connect: Vec<String>, session_id: impl Into<String>, scenario: Scenario) -> Self {
        Self {
            connect,
            zenoh_config: None,
            low_latency: false,
            prefix: "zmpc".to_string(),
            session_id: session_id.into(),
            scenario,
            config: None,
            mode: LinkMode::Stream,
            realtime: false,
            deadline: None,
            plant: PlantSpec::Simulated,
            policy: Policy::TwoStage,
            loop_started: None,
            record: None,
        }
    }
}

/// Why a run failed (a missing command is not a failure: it is a fallback).
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The scenario is invalid.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// Connecting or configuring failed.
    #[error("{0}")]
    Client(#[from] ClientError),
    /// The plant failed.
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// The simulated plant's configuration is invalid.
    #[error("plant: {0}")]
    PlantConfig(#[from] zmpc_control::ConfigError),
    /// The recording could not be written.
    #[error("recording {path}: {reason}")]
    Record {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct AgentReport {
    /// Every sample, as in `simulate`.
    pub trajectory: Trajectory,
    /// Round-trip times of the Commands that arrived in time, in ns.
    pub round_trip_ns: Histogram<u64>,
    /// The SessionInfo the server returned.
    pub info: SessionInfo,
    /// For a ROS 2 plant, what it received and dropped.
    pub ros2: Option<Ros2Counts>,
}

impl AgentReport {
    /// Round-trip quantile q ∈ [0, 1], in µs.
    pub fn round_trip_us(&self, q: f64) -> Option<f64> {
        quantile_us(&self.round_trip_ns, q)
    }
}

impl std::fmt::Display for AgentReport {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(formatter, "{}", crate::simulate::Summary::of(&self.trajectory))?;
        if let Some(counts) = &self.ros2 {
            writeln!(formatter, "{counts}")?;
        }
        match (self.round_trip_us(0.5), self.round_trip_us(0.99)) {
            (Some(p50), Some(p99)) => write!(
                formatter,
                "round trip         p50 {p50:.0} µs, p99 {p99:.0} µs over {} commands",
                self.round_trip_ns.len()
            ),
            _ => write!(formatter, "round trip         no command arrived in time"),
        }
    }
}

/// An empty histogram of round-trip times in ns: three significant digits, growing to
/// the largest time recorded (so `record` cannot fail on a duration in ns; note that
/// `saturating_record` would not grow it).
pub fn round_trip_histogram() -> Histogram<u64> {
    Histogram::new(3).expect("3 significant digits are within hdrhistogram's range")
}

/// The quantile q ∈ [0, 1] of a histogram of times in ns, in µs; `None` when empty.
pub fn quantile_us(histogram: &Histogram<u64>, q: f64) -> Option<f64> {
    (!histogram.is_empty()).then(|| histogram.value_at_quantile(q) as f64 / 1e3)
}

/// Attempts at configuring the session before giving up, and the wait for each.
const CONFIGURE_ATTEMPTS: u32 = 5;
const CONFIGURE_TIMEOUT: Duration = Duration::from_secs(2);
const CONFIGURE_RETRY_PAUSE: Duration = Duration::from_millis(200);

/// Configures the session, again if the query or its reply is lost (a lossy link, a
/// server still starting): configuring is idempotent, and the loop has not started.
async fn configure(client: &Client, id: &str, config: &SessionConfig) -> Result<SessionInfo, ClientError> {
    let mut attempt = 1;
    loop {
        match client.configure(id, config).await {
            Err(ClientError::Timeout(_) | ClientError::NoReply) if attempt < CONFIGURE_ATTEMPTS => {
                tracing::warn!(session = %id, attempt, "no answer to configure; trying again");
                attempt += 1;
                tokio::time::sleep(CONFIGURE_RETRY_PAUSE).await;
            }
            result => return result,
        }
    }
}

/// Feeds the stream's Commands to `sender` (step queries feed it from [`send`]).
fn start_replies(link: &Arc<SessionLink>, sender: mpsc::Sender<Command>) {
    if let SessionLink::Stream(_) = link.as_ref() {
        let link = Arc::clone(link);
        tokio::spawn(async move {
            let SessionLink::Stream(stream) = link.as_ref() else {
                return;
            };
            loop {
                match stream.recv(Duration::from_secs(3600)).await {
                    Ok(StreamReply::Command(command)) => {
                        if sender.send(command).await.is_err() {
                            break;
                        }
                    }
                    Ok(StreamReply::Error(error)) => {
                        tracing::warn!(code = %error.error.code, message = %error.error.message, "server refused a measurement");
                    }
                    Err(ClientError::Timeout(_) | ClientError::Decode(_)) => {}
                    Err(_) => break,
                }
            }
        });
    }
}

/// The file an edge recording goes to.
type EdgeWriter = McapWriter<std::io::BufWriter<std::fs::File>>;

/// The run's recording at the edge, when one is asked for (its file and writer): each
/// message logged at the edge's clock when it was sent or received.
struct EdgeRecorder(Option<(PathBuf, EdgeWriter)>);

impl EdgeRecorder {
    fn open(path: Option<&PathBuf>) -> Result<Self, AgentError> {
        let recording = path
            .map(|path| {
                let file = std::fs::File::create(path).map_err(|error| record_error(path, &error))?;
                let writer =
                    McapWriter::new(std::io::BufWriter::new(file)).map_err(|error| record_error(path, &error))?;
                Ok::<_, AgentError>((path.clone(), writer))
            })
            .transpose()?;
        Ok(Self(recording))
    }

    /// Logs with `write`, if recording.
    fn log(
        &mut self,
        write: impl FnOnce(&mut EdgeWriter, u64) -> Result<(), zmpc_recording::RecordingError>,
    ) -> Result<(), AgentError> {
        match &mut self.0 {
            Some((path, writer)) => write(writer, unix_ns()).map_err(|error| record_error(path, &error)),
            None => Ok(()),
        }
    }

    fn finish(self) -> Result<(), AgentError> {
        let Some((path, writer)) = self.0 else {
            return Ok(());
        };
        let out = writer.finish().map_err(|error| record_error(&path, &error))?;
        out.into_inner()
            .map_err(|error| record_error(&path, error.error()))?
            .sync_all()
            .map_err(|error| record_error(&path, &error))
    }
}

fn record_error(path: &std::path::Path, error: &dyn std::fmt::Display) -> AgentError {
    AgentError::Record {
        path: path.to_path_buf(),
        reason: error.to_string(),
    }
}

/// Runs the scenario against the server and returns the trajectory.
///
/// Each sample the agent measures the plant and hands the state to its [`EdgePolicy`],
/// sends the Measurement the policy makes, and reports every Command and deadline to
/// it, applying the force it returns. With `realtime`, events happen at their wall-clock
/// times and a simulated plant is integrated between them (a bridge takes one force per
/// period: the one in effect at the end of it; a ROS 2 robot, always in real time, is
/// sent each force as it is decided, and a sample without a fresh reading falls back
/// at once). Without, time stands still while the
/// agent waits: each sample ends when this sample's Command arrives or the deadline
/// passes, and the plant then advances one period under the force decided.
///
/// The steps: the scenario is prepared, the client connects and configures the
/// session, the recording opens, the policy and the link are made, the plant is opened,
/// and then the sample loop runs the samples.
pub async fn run(options: &AgentOptions) -> Result<AgentReport, AgentError> {
    let scenario = prepared_scenario(options)?;
    let ts = scenario.session.ts;
    let deadline = options.deadline.unwrap_or_else(|| Duration::from_secs_f64(0.5 * ts));
    // A robot is not simulated: its time is the wall clock's.
    let realtime = options.realtime || matches!(options.plant, PlantSpec::Ros2(_));

    let client = connect(options).await?;
    let info = configure(&client, &options.session_id, &scenario.session).await?;
    for warning in &info.warnings {
        tracing::warn!(session = %options.session_id, %warning, "configuration warning");
    }
    let mut recorder = EdgeRecorder::open(options.record.as_ref())?;
    let configured = ConfigEvent {
        change: ConfigChange::Configure,
        config: info.config.clone(),
    };
    recorder.log(|writer, at_ns| writer.config(at_ns, &configured))?;
    let policy = EdgePolicy::new(
        options.policy,
        &info,
        Some(deadline.as_secs_f64()),
        scenario.preview,
        scenario.substeps,
    )?
    .with_excitation(scenario.excite);
    let link = Arc::new(open_link(&client, options, deadline, ts).await?);
    let (reply_sender, replies) = mpsc::channel(REPLY_QUEUE);
    start_replies(&link, reply_sender.clone());
    let (plant, setup) = open_plant(options, &client, scenario, deadline, realtime).await?;
    if let Plant::Ros2(cart) = &plant {
        cart.wait_for_first_reading(FIRST_READING_TIMEOUT).await?;
    }
    if let Some(loop_started) = &options.loop_started {
        loop_started.notify_one();
    }
    let mut samples = SampleLoop::new(&setup, plant, policy, recorder, link, reply_sender, replies);
    for k in 0..setup.scenario.steps {
        samples.sample(k).await?;
    }
    let finished = samples.finish().await?;
    client.close().await;
    Ok(AgentReport {
        trajectory: Trajectory {
            ts,
            state_names: state_names(&setup.scenario.session.plant),
            samples: finished.samples,
        },
        round_trip_ns: finished.round_trip_ns,
        info,
        ros2: finished.ros2,
    })
}

/// The scenario of a run: the options' config in place of its own, with the estimator
/// its sensor implies, validated.
fn prepared_scenario(options: &AgentOptions) -> Result<Scenario, AgentError> {
    let mut scenario = options.scenario.clone();
    if let Some(config) = &options.config {
        scenario.session = config.clone();
    }
    let scenario = scenario::with_estimator(scenario);
    scenario::validate(&scenario)?;
    Ok(scenario)
}

/// The client of a run, connected to its endpoints (or its zenoh config's).
async fn connect(options: &AgentOptions) -> Result<Client, AgentError> {
    let mut builder = Client::builder()
        .endpoints(options.connect.iter().cloned())
        .prefix(options.prefix.as_str())
        .timeout(CONFIGURE_TIMEOUT)
        .low_latency(options.low_latency);
    if let Some(file) = &options.zenoh_config {
        builder = builder.zenoh_config_file(file);
    }
    Ok(builder.connect().await?)
}

/// The session's link, whose queries wait as long as a Command can still be used.
async fn open_link(
    client: &Client,
    options: &AgentOptions,
    deadline: Duration,
    ts: f64,
) -> Result<SessionLink, AgentError> {
    // A query may be answered up to the largest lead later than it was sent.
    let query_timeout = match options.policy {
        Policy::TwoStage => deadline,
        _ => Duration::from_secs_f64(ts * MAX_LEAD as f64).max(deadline),
    };
    Ok(client
        .with_timeout(query_timeout)
        .link(&options.session_id, options.mode)
        .await?)
}

/// The plant of a run (simulated, a bridge or a ROS 2 robot), and what the samples
/// need to know of it and of the scenario.
async fn open_plant(
    options: &AgentOptions,
    client: &Client,
    scenario: Scenario,
    deadline: Duration,
    realtime: bool,
) -> Result<(Plant, LoopSetup), AgentError> {
    let ts = scenario.session.ts;
    let simulated = SimulatedPlant::new(&scenario::simulated_plant(&scenario, &scenario.session.plant)?)?;
    let (n_states, n_inputs) = (simulated.n_states(), simulated.n_inputs());
    // With an estimator the edge reads only the measured states: a simulated plant
    // through the scenario's sensor, a bridge by itself.
    let sensor = scenario::sensor(&scenario, n_states)?;
    let measured = scenario
        .session
        .estimator
        .as_ref()
        .map(|estimator| estimator.measured.clone());
    let plant = match &options.plant {
        PlantSpec::Simulated => Plant::Simulated {
            state: scenario.x0.clone().unwrap_or_else(|| vec![0.0; n_states]),
            plant: simulated,
            substeps: scenario.substeps,
        },
        PlantSpec::Exec(command) => {
            let values = measured.as_ref().map_or(n_states, Vec::len);
            Plant::Exec(ExecBridge::spawn(command, values)?)
        }
        PlantSpec::Ros2(ros) => Plant::Ros2(Box::new(
            Ros2Cart::declare(
                client.zenoh(),
                &ros2::node_name(&options.session_id),
                ros,
                n_states,
                measured.as_deref(),
                scenario.session.plant.n_outputs(),
                ts,
            )
            .await?,
        )),
    };
    let n_outputs = scenario.session.reference_width();
    let setup = LoopSetup {
        schedule: ReferenceSchedule::new(&scenario.reference, ts, n_outputs),
        outputs: OutputMap::new(&scenario.session.plant)?,
        n_outputs,
        n_states,
        n_inputs,
        sensor,
        measured,
        ts,
        deadline,
        realtime,
        bridged: plant.is_external(),
        partial_periods: realtime && plant.holds_partial_periods(),
        at_once: plant.actuates_at_once(),
        scenario,
    };
    Ok((plant, setup))
}
