//! A QP solver for the structure of an optimal control problem: a primal-dual
//! interior-point method (Mehrotra's predictor–corrector) whose Newton systems are
//! solved by a Riccati recursion over the stages, HPIPM's scheme (Frison and Diehl,
//! 2020). Its cost is O(N·(nx + nu)³) per iteration, and it never forms the products
//! of the transition matrices that condensing forms.
//!
//! The stage-wise QP, over x_0 … x_N (nx each, x_0 given) and u_0 … u_{N−1} (nu_k each):
//!
//! ```text
//! minimise   Σ_{k<N} [½·x_kᵀQ_k·x_k + u_kᵀS_k·x_k + ½·u_kᵀR_k·u_k + q_kᵀx_k + r_kᵀu_k] + ½·x_NᵀQ_N·x_N + q_Nᵀx_N
//! subject to x_{k+1} = A_k·x_k + B_k·u_k + b_k,
//!            lo_i ≤ c_iᵀ·(x_k, u_k) ≤ hi_i   for every row i of stage k (either side may be infinite)
//! ```
//!
//! With the slacks t ≥ 0 of the rows' finite sides, their multipliers λ ≥ 0 and the
//! dynamics' multipliers π_{k+1}, every iteration linearises the KKT conditions. The
//! rows' Newton equations eliminate into the stages: each row adds w_i·c_i·c_iᵀ to its
//! stage's Hessian (w_i = λ/t summed over its sides) and a term to its gradient, and the
//! rest is the equality-constrained QP of the step, solved by the recursion
//!
//! ```text
//! P_N = Q̃_N,   R̄ = R̃_k + B_kᵀP_{k+1}B_k,   S̄ = S̃_k + B_kᵀP_{k+1}A_k,   K_k = −R̄⁻¹S̄,
//! P_k = Q̃_k + A_kᵀP_{k+1}A_k + S̄ᵀK_k,
//! p_k = g_x + A_kᵀ(P_{k+1}·e_k + p_{k+1}) + S̄ᵀk_k,   k_k = −R̄⁻¹(g_u + B_kᵀ(P_{k+1}·e_k + p_{k+1}))
//! ```
//!
//! and the forward pass Δu_k = K_k·Δx_k + k_k, Δx_{k+1} = A_k·Δx_k + B_k·Δu_k + e_k,
//! Δπ_{k+1} = P_{k+1}·Δx_{k+1} + p_{k+1} (e_k the dynamics' residual). The predictor and
//! the corrector share one factorisation; the corrector repeats only the vector pass.
//! R̄ is factorised by Cholesky; nothing is allocated per solve.
#![allow(non_snake_case)]
// The loops run over the subscripts of the formulas above.
#![allow(clippy::needless_range_loop)]

use std::ops::Range;

use zmpc_proto::SolveStatus;

/// The fraction of the step to the boundary taken (t, λ stay strictly positive).
const TO_BOUNDARY: f64 = 0.995;

/// μ at a solution, relative to the residuals' tolerance: the distance of an active
/// row to its bound is μ/λ, so that μ is driven well below the accuracy asked of z.
const COMPLEMENTARITY: f64 = 1e-3;

/// The rows' weight λ/t, relative to the data, above which a Newton step is refined:
/// the factorisation's rounding grows with the weights, which reach 1/μ on the active
/// rows near the solution; before that a refinement changes nothing that counts.
const REFINEMENT_WEIGHT: f64 = 1e4;

/// The least slack of a finite side at the start.
const INITIAL_SLACK: f64 = 1.0;

/// Which right-hand side a Newton step solves for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Newton {
    /// The affine-scaling (predictor) step.
    Affine,
    /// The corrector, centred at σ·μ (the value), with the affine step's second-order
    /// term.
    Corrector(f64),
    /// A correction of the last step for the residual of its stationarity rows.
    Refinement,
}

/// A row of one stage: lo ≤ Σ value·(x_k, u_k)[index] ≤ hi.
#[derive(Debug, Clone, PartialEq)]
struct Row {
    stage: usize,
    /// Its coefficients in `StageQp::entries`.
    entries: Range<usize>,
    lo: f64,
    hi: f64,
}

/// The data of a stage-wise QP: dimensions, the stages' matrices (row-major) and rows.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct StageQp {
    horizon: usize,
    nx: usize,
    /// nu_k (N entries) and the offsets of each stage's inputs in a flat u (N + 1).
    nu: Vec<usize>,
    u_offset: Vec<usize>,
    /// The offsets of R_k in `R` (N + 1).
    square_offset: Vec<usize>,
    A: Vec<f64>,
    B: Vec<f64>,
    b: Vec<f64>,
    Q: Vec<f64>,
    S: Vec<f64>,
    R: Vec<f64>,
    q: Vec<f64>,
    r: Vec<f64>,
    x0: Vec<f64>,
    rows: Vec<Row>,
    /// (index in (x_k, u_k), coefficient) of every row's nonzero coefficient.
    entries: Vec<(usize, f64)>,
    /// The rows of each stage (N + 1 ranges; the rows are added stage by stage).
    stage_rows: Vec<Range<usize>>,
}

impl StageQp {
    /// A QP of horizon `nu.len()` with nx states and nu_k inputs at stage k, every
    /// matrix zero and no rows.
    pub(crate) fn new(nx: usize, nu: &[usize]) -> Self {
        let horizon = nu.len();
        let mut u_offset = Vec::with_capacity(horizon + 1);
        let mut square_offset = Vec::with_capacity(horizon + 1);
        let (mut inputs, mut squares) = (0, 0);
        for &count in nu {
            u_offset.push(inputs);
            square_offset.push(squares);
            inputs += count;
            squares += count * count;
        }
        u_offset.push(inputs);
        square_offset.push(squares);
        Self {
            horizon,
            nx,
            nu: nu.to_vec(),
            u_offset,
            square_offset,
            A: vec![0.0; horizon * nx * nx],
            B: vec![0.0; nx * inputs],
            b: vec![0.0; horizon * nx],
            Q: vec![0.0; (horizon + 1) * nx * nx],
            S: vec![0.0; nx * inputs],
            R: vec![0.0; squares],
            q: vec![0.0; (horizon + 1) * nx],
            r: vec![0.0; inputs],
            x0: vec![0.0; nx],
            rows: Vec::new(),
            entries: Vec::new(),
            stage_rows: vec![0..0; horizon + 1],
        }
    }

    /// The number of states nx.
    pub(crate) fn nx(&self) -> usize {
        self.nx
    }

    /// nu_k (0 at k = N).
    pub(crate) fn nu(&self, k: usize) -> usize {
        self.nu.get(k).copied().unwrap_or(0)
    }

    /// The number of inputs of all stages.
    pub(crate) fn inputs(&self) -> usize {
        self.u_offset[self.horizon]
    }

    /// The number of rows.
    pub(crate) fn n_rows(&self) -> usize {
        self.rows.len()
    }

    /// Adds a row to stage `stage` (at or after the last row's stage) over the entries
    /// `indices` of (x_k, u_k), coefficients zero and bounds infinite. Returns its index.
    pub(crate) fn add_row(&mut self, stage: usize, indices: &[usize]) -> usize {
        debug_assert!(self.rows.last().is_none_or(|row| row.stage <= stage));
        debug_assert!(indices.iter().all(|&index| index < self.nx + self.nu(stage)));
        let start = self.entries.len();
        self.entries.extend(indices.iter().map(|&index| (index, 0.0)));
        let index = self.rows.len();
        self.rows.push(Row {
            stage,
            entries: start..self.entries.len(),
            lo: f64::NEG_INFINITY,
            hi: f64::INFINITY,
        });
        let range = &mut self.stage_rows[stage];
        if range.start == range.end {
            *range = index..index + 1;
        } else {
            range.end = index + 1;
        }
        index
    }

    /// Sets row `index`'s bounds and its coefficients (in the order of its indices).
    pub(crate) fn set_row(&mut self, index: usize, lo: f64, hi: f64, coefficients: impl IntoIterator<Item = f64>) {
        let row = &mut self.rows[index];
        row.lo = lo;
        row.hi = hi;
        for (entry, value) in self.entries[row.entries.clone()].iter_mut().zip(coefficients) {
            entry.1 = value;
        }
    }

    /// The stage of row `index`.
    pub(crate) fn row_stage(&self, index: usize) -> usize {
        self.rows[index].stage
    }

    /// x_0.
    pub(crate) fn x0_mut(&mut self) -> &mut [f64] {
        &mut self.x0
    }

    /// A_k, B_k and b_k of stage k < N.
    pub(crate) fn dynamics_mut(&mut self, k: usize) -> (&mut [f64], &mut [f64], &mut [f64]) {
        let (nx, inputs) = (self.nx, self.u_offset[k]..self.u_offset[k + 1]);
        (
            &mut self.A[k * nx * nx..(k + 1) * nx * nx],
            &mut self.B[nx * inputs.start..nx * inputs.end],
            &mut self.b[k * nx..(k + 1) * nx],
        )
    }

    /// Q_k, S_k, R_k, q_k and r_k of stage k (S, R and r empty at k = N).
    #[allow(clippy::type_complexity)]
    pub(crate) fn cost_mut(&mut self, k: usize) -> (&mut [f64], &mut [f64], &mut [f64], &mut [f64], &mut [f64]) {
        let nx = self.nx;
        let inputs = self.u_offset[k]..self.u_offset[(k + 1).min(self.horizon)];
        let squares = self.square_offset[k]..self.square_offset[(k + 1).min(self.horizon)];
        (
            &mut self.Q[k * nx * nx..(k + 1) * nx * nx],
            &mut self.S[nx * inputs.start..nx * inputs.end],
            &mut self.R[squares],
            &mut self.q[k * nx..(k + 1) * nx],
            &mut self.r[inputs],
        )
    }

    fn A(&self, k: usize) -> &[f64] {
        &self.A[k * self.nx * self.nx..(k + 1) * self.nx * self.nx]
    }

    fn B(&self, k: usize) -> &[f64] {
        &self.B[self.nx * self.u_offset[k]..self.nx * self.u_offset[k + 1]]
    }

    fn b(&self, k: usize) -> &[f64] {
        &self.b[k * self.nx..(k + 1) * self.nx]
    }

    fn Q(&self, k: usize) -> &[f64] {
        &self.Q[k * self.nx * self.nx..(k + 1) * self.nx * self.nx]
    }

    fn S(&self, k: usize) -> &[f64] {
        &self.S[self.nx * self.u_offset[k]..self.nx * self.u_offset[k + 1]]
    }

    fn R(&self, k: usize) -> &[f64] {
        &self.R[self.square_offset[k]..self.square_offset[k + 1]]
    }

    fn q(&self, k: usize) -> &[f64] {
        &self.q[k * self.nx..(k + 1) * self.nx]
    }

    fn r(&self, k: usize) -> &[f64] {
        &self.r[self.u_offset[k]..self.u_offset[k + 1]]
    }

    fn entries(&self, row: &Row) -> &[(usize, f64)] {
        &self.entries[row.entries.clone()]
    }

    /// c_iᵀ·(x_k, u_k) of row i.
    fn row_value(&self, row: &Row, x: &[f64], u: &[f64]) -> f64 {
        let nx = self.nx;
        self.entries(row)
            .iter()
            .map(|&(index, value)| value * if index < nx { x[index] } else { u[index - nx] })
            .sum()
    }
}

/// How a solve ended, with its measures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RiccatiOutcome {
    /// `optimal` at the tolerance, `iteration_limit`, or `infeasible` when the rows'
    /// residual stopped falling while their multipliers grew without bound.
    pub(crate) status: SolveStatus,
    /// Interior-point iterations.
    pub(crate) iterations: usize,
    /// The largest violation of a row's bounds or of the dynamics by the solution.
    pub(crate) violation: f64,
    /// The final complementarity λᵀt / (number of finite sides).
    pub(crate) mu: f64,
}

/// The interior-point solver with its iterate and buffers, for one QP's dimensions.
#[derive(Debug, Clone)]
pub(crate) struct RiccatiSolver {
    /// The iterate: x ((N + 1)·nx), u, π (N·nx: π_{k+1} of stage k's dynamics).
    x: Vec<f64>,
    u: Vec<f64>,
    pi: Vec<f64>,
    /// Slacks and multipliers of the rows' lower and upper sides (1 and 0 for an
    /// infinite side, which takes no part).
    t_lo: Vec<f64>,
    t_hi: Vec<f64>,
    lambda_lo: Vec<f64>,
    lambda_hi: Vec<f64>,
    /// The step (as the iterate) and the affine step's t, λ.
    dx: Vec<f64>,
    du: Vec<f64>,
    dpi: Vec<f64>,
    dt_lo: Vec<f64>,
    dt_hi: Vec<f64>,
    dlambda_lo: Vec<f64>,
    dlambda_hi: Vec<f64>,
    affine_t_lo: Vec<f64>,
    affine_t_hi: Vec<f64>,
    affine_lambda_lo: Vec<f64>,
    affine_lambda_hi: Vec<f64>,
    /// Residuals: stationarity in x (N + 1 blocks, block 0 unused) and u, dynamics
    /// (N blocks), the rows' sides (r_lo = lo − g + t_lo, r_hi = g + t_hi − hi), and
    /// each row's value g.
    rd_x: Vec<f64>,
    rd_u: Vec<f64>,
    re: Vec<f64>,
    r_lo: Vec<f64>,
    r_hi: Vec<f64>,
    g: Vec<f64>,
    /// The stationarity rows' residual of a step for its refinement (as rd), and the
    /// step before the correction.
    refine_x: Vec<f64>,
    refine_u: Vec<f64>,
    saved_x: Vec<f64>,
    saved_u: Vec<f64>,
    saved_pi: Vec<f64>,
    /// The Newton system's gradient (as rd) and the rows' weights w = λ/t.
    gx: Vec<f64>,
    gu: Vec<f64>,
    weight: Vec<f64>,
    /// The largest of the weights.
    largest_weight: f64,
    /// The factorisation: P_k ((N + 1)·nx²), p_k, K_k and S̄_k (nu_k × nx each), the
    /// Cholesky factor of R̄_k (lower, nu_k²) and k_k.
    P: Vec<f64>,
    p: Vec<f64>,
    K: Vec<f64>,
    S_bar: Vec<f64>,
    L: Vec<f64>,
    k_ff: Vec<f64>,
    /// Scratch of one stage: P·A (nx²), P·B (nx·nu), and P·e + p or a column of K
    /// (max(nx, nu)).
    PA: Vec<f64>,
    PB: Vec<f64>,
    s: Vec<f64>,
}

impl RiccatiSolver {
    /// Buffers for `qp`'s dimensions and rows.
    pub(crate) fn new(qp: &StageQp) -> Self {
        let (N, nx) = (qp.horizon, qp.nx);
        let inputs = qp.inputs();
        let rows = qp.n_rows();
        let nu_max = qp.nu.iter().copied().max().unwrap_or(0);
        let squares = qp.square_offset[N];
        let zeros = |count: usize| vec![0.0; count];
        Self {
            x: zeros((N + 1) * nx),
            u: zeros(inputs),
            pi: zeros(N * nx),
            t_lo: zeros(rows),
            t_hi: zeros(rows),
            lambda_lo: zeros(rows),
            lambda_hi: zeros(rows),
            dx: zeros((N + 1) * nx),
            du: zeros(inputs),
            dpi: zeros(N * nx),
            dt_lo: zeros(rows),
            dt_hi: zeros(rows),
            dlambda_lo: zeros(rows),
            dlambda_hi: zeros(rows),
            affine_t_lo: zeros(rows),
            affine_t_hi: zeros(rows),
            affine_lambda_lo: zeros(rows),
            affine_lambda_hi: zeros(rows),
            rd_x: zeros((N + 1) * nx),
            rd_u: zeros(inputs),
            re: zeros(N * nx),
            r_lo: zeros(rows),
            r_hi: zeros(rows),
            g: zeros(rows),
            refine_x: zeros((N + 1) * nx),
            refine_u: zeros(inputs),
            saved_x: zeros((N + 1) * nx),
            saved_u: zeros(inputs),
            saved_pi: zeros(N * nx),
            gx: zeros((N + 1) * nx),
            gu: zeros(inputs),
            weight: zeros(rows),
            largest_weight: 0.0,
            P: zeros((N + 1) * nx * nx),
            p: zeros((N + 1) * nx),
            K: zeros(inputs * nx),
            S_bar: zeros(inputs * nx),
            L: zeros(squares),
            k_ff: zeros(inputs),
            PA: zeros(nx * nx),
            PB: zeros(nx * nu_max),
            s: zeros(nx.max(nu_max)),
        }
    }

    /// The solution's states x_0 … x_N (flat by stage) and inputs (flat by stage).
    pub(crate) fn solution(&self) -> (&[f64], &[f64]) {
        (&self.x, &self.u)
    }

    /// Whether row i's lower and upper sides are active at the solution: λ > t.
    pub(crate) fn active_sides(&self, row: usize) -> (bool, bool) {
        (
            self.lambda_lo[row] > self.t_lo[row],
            self.lambda_hi[row] > self.t_hi[row],
        )
    }

    /// Solves `qp` to the tolerance `tolerance` (on the residuals relative to the data's
    /// scale, and on μ) in at most `max_iterations` iterations. Allocates nothing.
    pub(crate) fn solve(&mut self, qp: &StageQp, max_iterations: usize, tolerance: f64) -> RiccatiOutcome {
        self.start(qp);
        let sides = (0..qp.n_rows())
            .map(|i| usize::from(qp.rows[i].lo.is_finite()) + usize::from(qp.rows[i].hi.is_finite()))
            .sum::<usize>();
        let scale = 1.0 + data_scale(qp);
        let mut iterations = 0;
        let mut stalled = 0;
        let mut last_primal = f64::INFINITY;
        let status = loop {
            let mu = self.residuals(qp, sides);
            let dual = largest(&self.rd_x[qp.nx..]).max(largest(&self.rd_u));
            let primal = largest(&self.re).max(largest(&self.r_lo)).max(largest(&self.r_hi));
            let within = dual <= tolerance * scale && primal <= tolerance * scale;
            if within && mu <= COMPLEMENTARITY * tolerance {
                break SolveStatus::Optimal;
            }
            if !(dual.is_finite() && primal.is_finite() && mu.is_finite()) {
                break SolveStatus::IterationLimit;
            }
            // Infeasible rows: their residual stops falling while λ grows without bound.
            stalled = if primal > 0.9 * last_primal { stalled + 1 } else { 0 };
            last_primal = primal;
            let multipliers = largest(&self.lambda_lo).max(largest(&self.lambda_hi));
            if stalled >= 5 && multipliers > 1e10 * scale {
                break SolveStatus::Infeasible;
            }
            if iterations == max_iterations {
                break SolveStatus::IterationLimit;
            }
            iterations += 1;
            if !self.factorise(qp) {
                // Near the solution the rows' weights λ/t reach 1/μ and the recursion
                // loses its digits: the iterate stands if it is within the tolerance.
                break if within && mu <= tolerance {
                    SolveStatus::Optimal
                } else {
                    SolveStatus::IterationLimit
                };
            }
            // The predictor: the affine-scaling step.
            self.newton_step(qp, Newton::Affine);
            let alpha = self.step_to_boundary(qp);
            let mut mu_affine = 0.0;
            for i in 0..qp.n_rows() {
                let row = &qp.rows[i];
                if row.lo.is_finite() {
                    mu_affine +=
                        (self.t_lo[i] + alpha * self.dt_lo[i]) * (self.lambda_lo[i] + alpha * self.dlambda_lo[i]);
                }
                if row.hi.is_finite() {
                    mu_affine +=
                        (self.t_hi[i] + alpha * self.dt_hi[i]) * (self.lambda_hi[i] + alpha * self.dlambda_hi[i]);
                }
            }
            let sigma = if sides > 0 {
                (mu_affine / sides as f64 / mu).clamp(0.0, 1.0).powi(3)
            } else {
                0.0
            };
            // The corrector, centred at σ·μ with the affine step's second-order term.
            self.affine_t_lo.copy_from_slice(&self.dt_lo);
            self.affine_t_hi.copy_from_slice(&self.dt_hi);
            self.affine_lambda_lo.copy_from_slice(&self.dlambda_lo);
            self.affine_lambda_hi.copy_from_slice(&self.dlambda_hi);
            self.newton_step(qp, Newton::Corrector(sigma * mu));
            if self.largest_weight > REFINEMENT_WEIGHT * scale {
                self.refine(qp);
            }
            let alpha = (TO_BOUNDARY * self.step_to_boundary(qp)).min(1.0);
            self.take_step(alpha);
        };
        let violation = largest(&self.re)
            .max(
                (0..qp.n_rows())
                    .map(|i| (qp.rows[i].lo - self.g[i]).max(self.g[i] - qp.rows[i].hi))
                    .fold(0.0, f64::max),
            )
            .max(0.0);
        let mu = self.residuals(qp, sides);
        RiccatiOutcome {
            status,
            iterations,
            violation,
            mu,
        }
    }

    /// The starting iterate: x_0 given, every other state, input and dynamics
    /// multiplier zero; each finite side's slack its row's distance to the bound, at
    /// least [`INITIAL_SLACK`], its multiplier 1.
    fn start(&mut self, qp: &StageQp) {
        let nx = qp.nx;
        self.x.fill(0.0);
        self.u.fill(0.0);
        self.pi.fill(0.0);
        self.x[..nx].copy_from_slice(&qp.x0);
        for (i, row) in qp.rows.iter().enumerate() {
            let (x, u) = self.stage_values(qp, row.stage);
            let g = qp.row_value(row, x, u);
            (self.t_lo[i], self.lambda_lo[i]) = if row.lo.is_finite() {
                ((g - row.lo).max(INITIAL_SLACK), 1.0)
            } else {
                (1.0, 0.0)
            };
            (self.t_hi[i], self.lambda_hi[i]) = if row.hi.is_finite() {
                ((row.hi - g).max(INITIAL_SLACK), 1.0)
            } else {
                (1.0, 0.0)
            };
        }
    }

    /// (x_k, u_k) of the iterate.
    fn stage_values<'a>(&'a self, qp: &StageQp, k: usize) -> (&'a [f64], &'a [f64]) {
        let nx = qp.nx;
        let inputs = qp.u_offset[k]..qp.u_offset[(k + 1).min(qp.horizon)];
        (
            &self.x[k * nx..(k + 1) * nx],
            if k < qp.horizon { &self.u[inputs] } else { &[] },
        )
    }

    /// The residuals of the KKT conditions at the iterate; returns μ.
    fn residuals(&mut self, qp: &StageQp, sides: usize) -> f64 {
        let (N, nx) = (qp.horizon, qp.nx);
        stationarity(
            qp,
            Iterate {
                x: &self.x,
                u: &self.u,
                pi: &self.pi,
                lambda_lo: &self.lambda_lo,
                lambda_hi: &self.lambda_hi,
            },
            true,
            &mut self.rd_x,
            &mut self.rd_u,
        );
        for k in 0..N {
            let (A, B, b) = (qp.A(k), qp.B(k), qp.b(k));
            let x = &self.x[k * nx..(k + 1) * nx];
            let u = &self.u[qp.u_offset[k]..qp.u_offset[k + 1]];
            // A·x + B·u + b − x_{k+1}.
            let re = &mut self.re[k * nx..(k + 1) * nx];
            let x_next = &self.x[(k + 1) * nx..(k + 2) * nx];
            for ((value, b), x_next) in re.iter_mut().zip(b).zip(x_next) {
                *value = b - x_next;
            }
            add_product(A, x, re);
            add_product(B, u, re);
        }
        let mut complementarity = 0.0;
        for (i, row) in qp.rows.iter().enumerate() {
            let (x, u) = self.stage_values(qp, row.stage);
            let g = qp.row_value(row, x, u);
            self.g[i] = g;
            self.r_lo[i] = if row.lo.is_finite() {
                row.lo - g + self.t_lo[i]
            } else {
                0.0
            };
            self.r_hi[i] = if row.hi.is_finite() {
                g + self.t_hi[i] - row.hi
            } else {
                0.0
            };
            complementarity += self.lambda_lo[i] * self.t_lo[i] * f64::from(u8::from(row.lo.is_finite()))
                + self.lambda_hi[i] * self.t_hi[i] * f64::from(u8::from(row.hi.is_finite()));
        }
        if sides == 0 {
            0.0
        } else {
            complementarity / sides as f64
        }
    }

    /// Factorises the Newton system at the iterate: the rows' weights, then P_k, K_k,
    /// S̄_k and R̄_k's Cholesky factor backwards. False if some R̄_k is not positive
    /// definite or the factorisation is not finite.
    fn factorise(&mut self, qp: &StageQp) -> bool {
        let (N, nx) = (qp.horizon, qp.nx);
        for i in 0..qp.n_rows() {
            self.weight[i] = self.lambda_lo[i] / self.t_lo[i] + self.lambda_hi[i] / self.t_hi[i];
        }
        self.largest_weight = largest(&self.weight);
        // P_N = Q̃_N.
        self.P[N * nx * nx..].copy_from_slice(qp.Q(N));
        add_row_weights(qp, N, &self.weight, &mut self.P[N * nx * nx..], &mut [], &mut []);
        for k in (0..N).rev() {
            let nu = qp.nu[k];
            let (A, B) = (qp.A(k), qp.B(k));
            let (before, after) = self.P.split_at_mut((k + 1) * nx * nx);
            let P_next = &after[..nx * nx];
            let P_k = &mut before[k * nx * nx..];
            // PA = P_{k+1}·A, PB = P_{k+1}·B.
            multiply(P_next, A, nx, nx, &mut self.PA);
            multiply(P_next, B, nx, nu, &mut self.PB[..nx * nu]);
            let inputs = qp.u_offset[k]..qp.u_offset[k + 1];
            let squares = qp.square_offset[k]..qp.square_offset[k + 1];
            let L = &mut self.L[squares];
            let S_bar = &mut self.S_bar[nx * inputs.start..nx * inputs.end];
            // Q̃, S̃, R̃ of the stage into P_k, S̄, L.
            P_k.copy_from_slice(qp.Q(k));
            S_bar.copy_from_slice(qp.S(k));
            L.copy_from_slice(qp.R(k));
            add_row_weights(qp, k, &self.weight, P_k, S_bar, L);
            // R̄ = R̃ + Bᵀ·P·B, S̄ = S̃ + Bᵀ·P·A, P_k = Q̃ + Aᵀ·P·A.
            add_transposed_multiply(B, &self.PB[..nx * nu], nu, nu, L);
            add_transposed_multiply(B, &self.PA, nu, nx, S_bar);
            add_transposed_multiply(A, &self.PA, nx, nx, P_k);
            if !cholesky(L, nu) {
                return false;
            }
            // K = −R̄⁻¹·S̄, column by column; P_k += S̄ᵀ·K.
            let K = &mut self.K[nx * inputs.start..nx * inputs.end];
            for c in 0..nx {
                for j in 0..nu {
                    self.s[j] = -S_bar[j * nx + c];
                }
                cholesky_solve(L, nu, &mut self.s[..nu]);
                for j in 0..nu {
                    K[j * nx + c] = self.s[j];
                }
            }
            add_transposed_multiply(S_bar, K, nx, nx, P_k);
            // Symmetric by construction; rounding is averaged away.
            for a in 0..nx {
                for c in a + 1..nx {
                    let mean = 0.5 * (P_k[a * nx + c] + P_k[c * nx + a]);
                    P_k[a * nx + c] = mean;
                    P_k[c * nx + a] = mean;
                }
            }
            if !P_k.iter().all(|value| value.is_finite()) {
                return false;
            }
        }
        true
    }

    /// The Newton step into dx, du, dπ, dt, dλ, for `mode`'s right-hand side.
    fn newton_step(&mut self, qp: &StageQp, mode: Newton) {
        let (N, nx) = (qp.horizon, qp.nx);
        let refinement = mode == Newton::Refinement;
        // The gradient: the stationarity residual plus each row's e_i·c_i, with the
        // complementarity residual rc = λ·t (− σμ + Δt_aff·Δλ_aff for the corrector).
        if refinement {
            self.gx.copy_from_slice(&self.refine_x);
            self.gu.copy_from_slice(&self.refine_u);
        } else {
            self.gx.copy_from_slice(&self.rd_x);
            self.gu.copy_from_slice(&self.rd_u);
            for (i, row) in qp.rows.iter().enumerate() {
                let mut e = 0.0;
                if row.hi.is_finite() {
                    e += (self.lambda_hi[i] * self.r_hi[i] - self.complementarity_hi(i, mode)) / self.t_hi[i];
                }
                if row.lo.is_finite() {
                    e -= (self.lambda_lo[i] * self.r_lo[i] - self.complementarity_lo(i, mode)) / self.t_lo[i];
                }
                if e != 0.0 {
                    let k = row.stage;
                    let offset = qp.u_offset[k.min(N)];
                    for &(index, value) in qp.entries(row) {
                        if index < nx {
                            self.gx[k * nx + index] += e * value;
                        } else {
                            self.gu[offset + index - nx] += e * value;
                        }
                    }
                }
            }
        }
        // The dynamics' residual e_k enters but for a refinement.
        // The vector pass backwards: p_N = g_x,N; s = P_{k+1}·e_k + p_{k+1}.
        self.p[N * nx..].copy_from_slice(&self.gx[N * nx..]);
        for k in (0..N).rev() {
            let nu = qp.nu[k];
            let (A, B) = (qp.A(k), qp.B(k));
            let P_next = &self.P[(k + 1) * nx * nx..(k + 2) * nx * nx];
            let (p_k, p_next) = self.p[k * nx..(k + 2) * nx].split_at_mut(nx);
            let s = &mut self.s[..nx];
            s.copy_from_slice(p_next);
            if !refinement {
                add_product(P_next, &self.re[k * nx..(k + 1) * nx], s);
            }
            let inputs = qp.u_offset[k]..qp.u_offset[k + 1];
            let squares = qp.square_offset[k]..qp.square_offset[k + 1];
            let k_ff = &mut self.k_ff[inputs.clone()];
            k_ff.copy_from_slice(&self.gu[inputs.clone()]);
            add_transposed_product(B, s, k_ff);
            for value in k_ff.iter_mut() {
                *value = -*value;
            }
            cholesky_solve(&self.L[squares], nu, k_ff);
            if k > 0 {
                p_k.copy_from_slice(&self.gx[k * nx..(k + 1) * nx]);
                add_transposed_product(A, s, p_k);
                add_transposed_product(&self.S_bar[nx * inputs.start..nx * inputs.end], k_ff, p_k);
            }
        }
        // The forward pass from Δx_0 = 0.
        self.dx[..nx].fill(0.0);
        for k in 0..N {
            let (A, B) = (qp.A(k), qp.B(k));
            let inputs = qp.u_offset[k]..qp.u_offset[k + 1];
            let K = &self.K[nx * inputs.start..nx * inputs.end];
            let (done, rest) = self.dx.split_at_mut((k + 1) * nx);
            let dx = &done[k * nx..];
            let du = &mut self.du[inputs.clone()];
            du.copy_from_slice(&self.k_ff[inputs]);
            add_product(K, dx, du);
            let dx_next = &mut rest[..nx];
            if refinement {
                dx_next.fill(0.0);
            } else {
                dx_next.copy_from_slice(&self.re[k * nx..(k + 1) * nx]);
            }
            add_product(A, dx, dx_next);
            add_product(B, du, dx_next);
            let P_next = &self.P[(k + 1) * nx * nx..(k + 2) * nx * nx];
            let dpi = &mut self.dpi[k * nx..(k + 1) * nx];
            dpi.copy_from_slice(&self.p[(k + 1) * nx..(k + 2) * nx]);
            add_product(P_next, dx_next, dpi);
        }
        // The rows' slacks and multipliers.
        for (i, row) in qp.rows.iter().enumerate() {
            let k = row.stage;
            let offset = qp.u_offset[k.min(N)];
            let dg: f64 = qp
                .entries(row)
                .iter()
                .map(|&(index, value)| {
                    value
                        * if index < nx {
                            self.dx[k * nx + index]
                        } else {
                            self.du[offset + index - nx]
                        }
                })
                .sum();
            (self.dt_hi[i], self.dlambda_hi[i]) = if row.hi.is_finite() {
                let (r, rc) = if refinement {
                    (0.0, 0.0)
                } else {
                    (self.r_hi[i], self.complementarity_hi(i, mode))
                };
                let dt = -r - dg;
                (dt, -(rc + self.lambda_hi[i] * dt) / self.t_hi[i])
            } else {
                (0.0, 0.0)
            };
            (self.dt_lo[i], self.dlambda_lo[i]) = if row.lo.is_finite() {
                let (r, rc) = if refinement {
                    (0.0, 0.0)
                } else {
                    (self.r_lo[i], self.complementarity_lo(i, mode))
                };
                let dt = -r + dg;
                (dt, -(rc + self.lambda_lo[i] * dt) / self.t_lo[i])
            } else {
                (0.0, 0.0)
            };
        }
    }

    /// One step of iterative refinement of the Newton step just computed: the
    /// stationarity rows' residual H·Δw + Gᵀ·Δλ + Jᵀ·Δπ + r_d (the factorisation's
    /// rounding, which grows with the rows' weights near the solution) solved for a
    /// correction with the same factorisation. The other rows hold by construction.
    fn refine(&mut self, qp: &StageQp) {
        stationarity(
            qp,
            Iterate {
                x: &self.dx,
                u: &self.du,
                pi: &self.dpi,
                lambda_lo: &self.dlambda_lo,
                lambda_hi: &self.dlambda_hi,
            },
            false,
            &mut self.refine_x,
            &mut self.refine_u,
        );
        for (residual, rd) in self.refine_x.iter_mut().zip(&self.rd_x) {
            *residual += rd;
        }
        for (residual, rd) in self.refine_u.iter_mut().zip(&self.rd_u) {
            *residual += rd;
        }
        self.saved_x.copy_from_slice(&self.dx);
        self.saved_u.copy_from_slice(&self.du);
        self.saved_pi.copy_from_slice(&self.dpi);
        // The affine step's t and λ are not needed again in this iteration.
        self.affine_t_lo.copy_from_slice(&self.dt_lo);
        self.affine_t_hi.copy_from_slice(&self.dt_hi);
        self.affine_lambda_lo.copy_from_slice(&self.dlambda_lo);
        self.affine_lambda_hi.copy_from_slice(&self.dlambda_hi);
        self.newton_step(qp, Newton::Refinement);
        let pairs: [(&mut Vec<f64>, &Vec<f64>); 7] = [
            (&mut self.dx, &self.saved_x),
            (&mut self.du, &self.saved_u),
            (&mut self.dpi, &self.saved_pi),
            (&mut self.dt_lo, &self.affine_t_lo),
            (&mut self.dt_hi, &self.affine_t_hi),
            (&mut self.dlambda_lo, &self.affine_lambda_lo),
            (&mut self.dlambda_hi, &self.affine_lambda_hi),
        ];
        add_scaled(pairs, 1.0);
    }

    /// The upper side's complementarity residual λ·t (− σμ + Δt_aff·Δλ_aff).
    #[inline]
    fn complementarity_hi(&self, i: usize, mode: Newton) -> f64 {
        let product = self.lambda_hi[i] * self.t_hi[i];
        match mode {
            Newton::Corrector(centre) => product + self.affine_t_hi[i] * self.affine_lambda_hi[i] - centre,
            Newton::Affine | Newton::Refinement => product,
        }
    }

    /// The lower side's complementarity residual.
    #[inline]
    fn complementarity_lo(&self, i: usize, mode: Newton) -> f64 {
        let product = self.lambda_lo[i] * self.t_lo[i];
        match mode {
            Newton::Corrector(centre) => product + self.affine_t_lo[i] * self.affine_lambda_lo[i] - centre,
            Newton::Affine | Newton::Refinement => product,
        }
    }

    /// The largest α ≤ 1 with t + α·Δt ≥ 0 and λ + α·Δλ ≥ 0 on every finite side.
    fn step_to_boundary(&self, qp: &StageQp) -> f64 {
        let mut alpha = 1.0_f64;
        let mut limit = |value: f64, change: f64| {
            if change < 0.0 {
                alpha = alpha.min(-value / change);
            }
        };
        for (i, row) in qp.rows.iter().enumerate() {
            if row.lo.is_finite() {
                limit(self.t_lo[i], self.dt_lo[i]);
                limit(self.lambda_lo[i], self.dlambda_lo[i]);
            }
            if row.hi.is_finite() {
                limit(self.t_hi[i], self.dt_hi[i]);
                limit(self.lambda_hi[i], self.dlambda_hi[i]);
            }
        }
        alpha
    }

    fn take_step(&mut self, alpha: f64) {
        let pairs: [(&mut Vec<f64>, &Vec<f64>); 7] = [
            (&mut self.x, &self.dx),
            (&mut self.u, &self.du),
            (&mut self.pi, &self.dpi),
            (&mut self.t_lo, &self.dt_lo),
            (&mut self.t_hi, &self.dt_hi),
            (&mut self.lambda_lo, &self.dlambda_lo),
            (&mut self.lambda_hi, &self.dlambda_hi),
        ];
        add_scaled(pairs, alpha);
    }
}

/// values += α·steps for each pair of the primal-dual vectors.
fn add_scaled(pairs: [(&mut Vec<f64>, &Vec<f64>); 7], alpha: f64) {
    for (values, steps) in pairs {
        for (value, step) in values.iter_mut().zip(steps.iter()) {
            *value += alpha * step;
        }
    }
}

/// Adds stage k's rows' w_i·c_i·c_iᵀ to its Hessian blocks: Q̃ (nx²), S̃ (nu × nx) and
/// R̃ (nu²).
fn add_row_weights(qp: &StageQp, k: usize, weight: &[f64], Q: &mut [f64], S: &mut [f64], R: &mut [f64]) {
    let (nx, nu) = (qp.nx, qp.nu(k));
    for i in qp.stage_rows[k].clone() {
        let w = weight[i];
        if w == 0.0 {
            continue;
        }
        let entries = qp.entries(&qp.rows[i]);
        for &(a, value_a) in entries {
            for &(c, value_c) in entries {
                let product = w * value_a * value_c;
                match (a < nx, c < nx) {
                    (true, true) => Q[a * nx + c] += product,
                    (false, true) => S[(a - nx) * nx + c] += product,
                    (false, false) => R[(a - nx) * nu + (c - nx)] += product,
                    (true, false) => {}
                }
            }
        }
    }
}

/// A primal-dual point (an iterate or a step): x, u, π and the rows' λ.
#[derive(Clone, Copy)]
struct Iterate<'a> {
    x: &'a [f64],
    u: &'a [f64],
    pi: &'a [f64],
    lambda_lo: &'a [f64],
    lambda_hi: &'a [f64],
}

/// The Lagrangian's gradient at `point` into `out_x` (N + 1 blocks; block 0 is not a
/// variable) and `out_u`: Q_k·x_k + S_kᵀ·u_k + A_kᵀ·π_{k+1} − π_k + Σ c_x·(λ_hi − λ_lo)
/// and S_k·x_k + R_k·u_k + B_kᵀ·π_{k+1} + Σ c_u·(λ_hi − λ_lo), with q_k and r_k if
/// `linear` (without them, the Newton system's stationarity rows applied to a step).
fn stationarity(qp: &StageQp, point: Iterate<'_>, linear: bool, out_x: &mut [f64], out_u: &mut [f64]) {
    let (N, nx) = (qp.horizon, qp.nx);
    for k in 0..=N {
        let x = &point.x[k * nx..(k + 1) * nx];
        let gx = &mut out_x[k * nx..(k + 1) * nx];
        gx.fill(0.0);
        add_product(qp.Q(k), x, gx);
        if linear {
            for (value, q) in gx.iter_mut().zip(qp.q(k)) {
                *value += q;
            }
        }
        if k > 0 {
            for (value, pi) in gx.iter_mut().zip(&point.pi[(k - 1) * nx..k * nx]) {
                *value -= pi;
            }
        }
        if k == N {
            break;
        }
        let inputs = qp.u_offset[k]..qp.u_offset[k + 1];
        let u = &point.u[inputs.clone()];
        let (S, R, A, B) = (qp.S(k), qp.R(k), qp.A(k), qp.B(k));
        let pi_next = &point.pi[k * nx..(k + 1) * nx];
        add_transposed_product(S, u, gx);
        add_transposed_product(A, pi_next, gx);
        let gu = &mut out_u[inputs];
        if linear {
            gu.copy_from_slice(qp.r(k));
        } else {
            gu.fill(0.0);
        }
        add_product(S, x, gu);
        add_transposed_product(B, pi_next, gu);
        add_product(R, u, gu);
    }
    for (i, row) in qp.rows.iter().enumerate() {
        let multiplier = point.lambda_hi[i] - point.lambda_lo[i];
        if multiplier != 0.0 {
            let k = row.stage;
            let offset = qp.u_offset[k.min(N)];
            for &(index, value) in qp.entries(row) {
                if index < nx {
                    out_x[k * nx + index] += multiplier * value;
                } else {
                    out_u[offset + index - nx] += multiplier * value;
                }
            }
        }
    }
}

// The products below run over whole rows (slices zipped, row-major), so that the
// compiler checks no index and vectorises the inner loops.

/// out += M·v for M of out.len() × v.len().
fn add_product(M: &[f64], v: &[f64], out: &mut [f64]) {
    if v.is_empty() {
        return;
    }
    for (value, row) in out.iter_mut().zip(M.chunks_exact(v.len())) {
        *value += row.iter().zip(v).map(|(m, v)| m * v).sum::<f64>();
    }
}

/// out += Mᵀ·v for M of v.len() × out.len().
fn add_transposed_product(M: &[f64], v: &[f64], out: &mut [f64]) {
    if out.is_empty() {
        return;
    }
    for (row, &scale) in M.chunks_exact(out.len()).zip(v) {
        for (value, m) in out.iter_mut().zip(row) {
            *value += m * scale;
        }
    }
}

/// out (x_columns × y_columns) += Xᵀ·Y for X and Y of the same number of rows.
fn add_transposed_multiply(X: &[f64], Y: &[f64], x_columns: usize, y_columns: usize, out: &mut [f64]) {
    if x_columns == 0 || y_columns == 0 {
        return;
    }
    for (x_row, y_row) in X.chunks_exact(x_columns).zip(Y.chunks_exact(y_columns)) {
        for (out_row, &scale) in out.chunks_exact_mut(y_columns).zip(x_row) {
            for (value, y) in out_row.iter_mut().zip(y_row) {
                *value += scale * y;
            }
        }
    }
}

/// out (rows × columns) = X (rows × inner) · Y (inner × columns).
fn multiply(X: &[f64], Y: &[f64], inner: usize, columns: usize, out: &mut [f64]) {
    out.fill(0.0);
    if inner == 0 || columns == 0 {
        return;
    }
    for (out_row, x_row) in out.chunks_exact_mut(columns).zip(X.chunks_exact(inner)) {
        add_transposed_product(Y, x_row, out_row);
    }
}

/// The Cholesky factor of the symmetric positive definite M (n × n) in place, lower
/// triangle (the upper is left as it was). False unless positive definite.
fn cholesky(M: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let mut diagonal = M[j * n + j];
        for l in 0..j {
            diagonal -= M[j * n + l] * M[j * n + l];
        }
        if !(diagonal > 0.0 && diagonal.is_finite()) {
            return false;
        }
        let diagonal = diagonal.sqrt();
        M[j * n + j] = diagonal;
        for i in j + 1..n {
            let mut value = M[i * n + j];
            for l in 0..j {
                value -= M[i * n + l] * M[j * n + l];
            }
            M[i * n + j] = value / diagonal;
        }
    }
    true
}

/// Solves L·Lᵀ·y = v in place for the factor of [`cholesky`].
fn cholesky_solve(L: &[f64], n: usize, v: &mut [f64]) {
    for i in 0..n {
        let mut value = v[i];
        for l in 0..i {
            value -= L[i * n + l] * v[l];
        }
        v[i] = value / L[i * n + i];
    }
    for i in (0..n).rev() {
        let mut value = v[i];
        for l in i + 1..n {
            value -= L[l * n + i] * v[l];
        }
        v[i] = value / L[i * n + i];
    }
}

/// max_i |values_i|.
fn largest(values: &[f64]) -> f64 {
    values.iter().fold(0.0_f64, |largest, value| largest.max(value.abs()))
}

/// The scale of the QP's gradients, offsets and finite bounds, for relative tolerances.
fn data_scale(qp: &StageQp) -> f64 {
    let bounds = qp
        .rows
        .iter()
        .flat_map(|row| [row.lo, row.hi])
        .filter(|value| value.is_finite())
        .fold(0.0_f64, |largest, value| largest.max(value.abs()));
    largest(&qp.q)
        .max(largest(&qp.r))
        .max(largest(&qp.b))
        .max(largest(&qp.x0))
        .max(bounds)
}

#[cfg(test)]
pub(crate) mod tests {
    use nalgebra::{DMatrix, DVector};

    use super::*;

    /// A seeded xorshift generator of numbers in [−1, 1).
    struct Random(u64);

    impl Random {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        }

        fn fill(&mut self, values: &mut [f64], scale: f64) {
            for value in values {
                *value = scale * self.next();
            }
        }
    }

    /// A random QP of horizon N with nx states, inputs of 1 … 3 per stage, a random
    /// positive semidefinite stage Hessian (R positive definite), dynamics of spectral
    /// radius about 1.3, and rows around a feasible trajectory: input bounds, state
    /// bounds, and general rows over states and inputs, with some sides infinite.
    fn random_qp(random: &mut Random, N: usize, nx: usize) -> StageQp {
        let nu: Vec<usize> = (0..N).map(|k| 1 + (k * 7 + nx) % 3).collect();
        let mut qp = StageQp::new(nx, &nu);
        random.fill(qp.x0_mut(), 1.0);
        for k in 0..=N {
            let size = nx + qp.nu(k);
            let root = DMatrix::from_fn(size, size, |_, _| random.next());
            let mut H = root.transpose() * &root * 0.5;
            for j in nx..size {
                H[(j, j)] += 0.1;
            }
            let (Q, S, R, q, r) = qp.cost_mut(k);
            for a in 0..nx {
                for c in 0..nx {
                    Q[a * nx + c] = H[(a, c)];
                }
            }
            let nu_k = size - nx;
            for j in 0..nu_k {
                for c in 0..nx {
                    S[j * nx + c] = H[(nx + j, c)];
                }
                for l in 0..nu_k {
                    R[j * nu_k + l] = H[(nx + j, nx + l)];
                }
            }
            random.fill(q, 3.0);
            random.fill(r, 3.0);
        }
        // A feasible trajectory, and rows around it.
        let mut x = qp.x0.clone();
        let mut trajectory = vec![x.clone()];
        let mut inputs = Vec::new();
        for k in 0..N {
            let nu_k = nu[k];
            let (A, B, b) = qp.dynamics_mut(k);
            random.fill(A, 1.3 / (nx as f64).sqrt());
            random.fill(B, 1.0);
            random.fill(b, 0.2);
            let mut u = vec![0.0; nu_k];
            random.fill(&mut u, 1.0);
            let next: Vec<f64> = (0..nx)
                .map(|i| {
                    b[i] + (0..nx).map(|j| A[i * nx + j] * x[j]).sum::<f64>()
                        + (0..nu_k).map(|j| B[i * nu_k + j] * u[j]).sum::<f64>()
                })
                .collect();
            inputs.push(u);
            x = next;
            trajectory.push(x.clone());
        }
        for k in 0..=N {
            let nu_k = qp.nu(k);
            let mut rows: Vec<(Vec<usize>, Vec<f64>)> = Vec::new();
            for j in 0..nu_k {
                rows.push((vec![nx + j], vec![1.0]));
            }
            if k > 0 {
                rows.push((vec![k % nx], vec![1.0]));
            }
            let general: Vec<usize> = (0..nx + nu_k).filter(|index| (index + k) % 2 == 0).collect();
            let coefficients: Vec<f64> = general.iter().map(|_| random.next()).collect();
            rows.push((general, coefficients));
            for (index, (indices, coefficients)) in rows.into_iter().enumerate() {
                let value: f64 = indices
                    .iter()
                    .zip(&coefficients)
                    .map(|(&i, c)| c * if i < nx { trajectory[k][i] } else { inputs[k][i - nx] })
                    .sum();
                let (below, above) = (0.05 + 0.3 * random.next().abs(), 0.05 + 0.3 * random.next().abs());
                let lo = if (index + k) % 5 == 4 {
                    f64::NEG_INFINITY
                } else {
                    value - below
                };
                let hi = if (index + k) % 7 == 6 {
                    f64::INFINITY
                } else {
                    value + above
                };
                let row = qp.add_row(k, &indices);
                qp.set_row(row, lo, hi, coefficients);
            }
        }
        qp
    }

    /// The dense form over z = (x_1 … x_N, u_0 … u_{N−1}): ½zᵀHz + fᵀz, equalities
    /// E·z = d, and the rows' values G·z + h0 (one row per QP row).
    struct Dense {
        H: DMatrix<f64>,
        f: DVector<f64>,
        E: DMatrix<f64>,
        d: DVector<f64>,
        G: DMatrix<f64>,
        h0: DVector<f64>,
    }

    fn dense(qp: &StageQp) -> Dense {
        let (N, nx) = (qp.horizon, qp.nx);
        let states = N * nx;
        let size = states + qp.inputs();
        let x_at = |k: usize| (k - 1) * nx;
        let u_at = |k: usize| states + qp.u_offset[k];
        let mut H = DMatrix::zeros(size, size);
        let mut f = DVector::zeros(size);
        let mut E = DMatrix::zeros(states, size);
        let mut d = DVector::zeros(states);
        let x0 = &qp.x0;
        for k in 0..=N {
            let nu = qp.nu(k);
            for a in 0..nx {
                if k > 0 {
                    f[x_at(k) + a] += qp.q(k)[a];
                    for c in 0..nx {
                        H[(x_at(k) + a, x_at(k) + c)] += qp.Q(k)[a * nx + c];
                    }
                }
            }
            if k == N {
                break;
            }
            let (S, R, r) = (qp.S(k), qp.R(k), qp.r(k));
            for j in 0..nu {
                f[u_at(k) + j] += r[j];
                for l in 0..nu {
                    H[(u_at(k) + j, u_at(k) + l)] += R[j * nu + l];
                }
                for c in 0..nx {
                    if k > 0 {
                        H[(u_at(k) + j, x_at(k) + c)] += S[j * nx + c];
                        H[(x_at(k) + c, u_at(k) + j)] += S[j * nx + c];
                    } else {
                        f[u_at(k) + j] += S[j * nx + c] * x0[c];
                    }
                }
            }
            // x_{k+1} − A·x_k − B·u_k = b_k.
            let (A, B, b) = (qp.A(k), qp.B(k), qp.b(k));
            for i in 0..nx {
                let equation = k * nx + i;
                E[(equation, x_at(k + 1) + i)] = 1.0;
                d[equation] = b[i];
                for j in 0..nx {
                    if k > 0 {
                        E[(equation, x_at(k) + j)] -= A[i * nx + j];
                    } else {
                        d[equation] += A[i * nx + j] * x0[j];
                    }
                }
                for j in 0..nu {
                    E[(equation, u_at(k) + j)] -= B[i * nu + j];
                }
            }
        }
        let mut G = DMatrix::zeros(qp.n_rows(), size);
        let mut h0 = DVector::zeros(qp.n_rows());
        for (i, row) in qp.rows.iter().enumerate() {
            for &(index, value) in qp.entries(row) {
                if index < nx {
                    if row.stage == 0 {
                        h0[i] += value * x0[index];
                    } else {
                        G[(i, x_at(row.stage) + index)] += value;
                    }
                } else {
                    G[(i, u_at(row.stage) + index - nx)] += value;
                }
            }
        }
        Dense { H, f, E, d, G, h0 }
    }

    /// The solver's solution as z.
    fn flat_solution(qp: &StageQp, solver: &RiccatiSolver) -> DVector<f64> {
        let (x, u) = solver.solution();
        let nx = qp.nx;
        DVector::from_iterator(qp.horizon * nx + qp.inputs(), x[nx..].iter().chain(u).copied())
    }

    /// Checks optimality independently: with the solver's active sides held as
    /// equalities, the dense KKT system (solved by LU) gives the same z, multipliers of
    /// the right sign, and a z within every row. By convexity that z is the optimum.
    pub(crate) fn assert_optimal(case: usize, qp: &StageQp, solver: &RiccatiSolver, tolerance: f64) -> usize {
        let problem = dense(qp);
        let z = flat_solution(qp, solver);
        // (row, +1 upper / −1 lower, bound) of the active sides.
        let mut active = Vec::new();
        for (i, row) in qp.rows.iter().enumerate() {
            let (lower, upper) = solver.active_sides(i);
            if lower {
                active.push((i, -1.0, row.lo));
            }
            if upper {
                active.push((i, 1.0, row.hi));
            }
        }
        let (size, equations) = (problem.H.nrows(), problem.E.nrows());
        let order = size + equations + active.len();
        let mut kkt = DMatrix::zeros(order, order);
        let mut rhs = DVector::zeros(order);
        kkt.view_mut((0, 0), (size, size)).copy_from(&problem.H);
        kkt.view_mut((0, size), (size, equations))
            .copy_from(&problem.E.transpose());
        kkt.view_mut((size, 0), (equations, size)).copy_from(&problem.E);
        rhs.rows_mut(0, size).copy_from(&(-&problem.f));
        rhs.rows_mut(size, equations).copy_from(&problem.d);
        for (slot, &(i, sign, bound)) in active.iter().enumerate() {
            let row = problem.G.row(i) * sign;
            kkt.view_mut((size + equations + slot, 0), (1, size)).copy_from(&row);
            kkt.view_mut((0, size + equations + slot), (size, 1))
                .copy_from(&row.transpose());
            rhs[size + equations + slot] = sign * (bound - problem.h0[i]);
        }
        // LU with one step of iterative refinement.
        let lu = kkt.clone().lu();
        let mut solution = lu.solve(&rhs).expect("the active set's KKT system is regular");
        let residual = &rhs - &kkt * &solution;
        solution += lu.solve(&residual).expect("regular");
        let weakest = (0..active.len())
            .map(|slot| solution[size + equations + slot])
            .fold(f64::INFINITY, f64::min);
        for index in 0..size {
            assert!(
                (solution[index] - z[index]).abs() <= tolerance * (1.0 + z[index].abs()),
                "case {case}: z[{index}] {} vs the KKT system's {} (weakest active multiplier {weakest:.1e})",
                z[index],
                solution[index]
            );
        }
        for slot in 0..active.len() {
            assert!(
                solution[size + equations + slot] >= -tolerance,
                "case {case}: a negative multiplier"
            );
        }
        let values = &problem.G * &z + &problem.h0;
        for (i, row) in qp.rows.iter().enumerate() {
            assert!(
                values[i] >= row.lo - tolerance && values[i] <= row.hi + tolerance,
                "case {case}: row {i} at {} outside [{}, {}]",
                values[i],
                row.lo,
                row.hi
            );
        }
        let dynamics = &problem.E * &z - &problem.d;
        assert!(
            dynamics.amax() <= tolerance,
            "case {case}: dynamics residual {}",
            dynamics.amax()
        );
        active.len()
    }

    #[test]
    fn random_qps_are_solved_to_their_kkt_points() {
        let mut random = Random(0x5eed_1234_abcd);
        let mut active = 0;
        for case in 0..120 {
            let (N, nx) = (1 + case % 9, 1 + case % 5);
            let qp = random_qp(&mut random, N, nx);
            let mut solver = RiccatiSolver::new(&qp);
            let outcome = solver.solve(&qp, 100, 1e-9);
            assert_eq!(outcome.status, SolveStatus::Optimal, "case {case}: {outcome:?}");
            assert!(outcome.violation <= 1e-9, "case {case}: {outcome:?}");
            // An interior point stands μ/λ off an active row's bound (μ ≤ 1e-12 here), so a
            // weakly active row moves z by more than μ: 5e-8 bounds it on these problems.
            active += assert_optimal(case, &qp, &solver, 5e-8);
        }
        assert!(active > 100, "the bounds bind: {active} active sides");
    }

    #[test]
    fn a_long_horizon_through_unstable_dynamics_is_solved() {
        // Spectral radius about 1.3 over 200 stages: the products of A reach 1e22.
        let mut random = Random(0xfeed_0042);
        let qp = random_qp(&mut random, 200, 4);
        let mut solver = RiccatiSolver::new(&qp);
        let outcome = solver.solve(&qp, 100, 1e-9);
        assert_eq!(outcome.status, SolveStatus::Optimal, "{outcome:?}");
        assert_optimal(0, &qp, &solver, 1e-8);
    }

    #[test]
    fn contradictory_rows_are_infeasible() {
        let mut qp = StageQp::new(1, &[1, 1]);
        qp.x0_mut()[0] = 1.0;
        for k in 0..=2 {
            let (Q, _, R, _, _) = qp.cost_mut(k);
            Q[0] = 1.0;
            if k < 2 {
                R[0] = 1.0;
            }
        }
        for k in 0..2 {
            let (A, B, _) = qp.dynamics_mut(k);
            A[0] = 1.0;
            B[0] = 1.0;
        }
        // x_1 = 1 + u_0 with |u_0| ≤ 1, but x_1 ≥ 5.
        let row = qp.add_row(0, &[1]);
        qp.set_row(row, -1.0, 1.0, [1.0]);
        let row = qp.add_row(1, &[0]);
        qp.set_row(row, 5.0, f64::INFINITY, [1.0]);
        let mut solver = RiccatiSolver::new(&qp);
        let outcome = solver.solve(&qp, 200, 1e-10);
        assert_ne!(outcome.status, SolveStatus::Optimal, "{outcome:?}");
        assert!(outcome.violation > 1.0, "{outcome:?}");
    }
}
