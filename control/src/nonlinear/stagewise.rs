//! The QP of one SQP iteration in its stage-wise form, for the Riccati solver
//! (`"solver": {"kind": "riccati"}`): the nodes stay unknowns, so nothing multiplies
//! the unstable transition matrices together.
//!
//! The stage state is x_k = (Δs_k, p_k, ε_k): the node's step Δs_k (n); with an input
//! rate weight, p_k = u_{k−1} + Δu_{k−1}, the input in effect before node k (m); and the
//! soft bounds' slacks ε (constant over the stages). Stage k's inputs are Δu_k (m),
//! and at stage 0 also the slacks' values v, which enter as ε_1 = ε_0 + v with ε_0 = 0.
//! With W_k the node weights, the linearised dynamics and the cost of `mod.rs` are
//!
//! ```text
//! Δs_{k+1} = A_k·Δs_k + B_k·Δu_k + c_k,   p_{k+1} = Δu_k + u_k,   ε_{k+1} = ε_k (+ v at k = 0)
//! ½·Δs_kᵀ(2W_k)Δs_k + 2W_k(s_k − s_ref,k)ᵀΔs_k
//!   + Ts·(u_k + Δu_k − u_ref)ᵀR(…) + Ts·(u_k + Δu_k − p_k)ᵀR_Δ(…)    (k < N)
//!   + ρ₁ᵀv + vᵀdiag(ρ₂)v                                              (k = 0)
//! ```
//!
//! from x_0 = (s_measured − s_0, u(k−1), 0). The rows are those of `problem.rs` stage by
//! stage: an input bound is one two-sided row on Δu_k, a hard state bound one on
//! Δs_k[i], a path constraint one on H_x·Δs_k + H_u·Δu_k, and a soft bound or path
//! constraint its lower row with +ε and its upper row with −ε; v ≥ 0 is a row of
//! stage 0. Every row records the row of `problem.rs` each of its sides is, so that a
//! step reports its active rows as a condensed one does.

use super::Linearisations;
use super::problem::Problem;
use crate::riccati::{RiccatiOutcome, RiccatiSolver, StageQp};

/// What a stage-wise row stands for, to fill it from the iterate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RowKind {
    /// Input j's bounds.
    Input(usize),
    /// The slack of this index is ≥ 0.
    Slack(usize),
    /// State bound `index`; a soft one's lower (+ε) or upper (−ε) side alone.
    State { index: usize, side: Side },
    /// Path constraint `index`.
    Path { index: usize, side: Side },
}

/// Which sides of a bound a row holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    Both,
    Lower,
    Upper,
}

/// The stage-wise QP, its solver, and what maps it to the condensed layout.
#[derive(Debug, Clone)]
pub(super) struct Stagewise {
    qp: StageQp,
    solver: RiccatiSolver,
    /// Each row's kind and the `problem.rs` rows of its lower and upper sides.
    rows: Vec<(RowKind, Option<usize>, Option<usize>)>,
    /// Whether the state holds p (an input rate weight is set).
    rate: bool,
    /// The active rows of the last solve, in the order of `problem.rs`.
    active: Vec<usize>,
}

impl Stagewise {
    /// The QP's layout and rows for `problem`.
    pub(super) fn new(problem: &Problem) -> Self {
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        let rate = carries_input(problem);
        let p_width = if rate { m } else { 0 };
        let nx = dimensions(problem).0;
        let mut nu = vec![m; N];
        nu[0] += problem.n_soft;
        let mut qp = StageQp::new(nx, &nu);
        let slack_index = |k: usize, slot: usize| if k == 0 { nx + m + slot } else { n + p_width + slot };
        let mut rows = Vec::new();
        let mut indices = Vec::with_capacity(nx + m + 1);
        for k in 0..=N {
            if k < N && problem.u_bounds.is_some() {
                for j in 0..m {
                    qp.add_row(k, &[nx + j]);
                    let lower = k * m + j;
                    rows.push((RowKind::Input(j), Some(lower), Some(N * m + lower)));
                }
            }
            if k == 0 {
                for slot in 0..problem.n_soft {
                    qp.add_row(0, &[slack_index(0, slot)]);
                    rows.push((RowKind::Slack(slot), Some(problem.slack_rows() + slot), None));
                }
            }
            if k >= 1 {
                for (index, bound) in problem.bounds.iter().enumerate() {
                    let (lower, upper) = (problem.bound_rows(index) + k - 1, problem.bound_rows(index) + N + k - 1);
                    match bound.soft {
                        None => {
                            qp.add_row(k, &[bound.state]);
                            rows.push((
                                RowKind::State {
                                    index,
                                    side: Side::Both,
                                },
                                Some(lower),
                                Some(upper),
                            ));
                        }
                        Some((slot, _)) => {
                            for (side, lower, upper) in
                                [(Side::Lower, Some(lower), None), (Side::Upper, None, Some(upper))]
                            {
                                qp.add_row(k, &[bound.state, slack_index(k, slot)]);
                                rows.push((RowKind::State { index, side }, lower, upper));
                            }
                        }
                    }
                }
            }
            for (index, path) in problem.path.iter().enumerate() {
                if k < path.first_node || k >= path.first_node + N {
                    continue;
                }
                let node = k - path.first_node;
                let (lower, upper) = (problem.path_rows(index) + node, problem.path_rows(index) + N + node);
                indices.clear();
                indices.extend(0..n);
                if path.first_node == 0 {
                    indices.extend(nx..nx + m);
                }
                let sides: &[(Side, Option<usize>, Option<usize>)] = match path.soft {
                    None => &[(Side::Both, Some(lower), Some(upper))],
                    Some(_) => &[(Side::Lower, Some(lower), None), (Side::Upper, None, Some(upper))],
                };
                for &(side, lower, upper) in sides {
                    let mut row_indices = indices.clone();
                    if let Some((slot, _)) = path.soft {
                        row_indices.push(slack_index(k, slot));
                    }
                    qp.add_row(k, &row_indices);
                    rows.push((RowKind::Path { index, side }, lower, upper));
                }
            }
        }
        let solver = RiccatiSolver::new(&qp);
        Self {
            active: Vec::with_capacity(problem.rows()),
            qp,
            solver,
            rows,
            rate,
        }
    }

    /// The preparation phase: the dynamics, the reference-free cost terms and the rows
    /// at the iterate (`states`, N + 1 blocks of n; `inputs`, N blocks of m).
    pub(super) fn prepare(&mut self, problem: &Problem, states: &[f64], inputs: &[f64], linear: &Linearisations) {
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        let qp = &mut self.qp;
        let nx = qp.nx();
        let p_width = if self.rate { m } else { 0 };
        for k in 0..N {
            let nu = qp.nu(k);
            let (A, B, b) = qp.dynamics_mut(k);
            A.fill(0.0);
            B.fill(0.0);
            b.fill(0.0);
            let (A_k, B_k) = (linear.A(k), linear.B(k));
            for i in 0..n {
                A[i * nx..i * nx + n].copy_from_slice(&A_k[i * n..(i + 1) * n]);
                B[i * nu..i * nu + m].copy_from_slice(&B_k[i * m..(i + 1) * m]);
            }
            b[..n].copy_from_slice(linear.gap(k));
            for j in 0..p_width {
                B[(n + j) * nu + j] = 1.0;
                b[n + j] = inputs[k * m + j];
            }
            for slot in 0..problem.n_soft {
                let row = n + p_width + slot;
                A[row * nx + row] = 1.0;
                if k == 0 {
                    B[row * nu + m + slot] = 1.0;
                }
            }
            // The inputs' cost: 2·Ts·(R + R_Δ) on Δu, −2·Ts·R_Δ between Δu and p.
            let (Q, S, R, q, r) = qp.cost_mut(k);
            Q.fill(0.0);
            S.fill(0.0);
            R.fill(0.0);
            for j in 0..m {
                let (weight, rate) = (2.0 * problem.ts * problem.r[j], 2.0 * problem.ts * problem.r_rate[j]);
                R[j * nu + j] = weight + rate;
                r[j] = weight * (inputs[k * m + j] - problem.u_ref[j]) + rate * inputs[k * m + j];
                if self.rate {
                    Q[(n + j) * nx + n + j] = rate;
                    S[j * nx + n + j] = -rate;
                    q[n + j] = -rate * inputs[k * m + j];
                }
            }
            if k == 0 {
                for (slot, penalty) in problem.soft_bounds() {
                    R[(m + slot) * nu + m + slot] = 2.0 * penalty.quadratic;
                    r[m + slot] = penalty.linear;
                }
            }
        }
        qp.cost_mut(N).0.fill(0.0);
        for k in 0..=N {
            let weights = problem.node_weights(k);
            let Q = qp.cost_mut(k).0;
            for i in 0..n {
                Q[i * nx + i] = 2.0 * weights[i];
            }
        }
        for (row, &(kind, _, _)) in self.rows.iter().enumerate() {
            let stage = qp.row_stage(row);
            let node = &states[stage * n..(stage + 1) * n];
            let sign = |side: Side| match side {
                Side::Lower => 1.0,
                Side::Upper => -1.0,
                Side::Both => 0.0,
            };
            match kind {
                RowKind::Input(j) => {
                    let bounds = problem.u_bounds.as_ref().expect("input rows are made for input bounds")[j];
                    let u = inputs[stage * m + j];
                    qp.set_row(row, bounds.min - u, bounds.max - u, [1.0]);
                }
                RowKind::Slack(_) => qp.set_row(row, 0.0, f64::INFINITY, [1.0]),
                RowKind::State { index, side } => {
                    let bound = problem.bounds[index];
                    let value = node[bound.state];
                    let (lo, hi) = sided(side, bound.bounds.min - value, bound.bounds.max - value);
                    qp.set_row(row, lo, hi, [1.0, sign(side)]);
                }
                RowKind::Path { index, side } => {
                    let path = problem.path[index];
                    let (h, h_x, h_u) = linear.path(stage, index);
                    let (lo, hi) = sided(side, path.bounds.min - h, path.bounds.max - h);
                    let inputs_part = if path.first_node == 0 { h_u } else { &[] };
                    qp.set_row(
                        row,
                        lo,
                        hi,
                        h_x.iter()
                            .chain(inputs_part)
                            .copied()
                            .chain(std::iter::once(sign(side))),
                    );
                }
            }
        }
    }

    /// The feedback phase's solve: x_0 from Δs_0 (`initial_gap`) and u(k−1)
    /// (`previous_input`), the state cost's gradient 2·W_k·(s_k − s_ref,k) at the
    /// reference, then the interior-point method. Writes Δu_k and the slacks into `z`
    /// (as the condensed QP orders them) and Δs_k into `steps` (N + 1 blocks of n).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn solve(
        &mut self,
        problem: &Problem,
        states: &[f64],
        initial_gap: &[f64],
        previous_input: &[f64],
        target_at: impl Fn(usize, usize) -> f64,
        z: &mut [f64],
        steps: &mut [f64],
    ) -> RiccatiOutcome {
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        let qp = &mut self.qp;
        let x0 = qp.x0_mut();
        x0.fill(0.0);
        x0[..n].copy_from_slice(initial_gap);
        if self.rate {
            x0[n..n + m].copy_from_slice(previous_input);
        }
        for k in 0..=N {
            let weights = problem.node_weights(k);
            let q = qp.cost_mut(k).3;
            for i in 0..n {
                q[i] = 2.0 * weights[i] * (states[k * n + i] - target_at(k.max(1), i));
            }
        }
        let outcome = self
            .solver
            .solve(&self.qp, problem.max_qp_iterations, RICCATI_TOLERANCE);
        let (x, u) = self.solver.solution();
        let nx = self.qp.nx();
        for k in 0..N {
            let offset = k * m + if k == 0 { 0 } else { problem.n_soft };
            z[k * m..(k + 1) * m].copy_from_slice(&u[offset..offset + m]);
        }
        z[N * m..].copy_from_slice(&u[m..m + problem.n_soft]);
        for k in 0..=N {
            steps[k * n..(k + 1) * n].copy_from_slice(&x[k * nx..k * nx + n]);
        }
        self.active.clear();
        for (row, &(_, lower, upper)) in self.rows.iter().enumerate() {
            let (lower_active, upper_active) = self.solver.active_sides(row);
            if let Some(lower) = lower.filter(|_| lower_active) {
                self.active.push(lower);
            }
            if let Some(upper) = upper.filter(|_| upper_active) {
                self.active.push(upper);
            }
        }
        self.active.sort_unstable();
        outcome
    }

    /// The active rows of the last solve, in the order of `problem.rs`.
    pub(super) fn active(&self) -> &[usize] {
        &self.active
    }
}

/// Whether the stage state carries the input in effect p_k: an input rate is priced.
fn carries_input(problem: &Problem) -> bool {
    problem.r_rate.iter().any(|&weight| weight > 0.0)
}

/// The stage-wise QP's nx (the step Δs, the input in effect, the slacks) and its largest
/// nu (stage 0's: the inputs and the slacks' values).
pub(super) fn dimensions(problem: &Problem) -> (usize, usize) {
    let p_width = if carries_input(problem) { problem.m } else { 0 };
    (problem.n + p_width + problem.n_soft, problem.m + problem.n_soft)
}

/// The interior-point method's tolerance on its residuals, relative to the data.
const RICCATI_TOLERANCE: f64 = 1e-12;

/// (lo, hi) of a row holding `side` of the bounds lo ≤ · ≤ hi.
fn sided(side: Side, lo: f64, hi: f64) -> (f64, f64) {
    match side {
        Side::Both => (lo, hi),
        Side::Lower => (lo, f64::INFINITY),
        Side::Upper => (f64::NEG_INFINITY, hi),
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::PI;

    use zmpc_proto::{Plant, SessionConfig};

    use super::super::{NonlinearController, QpForm};
    use crate::SimulatedPlant;
    use crate::controller::Reference;
    use crate::riccati::tests::assert_optimal;

    /// Over horizons the condensed QP cannot take (κ ≥ 5e12 at N = 60, beyond 1e15 at
    /// N = 100), every stage-wise QP of a swing-up's real-time iteration is solved to
    /// its KKT point: with the active sides held as equalities, the dense full-space KKT
    /// system (LU, independent of the recursion) gives the same nodes and inputs to 1e-8
    /// relative, with multipliers of the right sign and every row held. (N = 200 is
    /// checked so on random unstable QPs in `riccati`'s tests: its dense system here
    /// takes minutes.)
    #[test]
    fn every_qp_of_a_long_horizon_swing_up_is_solved_to_its_kkt_point() {
        for horizon in [60, 100] {
            let config: SessionConfig = serde_json::from_str(&format!(
                r#"{{"plant": {{"cart_pendulum": {{}}}}, "nonlinear": {{"horizon": {horizon}}}, "solver": {{"kind": "riccati"}}}}"#
            ))
            .expect("config");
            let mut controller = NonlinearController::new(&config).expect("valid");
            let plant = SimulatedPlant::new(&Plant::default()).expect("plant");
            let mut state = vec![0.0, 0.0, PI, 0.0];
            let mut active = 0;
            for sample in 0..60 {
                let u = controller
                    .step(&state, Reference::SetPoint(0.0), None)
                    .expect("a step")
                    .u[0];
                let QpForm::Stagewise(stagewise) = &controller.form else {
                    panic!("a stage-wise QP");
                };
                active += assert_optimal(horizon * 1000 + sample, &stagewise.qp, &stagewise.solver, 1e-8);
                controller.prepare();
                plant.advance(&mut state, &[u], config.ts, 10);
            }
            assert!(active > 0, "N = {horizon}: the bounds bind along the swing-up");
        }
    }
}
