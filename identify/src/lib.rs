//! zmpc-identify: from a recording to the plant's model and its sensors' noise.
//!
//! # Layout
//! - `experiment`: a [`Recording`](zmpc_recording::Recording) as [`Experiment`]: runs
//!   of consecutive samples with the values measured and the inputs really applied.
//! - `shooting`: the multiple-shooting least-squares fit of a model's free parameters,
//!   window initial states and sensor noise, with the parameters' standard errors.
//! - `cart`: the cart-pendulum's physical parameters, on eq. (5)–(6) ([`identify_cart`]).
//! - `linear`: a discrete (A, B) of the recording's order ([`identify_state_space`]).
//! - `error`: [`IdentifyError`], the refusals with what to do about them.
//!
//! Either way the result is an [`Identification`]: the plant, each parameter with its
//! standard error, each measured state's noise and fit, and the simulated windows to
//! draw beside the measurements; [`Identification::config`] makes the session config
//! to run with it.
//!
//! Invariant: no IO; the numbers come from the recording alone, and the recorded
//! configuration gives the structure (states, measured indices, period) and the start.

#![warn(missing_docs)]
mod cart;
mod error;
mod experiment;
mod linear;
mod shooting;

pub use cart::{CartOptions, PARAMETER_NAMES, identify as identify_cart};
pub use error::IdentifyError;
pub use experiment::{Experiment, Segment};
pub use linear::identify as identify_state_space;

use zmpc_control::SimulatedPlant;
use zmpc_proto::{Plant, SessionConfig};

/// One parameter of the identified model.
#[derive(Debug, Clone, PartialEq)]
pub struct ParameterEstimate {
    /// Its name: a config field (`cart_friction`) or a matrix entry (`a[1][2]`).
    pub name: String,
    /// Its value.
    pub value: f64,
    /// Its standard error; `None` when it was held fixed.
    pub standard_error: Option<f64>,
}

/// How well the model explains one measured state.
#[derive(Debug, Clone, PartialEq)]
pub struct StateFit {
    /// The state index.
    pub state: usize,
    /// The standard deviation of its measurement noise, from the residuals.
    pub noise_std: f64,
    /// The rms of simulated − measured over the fit's windows (free runs from each
    /// window's fitted initial state).
    pub window_rms: f64,
    /// The rms of the one-sample prediction from each measured state; `None` when
    /// not every state is measured.
    pub one_step_rms: Option<f64>,
}

/// The model's simulation of one window, to draw beside the measurements.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedWindow {
    /// The seq of its first sample.
    pub first_seq: u64,
    /// The simulated state of each sample, every state.
    pub states: Vec<Vec<f64>>,
}

/// What a recording told of its plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Identification {
    /// The identified plant.
    pub plant: Plant,
    /// Every parameter, free or fixed.
    pub estimates: Vec<ParameterEstimate>,
    /// Each measured state, in the order of the Measurements' values.
    pub states: Vec<StateFit>,
    /// The simulated windows.
    pub windows: Vec<SimulatedWindow>,
    /// The samples used.
    pub samples: usize,
    /// Samples per window.
    pub window: usize,
    /// Model evaluations the fit took.
    pub evaluations: usize,
}

impl Identification {
    fn new(
        plant: Plant,
        estimates: Vec<ParameterEstimate>,
        fitted: shooting::Fitted,
        one_step: Option<Vec<f64>>,
        experiment: &Experiment,
    ) -> Self {
        let mut states = fitted.states;
        if let Some(one_step) = one_step {
            for (fit, rms) in states.iter_mut().zip(one_step) {
                fit.one_step_rms = Some(rms);
            }
        }
        Self {
            plant,
            estimates,
            states,
            windows: fitted.windows,
            samples: experiment.samples(),
            window: fitted.window,
            evaluations: fitted.evaluations,
        }
    }

    /// `recorded` with the identified plant and, for a session with an estimator, the
    /// measurement noise (variances, one per measured state).
    pub fn config(&self, recorded: &SessionConfig) -> SessionConfig {
        let mut config = recorded.clone();
        config.plant = self.plant.clone();
        if let Some(estimator) = &mut config.estimator {
            estimator.measurement_noise = Some(self.states.iter().map(|fit| fit.noise_std * fit.noise_std).collect());
        }
        config
    }
}

impl std::fmt::Display for Identification {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            formatter,
            "samples            {} (windows of {})",
            self.samples, self.window
        )?;
        writeln!(formatter, "parameter            value          standard error")?;
        for estimate in &self.estimates {
            match estimate.standard_error {
                Some(error) => writeln!(
                    formatter,
                    "  {:<19}{:<15.6e}{:.2e} ({:.2} %)",
                    estimate.name,
                    estimate.value,
                    error,
                    100.0 * error / estimate.value.abs().max(f64::MIN_POSITIVE)
                )?,
                None => writeln!(formatter, "  {:<19}{:<15.6e}fixed", estimate.name, estimate.value)?,
            }
        }
        write!(
            formatter,
            "state                noise std      window rms     one-step rms"
        )?;
        let names = zmpc_recording::state_names(&self.plant);
        for fit in &self.states {
            let one_step = fit
                .one_step_rms
                .map_or_else(|| "–".to_string(), |rms| format!("{rms:.3e}"));
            write!(
                formatter,
                "\n  {:<19}{:<15.3e}{:<15.3e}{one_step}",
                names.get(fit.state).map_or("?", String::as_str),
                fit.noise_std,
                fit.window_rms
            )?;
        }
        Ok(())
    }
}

/// The root mean square of `values` (0 for none).
fn rms(values: &[f64]) -> f64 {
    (values.iter().map(|value| value * value).sum::<f64>() / values.len().max(1) as f64).sqrt()
}

/// With every state measured: the rms, per state, of x(k+1) predicted by `plant` from
/// the measured x(k) under u(k), less the measured x(k+1).
fn one_step_rms(experiment: &Experiment, plant: &SimulatedPlant, substeps: usize) -> Option<Vec<f64>> {
    if !experiment.measures_every_state() {
        return None;
    }
    let n = experiment.measured.len();
    let mut errors = vec![Vec::new(); n];
    let mut state = vec![0.0; n];
    for segment in &experiment.segments {
        for (k, u) in segment.u.iter().enumerate() {
            // The values are in `measured` order: put them in state order.
            for (slot, &index) in experiment.measured.iter().enumerate() {
                state[index] = segment.y[k][slot];
            }
            plant.advance(&mut state, u, experiment.config.ts, substeps);
            for (slot, &index) in experiment.measured.iter().enumerate() {
                errors[slot].push(state[index] - segment.y[k + 1][slot]);
            }
        }
    }
    Some(errors.iter().map(|errors| rms(errors)).collect())
}
