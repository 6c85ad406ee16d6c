//! Nonlinear MPC on a plant's own nonlinear equations ẋ = f(x, u) (the built-in
//! cart-pendulum's (5)–(6), or a model written as equations): direct multiple shooting,
//! solved by the real-time iteration (Diehl, Bock, Schlöder 2005).
//!
//! At sample k, with s_0 the measured state and s_ref the target state (the cart's
//! [r, 0, 0, 0]; a model's, the Measurement's reference),
//!
//! ```text
//! minimise  Ts·Σ_{k<N} [(s_k − s_ref)ᵀQ(s_k − s_ref) + (u_k − u_ref)ᵀR(u_k − u_ref) + (u_k − u_{k−1})ᵀR_Δ(u_k − u_{k−1})]
//!           + (s_N − s_ref)ᵀQ_N(s_N − s_ref) + Σ_soft (ρ₁·ε + ρ₂·ε²)
//! subject to s_{k+1} = φ(s_k, u_k) (the RK4 map, `rk4.rs`), u_min ≤ u_k ≤ u_max (k < N),
//!           v_min − ε ≤ s_k[i] ≤ v_max + ε at the nodes k = 1 … N, ε ≥ 0
//! ```
//!
//! over the nodes s_1 … s_N and the inputs u_0 … u_{N−1} (u_{−1} the input applied last).
//! Angles enter unwrapped. Each SQP iteration linearises the dynamics at the current
//! iterate, condenses the QP into the inputs (`condensing.rs`) and solves it with the
//! dual active-set method; the cost is quadratic, so the Gauss–Newton Hessian is its
//! exact Hessian. The full step is taken.
//!
//! The real-time iteration splits each sample in two phases:
//! - **preparation** ([`NonlinearController::prepare`]), after a Command has left: the
//!   solution shifted by one sample, the RK4 map and its sensitivities at every node,
//!   condensing, and the QP's E and M with the dual matrices (everything but the
//!   measured state);
//! - **feedback** ([`NonlinearController::step`]), when the Measurement arrives: the
//!   gap Δs_0 = s_measured − s_0 enters g and b linearly, one QP solve, the full step;
//!   it allocates nothing. With `iterations` > 1 further SQP iterations (preparation
//!   and feedback at Δs_0 = 0) follow before the Command.
//!
//! [`NonlinearController::converge`] iterates the SQP to a KKT point instead, for the
//! reference checks against an independent NLP solver.
#![allow(non_snake_case)]
// The loops run over the subscripts of the formulas.
#![allow(clippy::needless_range_loop)]

mod condensing;
mod problem;
mod rk4;
mod stagewise;

use nalgebra::DMatrix;
use zmpc_proto::{Command, Plant, SessionConfig, SessionInfo, SolveStatus};

use crate::active_set::ActiveSet;
use crate::analysis::Gains;
use crate::controller::{Controller, Reference, check_applied_input};
use crate::dual::{DualQp, RefillScratch};
use crate::error::{ConfigError, StepError};
use condensing::Condensed;
use problem::{Problem, Target};
pub use rk4::Rk4Map;
use stagewise::Stagewise;
use zmpc_proto::SolverKind;

/// The largest condition number of the condensed Hessian at the upright without a
/// warning: the defaults' is 5e12; beyond 1e13 the dual solver's multipliers keep
/// fewer than three digits.
const MAX_CONDITION: f64 = 1e13;

/// What a nonlinear controller holds besides its arrays: the config, the gain law.
const NONLINEAR_OVERHEAD_BYTES: usize = 1024;

/// The gains of Wang's unconstrained MPC on the linearisation of `config`'s plant at its
/// period, with the paper's np, nc and rw, and its spectral radius: the cart's upright
/// (eq. 7), a model's `linearise_at`. A model without `linearise_at` has no gain law.
fn linear_gain_law(config: &SessionConfig) -> Result<(Gains, Option<f64>), ConfigError> {
    if let Plant::Model(plant) = &config.plant
        && plant.linearise_at.is_none()
    {
        return Ok((
            Gains {
                ky: Vec::new(),
                kmpc: Vec::new(),
            },
            None,
        ));
    }
    let linear = Controller::new(&SessionConfig {
        plant: config.plant.clone(),
        ts: config.ts,
        constraints: zmpc_proto::Constraints::default(),
        ..SessionConfig::default()
    })?;
    Ok((linear.gains().clone(), linear.spectral_radius()))
}

/// The outcome of one [`NonlinearController::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct NonlinearStep<'a> {
    /// The inputs u_0 to apply over the next period (m).
    pub u: &'a [f64],
    /// u_0 − u(k−1) (m).
    pub delta_u: &'a [f64],
    /// The planned inputs u_0 … u_{N−1} (by node, the inputs inner), on the hard bounds.
    pub u_plan: &'a [f64],
    /// The cost J at the new iterate (the nodes and inputs after the step).
    pub cost: f64,
    /// How the last QP solve ended.
    pub status: SolveStatus,
    /// SQP iterations performed.
    pub sqp_iterations: usize,
    /// Working-set changes of the QP solves, summed over the SQP iterations.
    pub qp_iterations: usize,
    /// The active rows of the last QP (in the order of `problem.rs`).
    pub active: &'a [usize],
    /// Largest violation of the last QP's constraints by its own solution.
    pub violation: f64,
    /// With soft bounds: the largest slack.
    pub slack: Option<f64>,
    /// The stationarity residual of the last SQP iteration: the largest entry of the
    /// Lagrangian's gradient in the nodes s_1 … s_N and the inputs at the linearisation
    /// point with the QP's multipliers, which the QP's own stationarity makes
    /// −∇²J·Δw: max(‖2·W_k·Δs_k‖∞, ‖(∇²J_U·ΔU)_k‖∞) (0 at a KKT point).
    pub kkt: f64,
    /// The largest shooting gap ‖φ(s_k, u_k) − s_{k+1}‖∞ of the linearisation point.
    pub gap: f64,
}

impl NonlinearStep<'_> {
    /// The Command that answers Measurement `seq`; `solve_ns` is the measured time.
    pub fn command(&self, seq: u64, solve_ns: u64) -> Command {
        Command {
            seq,
            u: self.u.to_vec(),
            du: self.delta_u.to_vec(),
            u_plan: self.u_plan.to_vec(),
            cost: self.cost,
            status: self.status,
            iterations: self.qp_iterations as u32,
            active: self.active.iter().map(|&row| row as u32).collect(),
            violation: self.violation,
            solve_ns,
            state_estimate: None,
            slack: self.slack,
            kkt: Some(self.kkt),
            server: None,
        }
    }
}

/// φ, A and B at every node of the iterate, the gaps c_k = φ(s_k, u_k) − s_{k+1}, and
/// the path expressions h with H_x = ∂h/∂x and H_u = ∂h/∂u at every node.
#[derive(Debug, Clone)]
pub(super) struct Linearisations {
    n: usize,
    m: usize,
    /// The number of path expressions p.
    p: usize,
    /// N blocks of n, n × n (row-major), n × m (row-major) and n.
    next: Vec<f64>,
    A: Vec<f64>,
    B: Vec<f64>,
    gaps: Vec<f64>,
    /// N + 1 blocks of p, p × n (row-major) and p × m (row-major): h at (s_k, u_k), and
    /// at (s_N, u_{N−1}) for the last node.
    path: Vec<f64>,
    path_x: Vec<f64>,
    path_u: Vec<f64>,
}

impl Linearisations {
    fn new(horizon: usize, n: usize, m: usize, p: usize) -> Self {
        Self {
            n,
            m,
            p,
            next: vec![0.0; horizon * n],
            A: vec![0.0; horizon * n * n],
            B: vec![0.0; horizon * n * m],
            gaps: vec![0.0; horizon * n],
            path: vec![0.0; (horizon + 1) * p],
            path_x: vec![0.0; (horizon + 1) * p * n],
            path_u: vec![0.0; (horizon + 1) * p * m],
        }
    }

    /// h_p(s_k, u_k), the row ∂h_p/∂x (n) and the row ∂h_p/∂u (m) at node k.
    pub(super) fn path(&self, k: usize, p: usize) -> (f64, &[f64], &[f64]) {
        let (n, m, row) = (self.n, self.m, k * self.p + p);
        (
            self.path[row],
            &self.path_x[row * n..(row + 1) * n],
            &self.path_u[row * m..(row + 1) * m],
        )
    }

    /// Evaluates the path expressions of `map` at every node of the iterate.
    fn linearise_path(&mut self, map: &mut Rk4Map, states: &[f64], inputs: &[f64]) {
        let (n, m, p) = (self.n, self.m, self.p);
        if p == 0 {
            return;
        }
        let horizon = inputs.len() / m;
        for k in 0..=horizon {
            let input = k.min(horizon - 1);
            map.dynamics().path_and_jacobian(
                &states[k * n..(k + 1) * n],
                &inputs[input * m..(input + 1) * m],
                &mut self.path[k * p..(k + 1) * p],
                &mut self.path_x[k * p * n..(k + 1) * p * n],
                &mut self.path_u[k * p * m..(k + 1) * p * m],
            );
        }
    }

    /// A_k, row-major.
    pub(super) fn A(&self, k: usize) -> &[f64] {
        let size = self.n * self.n;
        &self.A[k * size..(k + 1) * size]
    }

    /// B_k, row-major.
    pub(super) fn B(&self, k: usize) -> &[f64] {
        let size = self.n * self.m;
        &self.B[k * size..(k + 1) * size]
    }

    /// c_k.
    pub(super) fn gap(&self, k: usize) -> &[f64] {
        &self.gaps[k * self.n..(k + 1) * self.n]
    }

    /// Linearises `map` at node k of the iterate (`states`, `inputs`).
    fn linearise(&mut self, map: &mut Rk4Map, k: usize, states: &[f64], inputs: &[f64]) {
        let (n, m) = (self.n, self.m);
        let next = &mut self.next[k * n..(k + 1) * n];
        map.linearise(
            &states[k * n..(k + 1) * n],
            &inputs[k * m..(k + 1) * m],
            next,
            &mut self.A[k * n * n..(k + 1) * n * n],
            &mut self.B[k * n * m..(k + 1) * n * m],
        );
        for ((gap, next), state) in self.gaps[k * n..(k + 1) * n]
            .iter_mut()
            .zip(&*next)
            .zip(&states[(k + 1) * n..(k + 2) * n])
        {
            *gap = next - state;
        }
    }
}

/// What the iterate takes of a QP solve, from either solver.
struct QpOutcome {
    status: SolveStatus,
    iterations: usize,
    violation: f64,
}

/// Buffers of the feedback phase.
#[derive(Debug, Clone)]
struct Workspace {
    g: Vec<f64>,
    b: Vec<f64>,
    /// The QP's solution: ΔU, then the slacks.
    z: Vec<f64>,
    /// The inputs on the hard bounds.
    u_plan: Vec<f64>,
    /// The stage-wise QP's Δs_0 … Δs_N ((N + 1)·n).
    steps: Vec<f64>,
    /// Δs_0 and the propagated Δs_k (n each), and u_0 − u(k−1) (m).
    initial_gap: Vec<f64>,
    delta: Vec<f64>,
    delta_next: Vec<f64>,
    delta_u: Vec<f64>,
}

/// The QP of an SQP iteration as the config's solver takes it.
#[derive(Debug, Clone)]
enum QpForm {
    /// Condensed into the inputs, solved by the dual active-set method (`active_set`).
    Condensed {
        condensed: Box<Condensed>,
        qp: Box<ActiveSet>,
        scratch: Box<RefillScratch>,
    },
    /// Stage-wise, solved by the interior-point method's Riccati recursion (`riccati`).
    Stagewise(Box<Stagewise>),
}

/// Where the iterate stands in the real-time iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// No solution yet (after creation or a reset): the next Measurement sets every
    /// node to it, with the inputs at u_ref.
    Empty,
    /// The iterate, once shifted by `shift_due` samples, belongs to the coming sample;
    /// it is not linearised.
    Unprepared,
    /// The QP of the iterate is ready: only the measured state is missing.
    Prepared,
}

/// A condensed QP, (E, M, g, b) of ½·zᵀ·E·z + gᵀ·z subject to M·z ≤ b.
pub type CondensedQp<'a> = (&'a DMatrix<f64>, &'a DMatrix<f64>, &'a [f64], &'a [f64]);

/// A nonlinear MPC controller.
#[derive(Debug, Clone)]
pub struct NonlinearController {
    config: SessionConfig,
    problem: Problem,
    model: Rk4Map,
    /// The iterate: nodes s_0 … s_N (N + 1 blocks of n) and inputs u_0 … u_{N−1}
    /// (N blocks of m).
    states: Vec<f64>,
    inputs: Vec<f64>,
    linear: Linearisations,
    form: QpForm,
    work: Workspace,
    phase: Phase,
    /// Samples the iterate lags the coming one by: 1 after a step, more after a gap.
    shift_due: usize,
    /// u(k−1).
    previous_u: Vec<f64>,
    /// The gain law reported in SessionInfo and its closed loop's spectral radius.
    gain_law: (Gains, Option<f64>),
    /// Warnings found at construction.
    warnings: Vec<String>,
}

impl NonlinearController {
    /// Validates `config`, which must have `nonlinear`, and allocates every buffer.
    pub fn new(config: &SessionConfig) -> Result<Self, ConfigError> {
        let Some(nonlinear) = &config.nonlinear else {
            return Err(ConfigError::field(
                "nonlinear",
                "is required for a nonlinear controller",
            ));
        };
        let (problem, model) = Problem::new(config, nonlinear)?;
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        let (unknowns, rows) = (problem.unknowns(), problem.rows());
        let form = match problem.solver {
            SolverKind::Riccati => QpForm::Stagewise(Box::new(Stagewise::new(&problem))),
            SolverKind::ActiveSet | SolverKind::Hildreth => {
                let condensed = Condensed::new(&problem);
                // The QP's buffers, over a placeholder E until the first preparation.
                let dual = DualQp::new(&DMatrix::identity(unknowns, unknowns), &condensed.M)
                    .map_err(|error| ConfigError::field("constraints", error.to_string()))?;
                let scratch = dual.refill_scratch();
                let qp = ActiveSet::from_dual(dual, problem.max_qp_iterations);
                QpForm::Condensed {
                    condensed: Box::new(condensed),
                    qp: Box::new(qp),
                    scratch: Box::new(scratch),
                }
            }
        };
        let mut controller = Self {
            config: config.clone(),
            model,
            states: vec![0.0; (N + 1) * n],
            inputs: vec![0.0; N * m],
            linear: Linearisations::new(N, n, m, problem.path.len()),
            form,
            work: Workspace {
                g: vec![0.0; unknowns],
                b: vec![0.0; rows],
                z: vec![0.0; unknowns],
                u_plan: vec![0.0; N * m],
                steps: if problem.solver == SolverKind::Riccati {
                    vec![0.0; (N + 1) * n]
                } else {
                    Vec::new()
                },
                initial_gap: vec![0.0; n],
                delta: vec![0.0; n],
                delta_next: vec![0.0; n],
                delta_u: vec![0.0; m],
            },
            phase: Phase::Empty,
            shift_due: 0,
            previous_u: vec![0.0; m],
            gain_law: linear_gain_law(config)?,
            warnings: Vec::new(),
            problem,
        };
        if controller.problem.target == Target::Position && controller.problem.solver != SolverKind::Riccati {
            controller.warn_of_conditioning();
        }
        Ok(controller)
    }

    /// Warns when the cart's condensed QP at the upright equilibrium is conditioned worse
    /// than [`MAX_CONDITION`]: every linearisation near the upright then loses most of
    /// its digits in the dual solver, and steps may be refused.
    fn warn_of_conditioning(&mut self) {
        self.states.fill(0.0);
        self.inputs.fill(0.0);
        self.phase = Phase::Unprepared;
        self.linearise_and_condense();
        let QpForm::Condensed { condensed, .. } = &self.form else {
            return;
        };
        let count = self.problem.inputs();
        let eigenvalues = condensed
            .E
            .view((0, 0), (count, count))
            .into_owned()
            .symmetric_eigenvalues();
        let (smallest, largest) = (eigenvalues.min(), eigenvalues.max());
        let condition = if smallest > 0.0 {
            largest / smallest
        } else {
            f64::INFINITY
        };
        if condition > MAX_CONDITION {
            let N = self.problem.horizon;
            self.warnings.push(format!(
                "the condensed QP at the upright has condition number {condition:.1e} (above {MAX_CONDITION:.0e}): over a horizon of {N} samples the unstable upright amplifies the early forces so much that steps lose precision and may be refused; shorten the horizon or raise nonlinear.weights.input"
            ));
        }
        self.reset();
    }

    /// The preparation phase for the next sample: the last solution shifted by one
    /// sample (u_{N−1} kept, s_N = φ(s_N, u_{N−1})), linearised and condensed. A host
    /// calls it after a Command has left; [`NonlinearController::step`] runs it itself
    /// when it has not run. Before the first Measurement there is nothing to prepare.
    pub fn prepare(&mut self) {
        if self.phase == Phase::Empty {
            return;
        }
        if self.shift_due > 0 {
            self.shift(self.shift_due);
            self.shift_due = 0;
        }
        if self.phase == Phase::Unprepared {
            self.linearise_and_condense();
        }
    }

    /// One sample as a host runs it, at the reference point and towards it: the
    /// feedback phase of every one of the config's SQP iterations (none ends early,
    /// though at the reference the step is zero), then the next sample's preparation.
    /// A host times it to learn what a sample of this session costs before it accepts
    /// the session (a rehearsal on a copy: it moves the iterate). Returns whether the
    /// step was answered.
    pub fn rehearse(&mut self) -> bool {
        let (states, _) = self.reference_point();
        let reference = match self.problem.target {
            Target::Position => Reference::SetPoint(states[0]),
            Target::State => Reference::SetPoints(&states),
        };
        let answered = self
            .iterate(&states, reference, None, self.problem.iterations, f64::NEG_INFINITY)
            .is_ok();
        self.prepare();
        answered
    }

    /// Declares that `samples` more samples pass before the next Measurement than the
    /// one the solution is shifted for: a Measurement after a gap in seq, whose missed
    /// samples the edge ran on its plan.
    pub fn skip(&mut self, samples: usize) {
        if self.phase != Phase::Empty && samples > 0 {
            self.shift_due += samples;
            self.phase = Phase::Unprepared;
        }
    }

    fn shift(&mut self, samples: usize) {
        let (N, n, m) = (self.problem.horizon, self.problem.n, self.problem.m);
        for _ in 0..samples.min(N) {
            self.states.copy_within(n.., 0);
            self.inputs.copy_within(m.., 0);
            let (before, last) = self.states.split_at_mut(N * n);
            self.model
                .next(&before[(N - 1) * n..], &self.inputs[(N - 1) * m..], last);
        }
        self.phase = Phase::Unprepared;
    }

    /// Linearises and condenses the iterate. A non-finite linearisation (a state of
    /// 1e300) leaves the QP unprepared.
    fn linearise_and_condense(&mut self) {
        for k in 0..self.problem.horizon {
            self.linear.linearise(&mut self.model, k, &self.states, &self.inputs);
        }
        self.linear.linearise_path(&mut self.model, &self.states, &self.inputs);
        let (condensed, qp, scratch) = match &mut self.form {
            QpForm::Stagewise(stagewise) => {
                stagewise.prepare(&self.problem, &self.states, &self.inputs, &self.linear);
                let finite = self
                    .linear
                    .A
                    .iter()
                    .chain(&self.linear.B)
                    .chain(&self.linear.gaps)
                    .all(|v| v.is_finite());
                if finite {
                    self.phase = Phase::Prepared;
                }
                return;
            }
            QpForm::Condensed { condensed, qp, scratch } => (condensed, qp, scratch),
        };
        condensed.prepare(&self.problem, &self.states, &self.inputs, &self.linear);
        // E is positive definite by construction (R > 0, ρ₂ > 0) when it is finite, but
        // condensing through the unstable upright conditions it badly (κ ≈ 5e12 at the
        // cart's defaults); where rounding makes it indefinite, its diagonal is raised by
        // 1e-12, then 1e-10 … of its largest entry until it factorises.
        if !condensed.E.iter().all(|value| value.is_finite()) {
            return;
        }
        let E = &condensed.E;
        let largest = (0..E.nrows()).map(|k| E[(k, k)]).fold(0.0, f64::max);
        for regularisation in [0.0, 1e-12, 1e-10, 1e-8, 1e-6] {
            if regularisation > 0.0 {
                let raise = regularisation * largest;
                for k in 0..self.problem.inputs() {
                    condensed.E[(k, k)] += raise;
                }
            }
            if qp.refill(&condensed.E, &condensed.M, scratch).is_ok() {
                self.phase = Phase::Prepared;
                return;
            }
        }
    }

    /// One sample of the real-time iteration for the measured `state` and the
    /// `reference` (the cart's: a set point on x, or a preview of x at the nodes 1 … N;
    /// a model's: the target state, or a preview of it), the feedback phase, then any
    /// further SQP iterations the config asks for. An invalid input is refused and
    /// leaves the controller untouched; a non-finite result is refused, the solution kept
    /// for the next sample while it is finite.
    pub fn step(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
    ) -> Result<NonlinearStep<'_>, StepError> {
        self.iterate(state, reference, u_applied, self.problem.iterations, 0.0)
    }

    /// Iterates the SQP from the current iterate for `state` until the input step and
    /// the shooting gaps are at most `tolerance` (∞-norms) or `max_iterations` have run:
    /// a KKT point of the nonlinear program, for reference checks.
    pub fn converge(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        max_iterations: usize,
        tolerance: f64,
    ) -> Result<NonlinearStep<'_>, StepError> {
        self.iterate(state, reference, None, max_iterations, tolerance)
    }

    /// Replaces the iterate for the coming sample (N + 1 nodes of n states and N nodes
    /// of m inputs, each flat by node), e.g. with an initial guess for
    /// [`NonlinearController::converge`]. Returns false, changing nothing, on other
    /// lengths.
    pub fn set_iterate(&mut self, states: &[f64], inputs: &[f64]) -> bool {
        if states.len() != self.states.len() || inputs.len() != self.inputs.len() {
            return false;
        }
        self.states.copy_from_slice(states);
        self.inputs.copy_from_slice(inputs);
        self.phase = Phase::Unprepared;
        self.shift_due = 0;
        true
    }

    /// The last condensed QP solved, (E, M, g, b) of ½·zᵀ·E·z + gᵀ·z subject to M·z ≤ b
    /// (the rows of `problem.rs`, in the units of `nonlinear.scaling`), until the next
    /// preparation: e.g. to solve it elsewhere. None for the stage-wise (`riccati`) QP.
    pub fn last_qp(&self) -> Option<CondensedQp<'_>> {
        match &self.form {
            QpForm::Condensed { condensed, .. } => Some((&condensed.E, &condensed.M, &self.work.g, &self.work.b)),
            QpForm::Stagewise(_) => None,
        }
    }

    /// The rows of the QP solved each sample: the condensed QP's, or the stage-wise one's.
    pub fn qp_rows(&self) -> usize {
        match self.problem.solver {
            SolverKind::Riccati => self.problem.stage_rows(),
            SolverKind::ActiveSet | SolverKind::Hildreth => self.problem.rows(),
        }
    }

    /// The iterate: the nodes s_0 … s_N and the inputs u_0 … u_{N−1}, each flat by node.
    pub fn iterate_nodes(&self) -> (&[f64], &[f64]) {
        (&self.states, &self.inputs)
    }

    fn iterate(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
        max_iterations: usize,
        tolerance: f64,
    ) -> Result<NonlinearStep<'_>, StepError> {
        self.check_inputs(state, reference, u_applied)?;
        let (N, n, m) = (self.problem.horizon, self.problem.n, self.problem.m);
        let target = self.problem.target;
        let target_at = |k: usize, i: usize| target_state(target, reference, k, i);
        if self.phase == Phase::Empty {
            for node in self.states.chunks_exact_mut(n) {
                node.copy_from_slice(state);
            }
            for node in self.inputs.chunks_exact_mut(m) {
                node.copy_from_slice(&self.problem.u_ref);
            }
            self.phase = Phase::Unprepared;
            self.shift_due = 0;
        }
        let previous_input = u_applied.unwrap_or(&self.previous_u);
        self.work.delta_u.copy_from_slice(previous_input);
        let (mut qp_iterations, mut sqp_iterations) = (0, 0);
        let (mut status, mut violation, mut kkt, mut gap);
        loop {
            self.prepare();
            if self.phase != Phase::Prepared {
                self.refused();
                return Err(StepError::NonFiniteResult);
            }
            let work = &mut self.work;
            for ((gap, measured), node) in work.initial_gap.iter_mut().zip(state).zip(&self.states[..n]) {
                *gap = measured - node;
            }
            let solution = match &mut self.form {
                QpForm::Condensed { condensed, qp, .. } => {
                    condensed.feedback_terms(
                        &self.problem,
                        &work.initial_gap,
                        &work.delta_u,
                        target_at,
                        &mut work.g,
                        &mut work.b,
                    );
                    let solution = qp.solve(&work.g, &work.b, &mut work.z);
                    if !(solution.violation.is_finite() && work.z.iter().all(|value| value.is_finite())) {
                        qp.discard_last_solve();
                        self.refused();
                        return Err(StepError::NonFiniteResult);
                    }
                    condensed.unscale(&mut work.z);
                    QpOutcome {
                        status: solution.status,
                        iterations: solution.iterations,
                        violation: solution.violation,
                    }
                }
                QpForm::Stagewise(stagewise) => {
                    let outcome = stagewise.solve(
                        &self.problem,
                        &self.states,
                        &work.initial_gap,
                        &work.delta_u,
                        target_at,
                        &mut work.z,
                        &mut work.steps,
                    );
                    if !(outcome.violation.is_finite()
                        && work.z.iter().chain(&work.steps).all(|value| value.is_finite()))
                    {
                        self.refused();
                        return Err(StepError::NonFiniteResult);
                    }
                    QpOutcome {
                        status: outcome.status,
                        iterations: outcome.iterations,
                        violation: outcome.violation,
                    }
                }
            };
            qp_iterations += solution.iterations;
            sqp_iterations += 1;
            (status, violation) = (solution.status, solution.violation);
            gap = largest_magnitude(&self.linear.gaps);
            let step = largest_magnitude(&work.z[..N * m]);
            // The full step along the linearised dynamics, and the stationarity residual
            // ∇²J·Δw in the full space of nodes and inputs.
            work.delta.copy_from_slice(&work.initial_gap);
            self.states[..n].copy_from_slice(state);
            kkt = self.input_curvature_residual(&self.work.z[..N * m]);
            let work = &mut self.work;
            for k in 0..N {
                let (A, B, c) = (self.linear.A(k), self.linear.B(k), self.linear.gap(k));
                let input_step = &work.z[k * m..(k + 1) * m];
                for (((next, A_row), B_row), c) in work
                    .delta_next
                    .iter_mut()
                    .zip(A.chunks_exact(n))
                    .zip(B.chunks_exact(m))
                    .zip(c)
                {
                    *next = A_row.iter().zip(&work.delta).map(|(a, d)| a * d).sum::<f64>()
                        + B_row.iter().zip(input_step).map(|(b, u)| b * u).sum::<f64>()
                        + c;
                }
                if work.steps.is_empty() {
                    std::mem::swap(&mut work.delta, &mut work.delta_next);
                } else {
                    // The stage-wise QP's own nodes: its forward pass is the closed loop of
                    // the Riccati gains, not the open-loop products of the A_k.
                    work.delta.copy_from_slice(&work.steps[(k + 1) * n..(k + 2) * n]);
                }
                for (value, change) in self.inputs[k * m..(k + 1) * m].iter_mut().zip(input_step) {
                    *value += change;
                }
                for (value, change) in self.states[(k + 1) * n..(k + 2) * n].iter_mut().zip(&work.delta) {
                    *value += change;
                }
                let weights = self.problem.node_weights(k + 1);
                let node = (0..n).fold(0.0_f64, |largest, i| {
                    largest.max((2.0 * weights[i] * work.delta[i]).abs())
                });
                kkt = kkt.max(node);
            }
            self.phase = Phase::Unprepared;
            if sqp_iterations >= max_iterations || (step <= tolerance && gap <= tolerance) {
                break;
            }
        }
        self.shift_due = 1;
        // The plan on the hard bounds: what the QP returned, to its tolerance.
        let work = &mut self.work;
        work.u_plan.copy_from_slice(&self.inputs);
        if let Some(bounds) = &self.problem.u_bounds {
            for (index, u) in work.u_plan.iter_mut().enumerate() {
                let bound = bounds[index % m];
                *u = u.clamp(bound.min, bound.max);
            }
        }
        let cost = self.cost(&target_at) + self.soft_price(&self.work.z[N * m..]);
        if !(cost.is_finite() && self.work.u_plan.iter().all(|value| value.is_finite())) {
            // The step itself overflowed (a state of 1e300): the iterate it left is no
            // guess for anything.
            self.reset();
            return Err(StepError::NonFiniteResult);
        }
        let work = &mut self.work;
        for ((delta, u), previous) in work.delta_u.iter_mut().zip(&work.u_plan[..m]).zip(&mut self.previous_u) {
            // delta holds u(k−1) here.
            *delta = u - *delta;
            *previous = *u;
        }
        let slacks = &self.work.z[N * m..];
        Ok(NonlinearStep {
            u: &self.work.u_plan[..m],
            delta_u: &self.work.delta_u,
            u_plan: &self.work.u_plan,
            cost,
            status,
            sqp_iterations,
            qp_iterations,
            active: match &self.form {
                QpForm::Condensed { qp, .. } => qp.solution().active_set(),
                QpForm::Stagewise(stagewise) => stagewise.active(),
            },
            violation,
            slack: (self.problem.n_soft > 0).then(|| slacks.iter().fold(0.0_f64, |largest, &slack| largest.max(slack))),
            kkt,
            gap,
        })
    }

    /// ‖∇²J_U·ΔU‖∞ of the input terms alone: 2·Ts·((I ⊗ R)·ΔU + (I ⊗ R_Δ)·DᵀD·ΔU).
    fn input_curvature_residual(&self, steps: &[f64]) -> f64 {
        let problem = &self.problem;
        let m = problem.m;
        (0..steps.len()).fold(0.0_f64, |largest, index| {
            let c = index % m;
            let value = 2.0
                * problem.ts
                * (problem.r[c] * steps[index] + problem.r_rate[c] * problem.rate_product(steps, index));
            largest.max(value.abs())
        })
    }

    /// After a step refused before it changed the iterate (a QP that could not be set
    /// up or solved finitely): the solution is kept while it is finite, to be shifted to
    /// the next sample as the edge runs on its plan, since a cold start in mid-swing is
    /// the worse guess; otherwise it is forgotten.
    fn refused(&mut self) {
        let finite = self.states.iter().chain(&self.inputs).all(|value| value.is_finite());
        if finite {
            self.phase = Phase::Unprepared;
            self.shift_due = 1;
        } else {
            self.reset();
        }
    }

    /// J at the iterate's nodes and inputs (u_{−1} = `work.delta_u`), without the soft
    /// bounds' price.
    fn cost(&self, target_at: &impl Fn(usize, usize) -> f64) -> f64 {
        let problem = &self.problem;
        let (n, m) = (problem.n, problem.m);
        let mut cost = 0.0;
        for (k, node) in self.states.chunks_exact(n).enumerate() {
            let weights = problem.node_weights(k);
            for i in 0..n {
                let error = node[i] - target_at(k.max(1), i);
                cost += weights[i] * error * error;
            }
        }
        for (k, node) in self.inputs.chunks_exact(m).enumerate() {
            for c in 0..m {
                let error = node[c] - problem.u_ref[c];
                let before = if k > 0 {
                    self.inputs[(k - 1) * m + c]
                } else {
                    self.work.delta_u[c]
                };
                let change = node[c] - before;
                cost += problem.ts * (problem.r[c] * error * error + problem.r_rate[c] * change * change);
            }
        }
        cost
    }

    fn soft_price(&self, slacks: &[f64]) -> f64 {
        self.problem
            .soft_bounds()
            .map(|(slot, penalty)| penalty.linear * slacks[slot] + penalty.quadratic * slacks[slot] * slacks[slot])
            .sum()
    }

    /// Checks a step's inputs: n finite states, a reference of the target's shape
    /// (finite), and m finite `u_applied`.
    fn check_inputs(
        &self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
    ) -> Result<(), StepError> {
        let (N, n, m) = (self.problem.horizon, self.problem.n, self.problem.m);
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
        let finite = |values: &[f64]| values.iter().all(|value| value.is_finite());
        let valid = match (self.problem.target, reference) {
            (Target::Position, Reference::SetPoint(value)) => value.is_finite(),
            (Target::Position, Reference::Preview(values)) => values.len() == N && finite(values),
            (Target::Position, Reference::SetPoints(_) | Reference::PreviewRows(_)) => false,
            (Target::State, Reference::SetPoint(value)) => n == 1 && value.is_finite(),
            (Target::State, Reference::Preview(values)) => n == 1 && values.len() == N && finite(values),
            (Target::State, Reference::SetPoints(values)) => values.len() == n && finite(values),
            (Target::State, Reference::PreviewRows(rows)) => {
                rows.len() == N && rows.iter().all(|row| row.len() == n && finite(row))
            }
        };
        if !valid {
            let expected = match self.problem.target {
                Target::Position => {
                    format!("one finite number (x's set point) or {N} finite numbers (x at the nodes 1 … {N})")
                }
                Target::State => format!(
                    "the target state ({n} finite numbers) or {N} rows of {n} (the targets at the nodes 1 … {N})"
                ),
            };
            let got = match reference {
                Reference::SetPoint(_) => "a non-finite number or a number for several states".to_string(),
                Reference::Preview(values) | Reference::SetPoints(values) => {
                    format!("{} values, or a non-finite one", values.len())
                }
                Reference::PreviewRows(rows) => {
                    format!("{} rows, or a non-finite value or a row of another length", rows.len())
                }
            };
            return Err(StepError::BadReference { expected, got });
        }
        if let Some(values) = u_applied {
            check_applied_input(values, m)?;
        }
        Ok(())
    }

    /// Forgets the solution: the next step starts from every node at its measured
    /// state and the inputs at u_ref.
    pub fn reset(&mut self) {
        self.phase = Phase::Empty;
        self.shift_due = 0;
        self.previous_u.fill(0.0);
    }

    /// u(k−1), the last input computed.
    pub fn previous_u(&self) -> &[f64] {
        &self.previous_u
    }

    /// Takes over another nonlinear controller's solution, u(k−1) and warm start for a
    /// retune between two steps: its next step iterates from the same trajectory with
    /// the new weights and bounds. Returns false, changing nothing, unless both have
    /// the same plant dimensions, period, horizon and substeps.
    pub fn carry_over(&mut self, from: &NonlinearController) -> bool {
        let (ours, theirs) = (self.config.nonlinear.as_ref(), from.config.nonlinear.as_ref());
        let same_model = self.config.ts == from.config.ts
            && (self.problem.n, self.problem.m) == (from.problem.n, from.problem.m)
            && ours.map(|c| (c.horizon, c.substeps)) == theirs.map(|c| (c.horizon, c.substeps));
        if !same_model {
            return false;
        }
        self.states.copy_from_slice(&from.states);
        self.inputs.copy_from_slice(&from.inputs);
        self.phase = if from.phase == Phase::Empty {
            Phase::Empty
        } else {
            Phase::Unprepared
        };
        self.shift_due = from.shift_due;
        self.previous_u.copy_from_slice(&from.previous_u);
        if let (QpForm::Condensed { qp, .. }, QpForm::Condensed { qp: theirs, .. }) = (&mut self.form, &from.form)
            && self.problem.rows() == from.problem.rows()
        {
            qp.warm_start_from(theirs);
        }
        true
    }

    /// What a session with this controller reports: its config and, as the gain law an
    /// edge falls back on, the unconstrained gains of Wang's MPC on the linearisation of
    /// the plant (the cart's upright, eq. 7; a model's `linearise_at`, none without it)
    /// at the session's period with the paper's horizons and weight (np 20, nc 3,
    /// rw 0.001), with that loop's spectral radius.
    pub fn info(&self, id: &str) -> SessionInfo {
        SessionInfo {
            id: id.to_string(),
            config: self.config.clone(),
            gains: self.gain_law.0.clone(),
            spectral_radius: self.gain_law.1,
            warnings: self.warnings.clone(),
        }
    }

    /// An upper bound on the multiply-adds of one sample: the RK4 map with its
    /// sensitivities at every node, condensing, the dual matrices, and the QP's
    /// iterations, times the SQP iterations.
    pub fn worst_case_work(&self) -> usize {
        let problem = &self.problem;
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        let (unknowns, rows) = (problem.unknowns(), problem.rows());
        let substeps = self.config.nonlinear.as_ref().map_or(1, |c| c.substeps);
        let sensitivities = N * substeps * 4 * (n * (n + m) * n + 100);
        let path = (N + 1) * problem.path.len() * (n + m) * 10 + 2 * N * problem.path.len() * n * (n + N * m);
        let qp = match self.problem.solver {
            SolverKind::Riccati => {
                // Per interior-point iteration: the factorisation, three vector passes
                // and the residuals, over N + 1 stages of nx states and nu inputs.
                let (nx, nu) = stagewise::dimensions(&self.problem);
                let stage = 3 * nx * nx * nx + 4 * nx * nx * nu + nu * nu * (nu + nx) + 12 * nx * (nx + nu);
                let rows = problem.stage_rows() * (n + m + 2) * (n + m + 2);
                problem.max_qp_iterations * ((N + 1) * stage + 4 * rows)
            }
            SolverKind::ActiveSet | SolverKind::Hildreth => {
                let inputs = N * m;
                let condensing = 4 * inputs * inputs * N / 3 + n * n * N * inputs;
                let dual = unknowns * unknowns * unknowns + 2 * rows * unknowns * rows;
                condensing + dual + problem.max_qp_iterations * (rows * unknowns + unknowns * unknowns)
            }
        };
        problem.iterations * (sensitivities + path + qp)
    }

    /// An estimate of the heap bytes this controller holds, from its dimensions: the
    /// iterate and its linearisation, the condensed QP, the dual matrices (rows × rows
    /// dominates) and the solver's buffers.
    pub fn footprint_bytes(&self) -> usize {
        let problem = &self.problem;
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        let (u, rows) = (problem.unknowns(), problem.rows());
        let nodes = N + 1;
        let path = problem.path.len() * (1 + n + m) * nodes;
        let iterate = n * nodes + N * m + (n * n + n * m + 2 * n) * N + path;
        let map = 6 * n * (n + m) + 8 * n;
        let workspace = 3 * u + rows + N * m + 4 * n + m;
        let qp = match problem.solver {
            SolverKind::Riccati => {
                // The stages' matrices, the factorisation (P, K, S̄, R̄'s factor), the
                // iterate, step and residual vectors, and the rows' entries and sides.
                let (nx, nu) = stagewise::dimensions(&self.problem);
                let stage_rows = problem.stage_rows();
                let matrices = nodes * (2 * nx * nx + 3 * nx * nu + 2 * nu * nu);
                let factorisation = nodes * (nx * nx + 2 * nx * nu + nu * nu);
                let vectors = nodes * 16 * (nx + nu);
                let row_words = stage_rows * (20 + 2 * (n + m + 2));
                matrices + factorisation + vectors + row_words + rows + nodes * n
            }
            SolverKind::ActiveSet | SolverKind::Hildreth => {
                let condensed = N * m * n * nodes
                    + n * n * nodes
                    + 3 * n * nodes
                    + n * n * nodes
                    + u * u
                    + rows * u
                    + u
                    + N * m * n
                    + rows
                    + n * rows
                    + 2 * n * n
                    + N * m;
                let dual = u * u + rows * u + rows * rows + u * rows;
                let solver = 3 * rows + rows.div_ceil(8) + (u + 1) * (u + 1) + 5 * (u + 1) + u;
                let scratch = u * u + 3 * rows + 4 * rows * u + rows * rows;
                condensed + dual + solver + scratch
            }
        };
        let words = iterate + map + qp + workspace;
        words * std::mem::size_of::<f64>() + NONLINEAR_OVERHEAD_BYTES
    }

    /// The configuration, with all defaults filled in.
    pub fn config(&self) -> &SessionConfig {
        &self.config
    }

    /// The horizon N.
    pub fn horizon(&self) -> usize {
        self.problem.horizon
    }

    /// The numbers of states n and inputs m of the plant.
    pub fn dimensions(&self) -> (usize, usize) {
        (self.problem.n, self.problem.m)
    }

    /// The width of a Measurement's reference: 1 for the cart (x), n for a model.
    pub fn reference_width(&self) -> usize {
        match self.problem.target {
            Target::Position => 1,
            Target::State => self.problem.n,
        }
    }

    /// The point an estimator is designed at: the cart's upright at rest with no force,
    /// a model's `linearise_at`, or without it the origin with the inputs at u_ref.
    pub fn reference_point(&self) -> (Vec<f64>, Vec<f64>) {
        match &self.config.plant {
            Plant::Model(plant) => match &plant.linearise_at {
                Some(point) => (point.states.clone(), point.inputs.clone()),
                None => (vec![0.0; self.problem.n], self.problem.u_ref.clone()),
            },
            _ => (vec![0.0; self.problem.n], vec![0.0; self.problem.m]),
        }
    }

    /// The prediction model: the RK4 map and its sensitivities.
    pub fn model(&self) -> &Rk4Map {
        &self.model
    }
}

/// The target of state i at node k ≥ 1 that a checked `reference` gives.
fn target_state(target: Target, reference: Reference<'_>, k: usize, i: usize) -> f64 {
    // A preview of one value per node is x's for the cart, the lone state's for a model.
    match (target, reference) {
        (Target::Position, _) if i > 0 => 0.0,
        (_, Reference::SetPoint(r)) => r,
        (_, Reference::Preview(values)) => values[k.max(1) - 1],
        (_, Reference::SetPoints(values)) => values[i],
        (_, Reference::PreviewRows(rows)) => rows[k.max(1) - 1][i],
    }
}

/// max_i |values_i|.
fn largest_magnitude(values: &[f64]) -> f64 {
    values.iter().fold(0.0_f64, |largest, value| largest.max(value.abs()))
}
