//! The receding-horizon controller (paper Sections III–IV; Wang 2009, Chapters 1–2).
//!
//! At sample k, with x_aug(k) = [Δx(k); y(k)] and the set-point vector Rs (np values),
//! the cost (eq. 16)
//!
//! ```text
//! J = (Rs − Y)ᵀ(Rs − Y) + ΔUᵀ·R·ΔU,    Y = F·x_aug(k) + Φ·ΔU,    R = rw·I (nc × nc)
//! ```
//!
//! is minimised as the QP of eq. (24) written in the form of eq. (26):
//! E = 2(ΦᵀΦ + R), g = −2Φᵀ(Rs − F·x_aug(k)), subject to M·ΔU ≤ b (eq. 25) with the
//! rows, in this order:
//!
//! 1. input amplitude (eq. 18–20): −C2·ΔU ≤ −u_min + u(k−1), then C2·ΔU ≤ u_max − u(k−1),
//!    with C2 the nc × nc lower-triangular matrix of ones;
//! 2. input rate (eq. 21–22): −ΔU ≤ −Δu_min, then ΔU ≤ Δu_max;
//! 3. for every state bound s in configuration order (eq. 23, applied to states):
//!    −Φ_s·ΔU ≤ −x_min + F_s·[Δx(k); x_s(k)], then Φ_s·ΔU ≤ x_max − F_s·[Δx(k); x_s(k)],
//!    where (F_s, Φ_s) predict x_s(k+1..k+np) through the augmented model of row e_sᵀ.
//!
//! Each block runs over its horizon in time order, so a truncated Hildreth result is
//! reproducible. Only the first move is applied: u(k) = u(k−1) + Δu(k).
#![allow(non_snake_case)]

use nalgebra::{DMatrix, DVector, RowDVector};
use zmpc_proto::{
    Bounds, SessionConfig, SolverKind,
    limits::{MAX_CONSTRAINT_ROWS, MAX_ITERATIONS, MAX_NC, MAX_NP},
};

use crate::active_set::ActiveSet;
use crate::analysis::{self, Gains};
use crate::discretise::zero_order_hold;
use crate::error::{ConfigError, StepError};
use crate::hildreth::Hildreth;
use crate::plant::linear_model;
use crate::prediction::{AugmentedModel, augment, prediction_matrices};
use crate::qp::{DualQp, QpSetupError, QpSolver, SolveStatus, multiply};

/// The reference the controller tracks at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference<'a> {
    /// r(k), held constant over the prediction window (Rs = R̄s·r(k)), as in the paper.
    SetPoint(f64),
    /// r(k+1..k+np): a pre-calculated trajectory over the window (np values).
    Preview(&'a [f64]),
}

impl<'a> From<&'a zmpc_proto::ReferenceValue> for Reference<'a> {
    fn from(value: &'a zmpc_proto::ReferenceValue) -> Self {
        match value {
            zmpc_proto::ReferenceValue::SetPoint(r) => Reference::SetPoint(*r),
            zmpc_proto::ReferenceValue::Preview(values) => Reference::Preview(values),
        }
    }
}

/// The outcome of one [`Controller::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput<'a> {
    /// The force u(k) = u(k−1) + Δu(k) to apply over the next period.
    pub u: f64,
    /// The applied move Δu(k).
    pub delta_u: f64,
    /// The planned inputs u(k..k+nc−1) = u(k−1) + cumulative sums of ΔU.
    pub u_plan: &'a [f64],
    /// The cost J of eq. (16) at the returned ΔU.
    pub cost: f64,
    /// How the QP solve ended.
    pub status: SolveStatus,
    /// Iterations of the QP solver: Hildreth sweeps, or active-set changes (0 when the
    /// unconstrained optimum was feasible).
    pub iterations: usize,
    /// Indices of the active constraint rows (ordered as in the module docs).
    pub active: &'a [usize],
    /// Largest constraint violation of the returned ΔU (0 when feasible).
    pub violation: f64,
}

impl StepOutput<'_> {
    /// The Command that answers Measurement `seq` with this output; `solve_ns` is the
    /// measured solve time.
    pub fn command(&self, seq: u64, solve_ns: u64) -> zmpc_proto::Command {
        zmpc_proto::Command {
            seq,
            u: self.u,
            du: self.delta_u,
            u_plan: self.u_plan.to_vec(),
            cost: self.cost,
            status: self.status,
            iterations: self.iterations as u32,
            active: self.active.iter().map(|&row| row as u32).collect(),
            violation: self.violation,
            solve_ns,
        }
    }
}

/// Prediction of one constrained plant state over the horizon.
#[derive(Debug, Clone)]
struct StatePrediction {
    /// Index of the state in the plant state vector.
    index: usize,
    /// F_s (np × (n+1)), acting on [Δx(k); x_s(k)].
    F: DMatrix<f64>,
    /// The bounds on x_s.
    bounds: Bounds,
}

/// The set-point path, precomputed. For a reference held over the horizon, Rs = r·1,
/// the QP's linear term and the cost need no product with F or Φ at all:
/// g = −2Φᵀ(r·1 − F·x_aug) = r·g_r + G_x·x_aug, and
/// ‖Rs − F·x_aug‖² = np·r² − 2r·(1ᵀF)·x_aug + x_augᵀ(FᵀF)x_aug,
/// which costs O(nc·n + n²) per step instead of O(np·(n + nc)).
#[derive(Debug, Clone)]
#[allow(non_snake_case)]
struct SetPointTerms {
    /// g_r = −2Φᵀ·1 (nc).
    g_r: Vec<f64>,
    /// G_x = 2ΦᵀF (nc × (n+1)).
    G_x: DMatrix<f64>,
    /// 1ᵀF (n+1).
    ones_F: Vec<f64>,
    /// FᵀF ((n+1) × (n+1)).
    FtF: DMatrix<f64>,
    /// ΦᵀΦ + rw·I (nc × nc), so that J = ‖e‖² + gᵀΔU + ΔUᵀ(ΦᵀΦ + rw·I)ΔU.
    hessian: DMatrix<f64>,
}

impl SetPointTerms {
    #[allow(non_snake_case)]
    fn new(F: &DMatrix<f64>, phi: &DMatrix<f64>, hessian: &DMatrix<f64>) -> Self {
        let phi_t = phi.transpose();
        Self {
            g_r: phi_t.column_sum().iter().map(|sum| -2.0 * sum).collect(),
            G_x: &phi_t * F * 2.0,
            ones_F: F.row_sum().iter().copied().collect(),
            FtF: F.transpose() * F,
            hessian: hessian.clone(),
        }
    }
}

/// vᵀ·w.
fn dot(v: &[f64], w: &[f64]) -> f64 {
    v.iter().zip(w).map(|(a, b)| a * b).sum()
}

/// vᵀ·M·v for a column-major M, without allocating.
fn quadratic_form(m: &DMatrix<f64>, v: &[f64]) -> f64 {
    m.column_iter()
        .zip(v)
        .map(|(column, &v_j)| v_j * dot(column.as_slice(), v))
        .sum()
}

/// What the controller remembers between samples.
#[derive(Debug, Clone)]
struct Memory {
    /// x(k−1), valid when `has_previous`.
    previous_state: Vec<f64>,
    /// False after creation or reset: the next step takes Δx = 0.
    has_previous: bool,
    /// u(k−1), the input applied over the last period (0 initially).
    previous_u: f64,
}

/// Buffers reused by every step so that `step` allocates nothing.
#[derive(Debug, Clone)]
struct Workspace {
    /// x_aug = [Δx(k); y(k)].
    x_aug: Vec<f64>,
    /// [Δx(k); x_s(k)] for one constrained state.
    x_aug_state: Vec<f64>,
    /// Rs − F·x_aug (np), then the residual Rs − Y.
    tracking_error: Vec<f64>,
    /// F·x_aug or F_s·x_aug_state (np).
    free_response: Vec<f64>,
    /// Φ·ΔU (np).
    forced_response: Vec<f64>,
    /// The linear term g of the QP (nc).
    g: Vec<f64>,
    /// The optimal ΔU (nc).
    delta_u: Vec<f64>,
    /// u(k..k+nc−1) (nc).
    u_plan: Vec<f64>,
    /// The right-hand side b of the constraints (rows).
    b: Vec<f64>,
    /// x(k) − Bm·u(k−1) (n), for the estimate of x(k−1) after a gap.
    scratch_state: Vec<f64>,
}

/// What a controller holds besides its arrays: the configuration, warnings and gains.
const CONTROLLER_OVERHEAD_BYTES: usize = 256;

/// An MPC controller for one plant: built once from a validated configuration, then
/// stepped once per sample.
#[derive(Debug, Clone)]
pub struct Controller {
    /// The configuration this controller was built from, with all defaults filled in.
    config: SessionConfig,
    /// Number of plant states n.
    n_states: usize,
    /// The discrete plant matrix Am.
    am: DMatrix<f64>,
    /// The discrete plant input vector Bm.
    bm: DVector<f64>,
    /// Am⁻¹, to estimate x(k−1) after a gap (None if Am is singular).
    am_inverse: Option<DMatrix<f64>>,
    /// The tracked output row (first row of C).
    c: RowDVector<f64>,
    /// The augmented model of the tracked output (eq. 10).
    augmented: AugmentedModel,
    /// F (np × (n+1)) of eq. 15.
    F: DMatrix<f64>,
    /// Φ (np × nc) of eq. 15.
    phi: DMatrix<f64>,
    /// −2·Φᵀ (nc × np): g = −2Φᵀ(Rs − F·x_aug), for a previewed reference.
    minus_two_phi_t: DMatrix<f64>,
    /// The same for a set point, precomputed.
    set_point: SetPointTerms,
    /// The QP (E = 2(ΦᵀΦ + R) and the constraint matrix M).
    qp: QpSolver,
    /// Predictions of the constrained states, in configuration order.
    state_predictions: Vec<StatePrediction>,
    /// The unconstrained gains K_y and K_mpc.
    gains: Gains,
    /// Spectral radius of the unconstrained closed loop, if it could be computed.
    spectral_radius: Option<f64>,
    /// Warnings found at construction, e.g. an unstable unconstrained loop.
    warnings: Vec<String>,
    /// State kept between samples.
    memory: Memory,
    /// Per-step buffers.
    work: Workspace,
}

impl Controller {
    /// Validates `config` and precomputes everything that does not change per step.
    pub fn new(config: &SessionConfig) -> Result<Self, ConfigError> {
        validate_scalars(config)?;
        let model = linear_model(&config.plant)?;
        let n_states = model.n_states();
        let (np, nc, rw) = (config.np, config.nc, config.rw);

        let discretised = if model.discrete {
            Some((model.a.clone(), model.b.clone()))
        } else {
            zero_order_hold(&model.a, &model.b, config.ts)
        };
        let Some((am, bm)) = discretised.filter(|(am, bm)| am.iter().chain(bm.iter()).all(|value| value.is_finite()))
        else {
            return Err(ConfigError::field(
                "ts",
                "the discretised model is not finite; ts is too large for this plant",
            ));
        };
        let c = model.c.row(0).into_owned();
        let augmented = augment(&am, &bm, &c);
        let (F, phi) = prediction_matrices(&augmented, np, nc);

        let constraints = &config.constraints;
        for (field, bounds) in [("constraints.u", constraints.u), ("constraints.du", constraints.du)] {
            if let Some(bounds) = bounds {
                validate_bounds(field, bounds)?;
            }
        }
        let mut state_predictions = Vec::with_capacity(constraints.states.len());
        let mut state_blocks = Vec::with_capacity(constraints.states.len());
        for (bound_idx, bound) in constraints.states.iter().enumerate() {
            if bound.index >= n_states {
                return Err(ConfigError::field(
                    format!("constraints.states[{bound_idx}].index"),
                    format!(
                        "must be below the number of plant states {n_states}, got {}",
                        bound.index
                    ),
                ));
            }
            let bounds = Bounds {
                min: bound.min,
                max: bound.max,
            };
            validate_bounds(&format!("constraints.states[{bound_idx}]"), bounds)?;
            let unit_row = RowDVector::from_fn(n_states, |_, j| if j == bound.index { 1.0 } else { 0.0 });
            let (F_s, phi_s) = prediction_matrices(&augment(&am, &bm, &unit_row), np, nc);
            state_predictions.push(StatePrediction {
                index: bound.index,
                F: F_s,
                bounds,
            });
            state_blocks.push(phi_s);
        }
        let rows = 2 * nc * (usize::from(constraints.u.is_some()) + usize::from(constraints.du.is_some()))
            + 2 * np * constraints.states.len();
        if rows > MAX_CONSTRAINT_ROWS {
            return Err(ConfigError::field(
                "constraints",
                format!(
                    "make {rows} QP rows (2·nc per input bound, 2·np per state bound), above the limit of {MAX_CONSTRAINT_ROWS}"
                ),
            ));
        }
        let M = constraint_matrix(
            nc,
            constraints.u.is_some(),
            constraints.du.is_some(),
            &state_blocks,
            rows,
        );

        let hessian = phi.transpose() * &phi + DMatrix::identity(nc, nc) * rw;
        let E = &hessian * 2.0;
        let dual = DualQp::new(&E, &M).map_err(|error| match error {
            QpSetupError::HessianNotPositiveDefinite => {
                ConfigError::field("rw", "the Hessian ΦᵀΦ + rw·I is not positive definite; increase rw")
            }
            QpSetupError::DimensionMismatch => ConfigError::field("constraints", "inconsistent constraint dimensions"),
        })?;
        let solver = config.solver;
        let qp = match solver.kind {
            SolverKind::Hildreth => {
                QpSolver::Hildreth(Hildreth::from_dual(dual, solver.max_iterations, solver.tolerance))
            }
            SolverKind::ActiveSet => QpSolver::ActiveSet(ActiveSet::from_dual(dual, solver.max_iterations)),
        };
        // (ΦᵀΦ + R)⁻¹ = 2·E⁻¹.
        let hessian_inverse = qp.hessian_inverse() * 2.0;
        let gains = analysis::unconstrained_gains(&hessian_inverse, &phi, &F);
        let closed_loop = analysis::closed_loop(&augmented.a, &augmented.b, &gains.kmpc);
        let spectral_radius = analysis::spectral_radius(&closed_loop);
        let mut warnings = Vec::new();
        match spectral_radius {
            Some(radius) if radius >= 1.0 => warnings.push(format!(
                "the unconstrained closed loop is unstable: spectral radius of A − B·K_mpc is {radius:.4} ≥ 1; decrease rw or change np, nc"
            )),
            Some(_) => {}
            None => warnings.push("the spectral radius of A − B·K_mpc could not be computed".to_string()),
        }

        let n_aug = n_states + 1;
        Ok(Self {
            config: config.clone(),
            n_states,
            minus_two_phi_t: phi.transpose() * -2.0,
            set_point: SetPointTerms::new(&F, &phi, &hessian),
            am_inverse: am.clone().try_inverse(),
            am,
            bm,
            c,
            augmented,
            F,
            phi,
            qp,
            state_predictions,
            gains,
            spectral_radius,
            warnings,
            memory: Memory {
                previous_state: vec![0.0; n_states],
                has_previous: false,
                previous_u: 0.0,
            },
            work: Workspace {
                scratch_state: vec![0.0; n_states],
                x_aug: vec![0.0; n_aug],
                x_aug_state: vec![0.0; n_aug],
                tracking_error: vec![0.0; np],
                free_response: vec![0.0; np],
                forced_response: vec![0.0; np],
                g: vec![0.0; nc],
                delta_u: vec![0.0; nc],
                u_plan: vec![0.0; nc],
                b: vec![0.0; rows],
            },
        })
    }

    /// Computes u(k) from the measured `state` x(k) and the `reference`. `u_applied`,
    /// when given, is the input actually applied over the last period and replaces the
    /// controller's own u(k−1). Allocates nothing.
    ///
    /// A rejected input leaves the controller untouched.
    pub fn step(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<f64>,
    ) -> Result<StepOutput<'_>, StepError> {
        self.step_after_gap(state, reference, u_applied, false)
    }

    /// As [`Controller::step`], but with `samples_missed` the controller's x(k−1) is
    /// more than one period old (the edge ran on a fallback), so x(k) − x(k−1) is not
    /// the one-sample increment the augmented model needs. The step estimates x(k−1)
    /// from the model instead, as the state that u(k−1) carried to x(k):
    /// x̂(k−1) = Am⁻¹(x(k) − Bm·u(k−1)), so Δx = x(k) − x̂(k−1); for a singular Am it
    /// takes Δx = 0, as after creation. `u_applied` re-syncs u(k−1).
    pub fn step_after_gap(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<f64>,
        samples_missed: bool,
    ) -> Result<StepOutput<'_>, StepError> {
        self.check_inputs(state, reference, u_applied)?;
        let n = self.n_states;
        let np = self.config.np;
        let previous_u = u_applied.unwrap_or(self.memory.previous_u);
        let continuous = self.memory.has_previous && !samples_missed;
        let work = &mut self.work;

        // x_aug(k) = [Δx(k); y(k)], with Δx = 0 on the first step, and after a gap
        // Δx = x(k) − Am⁻¹(x(k) − Bm·u(k−1)).
        match (&self.am_inverse, continuous, samples_missed) {
            (_, true, _) => {
                for ((delta, x), previous) in work.x_aug.iter_mut().zip(state).zip(&self.memory.previous_state) {
                    *delta = x - previous;
                }
            }
            (Some(am_inverse), false, true) => {
                for ((scratch, x), b) in work.scratch_state.iter_mut().zip(state).zip(self.bm.iter()) {
                    *scratch = x - b * previous_u;
                }
                for i in 0..n {
                    let previous: f64 = (0..n).map(|j| am_inverse[(i, j)] * work.scratch_state[j]).sum();
                    work.x_aug[i] = state[i] - previous;
                }
            }
            _ => work.x_aug[..n].fill(0.0),
        }
        work.x_aug[n] = self.c.iter().zip(state).map(|(c, x)| c * x).sum();

        // g = −2Φᵀ(Rs − F·x_aug).
        match reference {
            Reference::SetPoint(r) => {
                multiply(&self.set_point.G_x, &work.x_aug, &mut work.g);
                for (g, g_r) in work.g.iter_mut().zip(&self.set_point.g_r) {
                    *g += r * g_r;
                }
            }
            Reference::Preview(values) => {
                multiply(&self.F, &work.x_aug, &mut work.free_response);
                for ((error, value), free) in work.tracking_error.iter_mut().zip(values).zip(&work.free_response) {
                    *error = value - free;
                }
                multiply(&self.minus_two_phi_t, &work.tracking_error, &mut work.g);
            }
        }

        // Right-hand side b, in the row order of M.
        let nc = self.config.nc;
        let mut row = 0;
        if let Some(bounds) = self.config.constraints.u {
            work.b[row..row + nc].fill(-bounds.min + previous_u);
            work.b[row + nc..row + 2 * nc].fill(bounds.max - previous_u);
            row += 2 * nc;
        }
        if let Some(bounds) = self.config.constraints.du {
            work.b[row..row + nc].fill(-bounds.min);
            work.b[row + nc..row + 2 * nc].fill(bounds.max);
            row += 2 * nc;
        }
        for prediction in &self.state_predictions {
            work.x_aug_state[..n].copy_from_slice(&work.x_aug[..n]);
            work.x_aug_state[n] = state[prediction.index];
            multiply(&prediction.F, &work.x_aug_state, &mut work.free_response);
            for i in 0..np {
                work.b[row + i] = -prediction.bounds.min + work.free_response[i];
                work.b[row + np + i] = prediction.bounds.max - work.free_response[i];
            }
            row += 2 * np;
        }

        let solution = self.qp.solve(&work.g, &work.b, &mut work.delta_u);

        // J of eq. (16) at the returned ΔU: ‖Rs − F·x_aug − Φ·ΔU‖² + rw·‖ΔU‖².
        let cost = match reference {
            Reference::SetPoint(r) => {
                // Expanded: ‖e‖² + gᵀΔU + ΔUᵀ(ΦᵀΦ + rw·I)ΔU with e = Rs − F·x_aug. J is a
                // sum of squares; the clamp only removes rounding below zero.
                let terms = &self.set_point;
                let error_squared = np as f64 * r * r - 2.0 * r * dot(&terms.ones_F, &work.x_aug)
                    + quadratic_form(&terms.FtF, &work.x_aug);
                (error_squared + dot(&work.g, &work.delta_u) + quadratic_form(&terms.hessian, &work.delta_u)).max(0.0)
            }
            Reference::Preview(_) => {
                multiply(&self.phi, &work.delta_u, &mut work.forced_response);
                let tracking: f64 = work
                    .tracking_error
                    .iter()
                    .zip(&work.forced_response)
                    .map(|(error, forced)| (error - forced) * (error - forced))
                    .sum();
                let effort: f64 = work.delta_u.iter().map(|move_| move_ * move_).sum();
                tracking + self.config.rw * effort
            }
        };

        let mut planned = previous_u;
        for (plan, move_) in work.u_plan.iter_mut().zip(&work.delta_u) {
            planned += move_;
            *plan = planned;
        }
        let u = work.u_plan[0];
        if !(u.is_finite() && cost.is_finite() && work.u_plan.iter().all(|value| value.is_finite())) {
            self.qp.discard_last_solve();
            return Err(StepError::NonFiniteResult);
        }

        self.memory.previous_state.copy_from_slice(state);
        self.memory.has_previous = true;
        self.memory.previous_u = u;
        Ok(StepOutput {
            u,
            delta_u: work.delta_u[0],
            u_plan: &work.u_plan,
            cost,
            status: solution.status,
            iterations: solution.iterations,
            active: self.qp.active_set(),
            violation: solution.violation,
        })
    }

    fn check_inputs(&self, state: &[f64], reference: Reference<'_>, u_applied: Option<f64>) -> Result<(), StepError> {
        if state.len() != self.n_states {
            return Err(StepError::BadState {
                expected: self.n_states,
                got: state.len().to_string(),
            });
        }
        if let Some(index) = state.iter().position(|value| !value.is_finite()) {
            return Err(StepError::BadState {
                expected: self.n_states,
                got: format!("a non-finite value at index {index}"),
            });
        }
        let np = self.config.np;
        match reference {
            Reference::SetPoint(value) if !value.is_finite() => {
                return Err(StepError::BadReference {
                    np,
                    got: "a non-finite value".to_string(),
                });
            }
            Reference::Preview(values) if values.len() != np => {
                return Err(StepError::BadReference {
                    np,
                    got: format!("{} values", values.len()),
                });
            }
            Reference::Preview(values) if values.iter().any(|value| !value.is_finite()) => {
                return Err(StepError::BadReference {
                    np,
                    got: "a non-finite value".to_string(),
                });
            }
            _ => {}
        }
        match u_applied {
            Some(value) if !value.is_finite() => Err(StepError::BadAppliedInput(value)),
            _ => Ok(()),
        }
    }

    /// An upper bound on the multiply-adds of one step: the predictions plus
    /// `max_iterations` full Hildreth sweeps. Lets a caller decide where to run a step.
    pub fn worst_case_work(&self) -> usize {
        let rows = self.qp.n_constraints();
        let n_aug = self.n_states + 1;
        let predictions = self.config.np * n_aug * (1 + self.state_predictions.len());
        predictions + 2 * rows * self.config.nc + rows * rows * self.config.solver.max_iterations
    }

    /// An estimate of the heap bytes this controller holds, from its dimensions: every
    /// matrix and buffer it keeps, of which the dual Hessian (rows × rows) dominates large
    /// sessions. It lets a host budget memory per session before accepting one; a test
    /// checks it against the bytes actually allocated.
    pub fn footprint_bytes(&self) -> usize {
        let (n, nc, np) = (self.n_states, self.config.nc, self.config.np);
        let (aug, rows) = (n + 1, self.qp.n_constraints());
        let plant = 3 * n * n + 3 * n + aug * aug + aug;
        let predictions = (1 + self.state_predictions.len()) * np * aug + 2 * np * nc;
        let set_point = nc * aug + aug * aug + nc * nc + 2 * nc + aug;
        let dual = rows * rows + 2 * rows * nc + nc * nc;
        // The solver's buffers: Hildreth's four row vectors, or the active set's row
        // vectors, its (nc+1)² factor and its working sets.
        let solver = 5 * rows + (nc + 1) * (nc + 1) + 7 * (nc + 1);
        let workspace = 2 * aug + 3 * np + 3 * nc + rows + 2 * n;
        let words = plant + predictions + set_point + dual + solver + workspace;
        words * std::mem::size_of::<f64>() + CONTROLLER_OVERHEAD_BYTES
    }

    /// Forgets x(k−1) and u(k−1): the next step takes Δx = 0 and u(k−1) = 0.
    pub fn reset(&mut self) {
        self.forget_previous_state();
        self.memory.previous_u = 0.0;
    }

    /// Forgets x(k−1) only: the next step takes Δx = 0, as after creation. Used when
    /// samples were missed, since x(k) − x(k−m) is not the one-sample increment the
    /// augmented model needs.
    pub fn forget_previous_state(&mut self) {
        self.memory.has_previous = false;
    }

    /// What a session with this controller reports: config, gains, spectral radius and
    /// warnings.
    pub fn info(&self, id: &str) -> zmpc_proto::SessionInfo {
        zmpc_proto::SessionInfo {
            id: id.to_string(),
            config: self.config().clone(),
            gains: self.gains().clone(),
            spectral_radius: self.spectral_radius(),
            warnings: self.warnings().to_vec(),
        }
    }

    /// The configuration, with all defaults filled in.
    pub fn config(&self) -> &SessionConfig {
        &self.config
    }

    /// Number of plant states n.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// u(k−1): the last computed (or reported applied) input.
    pub fn previous_u(&self) -> f64 {
        self.memory.previous_u
    }

    /// The discrete plant (Am, Bm).
    pub fn discrete_model(&self) -> (&DMatrix<f64>, &DVector<f64>) {
        (&self.am, &self.bm)
    }

    /// The augmented model (eq. 10) of the tracked output.
    pub fn augmented_model(&self) -> &AugmentedModel {
        &self.augmented
    }

    /// The prediction matrices (F, Φ) of eq. (15).
    pub fn prediction_matrices(&self) -> (&DMatrix<f64>, &DMatrix<f64>) {
        (&self.F, &self.phi)
    }

    /// The QP solved at every step (E, M), e.g. to solve the same problems elsewhere.
    pub fn qp(&self) -> &QpSolver {
        &self.qp
    }

    /// The linear term g and right-hand side b of the last step's QP.
    pub fn last_qp_data(&self) -> (&[f64], &[f64]) {
        (&self.work.g, &self.work.b)
    }

    /// The unconstrained gains K_y and K_mpc.
    pub fn gains(&self) -> &Gains {
        &self.gains
    }

    /// Spectral radius of A − B·K_mpc, if it could be computed.
    pub fn spectral_radius(&self) -> Option<f64> {
        self.spectral_radius
    }

    /// Warnings found at construction.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }
}

fn validate_scalars(config: &SessionConfig) -> Result<(), ConfigError> {
    if !(config.ts.is_finite() && config.ts > 0.0) {
        return Err(ConfigError::field(
            "ts",
            format!("must be a positive finite number of seconds, got {}", config.ts),
        ));
    }
    if config.np == 0 || config.np > MAX_NP {
        return Err(ConfigError::field(
            "np",
            format!("must be between 1 and {MAX_NP}, got {}", config.np),
        ));
    }
    if config.nc == 0 || config.nc > config.np || config.nc > MAX_NC {
        return Err(ConfigError::field(
            "nc",
            format!(
                "must be between 1 and min(np, {MAX_NC}) = {}, got {}",
                config.np.min(MAX_NC),
                config.nc
            ),
        ));
    }
    if !(config.rw.is_finite() && config.rw >= 0.0) {
        return Err(ConfigError::field(
            "rw",
            format!("must be a finite number ≥ 0, got {}", config.rw),
        ));
    }
    let solver = config.solver;
    if solver.max_iterations == 0 || solver.max_iterations > MAX_ITERATIONS {
        return Err(ConfigError::field(
            "solver.max_iterations",
            format!("must be between 1 and {MAX_ITERATIONS}, got {}", solver.max_iterations),
        ));
    }
    if !(solver.tolerance.is_finite() && solver.tolerance > 0.0) {
        return Err(ConfigError::field(
            "solver.tolerance",
            format!("must be a positive finite number, got {}", solver.tolerance),
        ));
    }
    Ok(())
}

fn validate_bounds(field: &str, bounds: Bounds) -> Result<(), ConfigError> {
    if !(bounds.min.is_finite() && bounds.max.is_finite()) {
        return Err(ConfigError::field(field, "bounds must be finite"));
    }
    if bounds.min > bounds.max {
        return Err(ConfigError::field(
            field,
            format!("min {} is greater than max {}", bounds.min, bounds.max),
        ));
    }
    Ok(())
}

/// M of eq. (25): [−C2; C2] for u, [−I; I] for Δu, [−Φ_s; Φ_s] for each state bound.
fn constraint_matrix(nc: usize, has_u: bool, has_du: bool, state_blocks: &[DMatrix<f64>], rows: usize) -> DMatrix<f64> {
    let mut M = DMatrix::zeros(rows, nc);
    let mut row = 0;
    let mut push_pair = |block: &DMatrix<f64>| {
        let height = block.nrows();
        M.view_mut((row, 0), (height, nc)).copy_from(&(-block));
        M.view_mut((row + height, 0), (height, nc)).copy_from(block);
        row += 2 * height;
    };
    if has_u {
        push_pair(&DMatrix::from_fn(nc, nc, |i, j| if i >= j { 1.0 } else { 0.0 }));
    }
    if has_du {
        push_pair(&DMatrix::identity(nc, nc));
    }
    for block in state_blocks {
        push_pair(block);
    }
    M
}
