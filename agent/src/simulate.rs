//! The offline closed loop: a simulated plant driven by an in-process controller.
//!
//! Row k holds the true state at t = k·ts, the force u(k) computed from it (or from
//! what the scenario's sensor read of it) and held over [t, t + ts), and that step's
//! cost, status and iterations. The controller answers each sample's Measurement as
//! the server does ([`SessionController`]: the seq rules, the estimator). The plant,
//! the scenario's `plant` when it gives one, is then advanced by one sample with
//! `substeps` RK4 steps under u(k) plus the scenario's disturbance. With an
//! excitation, u(k) is the controller's force plus the excitation's, and the next
//! Measurement reports it in `u_applied`, as the edge agent does.
//!
//! [`simulate_recorded`] also returns the run as a [`Recording`], as the edge agent
//! records one (`--record`), stamped with the simulated time.

use zmpc_client::Source;
use zmpc_control::{
    ConfigError, ControlLaw, Prbs, ReferenceSchedule, Refusal, SessionController, SimulatedPlant, SolveStatus,
};
use zmpc_proto::{ConfigChange, ConfigEvent, Measurement, PlantSample, Scenario};
use zmpc_recording::{RecordedStep, Recording, Stamped, unix_ns};

pub use zmpc_recording::{OutputMap, state_names};

use crate::scenario::{self, ScenarioError};

/// One sample of a closed-loop run.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Sample index k.
    pub k: usize,
    /// Time t = k·ts in seconds.
    pub t: f64,
    /// The reference r(k), one value per output.
    pub r: Vec<f64>,
    /// The outputs y(k) = C·x(k).
    pub y: Vec<f64>,
    /// The plant's true state x(k).
    pub state: Vec<f64>,
    /// The state x̂(k) the controller used, for a session with an estimator.
    pub state_estimate: Option<Vec<f64>>,
    /// The inputs u(k) applied over [t, t + ts) (the force on the cart).
    pub u: Vec<f64>,
    /// The moves Δu(k).
    pub du: Vec<f64>,
    /// The cost J of eq. (16) at the optimum; `None` when the force came from a fallback.
    pub cost: Option<f64>,
    /// Where the force came from: the controller (with its solve status) or a fallback.
    pub source: Source,
    /// Iterations of the QP solver: Hildreth sweeps or active-set changes (0 for a
    /// fallback).
    pub iterations: usize,
    /// Largest constraint violation of the solution.
    pub violation: f64,
}

/// A whole closed-loop run.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Sampling period in seconds.
    pub ts: f64,
    /// Names of the state columns: `x, xdot, theta, thetadot` for the cart-pendulum,
    /// `x0 … x{n−1}` otherwise.
    pub state_names: Vec<String>,
    /// One entry per sample.
    pub samples: Vec<Sample>,
}

impl Trajectory {
    /// The time from which `holds` is true of the plant's state at every sample to the
    /// end of the run (0 if always), or `None` if it fails at the last sample: e.g. when
    /// a swing-up is up for good, `|state| state[2].abs() < 0.05`.
    pub fn holding_from(&self, holds: impl Fn(&[f64]) -> bool) -> Option<f64> {
        match self.samples.iter().rposition(|sample| !holds(&sample.state)) {
            Some(k) if k + 1 == self.samples.len() => None,
            Some(k) => Some(self.samples[k + 1].t),
            None => Some(0.0),
        }
    }
}

/// What a swing-up did ([`Trajectory::swing_up`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SwingUpFigures {
    /// From when |θ| < 0.05 rad for good, if it got there.
    pub up: Option<f64>,
    /// From when, besides, |x| < 1 cm for good.
    pub settled: Option<f64>,
    /// The largest |x| of the run, in m.
    pub max_abs_x: f64,
    /// The largest |F| applied, in N.
    pub max_abs_u: f64,
}

impl Trajectory {
    /// The figures of a cart-pendulum run swinging up to the upright at x = 0.
    pub fn swing_up(&self) -> SwingUpFigures {
        let largest = |value: fn(&Sample) -> f64| self.samples.iter().map(value).fold(0.0, f64::max);
        SwingUpFigures {
            up: self.holding_from(|s| s[2].abs() < 0.05),
            settled: self.holding_from(|s| s[2].abs() < 0.05 && s[0].abs() < 0.01),
            max_abs_x: largest(|sample| sample.state[0].abs()),
            max_abs_u: largest(|sample| sample.u[0].abs()),
        }
    }
}

/// Why a simulation could not run to the end.
#[derive(Debug, thiserror::Error)]
pub enum SimulateError {
    /// The scenario itself is invalid.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// The controller configuration is invalid.
    #[error("session config: {0}")]
    Config(#[from] ConfigError),
    /// The controller refused a step, e.g. because the plant diverged to non-finite values.
    #[error("step {k}: {source}")]
    Step {
        /// The sample at which the step failed.
        k: usize,
        /// The controller's reason.
        source: Refusal,
    },
}

/// Runs `scenario` closed loop with the controller in process.
///
/// A scenario whose `measurement` reads only some states gets an estimator on its
/// session if it has none ([`scenario::with_estimator`]).
pub fn simulate(scenario: &Scenario) -> Result<Trajectory, SimulateError> {
    run(scenario, None)
}

/// Runs `scenario` as [`simulate`] does, and returns the run's recording too: its
/// configuration, each Measurement and Command, and the plant's true state, stamped
/// with the simulated time from now on.
pub fn simulate_recorded(scenario: &Scenario) -> Result<(Trajectory, Recording), SimulateError> {
    let mut recording = Recording::default();
    let trajectory = run(scenario, Some(&mut recording))?;
    Ok((trajectory, recording))
}

fn run(scenario: &Scenario, mut recording: Option<&mut Recording>) -> Result<Trajectory, SimulateError> {
    let scenario = &scenario::with_estimator(scenario.clone());
    scenario::validate(scenario)?;
    let config = &scenario.session;
    let started_ns = unix_ns();
    let sample_ns = |k: usize| started_ns + (k as f64 * config.ts * 1e9) as u64;
    if let Some(recording) = recording.as_deref_mut() {
        recording.configs.push(Stamped {
            at_ns: started_ns,
            message: ConfigEvent {
                change: ConfigChange::Configure,
                config: config.clone(),
            },
        });
    }
    let mut session = SessionController::new(ControlLaw::new(config)?)?;
    let plant = SimulatedPlant::new(&scenario::simulated_plant(scenario, &config.plant)?)?;
    let sensor = scenario::sensor(scenario, plant.n_states())?;
    let outputs = OutputMap::new(&config.plant)?;
    let p = session.controller().n_outputs();
    let schedule = ReferenceSchedule::new(&scenario.reference, config.ts, p);
    let mut state = scenario.x0.clone().unwrap_or_else(|| vec![0.0; plant.n_states()]);
    let mut excitation = scenario.excite.map(|excite| Prbs::new(excite, plant.n_inputs()));
    let mut samples = Vec::with_capacity(scenario.steps);
    // The inputs applied over the last sample, when they are not the controller's.
    let mut u_applied = None;
    for k in 0..scenario.steps {
        let t = k as f64 * config.ts;
        let r = schedule.value_at(t).to_vec();
        let reference = schedule.wire_reference(k as u64, config.ts, scenario.preview.then_some(config.preview_len()));
        let mut measurement = match &sensor {
            Some(sensor) => Measurement::of_measured(k as u64, sensor.read(&state, k as u64), reference),
            None => Measurement::new(k as u64, state.clone(), reference),
        };
        measurement.u_applied = u_applied.take();
        let command = session
            .answer(&measurement)
            .map_err(|source| SimulateError::Step { k, source })?
            .command;
        // The nonlinear law's preparation for the next sample, as a server runs it once
        // the Command has left.
        session.prepare();
        let u = match &mut excitation {
            Some(excitation) => {
                let excited = excitation.excite(k as u64, &command.u);
                u_applied = Some(excited.clone());
                excited
            }
            None => command.u.clone(),
        };
        let applied = scenario::disturbed(scenario, &u, t);
        if let Some(recording) = recording.as_deref_mut() {
            let at_ns = sample_ns(k);
            recording.plant.push(Stamped {
                at_ns,
                message: PlantSample {
                    seq: k as u64,
                    t,
                    state: state.clone(),
                    u: u.clone(),
                    source: command.status.to_string(),
                },
            });
            recording.steps.push(RecordedStep {
                measurement,
                received_ns: at_ns,
                command: Some(command.clone()),
                sent_ns: at_ns,
            });
        }
        samples.push(Sample {
            k,
            t,
            y: outputs.of(&state),
            r,
            state: state.clone(),
            state_estimate: command.state_estimate,
            du: command.du,
            cost: Some(command.cost),
            source: Source::Controller(command.status),
            iterations: command.iterations as usize,
            violation: command.violation,
            u,
        });
        plant.advance(&mut state, &applied, config.ts, scenario.substeps);
    }
    Ok(Trajectory {
        ts: config.ts,
        state_names: state_names(&config.plant),
        samples,
    })
}

/// Figures of merit of a run, as printed by the CLI.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Number of samples.
    pub steps: usize,
    /// Root-mean-square of r(k) − y(k) over the run and the outputs known at the edge.
    pub tracking_rms: f64,
    /// Largest |θ| (state 2) over the run, for a cart-pendulum.
    pub max_abs_theta: Option<f64>,
    /// Largest |Δu| over the inputs.
    pub max_abs_du: f64,
    /// Largest |u| over the inputs.
    pub max_abs_u: f64,
    /// Largest reported constraint violation.
    pub max_violation: f64,
    /// Steps by solve status, in the order of `SolveStatus::ALL`.
    pub status_counts: [usize; SolveStatus::ALL.len()],
    /// Samples whose force came from fallback stage 1 (plan buffer), stage 2 (gain law),
    /// or was held from an earlier sample.
    pub fallback_counts: [usize; 3],
    /// The first output at the last sample.
    pub final_output: f64,
}

impl Summary {
    /// Summarises a trajectory.
    pub fn of(trajectory: &Trajectory) -> Self {
        let samples = &trajectory.samples;
        let max_abs = |value: fn(&Sample) -> f64| samples.iter().map(value).fold(0.0, |a: f64, b| a.max(b.abs()));
        let largest = |values: &[f64]| values.iter().fold(0.0, |a: f64, b| a.max(b.abs()));
        // Outputs unknown at the edge (NaN: not measured, or a sample without a reading)
        // are left out.
        let errors = samples
            .iter()
            .flat_map(|s| s.r.iter().zip(&s.y).map(|(r, y)| r - y))
            .filter(|error| error.is_finite());
        let (squared_error, values) = errors.fold((0.0, 0usize), |(sum, n), error| (sum + error * error, n + 1));
        let mut status_counts = [0; SolveStatus::ALL.len()];
        let mut fallback_counts = [0; 3];
        for sample in samples {
            match sample.source {
                Source::Controller(status) => {
                    if let Some(slot) = SolveStatus::ALL.iter().position(|candidate| *candidate == status) {
                        status_counts[slot] += 1;
                    }
                }
                Source::PlanBuffer => fallback_counts[0] += 1,
                Source::GainLaw => fallback_counts[1] += 1,
                Source::Held => fallback_counts[2] += 1,
            }
        }
        Self {
            steps: samples.len(),
            tracking_rms: (squared_error / values.max(1) as f64).sqrt(),
            max_abs_theta: (trajectory.state_names.get(2).map(String::as_str) == Some("theta"))
                .then(|| max_abs(|s| s.state[2])),
            max_abs_du: samples.iter().map(|s| largest(&s.du)).fold(0.0, f64::max),
            max_abs_u: samples.iter().map(|s| largest(&s.u)).fold(0.0, f64::max),
            max_violation: max_abs(|s| s.violation),
            status_counts,
            fallback_counts,
            final_output: samples.last().and_then(|s| s.y.first().copied()).unwrap_or(0.0),
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(formatter, "steps              {}", self.steps)?;
        writeln!(formatter, "tracking RMS       {:.4} m", self.tracking_rms)?;
        writeln!(formatter, "final position     {:.4} m", self.final_output)?;
        if let Some(theta) = self.max_abs_theta {
            writeln!(formatter, "max |theta|        {theta:.4} rad")?;
        }
        writeln!(formatter, "max |u|            {:.3} N", self.max_abs_u)?;
        writeln!(formatter, "max |du|           {:.3} N", self.max_abs_du)?;
        writeln!(formatter, "max violation      {:.2e}", self.max_violation)?;
        write!(formatter, "solver status      ")?;
        for (i, (status, count)) in SolveStatus::ALL.iter().zip(self.status_counts).enumerate() {
            write!(formatter, "{}{status} {count}", if i == 0 { "" } else { ", " })?;
        }
        let [plan, law, held] = self.fallback_counts;
        if plan + law + held > 0 {
            write!(
                formatter,
                "\nfallbacks          plan buffer {plan}, gain law {law}, held {held}"
            )?;
        }
        Ok(())
    }
}
