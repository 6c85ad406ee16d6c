//! `zmpc-load run`: many simulated carts from one process, each on its own session,
//! closed loop at a fixed rate, with round-trip statistics; and `zmpc-load echo`, the
//! trivial zenoh peer that answers the same traffic for a baseline.
//!
//! Each cart configures `load-{i}` for the paper's cart sampled at the given rate with a
//! 2 s prediction horizon (np = 2 s / ts, nc = max(3, 0.1 s / ts): the paper's Np = 20,
//! Nc = 3 at 10 Hz; at 100 Hz np = 200, nc = 10, whose unconstrained loop is stable),
//! then at every tick measures its plant, sends the Measurement its two-stage
//! [`EdgePolicy`] makes, and waits for the Command up to 0.5·ts. A miss is counted, and
//! the cart applies what the policy falls back on, as an agent would. The carts' ticks
//! are spread evenly over the period, and the first comes once the server has taken in
//! every cart's link, so a run measures the steady state, not the fleet's arrival.

pub mod cli;

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use hdrhistogram::Histogram;
use tokio::time::{Instant, MissedTickBehavior};
use zenoh::Wait;
use zenoh::pubsub::Publisher;
use zmpc_agent::{quantile_us, round_trip_histogram};
use zmpc_client::{Client, ClientError, EdgePolicy, LinkMode, Policy, SessionLink, set_low_latency};
use zmpc_control::{Controller, FALL_ANGLE, ReferenceSchedule, SimulatedPlant};
use zmpc_proto::{
    Channel, Command, Constraints, KeySpace, SessionConfig, SolveStatus, decode_json, limits::MAX_PAYLOAD_BYTES,
};

/// What one load run does.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Zenoh endpoints of the server (or the echo peer).
    pub connect: Vec<String>,
    /// The key prefix.
    pub prefix: String,
    /// Number of carts, one session each.
    pub sessions: usize,
    /// Control rate, in Hz.
    pub rate_hz: f64,
    /// How long the carts run.
    pub duration: Duration,
    /// Stream or query.
    pub mode: LinkMode,
    /// Against the echo peer: no configuration, no controller.
    pub echo: bool,
    /// The server's pid, to read its CPU time and memory from /proc.
    pub server_pid: Option<u32>,
    /// Zenoh's low-latency transport with QoS off.
    pub low_latency: bool,
    /// The carts' session config instead of [`load_config`] at `rate_hz`: any plant,
    /// with several inputs and outputs too; its `ts` sets the rate.
    pub config: Option<SessionConfig>,
    /// How long a cart waits for each Command; `None`: half the sample time.
    pub deadline: Option<Duration>,
}

/// The controller configuration of the load carts at `rate_hz`.
pub fn load_config(rate_hz: f64) -> SessionConfig {
    let ts = 1.0 / rate_hz;
    SessionConfig {
        ts,
        np: (2.0 / ts).round().max(1.0) as usize,
        nc: ((0.1 / ts).round() as usize).max(3),
        constraints: Constraints::paper(),
        ..SessionConfig::default()
    }
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct LoadReport {
    /// Measurements sent.
    pub sent: u64,
    /// Commands received within their deadline.
    pub answered: u64,
    /// Samples without a command within 0.5·ts, error replies aside.
    pub deadline_misses: u64,
    /// When the first and the last deadline miss were sent, from the run's start: misses
    /// that all fall in its first moments are the carts' arrival, spread ones the steady
    /// state. `None` without a miss.
    pub misses_between: Option<(Duration, Duration)>,
    /// Error replies.
    pub errors: u64,
    /// Samples whose force came from the cart's fallback (a miss or an error reply):
    /// `answered + fallbacks = sent`.
    pub fallbacks: u64,
    /// Carts that fell (|θ| > `FALL_ANGLE`) and were set upright again.
    pub falls: u64,
    /// Round-trip times of the answered samples, in ns.
    pub round_trip_ns: Histogram<u64>,
    /// Server CPU over the run, in % of one core.
    pub server_cpu_percent: Option<f64>,
    /// Server resident memory before configuring and at the end, in bytes.
    pub server_rss_bytes: Option<(u64, u64)>,
    /// Wall time of the measured run.
    pub elapsed: Duration,
}

impl LoadReport {
    fn new() -> Self {
        Self {
            sent: 0,
            answered: 0,
            deadline_misses: 0,
            misses_between: None,
            errors: 0,
            fallbacks: 0,
            falls: 0,
            round_trip_ns: round_trip_histogram(),
            server_cpu_percent: None,
            server_rss_bytes: None,
            elapsed: Duration::ZERO,
        }
    }

    /// A round-trip quantile q ∈ [0, 1], in µs.
    pub fn round_trip_us(&self, q: f64) -> Option<f64> {
        quantile_us(&self.round_trip_ns, q)
    }

    fn merge(&mut self, cart: CartStats) {
        self.sent += cart.sent;
        self.answered += cart.round_trip_ns.len() as u64;
        self.deadline_misses += cart.misses;
        self.misses_between = match (self.misses_between, cart.misses_between) {
            (Some((first, last)), Some((cart_first, cart_last))) => Some((first.min(cart_first), last.max(cart_last))),
            (either, None) | (None, either) => either,
        };
        self.errors += cart.errors;
        self.fallbacks += cart.misses + cart.errors;
        self.falls += cart.falls;
        for round_trip in cart.round_trip_ns {
            // The histogram grows to any value, so recording cannot fail.
            let _ = self.round_trip_ns.record(round_trip);
        }
    }
}

impl LoadReport {
    /// The report as JSON, for scripts.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "sent": self.sent,
            "answered": self.answered,
            "deadline_misses": self.deadline_misses,
            "misses_between_s": self
                .misses_between
                .map(|(first, last)| [first.as_secs_f64(), last.as_secs_f64()]),
            "errors": self.errors,
            "fallbacks": self.fallbacks,
            "falls": self.falls,
            "round_trip_us": {
                "p50": self.round_trip_us(0.5),
                "p90": self.round_trip_us(0.9),
                "p99": self.round_trip_us(0.99),
                "max": self.round_trip_us(1.0),
            },
            "server_cpu_percent": self.server_cpu_percent,
            "server_rss_bytes": self.server_rss_bytes.map(|(before, after)| [before, after]),
            "elapsed_s": self.elapsed.as_secs_f64(),
        })
    }
}

impl std::fmt::Display for LoadReport {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let us = |p: f64| self.round_trip_us(p).map_or("–".to_string(), |v| format!("{v:.0}"));
        writeln!(
            formatter,
            "round trip µs      p50 {} p90 {} p99 {} max {}",
            us(0.5),
            us(0.9),
            us(0.99),
            us(1.0)
        )?;
        writeln!(
            formatter,
            "samples            sent {}, answered {}, deadline misses {}, errors {}, fallbacks {}, falls {}",
            self.sent, self.answered, self.deadline_misses, self.errors, self.fallbacks, self.falls
        )?;
        if let Some((first, last)) = self.misses_between {
            writeln!(
                formatter,
                "misses sent        from {:.3} s to {:.3} s of the run",
                first.as_secs_f64(),
                last.as_secs_f64()
            )?;
        }
        if let Some(cpu) = self.server_cpu_percent {
            writeln!(formatter, "server CPU         {cpu:.1} % of one core")?;
        }
        if let Some((before, after)) = self.server_rss_bytes {
            writeln!(
                formatter,
                "server RSS         {:.1} MiB before, {:.1} MiB after",
                before as f64 / 1048576.0,
                after as f64 / 1048576.0
            )?;
        }
        write!(formatter, "elapsed            {:.2} s", self.elapsed.as_secs_f64())
    }
}

/// CPU time (user + system) of a process, in seconds, from /proc (USER_HZ = 100).
pub fn process_cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name, which is in parentheses and may hold spaces.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}

/// Resident memory of a process, in bytes, from /proc.
pub fn process_rss_bytes(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|line| line.starts_with("VmRSS:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

/// One cart's counts. Its round trips stay a plain list (a histogram per cart would
/// cost each of a thousand carts its own buckets) until they are merged into the report.
#[derive(Debug, Default)]
struct CartStats {
    sent: u64,
    misses: u64,
    /// When its first and last miss were sent, from the run's start.
    misses_between: Option<(Duration, Duration)>,
    errors: u64,
    falls: u64,
    round_trip_ns: Vec<u64>,
}

/// Runs the load and returns its report.
pub async fn run(options: &LoadOptions) -> Result<LoadReport, ClientError> {
    let config = options.config.clone().unwrap_or_else(|| load_config(options.rate_hz));
    let ts = config.ts;
    let deadline = options.deadline.unwrap_or_else(|| Duration::from_secs_f64(0.5 * ts));
    let client = Client::builder()
        .endpoints(options.connect.iter().cloned())
        .prefix(options.prefix.as_str())
        .timeout(CONFIGURE_TIMEOUT)
        .low_latency(options.low_latency)
        .connect()
        .await?;
    let rss_before = options.server_pid.and_then(process_rss_bytes);

    // Configure every session first (at most 16 at a time), then start together. The
    // echo peer configures nothing: its carts' policies take the gains computed here.
    let local_info = if options.echo {
        Some(Controller::new(&config).map_err(config_error)?.info("load"))
    } else {
        None
    };
    let mut infos = Vec::with_capacity(options.sessions);
    for chunk in (0..options.sessions).collect::<Vec<_>>().chunks(16) {
        let mut pending = Vec::new();
        for &i in chunk {
            let (client, config, local_info) = (client.clone(), config.clone(), local_info.clone());
            pending.push(tokio::spawn(async move {
                match local_info {
                    Some(info) => Ok(info),
                    None => client.configure(&format!("load-{i}"), &config).await,
                }
            }));
        }
        for task in pending {
            infos.push(task.await.map_err(|error| ClientError::Zenoh(error.to_string()))??);
        }
    }

    // Every link first (a stream waits until its server's subscriber is known), so that
    // the carts start on time and together.
    let stepping = client.with_timeout(deadline);
    let mut links = Vec::with_capacity(options.sessions);
    for i in 0..infos.len() {
        links.push(stepping.link(&format!("load-{i}"), options.mode).await?);
    }
    // Then one config read behind the links' declarations: once it is answered, the
    // server's zenoh has taken all of them in, and the first samples do not queue behind
    // them. (Each declaration is matched against every key the server declared: with
    // 1000 sessions claimed, the read came back 14–79 ms after the last link.)
    if !options.echo
        && let Some(last) = infos.len().checked_sub(1)
    {
        client.get_config(&format!("load-{last}")).await?;
    }
    let cpu_before = options.server_pid.and_then(process_cpu_seconds);
    let started = Instant::now();
    let end = started + options.duration;
    let mut carts = Vec::with_capacity(options.sessions);
    for (i, (info, link)) in infos.iter().zip(links).enumerate() {
        let phase = Duration::from_secs_f64(ts * i as f64 / options.sessions.max(1) as f64);
        let cart = Cart {
            link,
            policy: EdgePolicy::new(Policy::TwoStage, info, Some(deadline.as_secs_f64()), false, 1)
                .map_err(config_error)?,
            plant: SimulatedPlant::new(&config.plant).map_err(config_error)?,
            ts,
            outputs: info.config.plant.n_outputs(),
            start: Cart::start(&config.plant),
            counts_falls: !options.echo,
        };
        carts.push(tokio::spawn(cart.run(started, started + phase, end)));
    }
    let mut report = LoadReport::new();
    for cart in carts {
        report.merge(cart.await.map_err(|error| ClientError::Zenoh(error.to_string()))?);
    }
    report.elapsed = started.elapsed();
    if let (Some(pid), Some(before)) = (options.server_pid, cpu_before) {
        report.server_cpu_percent =
            process_cpu_seconds(pid).map(|after| 100.0 * (after - before) / report.elapsed.as_secs_f64());
    }
    if let (Some(before), Some(after)) = (rss_before, options.server_pid.and_then(process_rss_bytes)) {
        report.server_rss_bytes = Some((before, after));
    }
    client.close().await;
    Ok(report)
}

/// How long configuring one cart's session may take.
const CONFIGURE_TIMEOUT: Duration = Duration::from_secs(10);

/// The load configuration as a client error (it is built here, so this does not happen).
fn config_error(error: zmpc_control::ConfigError) -> ClientError {
    ClientError::Zenoh(format!("load configuration: {error}"))
}

/// One cart: a tilted pendulum held upright by the server through a two-stage edge.
#[derive(Debug)]
struct Cart {
    /// The session's path to the server.
    link: SessionLink,
    /// What the cart applies, and when.
    policy: EdgePolicy,
    /// The simulated pendulum.
    plant: SimulatedPlant,
    /// The sampling period, in seconds.
    ts: f64,
    /// The session's number of outputs p (references are held at 0).
    outputs: usize,
    /// The state the cart starts from, and is set back to after a fall.
    start: Vec<f64>,
    /// Whether a fall means anything: not against the echo peer's canned forces.
    counts_falls: bool,
}

impl Cart {
    /// The state the paper's cart starts from, and is set back to after a fall.
    const TILTED: [f64; 4] = [0.0, 0.0, 0.05, 0.0];

    /// A state beyond which another plant counts as fallen (diverged).
    const DIVERGED: f64 = 1e3;

    /// The start: the tilted pendulum for the cart, every state at 0.05 otherwise.
    fn start(plant: &zmpc_proto::Plant) -> Vec<f64> {
        match plant {
            zmpc_proto::Plant::CartPendulum(_) => Self::TILTED.to_vec(),
            zmpc_proto::Plant::StateSpace(_) | zmpc_proto::Plant::Model(_) => vec![0.05; plant.n_states()],
        }
    }

    /// Whether `state` is a fall: the pendulum past [`FALL_ANGLE`], another plant past
    /// [`Cart::DIVERGED`], or a non-finite state.
    fn fallen(&self, state: &[f64]) -> bool {
        let cart = self.start.len() == 4 && self.start == Self::TILTED;
        !state.iter().all(|value| value.is_finite())
            || if cart {
                state[2].abs() >= FALL_ANGLE
            } else {
                state.iter().any(|value| value.abs() >= Self::DIVERGED)
            }
    }

    /// Runs at the rate from `first_tick` until `end`, in a run that began at `started`.
    async fn run(mut self, started: Instant, first_tick: Instant, end: Instant) -> CartStats {
        let mut stats = CartStats::default();
        let ts = self.ts;
        let schedule = ReferenceSchedule::new(&[], ts, self.outputs);
        let mut state = self.start.clone();
        let mut ticks = tokio::time::interval_at(first_tick, Duration::from_secs_f64(ts));
        ticks.set_missed_tick_behavior(MissedTickBehavior::Skip);
        // The policy's clock, in seconds since the first tick.
        let clock = |at: Instant| at.saturating_duration_since(first_tick).as_secs_f64();
        let mut k = 0;
        loop {
            let tick = ticks.tick().await;
            if tick >= end {
                break;
            }
            let sent = Instant::now();
            let action = self.policy.on_sample(k, clock(sent), &state, &schedule);
            stats.sent += 1;
            let deadline = action
                .deadline
                .map_or(sent, |at| first_tick + Duration::from_secs_f64(at));
            match self.link.exchange(&action.measurement, deadline).await {
                Ok(command) if self.policy.on_command(clock(Instant::now()), &command).is_some() => {
                    stats.round_trip_ns.push(sent.elapsed().as_nanos() as u64);
                }
                reply => {
                    if let Err(ClientError::Server(_)) = reply {
                        stats.errors += 1;
                    } else {
                        stats.misses += 1;
                        let at = sent.saturating_duration_since(started);
                        stats.misses_between = Some(stats.misses_between.map_or((at, at), |(first, _)| (first, at)));
                    }
                    self.policy.on_deadline(clock(Instant::now()), &state, &schedule);
                }
            }
            self.plant.advance(&mut state, self.policy.force(), ts, 4);
            if self.fallen(&state) {
                stats.falls += u64::from(self.counts_falls);
                state.clone_from(&self.start);
            }
            k += 1;
        }
        stats
    }
}

/// Only the seq of a Measurement: all the echo peer reads.
#[derive(serde::Deserialize)]
struct SeqOnly {
    seq: u64,
}

/// A Command of the size the server sends, for the echo peer to answer with.
fn echo_command(seq: u64, nc: usize) -> Vec<u8> {
    let command = Command {
        seq,
        u: vec![1.234_567_890_123],
        du: vec![0.123_456_789_012],
        u_plan: vec![1.234_567_890_123; nc],
        cost: 12.345_678_901_23,
        status: SolveStatus::Unconstrained,
        iterations: 0,
        active: Vec::new(),
        violation: 0.0,
        solve_ns: 1000,
        state_estimate: None,
        slack: None,
        kkt: None,
        // A zenoh id as the server writes it: 16 bytes in hex.
        server: Some("0123456789abcdef0123456789abcdef".to_string()),
    };
    zmpc_proto::encode_json(&command)
}

/// Command publishers the echo peer keeps, one per streaming session (the most carts a
/// `load` runs).
const ECHO_STREAMS: usize = 100_000;

/// What the echo peer listens on and answers.
#[derive(Debug, Clone)]
pub struct EchoOptions {
    /// Zenoh endpoints to listen on (an embedded router, like the server's).
    pub listen: Vec<String>,
    /// The key prefix to answer under.
    pub prefix: String,
    /// The control rate the replies are sized for (nc of [`load_config`]).
    pub rate_hz: f64,
    /// Zenoh's low-latency transport with QoS off.
    pub low_latency: bool,
}

/// `zmpc-agent echo`: answers `P/session/*/step` queries and `P/session/*/measurement`
/// puts with a Command of the usual size, without any controller. Calls `on_ready` once
/// it answers, and runs until `shutdown` resolves.
pub async fn echo(
    options: &EchoOptions,
    on_ready: impl FnOnce(),
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), ClientError> {
    let keys = KeySpace::new(&options.prefix)?;
    let mut config = zenoh::Config::default();
    let zenoh_error = |error: zenoh::Error| ClientError::Zenoh(error.to_string());
    config.insert_json5("mode", "\"router\"").map_err(zenoh_error)?;
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .map_err(zenoh_error)?;
    if options.low_latency {
        set_low_latency(&mut config)?;
    }
    let endpoints = serde_json::to_string(&options.listen).map_err(|error| ClientError::Zenoh(error.to_string()))?;
    config
        .insert_json5("listen/endpoints", &endpoints)
        .map_err(zenoh_error)?;
    let session = zenoh::open(config).await.map_err(zenoh_error)?;
    let nc = load_config(options.rate_hz).nc;
    // Like the server, and like zenoh's own ping-pong example, both are answered in
    // zenoh callbacks on its receive threads, each stream through its own publisher.
    let steps = session
        .declare_queryable(keys.all_sessions(Channel::Step))
        .callback(move |query| {
            let payload = query.payload().map(|bytes| bytes.to_bytes()).unwrap_or_default();
            let seq = decode_json::<SeqOnly>(&payload, MAX_PAYLOAD_BYTES).map_or(0, |m| m.seq);
            let _ = query.reply(query.key_expr().clone(), echo_command(seq, nc)).wait();
        })
        .await
        .map_err(zenoh_error)?;
    let publishers: Mutex<HashMap<String, Arc<Publisher<'static>>>> = Mutex::default();
    let (publishing, stream_keys) = (session.clone(), keys.clone());
    let measurements = session
        .declare_subscriber(keys.all_sessions(Channel::Measurement))
        .callback(move |sample| {
            let Some(id) = stream_keys.session_id_of(sample.key_expr().as_str(), Channel::Measurement) else {
                return;
            };
            let seq = decode_json::<SeqOnly>(&sample.payload().to_bytes(), MAX_PAYLOAD_BYTES).map_or(0, |m| m.seq);
            let publisher = {
                let mut publishers = publishers.lock().unwrap_or_else(PoisonError::into_inner);
                match publishers.get(id) {
                    Some(publisher) => Arc::clone(publisher),
                    None => {
                        let declared = publishing
                            .declare_publisher(stream_keys.session(id, Channel::Command))
                            .wait();
                        let Ok(publisher) = declared else { return };
                        // Bounded: ids come from the network.
                        if publishers.len() >= ECHO_STREAMS {
                            publishers.clear();
                        }
                        Arc::clone(publishers.entry(id.to_string()).or_insert(Arc::new(publisher)))
                    }
                }
            };
            let _ = publisher.put(echo_command(seq, nc)).wait();
        })
        .await
        .map_err(zenoh_error)?;
    on_ready();
    shutdown.await;
    for result in [steps.undeclare().await, measurements.undeclare().await] {
        result.map_err(zenoh_error)?;
    }
    session.close().await.map_err(zenoh_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cart's stats with two misses sent between `first` and `last` ms, or none.
    fn cart(missed: Option<(u64, u64)>) -> CartStats {
        CartStats {
            sent: 10,
            misses: if missed.is_some() { 2 } else { 0 },
            misses_between: missed.map(|(first, last)| (Duration::from_millis(first), Duration::from_millis(last))),
            ..CartStats::default()
        }
    }

    #[test]
    fn the_report_spans_the_first_and_the_last_miss_of_all_carts() {
        let mut report = LoadReport::new();
        report.merge(cart(None));
        assert_eq!(report.misses_between, None);
        assert_eq!(report.to_json()["misses_between_s"], serde_json::Value::Null);
        assert!(!report.to_string().contains("misses sent"));
        for missed in [Some((300, 900)), None, Some((120, 450))] {
            report.merge(cart(missed));
        }
        assert_eq!(report.deadline_misses, 4);
        assert_eq!(
            report.misses_between,
            Some((Duration::from_millis(120), Duration::from_millis(900)))
        );
        assert_eq!(report.to_json()["misses_between_s"], serde_json::json!([0.12, 0.9]));
        assert!(
            report
                .to_string()
                .contains("misses sent        from 0.120 s to 0.900 s of the run"),
            "{report}"
        );
    }
}
