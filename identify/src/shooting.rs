//! Multiple-shooting least squares: a model's parameters from the runs of an
//! [`Experiment`].
//!
//! The runs are cut into windows of about `window` samples. Each window's initial
//! state s_w is unknown, as are the free parameters p; the fit minimises
//!
//! ```text
//! Σ_w Σ_j Σ_i ( [Φ_p^j(s_w; u)]_i − y_i(w, j) )² / σ_i²
//! ```
//!
//! where Φ_p^j is j samples of the model under the recorded inputs, y_i the measured
//! values of state i and σ_i their noise. Short windows keep an unstable plant from
//! blowing a wrong guess up; the window states absorb the states not measured. The
//! Levenberg–Marquardt method (the `levenberg-marquardt` crate) solves it, with a
//! Jacobian by central differences: a parameter moves every window, a window's state
//! only its own.
//!
//! σ_i is re-estimated from the residuals and the fit repeated until it settles:
//! σ_i² = Σ e_i² / (n_i·(1 − P/N)), with P unknowns and N residuals. The parameters'
//! covariance is s²·(JᵀJ)⁻¹ at the solution, s² the whitened residuals' mean square
//! per degree of freedom; its diagonal gives the standard errors. A parameter the
//! measurements do not depend on, a set of them the Jacobian cannot tell apart, or
//! one whose standard error exceeds half its value is refused by name.

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use lm_nalgebra::{DMatrix, DVector, Dyn, Owned};
use zmpc_control::SimulatedPlant;

use crate::error::IdentifyError;
use crate::experiment::Experiment;
use crate::{SimulatedWindow, StateFit};

/// The residual of a window whose model is outside the physical region: large, so
/// that the step is rejected.
const OUTSIDE: f64 = 1e6;
/// The relative standard error above which a parameter counts as not identified.
const MAX_RELATIVE_ERROR: f64 = 0.5;
/// Least samples of a window.
pub const MIN_WINDOW: usize = 3;
/// Re-estimations of the noise.
const MAX_PASSES: usize = 5;
/// The singular value (of the column-normalised Jacobian) under which a direction of
/// the parameters counts as unseen.
const UNSEEN: f64 = 1e-8;

/// A model with free parameters.
pub trait Model {
    /// The number of states.
    fn n_states(&self) -> usize;
    /// The free parameters' names.
    fn names(&self) -> Vec<String>;
    /// The model at the free parameters' values `free`; `None` outside the region
    /// where it means anything (a non-positive mass).
    fn plant(&self, free: &[f64]) -> Option<SimulatedPlant>;
    /// A first guess of the state not measured at `index`, from the window's
    /// measured values (`measured(sample, index)`, samples from the window's start).
    fn guess_state(&self, index: usize, measured: &dyn Fn(usize, usize) -> Option<f64>, ts: f64) -> f64;
    /// Whether a parameter whose standard error exceeds half its value is refused
    /// (not for one that may well be 0).
    fn checks_relative_error(&self) -> bool {
        true
    }
}

/// One shooting window: samples `start..start + len` of a segment.
#[derive(Debug, Clone, Copy)]
struct Window {
    segment: usize,
    start: usize,
    len: usize,
    /// Its first residual row.
    row: usize,
}

/// The fitted parameters, their standard errors and the fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Fitted {
    /// The free parameters' values.
    pub values: Vec<f64>,
    /// Their standard errors.
    pub standard_errors: Vec<f64>,
    /// Each measured state's noise and fit (one-step rms left to the caller).
    pub states: Vec<StateFit>,
    /// The simulated windows.
    pub windows: Vec<SimulatedWindow>,
    /// Samples per window.
    pub window: usize,
    /// Model evaluations.
    pub evaluations: usize,
}

struct Shooting<'a, M: Model> {
    experiment: &'a Experiment,
    model: &'a M,
    windows: Vec<Window>,
    /// The scale each free parameter is fitted in.
    scale: Vec<f64>,
    /// 1/σ of each measured value.
    weights: Vec<f64>,
    substeps: usize,
    unknowns: DVector<f64>,
    rows: usize,
}

impl<M: Model> Shooting<'_, M> {
    fn globals(&self) -> usize {
        self.scale.len()
    }

    fn free_values(&self, unknowns: &DVector<f64>) -> Vec<f64> {
        self.scale
            .iter()
            .enumerate()
            .map(|(slot, scale)| unknowns[slot] * scale)
            .collect()
    }

    fn plant(&self, unknowns: &DVector<f64>) -> Option<SimulatedPlant> {
        self.model.plant(&self.free_values(unknowns))
    }

    fn window_state<'v>(&self, unknowns: &'v DVector<f64>, w: usize) -> &'v [f64] {
        let n = self.model.n_states();
        let at = self.globals() + w * n;
        &unknowns.as_slice()[at..at + n]
    }

    /// The window's simulated states, one per sample.
    fn simulate(&self, plant: &SimulatedPlant, initial: &[f64], window: &Window) -> Vec<Vec<f64>> {
        let segment = &self.experiment.segments[window.segment];
        let ts = self.experiment.config.ts;
        let mut state = initial.to_vec();
        let mut states = Vec::with_capacity(window.len);
        states.push(state.clone());
        for j in 1..window.len {
            plant.advance(&mut state, &segment.u[window.start + j - 1], ts, self.substeps);
            states.push(state.clone());
        }
        states
    }

    /// Writes the weighted residuals of window `w` into `out` (its rows).
    fn window_residuals(&self, plant: Option<&SimulatedPlant>, unknowns: &DVector<f64>, w: usize, out: &mut [f64]) {
        let window = &self.windows[w];
        let Some(plant) = plant else {
            out.fill(OUTSIDE);
            return;
        };
        let segment = &self.experiment.segments[window.segment];
        let states = self.simulate(plant, self.window_state(unknowns, w), window);
        let measured = &self.experiment.measured;
        for (j, state) in states.iter().enumerate() {
            let y = &segment.y[window.start + j];
            for (slot, &index) in measured.iter().enumerate() {
                let residual = (state[index] - y[slot]) * self.weights[slot];
                out[j * measured.len() + slot] = if residual.is_finite() { residual } else { OUTSIDE };
            }
        }
    }

    fn residuals_at(&self, unknowns: &DVector<f64>) -> DVector<f64> {
        let plant = self.plant(unknowns);
        let mut out = DVector::zeros(self.rows);
        let nm = self.experiment.measured.len();
        for (w, window) in self.windows.iter().enumerate() {
            let rows = &mut out.as_mut_slice()[window.row..window.row + window.len * nm];
            self.window_residuals(plant.as_ref(), unknowns, w, rows);
        }
        out
    }

    fn step_of(value: f64) -> f64 {
        1e-6 * value.abs().max(1.0)
    }

    fn jacobian_at(&self, unknowns: &DVector<f64>) -> DMatrix<f64> {
        let mut jacobian = DMatrix::zeros(self.rows, unknowns.len());
        let mut moved = unknowns.clone();
        for column in 0..self.globals() {
            let h = Self::step_of(unknowns[column]);
            moved[column] = unknowns[column] + h;
            let plus = self.residuals_at(&moved);
            moved[column] = unknowns[column] - h;
            let minus = self.residuals_at(&moved);
            moved[column] = unknowns[column];
            jacobian.set_column(column, &((plus - minus) / (2.0 * h)));
        }
        let plant = self.plant(unknowns);
        let (n, nm) = (self.model.n_states(), self.experiment.measured.len());
        let (mut plus, mut minus) = (Vec::new(), Vec::new());
        for (w, window) in self.windows.iter().enumerate() {
            let rows = window.len * nm;
            plus.resize(rows, 0.0);
            minus.resize(rows, 0.0);
            for state in 0..n {
                let column = self.globals() + w * n + state;
                let h = Self::step_of(unknowns[column]);
                moved[column] = unknowns[column] + h;
                self.window_residuals(plant.as_ref(), &moved, w, &mut plus);
                moved[column] = unknowns[column] - h;
                self.window_residuals(plant.as_ref(), &moved, w, &mut minus);
                moved[column] = unknowns[column];
                for row in 0..rows {
                    jacobian[(window.row + row, column)] = (plus[row] - minus[row]) / (2.0 * h);
                }
            }
        }
        jacobian
    }

    /// The raw residuals (simulated − measured) of each measured value.
    fn raw_residuals(&self) -> Vec<Vec<f64>> {
        let residuals = self.residuals_at(&self.unknowns);
        let nm = self.experiment.measured.len();
        let mut raw = vec![Vec::with_capacity(self.rows / nm.max(1)); nm];
        for (row, residual) in residuals.iter().enumerate() {
            raw[row % nm].push(residual / self.weights[row % nm]);
        }
        raw
    }

    /// The free parameters' standard errors; refuses those the data cannot tell.
    fn standard_errors(&self) -> Result<Vec<f64>, IdentifyError> {
        let jacobian = self.jacobian_at(&self.unknowns);
        let residuals = self.residuals_at(&self.unknowns);
        let (rows, columns) = jacobian.shape();
        let s2 = residuals.norm_squared() / (rows - columns) as f64;
        let names = self.model.names();
        let named = |slots: &[usize]| slots.iter().map(|&slot| names[slot].clone()).collect::<Vec<_>>();
        let norms: Vec<f64> = jacobian.column_iter().map(|column| column.norm()).collect();
        let largest = norms.iter().copied().fold(0.0, f64::max);
        let flat: Vec<usize> = (0..self.globals())
            .filter(|&slot| norms[slot] <= 1e-12 * largest)
            .collect();
        if largest == 0.0 || !flat.is_empty() {
            return Err(IdentifyError::NotIdentifiable {
                names: if flat.is_empty() { names } else { named(&flat) },
                reason: "the measured values do not depend on them".to_string(),
            });
        }
        // Columns scaled to unit length, so that the singular values compare directions.
        let mut scaled = jacobian;
        for (column, norm) in norms.iter().enumerate() {
            scaled.column_mut(column).scale_mut(1.0 / norm.max(f64::MIN_POSITIVE));
        }
        let svd = scaled.svd(false, true);
        let v_t = svd
            .v_t
            .as_ref()
            .ok_or_else(|| IdentifyError::Fit("the Jacobian's SVD failed".to_string()))?;
        let unseen: Vec<usize> = (0..self.globals())
            .filter(|&slot| {
                svd.singular_values
                    .iter()
                    .enumerate()
                    .any(|(k, sigma)| *sigma < UNSEEN && v_t[(k, slot)].abs() > 0.1)
            })
            .collect();
        if !unseen.is_empty() {
            return Err(IdentifyError::NotIdentifiable {
                names: named(&unseen),
                reason: "their effects on the measured values cannot be told apart".to_string(),
            });
        }
        // cov = s²·(JᵀJ)⁻¹ = s²·D⁻¹·V·Σ⁻²·Vᵀ·D⁻¹, D the column norms.
        let values = self.free_values(&self.unknowns);
        let standard_errors: Vec<f64> = (0..self.globals())
            .map(|slot| {
                let variance: f64 = svd
                    .singular_values
                    .iter()
                    .enumerate()
                    .map(|(k, sigma)| (v_t[(k, slot)] / sigma).powi(2))
                    .sum();
                (variance * s2).sqrt() / norms[slot] * self.scale[slot]
            })
            .collect();
        let poor: Vec<usize> = (0..self.globals())
            .filter(|&slot| {
                self.model.checks_relative_error() && standard_errors[slot] > MAX_RELATIVE_ERROR * values[slot].abs()
            })
            .collect();
        if !poor.is_empty() {
            let detail = poor
                .iter()
                .map(|&slot| format!("{} = {:.4e} ± {:.1e}", names[slot], values[slot], standard_errors[slot]))
                .collect::<Vec<_>>()
                .join(", ");
            return Err(IdentifyError::NotIdentifiable {
                names: named(&poor),
                reason: format!(
                    "their standard errors exceed {:.0} % of their values ({detail})",
                    MAX_RELATIVE_ERROR * 100.0
                ),
            });
        }
        Ok(standard_errors)
    }
}

impl<M: Model> LeastSquaresProblem<f64, Dyn, Dyn> for Shooting<'_, M> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, unknowns: &DVector<f64>) {
        self.unknowns.copy_from(unknowns);
    }

    fn params(&self) -> DVector<f64> {
        self.unknowns.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        Some(self.residuals_at(&self.unknowns))
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        Some(self.jacobian_at(&self.unknowns))
    }
}

/// Cuts each run into windows of about `window` samples.
fn windows(experiment: &Experiment, window: usize) -> Vec<Window> {
    let nm = experiment.measured.len();
    let mut windows = Vec::new();
    let mut row = 0;
    for (index, segment) in experiment.segments.iter().enumerate() {
        let samples = segment.y.len();
        if samples < MIN_WINDOW {
            continue;
        }
        let count = (samples / window).max(1);
        for chunk in 0..count {
            let (start, end) = (chunk * samples / count, (chunk + 1) * samples / count);
            windows.push(Window {
                segment: index,
                start,
                len: end - start,
                row,
            });
            row += (end - start) * nm;
        }
    }
    windows
}

/// A first guess of each measured value's noise: the robust spread of its second
/// differences y(k+1) − 2·y(k) + y(k−1), whose variance is 6σ² for white noise.
fn first_noise_guess(experiment: &Experiment) -> Vec<f64> {
    (0..experiment.measured.len())
        .map(|slot| {
            let mut second: Vec<f64> = experiment
                .segments
                .iter()
                .flat_map(|segment| {
                    segment
                        .y
                        .windows(3)
                        .map(move |y| (y[2][slot] - 2.0 * y[1][slot] + y[0][slot]).abs())
                })
                .collect();
            second.sort_by(f64::total_cmp);
            let median = second.get(second.len() / 2).copied().unwrap_or(0.0);
            (median / 0.6745 / 6f64.sqrt()).max(1e-9)
        })
        .collect()
}

/// Fits `model`'s free parameters, starting from `start` (each fitted as a multiple
/// of `scale`), over windows of `window` samples, the model integrated with
/// `substeps` RK4 steps per sample.
pub fn fit(
    experiment: &Experiment,
    model: &impl Model,
    start: &[f64],
    scale: &[f64],
    window: usize,
    substeps: usize,
) -> Result<Fitted, IdentifyError> {
    let window = window.max(MIN_WINDOW);
    let windows = windows(experiment, window);
    let (n, nm) = (model.n_states(), experiment.measured.len());
    let rows: usize = windows.iter().map(|window| window.len * nm).sum();
    let unknowns_count = start.len() + n * windows.len();
    if windows.is_empty() || rows < 2 * unknowns_count {
        return Err(IdentifyError::TooFewSamples {
            samples: experiment.samples(),
            needed: (2 * unknowns_count.max(start.len() + n)).div_ceil(nm.max(1)),
        });
    }
    let ts = experiment.config.ts;
    let mut unknowns = DVector::zeros(unknowns_count);
    for (slot, (value, scale)) in start.iter().zip(scale).enumerate() {
        unknowns[slot] = value / scale;
    }
    for (w, window) in windows.iter().enumerate() {
        let segment = &experiment.segments[window.segment];
        let measured = |sample: usize, index: usize| {
            let slot = experiment.measured.iter().position(|&measured| measured == index)?;
            segment.y.get(window.start + sample).map(|y| y[slot])
        };
        for index in 0..n {
            unknowns[start.len() + n * w + index] =
                measured(0, index).unwrap_or_else(|| model.guess_state(index, &measured, ts));
        }
    }
    let mut problem = Shooting {
        experiment,
        model,
        windows,
        scale: scale.to_vec(),
        weights: first_noise_guess(experiment).iter().map(|sigma| 1.0 / sigma).collect(),
        substeps: substeps.max(1),
        unknowns,
        rows,
    };
    let dof_share = 1.0 - unknowns_count as f64 / rows as f64;
    let mut evaluations = 0;
    let mut noise = vec![0.0; nm];
    for _ in 0..MAX_PASSES {
        let (solved, report) = LevenbergMarquardt::new().with_patience(200).minimize(problem);
        problem = solved;
        evaluations += report.number_of_evaluations;
        if report.termination.was_usage_issue() {
            return Err(IdentifyError::Fit(format!("{:?}", report.termination)));
        }
        noise = problem
            .raw_residuals()
            .iter()
            .map(|residuals| {
                let squares: f64 = residuals.iter().map(|e| e * e).sum();
                (squares / (residuals.len() as f64 * dof_share)).sqrt().max(1e-12)
            })
            .collect();
        let settled = noise
            .iter()
            .zip(&problem.weights)
            .all(|(sigma, weight)| (sigma * weight - 1.0).abs() < 0.02);
        problem.weights = noise.iter().map(|sigma| 1.0 / sigma).collect();
        if settled {
            break;
        }
    }
    let standard_errors = problem.standard_errors()?;
    let plant = problem
        .plant(&problem.unknowns)
        .ok_or_else(|| IdentifyError::Fit("the fit ended outside the model's region".to_string()))?;
    let raw = problem.raw_residuals();
    let windows = problem
        .windows
        .iter()
        .enumerate()
        .map(|(w, window)| SimulatedWindow {
            first_seq: experiment.segments[window.segment].first_seq + window.start as u64,
            states: problem.simulate(&plant, problem.window_state(&problem.unknowns, w), window),
        })
        .collect();
    Ok(Fitted {
        values: problem.free_values(&problem.unknowns),
        standard_errors,
        states: experiment
            .measured
            .iter()
            .enumerate()
            .map(|(slot, &state)| StateFit {
                state,
                noise_std: noise[slot],
                window_rms: crate::rms(&raw[slot]),
                one_step_rms: None,
            })
            .collect(),
        windows,
        window,
        evaluations,
    })
}
