//! Nonlinear MPC of the cart-pendulum on its own nonlinear equations (5)–(6): direct
//! multiple shooting, solved by the real-time iteration (Diehl, Bock, Schlöder 2005).
//!
//! At sample k, with s_0 the measured state and s_ref = [r, 0, 0, 0],
//!
//! ```text
//! minimise  Ts·Σ_{k<N} [(s_k − s_ref)ᵀQ(s_k − s_ref) + R·F_k²] + (s_N − s_ref)ᵀQ_N(s_N − s_ref)
//!           + Σ_soft (ρ₁·ε + ρ₂·ε²)
//! subject to s_{k+1} = φ(s_k, F_k) (the RK4 map, [`model`]), u_min ≤ F_k ≤ u_max (k < N),
//!           v_min − ε ≤ s_k[i] ≤ v_max + ε at the nodes k = 1 … N, ε ≥ 0
//! ```
//!
//! over the nodes s_1 … s_N and the forces F_0 … F_{N−1}. θ enters unwrapped. Each SQP
//! iteration linearises the dynamics at the current iterate, condenses the QP into the
//! forces (`condensing.rs`) and solves it with the dual active-set method; the cost is
//! quadratic, so the Gauss–Newton Hessian is its exact Hessian. The full step is taken.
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

mod condensing;
pub mod model;
mod problem;

use nalgebra::DMatrix;
use zmpc_proto::{Command, SessionConfig, SessionInfo, SolveStatus};

use crate::active_set::ActiveSet;
use crate::analysis::Gains;
use crate::controller::{Controller, Reference, check_applied_input};
use crate::dual::{DualQp, RefillScratch};
use crate::error::{ConfigError, StepError};
use condensing::Condensed;
use model::{CartModel, Linearisation, NX};
use problem::Problem;

/// The largest condition number of the condensed Hessian at the upright without a
/// warning: the defaults' is 5e12; beyond 1e13 the dual solver's multipliers keep
/// fewer than three digits.
const MAX_CONDITION: f64 = 1e13;

/// What a nonlinear controller holds besides its arrays: the config, the gain law.
const NONLINEAR_OVERHEAD_BYTES: usize = 1024;

/// The gains of Wang's unconstrained MPC on the upright linearisation of `config`'s
/// plant at its period, with the paper's np, nc and rw, and its spectral radius.
fn upright_gain_law(config: &SessionConfig) -> Result<(Gains, Option<f64>), ConfigError> {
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
    /// The force F_0 to apply over the next period.
    pub u: f64,
    /// F_0 − u(k−1).
    pub delta_u: f64,
    /// The planned forces F_0 … F_{N−1}, on the hard bounds.
    pub u_plan: &'a [f64],
    /// The cost J at the new iterate (the nodes and forces after the step).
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
    /// Lagrangian's gradient in the nodes s_1 … s_N and the forces at the linearisation
    /// point with the QP's multipliers, which the QP's own stationarity makes
    /// −∇²J·Δw: max(‖2·W_k·Δs_k‖∞, ‖2·Ts·R·ΔF_k‖∞) (0 at a KKT point).
    pub kkt: f64,
    /// The largest shooting gap ‖φ(s_k, F_k) − s_{k+1}‖∞ of the linearisation point.
    pub gap: f64,
}

impl NonlinearStep<'_> {
    /// The Command that answers Measurement `seq`; `solve_ns` is the measured time.
    pub fn command(&self, seq: u64, solve_ns: u64) -> Command {
        Command {
            seq,
            u: vec![self.u],
            du: vec![self.delta_u],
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

/// Buffers of the feedback phase.
#[derive(Debug, Clone)]
struct Workspace {
    g: Vec<f64>,
    b: Vec<f64>,
    /// The QP's solution: ΔF, then the slacks.
    z: Vec<f64>,
    /// The forces on the hard bounds.
    u_plan: Vec<f64>,
}

/// Where the iterate stands in the real-time iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// No solution yet (after creation or a reset): the next Measurement sets every
    /// node to it, with zero forces.
    Empty,
    /// The iterate, once shifted by `shift_due` samples, belongs to the coming sample;
    /// it is not linearised.
    Unprepared,
    /// The QP of the iterate is ready: only the measured state is missing.
    Prepared,
}

/// A nonlinear MPC controller of the cart-pendulum.
#[derive(Debug, Clone)]
pub struct NonlinearController {
    config: SessionConfig,
    problem: Problem,
    model: CartModel,
    /// The iterate: nodes s_0 … s_N and forces F_0 … F_{N−1}.
    states: Vec<[f64; NX]>,
    forces: Vec<f64>,
    /// φ, A and B at every node of the iterate, and the gaps c_k.
    linear: Vec<Linearisation>,
    gaps: Vec<[f64; NX]>,
    condensed: Condensed,
    qp: ActiveSet,
    scratch: RefillScratch,
    work: Workspace,
    phase: Phase,
    /// Samples the iterate lags the coming one by: 1 after a step, more after a gap.
    shift_due: usize,
    /// u(k−1).
    previous_u: [f64; 1],
    /// The gain law reported in SessionInfo and its closed loop's spectral radius.
    upright: (Gains, Option<f64>),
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
        let N = problem.horizon;
        let (unknowns, rows) = (problem.unknowns(), problem.rows());
        let condensed = Condensed::new(&problem);
        // The QP's buffers, over a placeholder E until the first preparation.
        let dual = DualQp::new(&DMatrix::identity(unknowns, unknowns), &condensed.M)
            .map_err(|error| ConfigError::field("constraints", error.to_string()))?;
        let scratch = dual.refill_scratch();
        let qp = ActiveSet::from_dual(dual, problem.max_qp_iterations);
        let linear = Linearisation {
            next: [0.0; NX],
            A: [[0.0; NX]; NX],
            B: [0.0; NX],
        };
        let mut controller = Self {
            config: config.clone(),
            model,
            states: vec![[0.0; NX]; N + 1],
            forces: vec![0.0; N],
            linear: vec![linear; N],
            gaps: vec![[0.0; NX]; N],
            condensed,
            qp,
            scratch,
            work: Workspace {
                g: vec![0.0; unknowns],
                b: vec![0.0; rows],
                z: vec![0.0; unknowns],
                u_plan: vec![0.0; N],
            },
            phase: Phase::Empty,
            shift_due: 0,
            previous_u: [0.0],
            upright: upright_gain_law(config)?,
            warnings: Vec::new(),
            problem,
        };
        controller.warn_of_conditioning();
        Ok(controller)
    }

    /// Warns when the condensed QP at the upright equilibrium is conditioned worse than
    /// [`MAX_CONDITION`]: every linearisation near the upright then loses most of its
    /// digits in the dual solver, and steps may be refused.
    fn warn_of_conditioning(&mut self) {
        self.states.fill([0.0; NX]);
        self.forces.fill(0.0);
        self.phase = Phase::Unprepared;
        self.linearise_and_condense();
        let N = self.problem.horizon;
        let eigenvalues = self
            .condensed
            .E
            .view((0, 0), (N, N))
            .into_owned()
            .symmetric_eigenvalues();
        let (smallest, largest) = (eigenvalues.min(), eigenvalues.max());
        let condition = if smallest > 0.0 {
            largest / smallest
        } else {
            f64::INFINITY
        };
        if condition > MAX_CONDITION {
            self.warnings.push(format!(
                "the condensed QP at the upright has condition number {condition:.1e} (above {MAX_CONDITION:.0e}): over a horizon of {N} samples the unstable upright amplifies the early forces so much that steps lose precision and may be refused; shorten the horizon or raise nonlinear.weights.input"
            ));
        }
        self.reset();
    }

    /// The preparation phase for the next sample: the last solution shifted by one
    /// sample (F_{N−1} kept, s_N = φ(s_N, F_{N−1})), linearised and condensed. A host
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
        let N = self.problem.horizon;
        for _ in 0..samples.min(N) {
            self.states.copy_within(1.., 0);
            self.forces.copy_within(1.., 0);
            self.states[N] = self.model.next(&self.states[N - 1], self.forces[N - 1]);
        }
        self.phase = Phase::Unprepared;
    }

    /// Linearises and condenses the iterate. A non-finite linearisation (a state of
    /// 1e300) leaves the QP unprepared.
    fn linearise_and_condense(&mut self) {
        for k in 0..self.problem.horizon {
            let linear = self.model.linearise(&self.states[k], self.forces[k]);
            self.gaps[k] = std::array::from_fn(|i| linear.next[i] - self.states[k + 1][i]);
            self.linear[k] = linear;
        }
        self.condensed
            .prepare(&self.problem, &self.states, &self.forces, &self.linear, &self.gaps);
        // E is positive definite by construction (R > 0, ρ₂ > 0) when it is finite, but
        // condensing through the unstable upright conditions it badly (κ ≈ 5e12 at the
        // defaults); where rounding makes it indefinite, its diagonal is raised by
        // 1e-12, then 1e-10 … of its largest entry until it factorises.
        if !self.condensed.E.iter().all(|value| value.is_finite()) {
            return;
        }
        let E = &self.condensed.E;
        let largest = (0..E.nrows()).map(|k| E[(k, k)]).fold(0.0, f64::max);
        for regularisation in [0.0, 1e-12, 1e-10, 1e-8, 1e-6] {
            if regularisation > 0.0 {
                let raise = regularisation * largest;
                for k in 0..self.problem.horizon {
                    self.condensed.E[(k, k)] += raise;
                }
            }
            if self
                .qp
                .refill(&self.condensed.E, &self.condensed.M, &mut self.scratch)
                .is_ok()
            {
                self.phase = Phase::Prepared;
                return;
            }
        }
    }

    /// One sample of the real-time iteration for the measured `state` and the
    /// `reference` (a set point on x, or a preview of x at the nodes 1 … N): the
    /// feedback phase, then any further SQP iterations the config asks for. An invalid
    /// input is refused and leaves the controller untouched; a non-finite result is
    /// refused, the solution kept for the next sample while it is finite.
    pub fn step(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
    ) -> Result<NonlinearStep<'_>, StepError> {
        self.iterate(state, reference, u_applied, self.problem.iterations, 0.0)
    }

    /// Iterates the SQP from the current iterate for `state` until the force step and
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

    /// Replaces the iterate for the coming sample (N + 1 nodes, N forces), e.g. with an
    /// initial guess for [`NonlinearController::converge`]. Returns false, changing
    /// nothing, on other lengths.
    pub fn set_iterate(&mut self, states: &[[f64; NX]], forces: &[f64]) -> bool {
        if states.len() != self.states.len() || forces.len() != self.forces.len() {
            return false;
        }
        self.states.copy_from_slice(states);
        self.forces.copy_from_slice(forces);
        self.phase = Phase::Unprepared;
        self.shift_due = 0;
        true
    }

    /// The last QP solved, (E, M, g, b) of ½·zᵀ·E·z + gᵀ·z subject to M·z ≤ b
    /// (the rows of `problem.rs`), until the next preparation: e.g. to solve it elsewhere.
    pub fn last_qp(&self) -> (&DMatrix<f64>, &DMatrix<f64>, &[f64], &[f64]) {
        (&self.condensed.E, &self.condensed.M, &self.work.g, &self.work.b)
    }

    /// The iterate: the nodes s_0 … s_N and the forces F_0 … F_{N−1}.
    pub fn iterate_nodes(&self) -> (&[[f64; NX]], &[f64]) {
        (&self.states, &self.forces)
    }

    fn iterate(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
        max_iterations: usize,
        tolerance: f64,
    ) -> Result<NonlinearStep<'_>, StepError> {
        let measured = self.check_inputs(state, reference, u_applied)?;
        let N = self.problem.horizon;
        let reference_at = |k: usize| match reference {
            Reference::SetPoint(r) => r,
            Reference::Preview(values) => values[k.max(1) - 1],
            Reference::SetPoints(_) | Reference::PreviewRows(_) => unreachable!("refused by check_inputs"),
        };
        if self.phase == Phase::Empty {
            self.states.fill(measured);
            self.forces.fill(0.0);
            self.phase = Phase::Unprepared;
            self.shift_due = 0;
        }
        let (mut qp_iterations, mut sqp_iterations) = (0, 0);
        let (mut status, mut violation, mut kkt, mut gap);
        loop {
            self.prepare();
            if self.phase != Phase::Prepared {
                self.refused();
                return Err(StepError::NonFiniteResult);
            }
            let initial_gap: [f64; NX] = std::array::from_fn(|i| measured[i] - self.states[0][i]);
            let work = &mut self.work;
            self.condensed
                .feedback_terms(&self.problem, &initial_gap, reference_at, &mut work.g, &mut work.b);
            let solution = self.qp.solve(&work.g, &work.b, &mut work.z);
            if !(solution.violation.is_finite() && work.z.iter().all(|value| value.is_finite())) {
                self.qp.discard_last_solve();
                self.refused();
                return Err(StepError::NonFiniteResult);
            }
            qp_iterations += solution.iterations;
            sqp_iterations += 1;
            (status, violation) = (solution.status, solution.violation);
            gap = largest_magnitude(self.gaps.as_flattened());
            let step = largest_magnitude(&work.z[..N]);
            // The full step along the linearised dynamics, and the stationarity residual
            // ∇²J·Δw in the full space of nodes and forces.
            let mut delta = initial_gap;
            self.states[0] = measured;
            let input_curvature = 2.0 * self.problem.ts * self.problem.r;
            kkt = 0.0_f64;
            for k in 0..N {
                let Linearisation { A, B, .. } = &self.linear[k];
                let force_step = work.z[k];
                delta = std::array::from_fn(|i| {
                    (0..NX).map(|l| A[i][l] * delta[l]).sum::<f64>() + B[i] * force_step + self.gaps[k][i]
                });
                self.forces[k] += force_step;
                for (value, change) in self.states[k + 1].iter_mut().zip(&delta) {
                    *value += change;
                }
                let weights = self.problem.node_weights(k + 1);
                let node = (0..NX).fold(0.0_f64, |largest, i| largest.max((2.0 * weights[i] * delta[i]).abs()));
                kkt = kkt.max(node).max((input_curvature * force_step).abs());
            }
            self.phase = Phase::Unprepared;
            if sqp_iterations >= max_iterations || (step <= tolerance && gap <= tolerance) {
                break;
            }
        }
        self.shift_due = 1;
        // The plan on the hard bounds: what the QP returned, to its tolerance.
        let work = &mut self.work;
        work.u_plan.copy_from_slice(&self.forces);
        if let Some(bounds) = self.problem.u_bounds {
            for force in &mut work.u_plan {
                *force = force.clamp(bounds.min, bounds.max);
            }
        }
        let cost = self.cost(&reference_at) + self.soft_price(&self.work.z[N..]);
        if !(cost.is_finite() && self.work.u_plan.iter().all(|value| value.is_finite())) {
            // The step itself overflowed (a state of 1e300): the iterate it left is no
            // guess for anything.
            self.reset();
            return Err(StepError::NonFiniteResult);
        }
        let u = self.work.u_plan[0];
        let delta_u = u - u_applied.map_or(self.previous_u[0], |applied| applied[0]);
        self.previous_u = [u];
        let slacks = &self.work.z[N..];
        Ok(NonlinearStep {
            u,
            delta_u,
            u_plan: &self.work.u_plan,
            cost,
            status,
            sqp_iterations,
            qp_iterations,
            active: self.qp.solution().active_set(),
            violation,
            slack: (self.problem.n_soft > 0).then(|| slacks.iter().fold(0.0_f64, |largest, &slack| largest.max(slack))),
            kkt,
            gap,
        })
    }

    /// After a step refused before it changed the iterate (a QP that could not be set
    /// up or solved finitely): the solution is kept while it is finite, to be shifted to
    /// the next sample as the edge runs on its plan, since a cold start in mid-swing is
    /// the worse guess; otherwise it is forgotten.
    fn refused(&mut self) {
        let finite = self
            .states
            .as_flattened()
            .iter()
            .chain(&self.forces)
            .all(|value| value.is_finite());
        if finite {
            self.phase = Phase::Unprepared;
            self.shift_due = 1;
        } else {
            self.reset();
        }
    }

    /// J at the iterate's nodes and forces, without the soft bounds' price.
    fn cost(&self, reference_at: &impl Fn(usize) -> f64) -> f64 {
        let problem = &self.problem;
        let mut cost = 0.0;
        for (k, node) in self.states.iter().enumerate() {
            let weights = problem.node_weights(k);
            for i in 0..NX {
                let target = if i == 0 { reference_at(k) } else { 0.0 };
                cost += weights[i] * (node[i] - target) * (node[i] - target);
            }
        }
        let input_weight = problem.ts * problem.r;
        cost + self
            .forces
            .iter()
            .map(|force| input_weight * force * force)
            .sum::<f64>()
    }

    fn soft_price(&self, slacks: &[f64]) -> f64 {
        self.problem
            .bounds
            .iter()
            .filter_map(|bound| bound.soft)
            .map(|(slot, penalty)| penalty.linear * slacks[slot] + penalty.quadratic * slacks[slot] * slacks[slot])
            .sum()
    }

    /// Checks a step's inputs: 4 finite states, a finite set point or a preview of N
    /// finite values, and one finite `u_applied`.
    fn check_inputs(
        &self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
    ) -> Result<[f64; NX], StepError> {
        let measured = <[f64; NX]>::try_from(state).map_err(|_| StepError::BadState {
            expected: NX,
            got: state.len().to_string(),
        })?;
        if let Some(index) = measured.iter().position(|value| !value.is_finite()) {
            return Err(StepError::BadState {
                expected: NX,
                got: format!("a non-finite value at index {index}"),
            });
        }
        let N = self.problem.horizon;
        let bad_reference = |got: String| StepError::BadReference {
            expected: format!("one finite number (x's set point) or {N} finite numbers (x at the nodes 1 … {N})"),
            got,
        };
        match reference {
            Reference::SetPoint(value) if value.is_finite() => {}
            Reference::Preview(values) if values.len() == N && values.iter().all(|value| value.is_finite()) => {}
            Reference::SetPoint(_) | Reference::Preview(_) => {
                return Err(bad_reference("a non-finite value or another length".to_string()));
            }
            Reference::SetPoints(values) => return Err(bad_reference(format!("{} values", values.len()))),
            Reference::PreviewRows(rows) => return Err(bad_reference(format!("{} rows", rows.len()))),
        }
        if let Some(values) = u_applied {
            check_applied_input(values, 1)?;
        }
        Ok(measured)
    }

    /// Forgets the solution: the next step starts from every node at its measured
    /// state and zero forces.
    pub fn reset(&mut self) {
        self.phase = Phase::Empty;
        self.shift_due = 0;
        self.previous_u = [0.0];
    }

    /// u(k−1), the last force computed.
    pub fn previous_u(&self) -> &[f64] {
        &self.previous_u
    }

    /// Takes over another nonlinear controller's solution, u(k−1) and warm start for a
    /// retune between two steps: its next step iterates from the same trajectory with
    /// the new weights and bounds. Returns false, changing nothing, unless both have
    /// the same period, horizon and substeps.
    pub fn carry_over(&mut self, from: &NonlinearController) -> bool {
        let (ours, theirs) = (self.config.nonlinear.as_ref(), from.config.nonlinear.as_ref());
        let same_model = self.config.ts == from.config.ts
            && ours.map(|c| (c.horizon, c.substeps)) == theirs.map(|c| (c.horizon, c.substeps));
        if !same_model {
            return false;
        }
        self.states.copy_from_slice(&from.states);
        self.forces.copy_from_slice(&from.forces);
        self.phase = if from.phase == Phase::Empty {
            Phase::Empty
        } else {
            Phase::Unprepared
        };
        self.shift_due = from.shift_due;
        self.previous_u = from.previous_u;
        if self.problem.rows() == from.problem.rows() {
            self.qp.warm_start_from(&from.qp);
        }
        true
    }

    /// What a session with this controller reports: its config and, as the gain law an
    /// edge falls back on near the upright, the unconstrained gains of Wang's MPC on the
    /// upright linearisation (eq. 7) at the session's period with the paper's horizons
    /// and weight (np 20, nc 3, rw 0.001), with that loop's spectral radius.
    pub fn info(&self, id: &str) -> SessionInfo {
        SessionInfo {
            id: id.to_string(),
            config: self.config.clone(),
            gains: self.upright.0.clone(),
            spectral_radius: self.upright.1,
            warnings: self.warnings.clone(),
        }
    }

    /// An upper bound on the multiply-adds of one sample: the RK4 map with its
    /// sensitivities at every node, condensing, the dual matrices, and the QP's
    /// iterations, times the SQP iterations.
    pub fn worst_case_work(&self) -> usize {
        let problem = &self.problem;
        let (N, unknowns, rows) = (problem.horizon, problem.unknowns(), problem.rows());
        let substeps = self.config.nonlinear.as_ref().map_or(1, |c| c.substeps);
        let sensitivities = N * substeps * 4 * (NX * (NX + 1) * NX + 100);
        let condensing = 4 * N * N * N / 3 + NX * NX * N * N;
        let dual = unknowns * unknowns * unknowns + 2 * rows * unknowns * rows;
        let qp = problem.max_qp_iterations * (rows * unknowns + unknowns * unknowns);
        problem.iterations * (sensitivities + condensing + dual + qp)
    }

    /// An estimate of the heap bytes this controller holds, from its dimensions: the
    /// iterate and its linearisation, the condensed QP, the dual matrices (rows × rows
    /// dominates) and the solver's buffers.
    pub fn footprint_bytes(&self) -> usize {
        let problem = &self.problem;
        let (N, u, rows) = (problem.horizon, problem.unknowns(), problem.rows());
        let nodes = N + 1;
        let iterate = NX * nodes + N + (NX * NX + 2 * NX) * N + NX * N;
        let condensed = N * NX * nodes
            + (NX * NX + 2 * NX) * nodes
            + NX * NX * nodes
            + u * u
            + rows * u
            + u
            + NX * N
            + rows
            + NX * rows;
        let dual = u * u + rows * u + rows * rows + u * rows;
        let solver = 3 * rows + rows.div_ceil(8) + (u + 1) * (u + 1) + 5 * (u + 1) + u;
        let scratch = u * u + 3 * rows + 4 * rows * u + rows * rows;
        let workspace = 3 * u + rows + N + u;
        let words = iterate + condensed + dual + solver + scratch + workspace;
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

    /// The prediction model: the RK4 map and its sensitivities.
    pub fn model(&self) -> &CartModel {
        &self.model
    }
}

/// max_i |values_i|.
fn largest_magnitude(values: &[f64]) -> f64 {
    values.iter().fold(0.0_f64, |largest, value| largest.max(value.abs()))
}
