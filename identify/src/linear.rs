//! A discrete linear model x(k+1) = A·x(k) + B·u(k), y = C·x, of the recording's
//! order: the multiple-shooting fit of [`crate::shooting`] on the entries of A and B.
//!
//! The fit starts from the least-squares (A, B) of the one-sample regression
//! x(k+1) ≈ [A B]·[x(k); u(k)]. C is the recorded session's, and the order the
//! recorded plant's number of states. Every state must be measured: from fewer, any
//! change of basis that keeps C fits as well, and (A, B) is not unique.

use lm_nalgebra::DMatrix;
use zmpc_control::SimulatedPlant;
use zmpc_proto::{Plant, StateSpace};

use crate::error::IdentifyError;
use crate::experiment::Experiment;
use crate::shooting::{self, Model};
use crate::{Identification, ParameterEstimate};

/// A discrete (A, B) of n states and m inputs, every entry free.
struct Linear {
    n: usize,
    m: usize,
}

impl Linear {
    fn matrices(&self, free: &[f64]) -> (nalgebra::DMatrix<f64>, nalgebra::DMatrix<f64>) {
        let (n, m) = (self.n, self.m);
        let a = nalgebra::DMatrix::from_row_slice(n, n, &free[..n * n]);
        let b = nalgebra::DMatrix::from_row_slice(n, m, &free[n * n..n * (n + m)]);
        (a, b)
    }
}

impl Model for Linear {
    fn n_states(&self) -> usize {
        self.n
    }

    fn names(&self) -> Vec<String> {
        let a = (0..self.n).flat_map(|i| (0..self.n).map(move |j| format!("a[{i}][{j}]")));
        let b = (0..self.n).flat_map(|i| (0..self.m).map(move |j| format!("b[{i}][{j}]")));
        a.chain(b).collect()
    }

    fn plant(&self, free: &[f64]) -> Option<SimulatedPlant> {
        let (a, b) = self.matrices(free);
        Some(SimulatedPlant::Discrete { a, b })
    }

    fn guess_state(&self, _index: usize, _measured: &dyn Fn(usize, usize) -> Option<f64>, _ts: f64) -> f64 {
        0.0
    }

    /// An entry of A or B may be 0: its standard error is not compared with it.
    fn checks_relative_error(&self) -> bool {
        false
    }
}

/// [A B] by least squares on the one-sample regression, every state measured.
fn least_squares(experiment: &Experiment, n: usize, m: usize) -> Option<Vec<f64>> {
    let pairs: Vec<(Vec<f64>, Vec<f64>)> = experiment
        .segments
        .iter()
        .flat_map(|segment| {
            segment.u.iter().enumerate().map(|(k, u)| {
                let mut state = vec![0.0; n];
                let mut next = vec![0.0; n];
                for (slot, &index) in experiment.measured.iter().enumerate() {
                    state[index] = segment.y[k][slot];
                    next[index] = segment.y[k + 1][slot];
                }
                state.extend_from_slice(u);
                (state, next)
            })
        })
        .collect();
    let z = DMatrix::from_fn(n + m, pairs.len(), |row, column| pairs[column].0[row]);
    let x1 = DMatrix::from_fn(n, pairs.len(), |row, column| pairs[column].1[row]);
    // Θ = [A B] = X₁·Zᵀ·(Z·Zᵀ)⁻¹, by the pseudo-inverse.
    let theta = x1 * z.transpose() * (&z * z.transpose()).pseudo_inverse(1e-12).ok()?;
    let a = (0..n).flat_map(|i| (0..n).map(move |j| (i, j)));
    let b = (0..n).flat_map(|i| (0..m).map(move |j| (i, n + j)));
    Some(a.chain(b).map(|entry| theta[entry]).collect())
}

/// Identifies a discrete (A, B) of the recording's order; C is the recorded one.
pub fn identify(experiment: &Experiment, window: Option<usize>) -> Result<Identification, IdentifyError> {
    let config = &experiment.config;
    let (n, m) = (config.plant.n_states(), config.plant.n_inputs());
    let linear = Linear { n, m };
    if !experiment.measures_every_state() {
        return Err(IdentifyError::Structural(format!(
            "a state_space model of {n} states is not unique from {} measured values: any change of basis \
             that keeps C fits them as well; measure every state, or identify the cart's parameters",
            experiment.measured.len()
        )));
    }
    let start = least_squares(experiment, n, m)
        .ok_or_else(|| IdentifyError::Fit("the one-sample least squares is singular".to_string()))?;
    let scale = vec![1.0; start.len()];
    let window = window.unwrap_or((1.0 / config.ts).round() as usize);
    let fitted = shooting::fit(experiment, &linear, &start, &scale, window, 1)?;
    let (a, b) = linear.matrices(&fitted.values);
    let c = zmpc_control::linear_model(&config.plant)
        .map_err(|error| IdentifyError::Fit(format!("the recorded plant: {error}")))?
        .c;
    let rows = |matrix: &nalgebra::DMatrix<f64>| -> Vec<Vec<f64>> {
        matrix.row_iter().map(|row| row.iter().copied().collect()).collect()
    };
    let plant = Plant::StateSpace(StateSpace {
        a: rows(&a),
        b: rows(&b),
        c: rows(&c),
        discrete: true,
    });
    let simulated = SimulatedPlant::Discrete { a, b };
    let one_step = crate::one_step_rms(experiment, &simulated, 1);
    let estimates = linear
        .names()
        .into_iter()
        .zip(fitted.values.iter().zip(&fitted.standard_errors))
        .map(|(name, (&value, &error))| ParameterEstimate {
            name,
            value,
            standard_error: Some(error),
        })
        .collect();
    Ok(Identification::new(plant, estimates, fitted, one_step, experiment))
}
