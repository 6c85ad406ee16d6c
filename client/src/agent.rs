//! The edge agent: runs a plant closed loop against the controller on the server.
//!
//! Each sample it measures the plant, sends the Measurement (by query or on the stream)
//! and waits for the Command up to a deadline (default 0.5·ts). On a timeout or an
//! error it falls back in two stages: the next element of the last command's `u_plan`,
//! then, once that is used up, the local gain law from the SessionInfo. A command that
//! arrives after its deadline is never applied. The next Measurement reports the force
//! actually applied in `u_applied`, so the server's controller stays in sync.

use std::time::Duration;

use tokio::time::Instant;
use zmpc_control::simulation::SimulatedPlant;
use zmpc_proto::{Measurement, ReferenceValue, Scenario, SessionConfig, SessionInfo};

use crate::client::{Client, ClientError, SessionLink};
use crate::fallback::{FallbackLaw, PlanBuffer};
use crate::plant::{ExecBridge, Plant, PlantError};
use crate::scenario::{self, ReferenceSchedule, ScenarioError};
use crate::simulate::{Sample, Source, Trajectory, state_names};

/// How Measurements reach the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Publish on `measurement`, receive on `command`.
    Stream,
    /// One `step` query per sample.
    Query,
}

/// Which plant the agent drives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PlantSpec {
    /// The scenario's plant, simulated.
    Simulated,
    /// A bridge process (`--plant exec:CMD`).
    Exec(String),
}

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    /// Zenoh endpoints of the server or a router.
    pub connect: Vec<String>,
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
    pub mode: Mode,
    /// Pace samples by the wall clock.
    pub realtime: bool,
    /// Wait at most this long for each Command (default 0.5·ts).
    pub deadline: Option<Duration>,
    /// The plant.
    pub plant: PlantSpec,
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
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct AgentReport {
    /// Every sample, as in `simulate`.
    pub trajectory: Trajectory,
    /// Round-trip times of the Commands that arrived in time, in ns.
    pub round_trip_ns: Vec<u64>,
    /// The SessionInfo the server returned.
    pub info: SessionInfo,
}

impl AgentReport {
    /// Round-trip percentile p ∈ [0, 1], in µs.
    pub fn round_trip_us(&self, p: f64) -> Option<f64> {
        let mut sorted = self.round_trip_ns.clone();
        sorted.sort_unstable();
        (!sorted.is_empty()).then(|| sorted[((sorted.len() - 1) as f64 * p).round() as usize] as f64 / 1e3)
    }
}

impl std::fmt::Display for AgentReport {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(formatter, "{}", crate::simulate::Summary::of(&self.trajectory))?;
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

/// Runs the scenario against the server and returns the trajectory.
pub async fn run(options: &AgentOptions) -> Result<AgentReport, AgentError> {
    let mut scenario = options.scenario.clone();
    if let Some(config) = &options.config {
        scenario.session = config.clone();
    }
    scenario::validate(&scenario)?;
    let ts = scenario.session.ts;
    let deadline = options.deadline.unwrap_or_else(|| Duration::from_secs_f64(0.5 * ts));

    let client = Client::connect(&options.connect, &options.prefix).await?;
    let info = client
        .configure(&options.session_id, &scenario.session, Duration::from_secs(5))
        .await?;
    for warning in &info.warnings {
        tracing::warn!(session = %options.session_id, %warning, "configuration warning");
    }
    let law = FallbackLaw::from_session_info(&info);
    let link = match options.mode {
        Mode::Query => SessionLink::Query(client.stepper(&options.session_id, deadline).await?),
        Mode::Stream => SessionLink::Stream(client.stream(&options.session_id).await?),
    };
    let simulated = SimulatedPlant::new(&scenario.session.plant)?;
    let n_states = simulated.n_states();
    let mut plant = match &options.plant {
        PlantSpec::Simulated => Plant::Simulated {
            state: scenario.x0.clone().unwrap_or_else(|| vec![0.0; n_states]),
            plant: simulated,
            substeps: scenario.substeps,
        },
        PlantSpec::Exec(command) => Plant::Exec(ExecBridge::spawn(command, n_states)?),
    };

    let schedule = ReferenceSchedule::new(&scenario.reference, ts);
    let mut samples = Vec::with_capacity(scenario.steps);
    let mut round_trip_ns = Vec::with_capacity(scenario.steps);
    let mut plan = PlanBuffer::default();
    let mut previous: Option<(Vec<f64>, f64)> = None;
    let started = Instant::now();
    for k in 0..scenario.steps {
        let state = plant.measure().await?;
        let t = k as f64 * ts;
        let r = schedule.value_at(t);
        let reference = if scenario.preview {
            ReferenceValue::Preview(
                (1..=scenario.session.np)
                    .map(|i| schedule.value_at((k + i) as f64 * ts))
                    .collect(),
            )
        } else {
            ReferenceValue::SetPoint(r)
        };
        let measurement = Measurement {
            seq: k as u64 + 1,
            t: Some(t),
            state: state.clone(),
            reference,
            u_applied: previous.as_ref().map(|(_, u)| *u),
            lead: None,
        };
        let sent = Instant::now();
        let reply = tokio::time::timeout_at(sent + deadline, link.exchange(&measurement, sent + deadline))
            .await
            .unwrap_or(Err(ClientError::Timeout(deadline)));
        let previous_u = previous.as_ref().map_or(0.0, |(_, u)| *u);
        let (u, cost, source, iterations, violation) = match reply {
            // A command is applied only in time and only if every force in it is finite.
            Ok(command)
                if sent.elapsed() <= deadline
                    && command.u.is_finite()
                    && command.u_plan.iter().all(|u| u.is_finite()) =>
            {
                round_trip_ns.push(sent.elapsed().as_nanos() as u64);
                plan.refill(&command.u_plan);
                (
                    command.u,
                    Some(command.cost),
                    Source::Controller(command.status),
                    command.iterations as usize,
                    command.violation,
                )
            }
            failure => {
                let reason = match failure {
                    Ok(_) => "the command arrived after its deadline, or held a non-finite force".to_string(),
                    Err(error) => error.to_string(),
                };
                let (u, source) = match plan.take_next() {
                    Some(u) => (u, Source::PlanBuffer),
                    None => (
                        law.control(&state, previous.as_ref().map(|(x, _)| x.as_slice()), previous_u, r),
                        Source::GainLaw,
                    ),
                };
                tracing::warn!(k, stage = source.as_str(), %reason, "fallback");
                (u, None, source, 0, 0.0)
            }
        };
        plant.apply(u, ts).await?;
        samples.push(Sample {
            k,
            t,
            r,
            state: state.clone(),
            u,
            du: u - previous_u,
            cost,
            source,
            iterations,
            violation,
        });
        previous = Some((state, u));
        if options.realtime {
            tokio::time::sleep_until(started + Duration::from_secs_f64((k + 1) as f64 * ts)).await;
        }
    }
    plant.close().await;
    drop(link);
    client.close().await;
    Ok(AgentReport {
        trajectory: Trajectory {
            ts,
            state_names: state_names(&scenario.session.plant),
            samples,
        },
        round_trip_ns,
        info,
    })
}
