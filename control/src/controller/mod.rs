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
//! onto the hard input bounds before it leaves (`constraints::project_plan`).
#![allow(non_snake_case)]

mod constraints;
mod cost;
mod validate;

use nalgebra::DMatrix;
use zmpc_proto::{SessionConfig, SolverKind};

use crate::active_set::ActiveSet;
use crate::analysis::{self, Gains};
use crate::discretise::zero_order_hold;
use crate::dual::{DualQp, QpSetupError};
use crate::error::{ConfigError, StepError};
use crate::hildreth::Hildreth;
use crate::plant::linear_model;
use crate::prediction::{AugmentedModel, augment, prediction_matrices};
use crate::qp::{QpSolver, SolveStatus};
use constraints::{ConstraintRows, Constraints, project_plan};
use cost::{SetPointTerms, linear_term, preview_cost};
pub(crate) use validate::{
    check_applied_input, input_bounds, validate_bounds, validate_penalty, validate_state_indices,
};
use validate::{validate_dimensions, validate_scalars, weights};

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
            kkt: None,
            server: None,
        }
    }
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

impl Workspace {
    /// Writes x_aug(k) = [Δx(k); y(k)] for the measured `state` x(k), with Δx as
    /// `increment` says: from x(k−1) (`previous_state`, `None` after creation or a
    /// reset, when Δx = 0), or across a gap Δx = x(k) − Am⁻¹(x(k) − Bm·u(k−1)).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn fill_augmented_state(
        &mut self,
        state: &[f64],
        previous_u: &[f64],
        previous_state: Option<&Vec<f64>>,
        increment: Increment,
        am_inverse: Option<&DMatrix<f64>>,
        bm: &DMatrix<f64>,
        c_rows: &[f64],
    ) {
        let (n, m) = (state.len(), previous_u.len());
        match (increment, previous_state, am_inverse) {
            (Increment::FromPreviousSample, Some(previous_state), _) => {
                for ((delta, x), previous) in self.x_aug.iter_mut().zip(state).zip(previous_state) {
                    *delta = x - previous;
                }
            }
            (Increment::AcrossGap, _, Some(am_inverse)) => {
                for (i, (scratch, x)) in self.scratch_state.iter_mut().zip(state).enumerate() {
                    let forced = (1..m).fold(bm[(i, 0)] * previous_u[0], |sum, input| {
                        sum + bm[(i, input)] * previous_u[input]
                    });
                    *scratch = x - forced;
                }
                for i in 0..n {
                    let previous: f64 = (0..n).map(|j| am_inverse[(i, j)] * self.scratch_state[j]).sum();
                    self.x_aug[i] = state[i] - previous;
                }
            }
            _ => self.x_aug[..n].fill(0.0),
        }
        // (Index arithmetic rather than chunks: a chunk count costs a division.)
        for (output, y) in self.x_aug[n..].iter_mut().enumerate() {
            let row = &c_rows[output * n..(output + 1) * n];
            *y = row.iter().zip(state).map(|(c, x)| c * x).sum();
        }
    }
}

/// How a step finds the increment Δx(k) = x(k) − x(k−1) of the augmented model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Increment {
    /// x(k−1) is the previous step's state, one period old: Δx = x(k) − x(k−1). The
    /// first step after creation or a reset takes Δx = 0.
    FromPreviousSample,
    /// Samples were missed (the edge ran on a fallback), so the controller's x(k−1) is
    /// more than one period old and x(k) − x(k−1) is not the one-sample increment the
    /// model needs. x(k−1) is estimated from the model instead, as the state that u(k−1)
    /// carried to x(k): x̂(k−1) = Am⁻¹(x(k) − Bm·u(k−1)), so Δx = x(k) − x̂(k−1); for a
    /// singular Am, Δx = 0, as after creation.
    AcrossGap,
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
    /// The input bounds and the predictions of the bounded states and outputs.
    constraints: Constraints,
    /// The QP (E = 2(ΦᵀQ̄Φ + R̄) and the constraint matrix M).
    qp: QpSolver,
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

        let (constraints, ConstraintRows { M, unknowns, rows }) = Constraints::new(config, &am, &bm, &c)?;
        let moves = nc * m;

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
        if constraints.n_soft > 0 {
            E = E.resize(unknowns, unknowns, 0.0);
            for (slot, penalty) in constraints.soft_penalties().enumerate() {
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
            SolverKind::Riccati => {
                return Err(ConfigError::field(
                    "solver.kind",
                    "riccati solves a nonlinear session's stage-wise QP; a linear session's condensed QP takes hildreth or active_set",
                ));
            }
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
        let initial_g = constraints.initial_g(moves);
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
            qp,
            gains,
            spectral_radius,
            warnings,
            constraints,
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
                g: initial_g,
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
        self.step_with(state, reference, u_applied, Increment::FromPreviousSample)
    }

    /// As [`Controller::step`], with Δx(k) taken as `increment` says. After a gap
    /// ([`Increment::AcrossGap`]) `u_applied` re-syncs u(k−1).
    pub fn step_with(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
        increment: Increment,
    ) -> Result<StepOutput<'_>, StepError> {
        self.check_inputs(state, reference, u_applied)?;
        let m = self.n_inputs;
        let (nc, moves) = (self.config.nc, self.config.nc * m);
        let previous_u = u_applied.unwrap_or(&self.memory.previous_u);
        let work = &mut self.work;
        work.fill_augmented_state(
            state,
            previous_u,
            self.memory.has_previous.then_some(&self.memory.previous_state),
            increment,
            self.am_inverse.as_ref(),
            &self.bm,
            &self.c_rows,
        );
        // g = −2ΦᵀQ̄(Rs − F·x_aug), for the set-points r(k) (`set_points`) or a preview
        // (`set_points` empty).
        let set_points = linear_term(
            &reference,
            &self.F,
            &self.minus_two_qphi_t,
            &self.set_point,
            &work.x_aug,
            &mut work.tracking_error,
            &mut work.free_response,
            &mut work.g[..moves],
        );
        let preview = set_points.is_empty();
        self.constraints.fill_rhs(
            &mut work.b,
            &mut work.x_aug_bound,
            &mut work.free_response[..self.config.np],
            &work.x_aug,
            state,
            previous_u,
            nc,
        );

        let solution = self.qp.solve(&work.g, &work.b, &mut work.delta_u);
        // Inputs that are finite but huge (a state of 1e300) overflow g, and the solver's
        // ΔU with them; projecting such a ΔU onto the bounds would hide the overflow
        // behind a bound-hugging force, so the step is refused before anything is derived.
        if !(solution.violation.is_finite() && work.delta_u.iter().all(|value| value.is_finite())) {
            self.qp.discard_last_solve();
            return Err(StepError::NonFiniteResult);
        }
        let (moves_solved, slacks) = work.delta_u.split_at(moves);
        // J of eq. (16) at the returned ΔU, then the soft bounds' price and the largest
        // slack.
        let cost = if preview {
            preview_cost(
                &self.phi,
                &work.tracking_error,
                &mut work.forced_response,
                moves_solved,
                &self.output_weights,
                &self.move_weights,
            )
        } else {
            self.set_point
                .cost(set_points, &work.x_aug, &work.g[..moves], moves_solved)
        };
        let (cost, slack) = match self.constraints.soft_price(slacks) {
            Some((price, largest)) => (cost + price, Some(largest)),
            None => (cost, None),
        };

        project_plan(
            &mut work.delta_u[..moves],
            &mut work.u_plan,
            previous_u,
            self.constraints.u_bounds.as_deref(),
            self.constraints.du_bounds.as_deref(),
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
            active: self.qp.solution().active_set(),
            violation: solution.violation,
            slack,
        })
    }

    /// An upper bound on the multiply-adds of one step: the predictions plus
    /// `max_iterations` full Hildreth sweeps. Lets a caller decide where to run a step.
    pub fn worst_case_work(&self) -> usize {
        let rows = self.qp.n_constraints();
        let (n, p) = (self.n_states, self.n_outputs);
        let unknowns = self.config.nc * self.n_inputs + self.constraints.n_soft;
        let predictions = self.config.np * (p * (n + p) + (n + 1) * self.constraints.n_bounds());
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
            + self.constraints.n_bounds() * self.config.np * (n + 1)
            + 2 * predicted * moves
            + p
            + m
            + 4 * m;
        let set_point = moves * p + moves * aug + aug * p + p + aug * aug + moves * moves;
        let unknowns = moves + self.constraints.n_soft;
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
