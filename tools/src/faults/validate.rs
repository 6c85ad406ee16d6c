//! The network model against reality: a cell of the matrix run for real, with the agent
//! in real time over zenoh `udp/` through the fault proxy ([`super::proxy`]) to a real
//! server, next to the model's seeded runs of the same cell.
//!
//! The real run uses the model's own parameters: one-way delay RTT/2 plus jitter of
//! width `jitter_fraction`·RTT/2, the same loss in each direction, and link outages at
//! the times the model draws for the run's seed. It differs where reality does: zenoh
//! batches, sends keep-alives and may fragment, so a "message" of the model is a
//! datagram of the proxy; the agent's plant has no measurement noise; the times are
//! the machine's.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::UdpSocket;
use tokio::sync::Notify;
use zmpc_proto::{Scenario, SetPointChange};

use super::matrix::{Aggregate, Cell, Variant};
use super::network::{NetworkModel, OutageClass};
use super::proxy::{self, FaultClock, FaultSpec, ProxyCounts};
use super::rng::Draws;
use super::sim::{RunOutcome, Task, has_fallen};
use zmpc_agent::{AgentError, AgentOptions, Trajectory};

/// How long after the first sample the proxy's faults begin. Zenoh sends the
/// declarations of a session (key expressions, subscribers) once, over the same
/// unreliable link as the data: a lost one leaves that key dead for the whole session
/// ("Route data with unknown scope" in the server's log). Some go out with the first
/// messages of the loop, so the faults wait until those are through; the model's
/// losses start at t = 0, so the real runs see 0.5 s (of 10 s) fewer losses before the
/// step. docs/reliability.md has the whole story.
pub const WARM_UP: Duration = Duration::from_millis(500);

/// Why a real run could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ValidateError {
    /// The cell cannot be run through the proxy (a server crash is not a link fault).
    #[error(
        "a server outage cannot be injected by the proxy: kill the server instead (tests/integration/crash_restart.rs)"
    )]
    ServerOutage,
    /// The proxy's socket failed.
    #[error("proxy: {0}")]
    Proxy(#[from] std::io::Error),
    /// The agent failed.
    #[error(transparent)]
    Agent(#[from] AgentError),
}

/// One real run.
#[derive(Debug, Clone, PartialEq)]
pub struct RealRun {
    /// Falls, max |θ|, tracking RMS and sources, as the model counts them.
    pub outcome: RunOutcome,
    /// Median round trip of the Commands that arrived in time, in ms.
    pub round_trip_p50_ms: Option<f64>,
    /// What the proxy did.
    pub proxy: ProxyCounts,
}

/// The agent's scenario for `task` at the cell's period, on `variant`'s session.
pub fn scenario(cell: &Cell, variant: Variant, task: &Task) -> Scenario {
    let session = variant.config(cell.ts, task.session.as_ref());
    Scenario {
        x0: None,
        steps: (task.duration / session.ts).round() as usize,
        substeps: task.substeps,
        // The step on the first output; any others are held at 0.
        reference: [(0.0, 0.0), (task.step_at, task.step)]
            .into_iter()
            .map(|(t_from, first)| {
                let mut value = vec![0.0; session.plant.n_outputs()];
                value[0] = first;
                SetPointChange { t_from, value }
            })
            .collect(),
        preview: false,
        session,
        ..Scenario::default()
    }
}

/// The proxy's faults for `cell` in run `seed`: the model's delays, loss and outages.
pub fn fault_spec(cell: &Cell, task: &Task, seed: u64) -> Result<FaultSpec, ValidateError> {
    let conditions = cell.conditions;
    if matches!(conditions.outage, OutageClass::Server { .. }) {
        return Err(ValidateError::ServerOutage);
    }
    let one_way = conditions.round_trip / 2.0;
    let model = NetworkModel::new(conditions, Draws::new(seed), task.step_at, task.duration);
    Ok(FaultSpec {
        delay: Duration::from_secs_f64(one_way),
        jitter: Duration::from_secs_f64(conditions.jitter_fraction * one_way),
        loss: conditions.loss,
        outages: model
            .outages()
            .iter()
            .map(|outage| {
                (
                    // Outages count from the arming, WARM_UP into the run.
                    Duration::from_secs_f64((outage.start - WARM_UP.as_secs_f64()).max(0.0)),
                    Duration::from_secs_f64(outage.end - outage.start),
                )
            })
            .collect(),
        resets: Vec::new(),
        seed,
    })
}

/// What a real trajectory comes to, counted as the model counts its runs: up to the
/// sample at which it fell, if it did.
pub fn outcome_of(trajectory: &Trajectory, plant: &zmpc_proto::Plant) -> RunOutcome {
    let mut outcome = RunOutcome::default();
    let mut squared_error = 0.0;
    let mut counted = 0;
    for sample in &trajectory.samples {
        if matches!(plant, zmpc_proto::Plant::CartPendulum(_)) {
            outcome.max_abs_theta = outcome.max_abs_theta.max(sample.state[2].abs());
        }
        if has_fallen(plant, &sample.state) {
            outcome.fell_at = Some(sample.t);
            break;
        }
        outcome.sources[sample.source.slot()] += 1;
        squared_error += (sample.r[0] - sample.y[0]).powi(2);
        counted += 1;
    }
    outcome.tracking_rms = (squared_error / counted.max(1) as f64).sqrt();
    outcome
}

/// Runs `variant` on `cell` for real: a proxy on a free loopback UDP port in front of
/// the server's zenoh `udp/` endpoint `server`, and a real-time agent on session
/// `session` through it.
pub async fn real_run(
    server: SocketAddr,
    cell: &Cell,
    variant: Variant,
    task: &Task,
    seed: u64,
    session: &str,
) -> Result<RealRun, ValidateError> {
    let spec = fault_spec(cell, task, seed)?;
    let socket = Arc::new(UdpSocket::bind("127.0.0.1:0").await?);
    let listen = socket.local_addr()?;
    let (stop, stopped) = tokio::sync::watch::channel(false);
    // Faults from WARM_UP after the first sample on; see FaultClock and WARM_UP.
    let clock = FaultClock::default();
    let loop_started = Arc::new(Notify::new());
    tokio::spawn({
        let (clock, loop_started) = (clock.clone(), Arc::clone(&loop_started));
        async move {
            loop_started.notified().await;
            tokio::time::sleep(WARM_UP).await;
            clock.arm();
        }
    });
    let proxy = tokio::spawn(async move { proxy::udp(socket, server, &spec, clock, stopped).await });
    let options = AgentOptions {
        realtime: true,
        policy: variant.policy,
        loop_started: Some(loop_started),
        ..AgentOptions::new(vec![format!("udp/{listen}")], session, scenario(cell, variant, task))
    };
    let plant = options.scenario.session.plant.clone();
    let report = zmpc_agent::run(&options).await;
    let _ = stop.send(true);
    let counts = proxy.await.map_err(|join| std::io::Error::other(join.to_string()))??;
    let report = report?;
    Ok(RealRun {
        outcome: outcome_of(&report.trajectory, &plant),
        round_trip_p50_ms: report.round_trip_us(0.5).map(|us| us / 1e3),
        proxy: counts,
    })
}

/// The model's aggregate and the real runs of one variant in one cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// The cell.
    pub cell: Cell,
    /// The policy.
    pub variant: Variant,
    /// The model's seeded runs.
    pub model: Aggregate,
    /// The real runs.
    pub real: Vec<RealRun>,
}

impl Comparison {
    /// The real runs summed as the model's are.
    pub fn real_aggregate(&self) -> Aggregate {
        let outcomes: Vec<RunOutcome> = self.real.iter().map(|run| run.outcome).collect();
        Aggregate::of(&outcomes)
    }

    /// The share of datagrams the proxy dropped, in %.
    pub fn dropped_percent(&self) -> f64 {
        let (dropped, total) = self.real.iter().fold((0, 0), |(dropped, total), run| {
            (
                dropped + run.proxy.dropped,
                total + run.proxy.dropped + run.proxy.forwarded,
            )
        });
        100.0 * dropped as f64 / total.max(1) as f64
    }
}

/// A Markdown table of comparisons: the model's row and the real row of each.
pub fn markdown_table(comparisons: &[Comparison]) -> String {
    use std::fmt::Write;
    let mut out = String::from(
        "| ts (s) | RTT (ms) | loss | outages | policy | source | runs | falls | max \\|θ\\| (rad) | \
         command / plan / law / held (%) | datagrams dropped | RTT p50 (ms) |\n\
         |---|---|---|---|---|---|---:|---:|---:|---|---:|---:|\n",
    );
    for comparison in comparisons {
        let cell = &comparison.cell;
        let columns = format!(
            "{} | {:.0} | {:.0} % | {} | {}",
            cell.ts,
            cell.conditions.round_trip * 1e3,
            cell.conditions.loss * 100.0,
            cell.outage_label(),
            comparison.variant.label()
        );
        let shares = |aggregate: &Aggregate| {
            aggregate
                .source_percent()
                .map(|share| format!("{share:.1}"))
                .join(" / ")
        };
        let model = &comparison.model;
        let _ = writeln!(
            out,
            "| {columns} | model | {} | {} | {:.3} | {} | – | {:.1} |",
            model.runs,
            model.falls,
            model.max_abs_theta,
            shares(model),
            (cell.conditions.round_trip + 2.0 * super::network::BASE_ONE_WAY) * 1e3
        );
        let real = comparison.real_aggregate();
        let mut p50: Vec<f64> = comparison.real.iter().filter_map(|run| run.round_trip_p50_ms).collect();
        p50.sort_by(f64::total_cmp);
        let _ = writeln!(
            out,
            "| {columns} | **real** | {} | {} | {:.3} | {} | {:.1} % | {} |",
            real.runs,
            real.falls,
            real.max_abs_theta,
            shares(&real),
            comparison.dropped_percent(),
            p50.get(p50.len() / 2).map_or("–".to_string(), |ms| format!("{ms:.1}"))
        );
    }
    out
}
