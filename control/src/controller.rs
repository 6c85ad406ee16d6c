//! The receding-horizon controller (paper Sections III–IV; Wang 2009, Chapters 1–2),
//! for m inputs and p outputs.
//!
//! At sample k, with x_aug(k) = [Δx(k); y(k)] and the reference Rs (np·p values, by
//! sample with the outputs inner), the cost (eq. 16, weighted)
//!
//! ```text
//! J = (Rs − Y)ᵀ·Q̄·(Rs − Y) + ΔUᵀ·R̄·ΔU,    Y = F·x_aug(k) + Φ·ΔU,
//! Q̄ = I_np ⊗ diag(q),    R̄ = I_nc ⊗ diag(r)
//! ```
//!
//! (q = 1 and r = rw for the paper) is minimised as the QP of eq. (24) written in the
//! form of eq. (26): E = 2(ΦᵀQ̄Φ + R̄), g = −2ΦᵀQ̄(Rs − F·x_aug(k)), subject to M·ΔU ≤ b
//! (eq. 25) with the rows, in this order:
//!
//! 1. input amplitude (eq. 18–20): −C2·ΔU ≤ −u_min + u(k−1), then C2·ΔU ≤ u_max − u(k−1),
//!    with C2 = L ⊗ I_m and L the nc × nc lower-triangular matrix of ones;
//! 2. input rate (eq. 21–22): −ΔU ≤ −Δu_min, then ΔU ≤ Δu_max;
//! 3. for every soft bound, in configuration order, its slack's −ε ≤ 0;
//! 4. for every state or output bound s in configuration order (eq. 23):
//!    −Φ_s·ΔU ≤ −v_min + F_s·[Δx(k); v_s(k)], then Φ_s·ΔU ≤ v_max − F_s·[Δx(k); v_s(k)],
//!    where v_s = c_s·x (c_s = e_sᵀ for a state, row j of C for an output) and (F_s, Φ_s)
//!    predict v_s(k+1..k+np) through the augmented model of the row c_s.
//!
//! A soft bound s has a slack ε_s ≥ 0, an unknown after ΔU, subtracted from each of its
//! rows (−Φ_s·ΔU − ε_s ≤ …, Φ_s·ΔU − ε_s ≤ …), and ρ₁·ε_s + ρ₂·ε_s² is added to J:
//! E gains the diagonal 2ρ₂ and g the constant ρ₁ for it (`docs/control.md`, "Soft
//! bounds").
//!
//! Blocks 1 and 2 run over the control horizon time-major with the inputs inner (row
//! i·m + j is input j at sample k+i), block 4 over the prediction horizon in time
//! order, so a truncated Hildreth result is reproducible. The slacks' rows come before
//! the bounds they relax, so that Hildreth's first sweep settles ε ≥ 0 before the rows
//! that depend on it. Only the first move is
//! applied: u(k) = u(k−1) + Δu(k). Whatever the solver returns, the plan is projected
//! onto the hard input bounds before it leaves ([`project_plan`]).
#![allow(non_snake_case)]

use nalgebra::{DMatrix, RowDVector};
use zmpc_proto::{
    BoundTarget, Bounds, InputBounds, SessionConfig, SoftPenalty, SolverKind,
    limits::{MAX_CONSTRAINT_ROWS, MAX_ITERATIONS, MAX_MOVES, MAX_NC, MAX_NP, MAX_PREDICTIONS},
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
    /// r(k) of a single output, held constant over the prediction window
    /// (Rs = R̄s·r(k)), as in the paper.
    SetPoint(f64),
    /// r(k), one value per output, held constant over the prediction window.
    SetPoints(&'a [f64]),
    /// r(k+1..k+np): a pre-calculated trajectory over the window, np·p values by
    /// sample with the outputs inner.
    Preview(&'a [f64]),
    /// r(k+1..k+np) as np rows of p values.
    PreviewRows(&'a [Vec<f64>]),
}

impl<'a> Reference<'a> {
    /// The reference a wire value gives a session with `outputs` outputs: a list is a
    /// preview for one output, and the set-points of the outputs for several.
    pub fn from_wire(value: &'a zmpc_proto::ReferenceValue, outputs: usize) -> Self {
        match value {
            zmpc_proto::ReferenceValue::SetPoint(r) => Reference::SetPoint(*r),
            zmpc_proto::ReferenceValue::List(values) if outputs == 1 => Reference::Preview(values),
            zmpc_proto::ReferenceValue::List(values) => Reference::SetPoints(values),
            zmpc_proto::ReferenceValue::Rows(rows) => Reference::PreviewRows(rows),
        }
    }
}

/// The outcome of one [`Controller::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput<'a> {
    /// The inputs u(k) = u(k−1) + Δu(k) to apply over the next period (m).
    pub u: &'a [f64],
    /// The applied move Δu(k) (m).
    pub delta_u: &'a [f64],
    /// The planned inputs u(k..k+nc−1) = u(k−1) + cumulative sums of ΔU, time-major
    /// with the inputs inner (nc·m).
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
    /// Largest constraint violation of the solver's own ΔU (0 when feasible), before
    /// the plan was projected onto the hard input bounds.
    pub violation: f64,
    /// With soft bounds: the largest slack max_s ε_s, the largest bound violation the
    /// plan accepts. `None` without soft bounds.
    pub slack: Option<f64>,
}

impl StepOutput<'_> {
    /// The Command that answers Measurement `seq` with this output; `solve_ns` is the
    /// measured solve time.
    pub fn command(&self, seq: u64, solve_ns: u64) -> zmpc_proto::Command {
        zmpc_proto::Command {
            seq,
            u: self.u.to_vec(),
            du: self.delta_u.to_vec(),
            u_plan: self.u_plan.to_vec(),
            cost: self.cost,
            status: self.status,
            iterations: self.iterations as u32,
            active: self.active.iter().map(|&row| row as u32).collect(),
            violation: self.violation,
            solve_ns,
            state_estimate: None,
            slack: self.slack,
            server: None,
        }
    }
}

/// Prediction of one bounded state or output over the horizon.
#[derive(Debug, Clone)]
struct BoundPrediction {
    /// What is bounded: a state index, or an output's row of C.
    target: BoundTarget,
    /// F_s (np × (n+1)), acting on [Δx(k); v_s(k)].
    F: DMatrix<f64>,
    /// The bounds on v_s.
    bounds: Bounds,
    /// For a soft bound: its penalty (its slack is the next unknown after the earlier
    /// soft bounds' slacks).
    soft: Option<SoftPenalty>,
}

/// The set-point path, precomputed. For a reference held over the horizon,
/// Rs = 1_np ⊗ r, the QP's linear term and the cost need no product with F or Φ:
/// g = −2ΦᵀQ̄(Rs − F·x_aug) = Σ_j r_j·g_r,j + G_x·x_aug, and
/// ‖Rs − F·x_aug‖²_Q̄ = Σ_j (np·q_j·r_j² − 2r_j·(1_jᵀQ̄F)·x_aug) + x_augᵀ(FᵀQ̄F)x_aug,
/// which costs O(nc·m·(n+p) + (n+p)²) per step instead of O(np·p·(n + p + nc·m)).
#[derive(Debug, Clone)]
#[allow(non_snake_case)]
struct SetPointTerms {
    /// g_r,j = −2·Σ_i (Q̄Φ)ᵀ[:, i·p + j] (nc·m), one column per output j.
    g_r: DMatrix<f64>,
    /// G_x = 2ΦᵀQ̄F (nc·m × (n+p)).
    G_x: DMatrix<f64>,
    /// Column j: (1_jᵀQ̄F)ᵀ = q_j·Σ_i F[i·p + j, :]ᵀ ((n+p) × p).
    ones_QF: DMatrix<f64>,
    /// np·q_j (p).
    np_q: Vec<f64>,
    /// FᵀQ̄F ((n+p) × (n+p)).
    FtQF: DMatrix<f64>,
    /// ΦᵀQ̄Φ + R̄ (nc·m × nc·m), so that J = ‖e‖²_Q̄ + gᵀΔU + ΔUᵀ(ΦᵀQ̄Φ + R̄)ΔU.
    hessian: DMatrix<f64>,
}

impl SetPointTerms {
    #[allow(non_snake_case)]
    fn new(F: &DMatrix<f64>, qphi_t: &DMatrix<f64>, hessian: &DMatrix<f64>, output_weights: &[f64]) -> Self {
        let p = output_weights.len();
        let np = F.nrows() / p;
        let moves = qphi_t.nrows();
        let mut g_r = DMatrix::<f64>::zeros(moves, p);
        let mut ones_QF = DMatrix::zeros(F.ncols(), p);
        let mut QF = F.clone();
        for i in 0..np {
            for (j, q) in output_weights.iter().enumerate() {
                let row = i * p + j;
                for move_ in 0..moves {
                    g_r[(move_, j)] += qphi_t[(move_, row)];
                }
                for column in 0..F.ncols() {
                    QF[(row, column)] *= q;
                    ones_QF[(column, j)] += QF[(row, column)];
                }
            }
        }
        Self {
            g_r: g_r.map(|sum| -2.0 * sum),
            G_x: qphi_t * F * 2.0,
            ones_QF,
            np_q: output_weights.iter().map(|q| np as f64 * q).collect(),
            FtQF: F.transpose() * QF,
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

/// What the controller remembers between samples: what a retune carries over.
#[derive(Debug, Clone, PartialEq)]
pub struct Memory {
    /// x(k−1), valid when `has_previous`.
    previous_state: Vec<f64>,
    /// False after creation or reset: the next step takes Δx = 0.
    has_previous: bool,
    /// u(k−1), the inputs applied over the last period (0 initially).
    previous_u: Vec<f64>,
}

/// Buffers reused by every step so that `step` allocates nothing.
#[derive(Debug, Clone)]
struct Workspace {
    /// x_aug = [Δx(k); y(k)].
    x_aug: Vec<f64>,
    /// [Δx(k); v_s(k)] for one bounded state or output.
    x_aug_bound: Vec<f64>,
    /// Rs − F·x_aug (np·p), then the residual Rs − Y.
    tracking_error: Vec<f64>,
    /// F·x_aug or F_s·x_aug_bound (np·p).
    free_response: Vec<f64>,
    /// Φ·ΔU (np·p).
    forced_response: Vec<f64>,
    /// The linear term g of the QP (nc·m, then ρ₁ per soft bound, constant).
    g: Vec<f64>,
    /// The solver's ΔU (nc·m), then the slacks; after the projection, the applied moves.
    delta_u: Vec<f64>,
    /// u(k..k+nc−1) (nc·m).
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
    /// Number of inputs m.
    n_inputs: usize,
    /// Number of outputs p.
    n_outputs: usize,
    /// The discrete plant matrix Am.
    am: DMatrix<f64>,
    /// The discrete plant input matrix Bm (n × m).
    bm: DMatrix<f64>,
    /// Am⁻¹, to estimate x(k−1) after a gap (None if Am is singular).
    am_inverse: Option<DMatrix<f64>>,
    /// The output matrix C (p × n).
    c: DMatrix<f64>,
    /// C by rows, contiguous (p·n), for y = C·x in the step.
    c_rows: Vec<f64>,
    /// The augmented model of the outputs (eq. 10).
    augmented: AugmentedModel,
    /// F (np·p × (n+p)) of eq. 15.
    F: DMatrix<f64>,
    /// Φ (np·p × nc·m) of eq. 15.
    phi: DMatrix<f64>,
    /// q (p): Q̄ = I_np ⊗ diag(q).
    output_weights: Vec<f64>,
    /// r (m): R̄ = I_nc ⊗ diag(r).
    move_weights: Vec<f64>,
    /// −2·(Q̄Φ)ᵀ (nc·m × np·p): g = −2ΦᵀQ̄(Rs − F·x_aug), for a previewed reference.
    minus_two_qphi_t: DMatrix<f64>,
    /// The same for a set point, precomputed.
    set_point: SetPointTerms,
    /// The input bounds per input, if any: amplitude and rate.
    u_bounds: Option<Vec<Bounds>>,
    du_bounds: Option<Vec<Bounds>>,
    /// The number of soft bounds (slack unknowns after ΔU).
    n_soft: usize,
    /// The QP (E = 2(ΦᵀQ̄Φ + R̄) and the constraint matrix M).
    qp: QpSolver,
    /// Predictions of the bounded states and outputs, in configuration order.
    bound_predictions: Vec<BoundPrediction>,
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
        let (n, m, p) = (model.n_states(), model.n_inputs(), model.n_outputs());
        let (np, nc) = (config.np, config.nc);
        validate_dimensions(np, nc, m, p)?;
        let (output_weights, move_weights) = weights(config, m, p)?;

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
        let c = model.c.clone();
        let augmented = augment(&am, &bm, &c);
        let (F, phi) = prediction_matrices(&augmented, np, nc);

        let constraints = &config.constraints;
        let u_bounds = input_bounds("constraints.u", constraints.u.as_ref(), m)?;
        let du_bounds = input_bounds("constraints.du", constraints.du.as_ref(), m)?;
        let mut bound_predictions = Vec::with_capacity(constraints.states.len());
        let mut bound_blocks = Vec::with_capacity(constraints.states.len());
        for (bound_idx, bound) in constraints.states.iter().enumerate() {
            let row = match bound.target {
                BoundTarget::State(index) if index < n => {
                    RowDVector::from_fn(n, |_, j| if j == index { 1.0 } else { 0.0 })
                }
                BoundTarget::State(index) => {
                    return Err(ConfigError::field(
                        format!("constraints.states[{bound_idx}].index"),
                        format!("must be below the number of plant states {n}, got {index}"),
                    ));
                }
                BoundTarget::Output(output) if output < p => c.row(output).into_owned(),
                BoundTarget::Output(output) => {
                    return Err(ConfigError::field(
                        format!("constraints.states[{bound_idx}].output"),
                        format!("must be below the number of outputs {p}, got {output}"),
                    ));
                }
            };
            let bounds = Bounds {
                min: bound.min,
                max: bound.max,
            };
            validate_bounds(&format!("constraints.states[{bound_idx}]"), bounds)?;
            if let Some(penalty) = bound.soft {
                validate_penalty(&format!("constraints.states[{bound_idx}].soft"), penalty)?;
            }
            let (F_s, phi_s) = prediction_matrices(
                &augment(&am, &bm, &DMatrix::from_row_slice(1, n, row.as_slice())),
                np,
                nc,
            );
            bound_predictions.push(BoundPrediction {
                target: bound.target,
                F: F_s,
                bounds,
                soft: bound.soft,
            });
            bound_blocks.push(phi_s);
        }
        let moves = nc * m;
        let soft: Vec<Option<SoftPenalty>> = bound_predictions.iter().map(|prediction| prediction.soft).collect();
        let n_soft = soft.iter().flatten().count();
        let unknowns = moves + n_soft;
        if unknowns > MAX_MOVES {
            return Err(ConfigError::field(
                "constraints",
                format!(
                    "nc·m moves and one slack per soft bound make {unknowns} QP unknowns, above the limit of {MAX_MOVES}"
                ),
            ));
        }
        let rows = 2 * moves * (usize::from(u_bounds.is_some()) + usize::from(du_bounds.is_some()))
            + 2 * np * constraints.states.len()
            + n_soft;
        if rows > MAX_CONSTRAINT_ROWS {
            return Err(ConfigError::field(
                "constraints",
                format!(
                    "make {rows} QP rows (2·nc·m per input bound, 2·np per state or output bound, 1 per soft bound), above the limit of {MAX_CONSTRAINT_ROWS}"
                ),
            ));
        }
        let M = constraint_matrix(
            nc,
            m,
            u_bounds.is_some(),
            du_bounds.is_some(),
            &bound_blocks,
            &soft,
            rows,
        );

        // Q̄Φ: Φ's rows scaled by their output's weight (exactly Φ when q = 1).
        let mut qphi = phi.clone();
        for (row, mut values) in qphi.row_iter_mut().enumerate() {
            values *= output_weights[row % p];
        }
        let qphi_t = qphi.transpose();
        let r_bar = DMatrix::from_fn(moves, moves, |i, j| if i == j { move_weights[i % m] } else { 0.0 });
        let hessian = phi.transpose() * &qphi + r_bar;
        // E = blockdiag(2(ΦᵀQ̄Φ + R̄), 2ρ₂ per soft bound).
        let mut E = &hessian * 2.0;
        if n_soft > 0 {
            E = E.resize(unknowns, unknowns, 0.0);
            for (slot, penalty) in soft.iter().flatten().enumerate() {
                E[(moves + slot, moves + slot)] = 2.0 * penalty.quadratic;
            }
        }
        let dual = DualQp::new(&E, &M).map_err(|error| match error {
            QpSetupError::HessianNotPositiveDefinite => ConfigError::field(
                if config.weights.as_ref().is_some_and(|weights| weights.du.is_some()) {
                    "weights.du"
                } else {
                    "rw"
                },
                "the Hessian ΦᵀQ̄Φ + R̄ is not positive definite; increase the move weights",
            ),
            QpSetupError::DimensionMismatch => ConfigError::field("constraints", "inconsistent constraint dimensions"),
        })?;
        let solver = config.solver;
        let qp = match solver.kind {
            SolverKind::Hildreth => {
                QpSolver::Hildreth(Hildreth::from_dual(dual, solver.max_iterations, solver.tolerance))
            }
            SolverKind::ActiveSet => QpSolver::ActiveSet(ActiveSet::from_dual(dual, solver.max_iterations)),
        };
        // (ΦᵀQ̄Φ + R̄)⁻¹ = 2·E⁻¹, E⁻¹'s block of the moves (E is block diagonal).
        let hessian_inverse = qp.hessian_inverse().view((0, 0), (moves, moves)) * 2.0;
        let gains = analysis::unconstrained_gains(&hessian_inverse, &qphi_t, &F, m, p);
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

        let mut config = config.clone();
        if config.weights.as_ref().is_none_or(|weights| weights.du.is_none()) {
            config.rw = Some(config.rw_or_default());
        }
        let n_aug = n + p;
        Ok(Self {
            config,
            n_states: n,
            n_inputs: m,
            n_outputs: p,
            minus_two_qphi_t: &qphi_t * -2.0,
            set_point: SetPointTerms::new(&F, &qphi_t, &hessian, &output_weights),
            am_inverse: am.clone().try_inverse(),
            am,
            bm,
            c_rows: c.transpose().as_slice().to_vec(),
            c,
            augmented,
            F,
            phi,
            output_weights,
            move_weights,
            u_bounds,
            du_bounds,
            n_soft,
            qp,
            bound_predictions,
            gains,
            spectral_radius,
            warnings,
            memory: Memory {
                previous_state: vec![0.0; n],
                has_previous: false,
                previous_u: vec![0.0; m],
            },
            work: Workspace {
                scratch_state: vec![0.0; n],
                x_aug: vec![0.0; n_aug],
                x_aug_bound: vec![0.0; n + 1],
                tracking_error: vec![0.0; np * p],
                free_response: vec![0.0; np * p],
                forced_response: vec![0.0; np * p],
                g: moves_then_penalties(moves, &soft),
                delta_u: vec![0.0; unknowns],
                u_plan: vec![0.0; moves],
                b: vec![0.0; rows],
            },
        })
    }

    /// Computes u(k) from the measured `state` x(k) and the `reference`. `u_applied`,
    /// when given, is the input actually applied over the last period (m values) and
    /// replaces the controller's own u(k−1). Allocates nothing.
    ///
    /// A rejected input leaves the controller untouched.
    pub fn step(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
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
        u_applied: Option<&[f64]>,
        samples_missed: bool,
    ) -> Result<StepOutput<'_>, StepError> {
        self.check_inputs(state, reference, u_applied)?;
        let (n, m, p) = (self.n_states, self.n_inputs, self.n_outputs);
        let np = self.config.np;
        let continuous = self.memory.has_previous && !samples_missed;
        let work = &mut self.work;
        let previous_u = u_applied.unwrap_or(&self.memory.previous_u);

        // x_aug(k) = [Δx(k); y(k)], with Δx = 0 on the first step, and after a gap
        // Δx = x(k) − Am⁻¹(x(k) − Bm·u(k−1)).
        match (&self.am_inverse, continuous, samples_missed) {
            (_, true, _) => {
                for ((delta, x), previous) in work.x_aug.iter_mut().zip(state).zip(&self.memory.previous_state) {
                    *delta = x - previous;
                }
            }
            (Some(am_inverse), false, true) => {
                for (i, (scratch, x)) in work.scratch_state.iter_mut().zip(state).enumerate() {
                    let forced = (1..m).fold(self.bm[(i, 0)] * previous_u[0], |sum, input| {
                        sum + self.bm[(i, input)] * previous_u[input]
                    });
                    *scratch = x - forced;
                }
                for i in 0..n {
                    let previous: f64 = (0..n).map(|j| am_inverse[(i, j)] * work.scratch_state[j]).sum();
                    work.x_aug[i] = state[i] - previous;
                }
            }
            _ => work.x_aug[..n].fill(0.0),
        }
        // (Index arithmetic rather than chunks: a chunk count costs a division.)
        for (output, y) in work.x_aug[n..].iter_mut().enumerate() {
            let row = &self.c_rows[output * n..(output + 1) * n];
            *y = row.iter().zip(state).map(|(c, x)| c * x).sum();
        }

        // The reference: the set-points r(k), or Rs − F·x_aug for a preview.
        // `set_points` is empty for a preview.
        let set_points: &[f64] = match &reference {
            Reference::SetPoint(r) => std::slice::from_ref(r),
            Reference::SetPoints(values) => values,
            Reference::Preview(values) => {
                work.tracking_error.copy_from_slice(values);
                &[]
            }
            Reference::PreviewRows(rows) => {
                for (sample, row) in work.tracking_error.chunks_exact_mut(p).zip(rows.iter()) {
                    sample.copy_from_slice(row);
                }
                &[]
            }
        };
        let preview = set_points.is_empty();

        // g = −2ΦᵀQ̄(Rs − F·x_aug).
        let moves = self.config.nc * m;
        if preview {
            multiply(&self.F, &work.x_aug, &mut work.free_response);
            for (error, free) in work.tracking_error.iter_mut().zip(&work.free_response) {
                *error -= free;
            }
            multiply(&self.minus_two_qphi_t, &work.tracking_error, &mut work.g[..moves]);
        } else {
            multiply(&self.set_point.G_x, &work.x_aug, &mut work.g[..moves]);
            for (output, r) in set_points.iter().enumerate() {
                for (g, g_r) in work.g[..moves]
                    .iter_mut()
                    .zip(self.set_point.g_r.column(output).as_slice())
                {
                    *g += r * g_r;
                }
            }
        }

        // Right-hand side b, in the row order of M (the slacks' rows, 0, are constant).
        let mut row = 0;
        let nc = self.config.nc;
        if let Some(bounds) = &self.u_bounds {
            for sample in 0..nc {
                for (input, (bound, previous)) in bounds.iter().zip(previous_u).enumerate() {
                    let i = row + sample * m + input;
                    work.b[i] = -bound.min + previous;
                    work.b[i + moves] = bound.max - previous;
                }
            }
            row += 2 * moves;
        }
        if let Some(bounds) = &self.du_bounds {
            for sample in 0..nc {
                for (input, bound) in bounds.iter().enumerate() {
                    let i = row + sample * m + input;
                    work.b[i] = -bound.min;
                    work.b[i + moves] = bound.max;
                }
            }
            row += 2 * moves;
        }
        row += self.n_soft;
        for prediction in &self.bound_predictions {
            work.x_aug_bound[..n].copy_from_slice(&work.x_aug[..n]);
            work.x_aug_bound[n] = match prediction.target {
                BoundTarget::State(index) => state[index],
                BoundTarget::Output(output) => work.x_aug[n + output],
            };
            let free = &mut work.free_response[..np];
            multiply(&prediction.F, &work.x_aug_bound, free);
            for (i, free) in free.iter().enumerate() {
                work.b[row + i] = -prediction.bounds.min + free;
                work.b[row + np + i] = prediction.bounds.max - free;
            }
            row += 2 * np;
        }

        let solution = self.qp.solve(&work.g, &work.b, &mut work.delta_u);
        // Inputs that are finite but huge (a state of 1e300) overflow g, and the solver's
        // ΔU with them; projecting such a ΔU onto the bounds would hide the overflow
        // behind a bound-hugging force, so the step is refused before anything is derived.
        if !(solution.violation.is_finite() && work.delta_u.iter().all(|value| value.is_finite())) {
            self.qp.discard_last_solve();
            return Err(StepError::NonFiniteResult);
        }
        let (moves_solved, slacks) = work.delta_u.split_at(moves);

        // J of eq. (16) at the returned ΔU: ‖Rs − F·x_aug − Φ·ΔU‖²_Q̄ + ‖ΔU‖²_R̄.
        let cost = if preview {
            multiply(&self.phi, moves_solved, &mut work.forced_response);
            let tracking: f64 = work
                .tracking_error
                .chunks_exact(p)
                .zip(work.forced_response.chunks_exact(p))
                .flat_map(|(errors, forced)| errors.iter().zip(forced).zip(&self.output_weights))
                .map(|((error, forced), q)| q * (error - forced) * (error - forced))
                .sum();
            let effort: f64 = (0..m)
                .map(|input| {
                    let moves_squared: f64 = moves_solved[input..].iter().step_by(m).map(|move_| move_ * move_).sum();
                    self.move_weights[input] * moves_squared
                })
                .sum();
            tracking + effort
        } else {
            // Expanded: ‖e‖²_Q̄ + gᵀΔU + ΔUᵀ(ΦᵀQ̄Φ + R̄)ΔU with e = Rs − F·x_aug. J is a
            // sum of squares; the clamp only removes rounding below zero, and keeps a NaN
            // (from terms that overflowed) for the check below, where `max` would drop it.
            let terms = &self.set_point;
            let set_point_terms = (1..p).fold(set_point_error(terms, set_points, &work.x_aug, 0), |sum, output| {
                sum + set_point_error(terms, set_points, &work.x_aug, output)
            });
            let error_squared = set_point_terms + quadratic_form(&terms.FtQF, &work.x_aug);
            let expanded =
                error_squared + dot(&work.g[..moves], moves_solved) + quadratic_form(&terms.hessian, moves_solved);
            if expanded < 0.0 { 0.0 } else { expanded }
        };
        // The soft bounds' price, ρ₁·ε + ρ₂·ε² each, and the largest slack.
        let (cost, slack) = if self.n_soft == 0 {
            (cost, None)
        } else {
            let penalties = self.bound_predictions.iter().filter_map(|prediction| prediction.soft);
            let price: f64 = penalties
                .zip(slacks)
                .map(|(penalty, &slack)| penalty.linear * slack + penalty.quadratic * slack * slack)
                .sum();
            (
                cost + price,
                Some(slacks.iter().fold(0.0, |largest: f64, &slack| largest.max(slack))),
            )
        };

        project_plan(
            &mut work.delta_u[..moves],
            &mut work.u_plan,
            previous_u,
            self.u_bounds.as_deref(),
            self.du_bounds.as_deref(),
        );
        if !(cost.is_finite() && work.u_plan.iter().all(|value| value.is_finite())) {
            self.qp.discard_last_solve();
            return Err(StepError::NonFiniteResult);
        }

        self.memory.previous_state.copy_from_slice(state);
        self.memory.has_previous = true;
        self.memory.previous_u.copy_from_slice(&work.u_plan[..m]);
        Ok(StepOutput {
            u: &work.u_plan[..m],
            delta_u: &work.delta_u[..m],
            u_plan: &work.u_plan,
            cost,
            status: solution.status,
            iterations: solution.iterations,
            active: self.qp.active_set(),
            violation: solution.violation,
            slack,
        })
    }

    fn check_inputs(
        &self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
    ) -> Result<(), StepError> {
        let n = self.n_states;
        if state.len() != n {
            return Err(StepError::BadState {
                expected: n,
                got: state.len().to_string(),
            });
        }
        if let Some(index) = state.iter().position(|value| !value.is_finite()) {
            return Err(StepError::BadState {
                expected: n,
                got: format!("a non-finite value at index {index}"),
            });
        }
        let (np, p) = (self.config.np, self.n_outputs);
        let bad_reference = |got: String| {
            let expected = if p == 1 {
                format!("one finite number or {np} finite numbers (r(k+1..k+np))")
            } else {
                format!("{p} finite numbers (one per output) or {np} lists of {p} (r(k+1..k+np))")
            };
            Err(StepError::BadReference { expected, got })
        };
        let non_finite = |values: &[f64]| values.iter().any(|value| !value.is_finite());
        match reference {
            Reference::SetPoint(_) if p != 1 => return bad_reference("one number".to_string()),
            Reference::SetPoint(value) if !value.is_finite() => return bad_reference("a non-finite value".to_string()),
            Reference::SetPoints(values) if values.len() != p => {
                return bad_reference(format!("{} values", values.len()));
            }
            Reference::Preview(values) if values.len() != np * p => {
                return bad_reference(format!("{} values", values.len()));
            }
            Reference::SetPoints(values) | Reference::Preview(values) if non_finite(values) => {
                return bad_reference("a non-finite value".to_string());
            }
            Reference::PreviewRows(rows) if rows.len() != np || rows.iter().any(|row| row.len() != p) => {
                let lengths = rows.iter().map(Vec::len).max().unwrap_or(0);
                return bad_reference(format!("{} lists of up to {lengths}", rows.len()));
            }
            Reference::PreviewRows(rows) if rows.iter().any(|row| non_finite(row)) => {
                return bad_reference("a non-finite value".to_string());
            }
            _ => {}
        }
        match u_applied {
            Some(values) => check_applied_input(values, self.n_inputs),
            None => Ok(()),
        }
    }

    /// An upper bound on the multiply-adds of one step: the predictions plus
    /// `max_iterations` full Hildreth sweeps. Lets a caller decide where to run a step.
    pub fn worst_case_work(&self) -> usize {
        let rows = self.qp.n_constraints();
        let (n, p) = (self.n_states, self.n_outputs);
        let unknowns = self.config.nc * self.n_inputs + self.n_soft;
        let predictions = self.config.np * (p * (n + p) + (n + 1) * self.bound_predictions.len());
        predictions + 2 * rows * unknowns + rows * rows * self.config.solver.max_iterations
    }

    /// An estimate of the heap bytes this controller holds, from its dimensions: every
    /// matrix and buffer it keeps, of which the dual Hessian (rows × rows) dominates large
    /// sessions. It lets a host budget memory per session before accepting one; a test
    /// checks it against the bytes actually allocated.
    pub fn footprint_bytes(&self) -> usize {
        let (n, m, p) = (self.n_states, self.n_inputs, self.n_outputs);
        let (moves, predicted) = (self.config.nc * m, self.config.np * p);
        let (aug, rows) = (n + p, self.qp.n_constraints());
        let plant = 2 * n * n + 2 * n * m + 2 * p * n + aug * aug + aug * m;
        let predictions = predicted * aug
            + self.bound_predictions.len() * self.config.np * (n + 1)
            + 2 * predicted * moves
            + p
            + m
            + 4 * m;
        let set_point = moves * p + moves * aug + aug * p + p + aug * aug + moves * moves;
        let unknowns = moves + self.n_soft;
        let dual = rows * rows + 2 * rows * unknowns + unknowns * unknowns;
        // The solver's buffers: Hildreth's four row vectors, or the active set's row
        // vectors and row mask, its (unknowns+1)² factor and its working sets.
        let solver = 5 * rows + rows.div_ceil(8) + (unknowns + 1) * (unknowns + 1) + 7 * (unknowns + 1);
        let workspace = aug + n + 1 + 3 * predicted + 3 * unknowns + rows + 2 * n;
        let words = plant + predictions + set_point + dual + solver + workspace;
        words * std::mem::size_of::<f64>() + CONTROLLER_OVERHEAD_BYTES
    }

    /// Forgets x(k−1) and u(k−1): the next step takes Δx = 0 and u(k−1) = 0.
    pub fn reset(&mut self) {
        self.forget_previous_state();
        self.memory.previous_u.fill(0.0);
    }

    /// Forgets x(k−1) only: the next step takes Δx = 0, as after creation. Used when
    /// samples were missed, since x(k) − x(k−m) is not the one-sample increment the
    /// augmented model needs.
    pub fn forget_previous_state(&mut self) {
        self.memory.has_previous = false;
    }

    /// x(k−1) and u(k−1), which a retune carries over ([`Controller::carry_over`]).
    pub fn memory(&self) -> &Memory {
        &self.memory
    }

    /// Takes over another controller's memory, x(k−1), u(k−1) and the active-set warm
    /// start, for a retune between two steps. The other controller must model the same
    /// plant with the same period and horizons; the warm start is kept only when the
    /// QPs have the same rows. Returns false, changing nothing, on other dimensions.
    pub fn carry_over(&mut self, from: &Controller) -> bool {
        let same_model = self.n_states == from.n_states
            && self.n_inputs == from.n_inputs
            && self.config.np == from.config.np
            && self.config.nc == from.config.nc;
        if !same_model {
            return false;
        }
        self.memory.clone_from(&from.memory);
        self.qp.warm_start_from(&from.qp);
        true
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

    /// Number of inputs m.
    pub fn n_inputs(&self) -> usize {
        self.n_inputs
    }

    /// Number of outputs p.
    pub fn n_outputs(&self) -> usize {
        self.n_outputs
    }

    /// u(k−1): the last computed (or reported applied) inputs.
    pub fn previous_u(&self) -> &[f64] {
        &self.memory.previous_u
    }

    /// The discrete plant (Am, Bm).
    pub fn discrete_model(&self) -> (&DMatrix<f64>, &DMatrix<f64>) {
        (&self.am, &self.bm)
    }

    /// The output matrix C (p × n).
    pub fn output_matrix(&self) -> &DMatrix<f64> {
        &self.c
    }

    /// The augmented model (eq. 10) of the outputs.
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

/// Checks `u_applied` against the session's `inputs`.
pub(crate) fn check_applied_input(values: &[f64], inputs: usize) -> Result<(), StepError> {
    if values.len() != inputs {
        return Err(StepError::bad_applied_input(inputs, format!("{} values", values.len())));
    }
    match values.iter().find(|value| !value.is_finite()) {
        Some(value) => Err(StepError::bad_applied_input(inputs, value.to_string())),
        None => Ok(()),
    }
}

/// Output j's share of ‖Rs − F·x_aug‖²_Q̄ for a set point, without the quadratic term
/// in x_aug: np·q_j·r_j² − 2r_j·(1_jᵀQ̄F)·x_aug.
#[inline(always)]
fn set_point_error(terms: &SetPointTerms, set_points: &[f64], x_aug: &[f64], output: usize) -> f64 {
    let r = set_points[output];
    terms.np_q[output] * r * r - 2.0 * r * dot(terms.ones_QF.column(output).as_slice(), x_aug)
}

fn validate_dimensions(np: usize, nc: usize, m: usize, p: usize) -> Result<(), ConfigError> {
    if nc * m > MAX_MOVES {
        return Err(ConfigError::field(
            "nc",
            format!("nc·m = {nc}·{m} QP unknowns is above the limit of {MAX_MOVES}"),
        ));
    }
    if np * p > MAX_PREDICTIONS {
        return Err(ConfigError::field(
            "np",
            format!("np·p = {np}·{p} predicted outputs is above the limit of {MAX_PREDICTIONS}"),
        ));
    }
    Ok(())
}

/// q (p) and r (m) of Q̄ = I_np ⊗ diag(q) and R̄ = I_nc ⊗ diag(r).
fn weights(config: &SessionConfig, m: usize, p: usize) -> Result<(Vec<f64>, Vec<f64>), ConfigError> {
    let given = config.weights.clone().unwrap_or_default();
    if given.du.is_some() && config.rw.is_some() {
        return Err(ConfigError::field(
            "rw",
            "give either rw (the same weight on every move) or weights.du (one per input), not both",
        ));
    }
    let check = |field: &str, values: &[f64], expected: usize, what: &str| {
        if values.len() != expected {
            return Err(ConfigError::field(
                field,
                format!("must have {expected} entries (one per {what}), got {}", values.len()),
            ));
        }
        match values.iter().position(|value| !(value.is_finite() && *value >= 0.0)) {
            Some(index) => Err(ConfigError::field(
                format!("{field}[{index}]"),
                format!("must be a finite number ≥ 0, got {}", values[index]),
            )),
            None => Ok(values.to_vec()),
        }
    };
    let outputs = match &given.outputs {
        Some(values) => check("weights.outputs", values, p, "output")?,
        None => vec![1.0; p],
    };
    let moves = match &given.du {
        Some(values) => check("weights.du", values, m, "input")?,
        None => vec![config.rw_or_default(); m],
    };
    Ok((outputs, moves))
}

/// The bounds of every input, from one pair or one pair per input.
fn input_bounds(field: &str, bounds: Option<&InputBounds>, m: usize) -> Result<Option<Vec<Bounds>>, ConfigError> {
    let Some(bounds) = bounds else { return Ok(None) };
    let per_input: Vec<Bounds> = match bounds {
        InputBounds::All(pair) => vec![*pair; m],
        InputBounds::PerInput(pairs) if pairs.len() == m => pairs.clone(),
        InputBounds::PerInput(pairs) => {
            return Err(ConfigError::field(
                field,
                format!(
                    "must be one [min, max] pair for every input or {m} pairs (one per input), got {} pairs",
                    pairs.len()
                ),
            ));
        }
    };
    for (input, pair) in per_input.iter().enumerate() {
        let name = match bounds {
            InputBounds::All(_) => field.to_string(),
            InputBounds::PerInput(_) => format!("{field}[{input}]"),
        };
        validate_bounds(&name, *pair)?;
    }
    Ok(Some(per_input))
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
    if let Some(rw) = config.rw
        && !(rw.is_finite() && rw >= 0.0)
    {
        return Err(ConfigError::field(
            "rw",
            format!("must be a finite number ≥ 0, got {rw}"),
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

fn validate_penalty(field: &str, penalty: SoftPenalty) -> Result<(), ConfigError> {
    if !(penalty.linear.is_finite() && penalty.linear >= 0.0) {
        return Err(ConfigError::field(
            format!("{field}.linear"),
            format!("must be a finite number ≥ 0, got {}", penalty.linear),
        ));
    }
    if !(penalty.quadratic.is_finite() && penalty.quadratic > 0.0) {
        return Err(ConfigError::field(
            format!("{field}.quadratic"),
            format!(
                "must be a finite number > 0 (the dual solvers need a strictly convex QP), got {}",
                penalty.quadratic
            ),
        ));
    }
    Ok(())
}

/// g's initial value: 0 for the moves (written every step), then ρ₁ of each soft bound.
fn moves_then_penalties(moves: usize, soft: &[Option<SoftPenalty>]) -> Vec<f64> {
    let mut g = vec![0.0; moves];
    g.extend(soft.iter().flatten().map(|penalty| penalty.linear));
    g
}

/// Projects a plan onto the hard input bounds, in plan order: for i = 0 … nc−1 and each
/// input, Δu_i ← clamp(Δu_i, Δu bounds), then u_i ← clamp(u_{i−1} + Δu_i, u bounds),
/// with u_{−1} = u(k−1); the moves become u_i − u_{i−1}. A feasible plan is unchanged,
/// bit for bit; an `infeasible` or truncated solve never reaches a cart outside its
/// bounds.
pub(crate) fn project_plan(
    moves: &mut [f64],
    u_plan: &mut [f64],
    previous_u: &[f64],
    u_bounds: Option<&[Bounds]>,
    du_bounds: Option<&[Bounds]>,
) {
    let m = previous_u.len();
    for i in 0..moves.len() {
        let input = i % m;
        let before = if i < m { previous_u[i] } else { u_plan[i - m] };
        let mut move_ = moves[i];
        if let Some(bounds) = du_bounds {
            move_ = move_.clamp(bounds[input].min, bounds[input].max);
        }
        let mut u = before + move_;
        if let Some(bounds) = u_bounds {
            u = u.clamp(bounds[input].min, bounds[input].max);
        }
        if u != before + moves[i] {
            moves[i] = u - before;
        }
        u_plan[i] = u;
    }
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

/// M of eq. (25): [−C2; C2] for u (C2 = L ⊗ I_m), [−I; I] for Δu, −1 in each slack's
/// column for ε ≥ 0, then [−Φ_s; Φ_s] for each state or output bound (with −1 in its
/// slack's column when it is soft).
fn constraint_matrix(
    nc: usize,
    m: usize,
    has_u: bool,
    has_du: bool,
    bound_blocks: &[DMatrix<f64>],
    soft: &[Option<SoftPenalty>],
    rows: usize,
) -> DMatrix<f64> {
    let moves = nc * m;
    let unknowns = moves + soft.iter().flatten().count();
    let mut M = DMatrix::zeros(rows, unknowns);
    let mut row = 0;
    let push_pair = |M: &mut DMatrix<f64>, row: &mut usize, block: &DMatrix<f64>, slack: Option<usize>| {
        let height = block.nrows();
        M.view_mut((*row, 0), (height, moves)).copy_from(&(-block));
        M.view_mut((*row + height, 0), (height, moves)).copy_from(block);
        if let Some(column) = slack {
            M.view_mut((*row, column), (2 * height, 1)).fill(-1.0);
        }
        *row += 2 * height;
    };
    if has_u {
        let C2 = DMatrix::from_fn(
            moves,
            moves,
            |i, j| {
                if i / m >= j / m && i % m == j % m { 1.0 } else { 0.0 }
            },
        );
        push_pair(&mut M, &mut row, &C2, None);
    }
    if has_du {
        push_pair(&mut M, &mut row, &DMatrix::identity(moves, moves), None);
    }
    for column in moves..unknowns {
        M[(row, column)] = -1.0;
        row += 1;
    }
    let mut slack_column = moves;
    for (block, penalty) in bound_blocks.iter().zip(soft) {
        let slack = penalty.map(|_| {
            slack_column += 1;
            slack_column - 1
        });
        push_pair(&mut M, &mut row, block, slack);
    }
    M
}
