//! Condensing: the QP of one SQP iteration in the inputs alone.
//!
//! At the iterate (s_0 … s_N, u_0 … u_{N−1}) with A_k, B_k the sensitivities of φ at
//! (s_k, u_k) and c_k = φ(s_k, u_k) − s_{k+1} the shooting gaps, the linearised
//! dynamics Δs_{k+1} = A_k·Δs_k + B_k·Δu_k + c_k give every node as
//!
//! ```text
//! Δs_k = Φ_k·Δs_0 + Γ_k·ΔU + d_k,   Φ_0 = I, Φ_{k+1} = A_k·Φ_k,
//!                                  d_0 = 0, d_{k+1} = A_k·d_k + c_k,
//!                                  Γ_{k+1} = A_k·Γ_k + B_k·E_kᵀ
//! ```
//!
//! (ΔU = [Δu_0; …; Δu_{N−1}], E_k selecting Δu_k). The cost
//! Σ_k (s_k + Δs_k − s_ref)ᵀ W_k (…) + Ts·Σ_k [(u_k + Δu_k − u_ref)ᵀR(…) + (Δ of u_k − u_{k−1})ᵀR_Δ(…)],
//! with W_k = Ts·Q (k < N) and Q_N (k = N), is quadratic already, so its Gauss–Newton
//! Hessian is exact: in the form ½·zᵀ·E·z + gᵀ·z,
//!
//! ```text
//! E = 2·(Σ_k Γ_kᵀ W_k Γ_k + Ts·(I ⊗ R) + Ts·Dᵀ(I ⊗ R_Δ)D)
//! g = 2·Σ_k Γ_kᵀ W_k (s_k + d_k − s_ref,k + Φ_k·Δs_0) + 2·Ts·(I ⊗ R)(U − U_ref) + 2·Ts·Dᵀ(I ⊗ R_Δ)(D·U − u_{−1} e_0)
//! ```
//!
//! (D the first difference of the inputs, u_{−1} the input applied last), with each soft
//! bound's slack adding 2ρ₂ to E's diagonal and ρ₁ to g. E is formed in O(N²) by the
//! backward recursion S_N = W_N, S_k = W_k + A_kᵀ·S_{k+1}·A_k, since for an input i of
//! a node at or before j, E_{i,(j,c)} = 2·Γ_{j+1}[:, i]ᵀ·S_{j+1}·B_j[:, c]. Everything but
//! Δs_0 = s_measured − s_0, u_{−1} and the reference is known before the Measurement
//! arrives: the preparation phase ([`Condensed::prepare`]) writes E, M and the parts g₀,
//! ∂g/∂Δs_0 of g and b₀, ∂b/∂Δs_0 of b; the feedback phase
//! ([`Condensed::feedback_terms`]) adds Δs_0's, u_{−1}'s and the reference's share in
//! O(N²) and allocates nothing.
#![allow(non_snake_case)]
// The loops run over the subscripts of the formulas above.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, DVectorView, DVectorViewMut};

use super::Linearisations;
use super::problem::Problem;

/// The condensed QP and what the feedback phase needs to finish it.
#[derive(Debug, Clone)]
pub(super) struct Condensed {
    /// Γ by columns: column n·k + i is row i of Γ_k, ∂Δs_k[i]/∂ΔU (N·m entries, those
    /// of the inputs at or after node k zero). N·m × n·(N+1).
    pub(super) gamma_t: DMatrix<f64>,
    /// Φ_k, row-major (N+1 blocks of n × n).
    phi: Vec<f64>,
    /// d_k (N+1 blocks of n).
    offset: Vec<f64>,
    /// The weighted residual W_k·(s_k + d_k) of every node by columns of Γ (n·(N+1)),
    /// and W_k·Φ_k (n·(N+1) × n), the products g₀ and ∂g/∂Δs_0 are made of.
    weighted_residual: Vec<f64>,
    weighted_phi: DMatrix<f64>,
    /// E (unknowns × unknowns) and M (rows × unknowns).
    pub(super) E: DMatrix<f64>,
    pub(super) M: DMatrix<f64>,
    /// g at Δs_0 = 0, u_{−1} = 0 and a zero reference (unknowns); ∂g_U/∂Δs_0 (N·m × n).
    g0: Vec<f64>,
    g_state: DMatrix<f64>,
    /// b at Δs_0 = 0 (rows); ∂b/∂Δs_0 (rows × n, row-major; zero for the input and
    /// slack rows).
    b0: Vec<f64>,
    b_state: Vec<f64>,
    /// The QP's scales: of each unknown (an input change's, 1 for a slack) and of each
    /// row (1 / the input's or the bounded state's scale, 1 for a slack's row).
    column_scale: Vec<f64>,
    row_scale: Vec<f64>,
    /// The recursion's S (n × n), S·A, and S·B_j's column (n).
    S: Vec<f64>,
    SA: Vec<f64>,
    SB: Vec<f64>,
    /// A path row's coefficients of the input changes (N·m).
    path_row: Vec<f64>,
}

impl Condensed {
    /// Buffers for `problem`.
    pub(super) fn new(problem: &Problem) -> Self {
        let (N, n) = (problem.horizon, problem.n);
        let inputs = problem.inputs();
        let (unknowns, rows) = (problem.unknowns(), problem.rows());
        let mut M = DMatrix::zeros(rows, unknowns);
        // The constant rows: the input bounds and ε ≥ 0.
        if problem.u_bounds.is_some() {
            for i in 0..inputs {
                M[(i, i)] = -1.0;
                M[(inputs + i, i)] = 1.0;
            }
        }
        for slot in 0..problem.n_soft {
            M[(problem.slack_rows() + slot, inputs + slot)] = -1.0;
        }
        let mut column_scale = vec![1.0; unknowns];
        let mut row_scale = vec![1.0; rows];
        for (index, scale) in column_scale[..inputs].iter_mut().enumerate() {
            *scale = problem.input_scale[index % problem.m];
        }
        if problem.u_bounds.is_some() {
            for index in 0..inputs {
                let scale = 1.0 / column_scale[index];
                row_scale[index] = scale;
                row_scale[inputs + index] = scale;
            }
        }
        for (index, bound) in problem.bounds.iter().enumerate() {
            let first = problem.bound_rows(index);
            row_scale[first..first + 2 * N].fill(1.0 / problem.state_scale[bound.state]);
        }
        Self {
            column_scale,
            row_scale,
            gamma_t: DMatrix::zeros(inputs, n * (N + 1)),
            phi: vec![0.0; n * n * (N + 1)],
            offset: vec![0.0; n * (N + 1)],
            weighted_residual: vec![0.0; n * (N + 1)],
            weighted_phi: DMatrix::zeros(n * (N + 1), n),
            E: DMatrix::zeros(unknowns, unknowns),
            M,
            g0: vec![0.0; unknowns],
            g_state: DMatrix::zeros(inputs, n),
            b0: vec![0.0; rows],
            b_state: vec![0.0; rows * n],
            S: vec![0.0; n * n],
            SA: vec![0.0; n * n],
            SB: vec![0.0; n],
            path_row: vec![0.0; inputs],
        }
    }

    /// The preparation phase's condensing of the iterate (`states`, N + 1 blocks of n;
    /// `inputs`, N blocks of m) with its linearisation.
    pub(super) fn prepare(&mut self, problem: &Problem, states: &[f64], inputs: &[f64], linear: &Linearisations) {
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        // Φ, d and Γ node by node.
        self.gamma_t.fill(0.0);
        self.phi[..n * n].fill(0.0);
        for i in 0..n {
            self.phi[i * n + i] = 1.0;
        }
        self.offset[..n].fill(0.0);
        for k in 0..N {
            let (A, B, gap) = (linear.A(k), linear.B(k), linear.gap(k));
            let (phi_before, phi_after) = self.phi.split_at_mut(n * n * (k + 1));
            let (phi_k, phi_next) = (&phi_before[n * n * k..], &mut phi_after[..n * n]);
            let (offset_before, offset_after) = self.offset.split_at_mut(n * (k + 1));
            let (offset_k, offset_next) = (&offset_before[n * k..], &mut offset_after[..n]);
            for i in 0..n {
                let A_row = &A[i * n..(i + 1) * n];
                for c in 0..n {
                    phi_next[i * n + c] = (0..n).map(|l| A_row[l] * phi_k[l * n + c]).sum();
                }
                offset_next[i] = (0..n).map(|l| A_row[l] * offset_k[l]).sum::<f64>() + gap[i];
            }
            let (before, after) = self
                .gamma_t
                .columns_range_pair_mut(..n * (k + 1), n * (k + 1)..n * (k + 2));
            let mut next = after;
            for i in 0..n {
                for l in 0..n {
                    let coefficient = A[i * n + l];
                    if coefficient != 0.0 {
                        let source = before.column(n * k + l);
                        let mut target = next.column_mut(i);
                        for j in 0..k * m {
                            target[j] += coefficient * source[j];
                        }
                    }
                }
                for c in 0..m {
                    next[(k * m + c, i)] = B[i * m + c];
                }
            }
        }

        // The weighted residuals and W_k·Φ_k.
        for k in 1..=N {
            let weights = problem.node_weights(k);
            for i in 0..n {
                let column = n * k + i;
                self.weighted_residual[column] = weights[i] * (states[column] + self.offset[column]);
                for l in 0..n {
                    self.weighted_phi[(column, l)] = weights[i] * self.phi[n * n * k + i * n + l];
                }
            }
        }
        // E = 2·(Σ_k Γ_kᵀ W_k Γ_k + …) in O(N²) by the backward recursion
        // S_N = W_N, S_k = W_k + A_kᵀ·S_{k+1}·A_k: input (j, c) moves the nodes after j
        // by Γ_k[:, (j, c)] = A_{k−1}⋯A_{j+1}·B_j[:, c], so for an input i at or before j
        // E_{i,(j,c)} = 2·Σ_{k>j} Γ_k[:, i]ᵀ W_k Γ_k[:, (j,c)] = 2·Γ_{j+1}[:, i]ᵀ·(S_{j+1}·B_j[:, c]).
        self.S.fill(0.0);
        for (i, weight) in problem.node_weights(N).iter().enumerate() {
            self.S[i * n + i] = *weight;
        }
        for j in (0..N).rev() {
            let (A, B) = (linear.A(j), linear.B(j));
            let gamma = self.gamma_t.columns(n * (j + 1), n);
            for c in 0..m {
                for i in 0..n {
                    self.SB[i] = (0..n).map(|l| self.S[i * n + l] * B[l * m + c]).sum();
                }
                let column = j * m + c;
                for i in 0..(j + 1) * m {
                    let entry = 2.0 * (0..n).map(|l| gamma[(i, l)] * self.SB[l]).sum::<f64>();
                    self.E[(i, column)] = entry;
                    self.E[(column, i)] = entry;
                }
            }
            if j > 0 {
                let weights = problem.node_weights(j);
                for r in 0..n {
                    for c in 0..n {
                        self.SA[r * n + c] = (0..n).map(|l| self.S[r * n + l] * A[l * n + c]).sum();
                    }
                }
                for r in 0..n {
                    for c in 0..n {
                        let propagated: f64 = (0..n).map(|l| A[l * n + r] * self.SA[l * n + c]).sum();
                        self.S[r * n + c] = if r == c { propagated + weights[r] } else { propagated };
                    }
                }
            }
        }
        // The inputs' own terms: 2·Ts·R on the diagonal, 2·Ts·R_Δ·DᵀD.
        let ts = problem.ts;
        for k in 0..N {
            for c in 0..m {
                let index = k * m + c;
                let rate = 2.0 * ts * problem.r_rate[c];
                self.E[(index, index)] += 2.0 * ts * problem.r[c] + rate;
                if k + 1 < N {
                    self.E[(index, index)] += rate;
                }
                if k > 0 {
                    self.E[(index, index - m)] -= rate;
                    self.E[(index - m, index)] -= rate;
                }
            }
        }
        // g₀ = 2·Γᵀ·(W·(s + d)) + 2·Ts·R·(U − U_ref) + 2·Ts·R_Δ·Dᵀ·D·U and
        // ∂g/∂Δs_0 = 2·Γᵀ·W·Φ.
        let count = problem.inputs();
        let mut g_inputs = DVectorViewMut::from_slice(&mut self.g0[..count], count);
        g_inputs.gemv(
            2.0,
            &self.gamma_t,
            &DVectorView::from_slice(&self.weighted_residual, n * (N + 1)),
            0.0,
        );
        for (index, u) in inputs.iter().enumerate() {
            let c = index % m;
            self.g0[index] += 2.0
                * ts
                * (problem.r[c] * (u - problem.u_ref[c]) + problem.r_rate[c] * problem.rate_product(inputs, index));
        }
        self.g_state.gemm(2.0, &self.gamma_t, &self.weighted_phi, 0.0);
        for (slot, penalty) in problem.soft_bounds() {
            self.E[(count + slot, count + slot)] = 2.0 * penalty.quadratic;
            self.g0[count + slot] = penalty.linear;
        }

        // b₀, ∂b/∂Δs_0 and the rows of M that follow the linearisation.
        if let Some(bounds) = &problem.u_bounds {
            for (index, u) in inputs.iter().enumerate() {
                let bound = bounds[index % m];
                self.b0[index] = u - bound.min;
                self.b0[count + index] = bound.max - u;
            }
        }
        for (index, bound) in problem.bounds.iter().enumerate() {
            let first = problem.bound_rows(index);
            let i = bound.state;
            for k in 1..=N {
                let (lower, upper) = (first + k - 1, first + N + k - 1);
                let predicted = states[n * k + i] + self.offset[n * k + i];
                self.b0[lower] = predicted - bound.bounds.min;
                self.b0[upper] = bound.bounds.max - predicted;
                let phi_row = &self.phi[n * n * k + i * n..n * n * k + (i + 1) * n];
                for l in 0..n {
                    self.b_state[lower * n + l] = phi_row[l];
                    self.b_state[upper * n + l] = -phi_row[l];
                }
                let gamma = self.gamma_t.column(n * k + i);
                for j in 0..count {
                    self.M[(lower, j)] = -gamma[j];
                    self.M[(upper, j)] = gamma[j];
                }
                if let Some((slot, _)) = bound.soft {
                    self.M[(lower, count + slot)] = -1.0;
                    self.M[(upper, count + slot)] = -1.0;
                }
            }
        }
        // A path row at node k: h + H_x·Δs_k + H_u·Δu_k with Δs_k = Φ_k·Δs_0 + Γ_k·ΔU + d_k.
        for (index, row) in problem.path.iter().enumerate() {
            let first = problem.path_rows(index);
            for node in 0..N {
                let k = row.first_node + node;
                let (lower, upper) = (first + node, first + N + node);
                let (h, h_x, h_u) = linear.path(k, index);
                let offset = &self.offset[n * k..n * (k + 1)];
                let predicted = h + h_x.iter().zip(offset).map(|(a, b)| a * b).sum::<f64>();
                self.b0[lower] = predicted - row.bounds.min;
                self.b0[upper] = row.bounds.max - predicted;
                let phi = &self.phi[n * n * k..n * n * (k + 1)];
                for l in 0..n {
                    let sensitivity: f64 = (0..n).map(|i| h_x[i] * phi[i * n + l]).sum();
                    self.b_state[lower * n + l] = sensitivity;
                    self.b_state[upper * n + l] = -sensitivity;
                }
                // H_x·Γ_k: the inputs before node k move s_k.
                let coefficients = &mut self.path_row[..count];
                coefficients.fill(0.0);
                for (i, &weight) in h_x.iter().enumerate() {
                    if weight != 0.0 {
                        let gamma = self.gamma_t.column(n * k + i);
                        for (coefficient, entry) in coefficients[..k * m].iter_mut().zip(gamma.iter()) {
                            *coefficient += weight * entry;
                        }
                    }
                }
                if k < N {
                    coefficients[k * m..(k + 1) * m].copy_from_slice(h_u);
                }
                for (j, &coefficient) in coefficients.iter().enumerate() {
                    self.M[(lower, j)] = -coefficient;
                    self.M[(upper, j)] = coefficient;
                }
                if let Some((slot, _)) = row.soft {
                    self.M[(lower, count + slot)] = -1.0;
                    self.M[(upper, count + slot)] = -1.0;
                }
            }
        }
        self.scale(problem);
    }

    /// The feedback phase's g and b for Δs_0 = `initial_gap`, the input applied last
    /// `previous_input` (u_{−1}) and the target `target(k, i)` of state i at the nodes
    /// k = 1 … N. Allocates nothing.
    pub(super) fn feedback_terms(
        &self,
        problem: &Problem,
        initial_gap: &[f64],
        previous_input: &[f64],
        target: impl Fn(usize, usize) -> f64,
        g: &mut [f64],
        b: &mut [f64],
    ) {
        let (N, n, m) = (problem.horizon, problem.n, problem.m);
        g.copy_from_slice(&self.g0);
        let gap = DVectorView::from_slice(initial_gap, n);
        DVectorViewMut::from_slice(&mut g[..N * m], N * m).gemv(1.0, &self.g_state, &gap, 1.0);
        // g_U −= 2·Σ_k Γ_kᵀ·W_k·s_ref,k.
        for k in 1..=N {
            let weights = problem.node_weights(k);
            for i in 0..n {
                let shift = 2.0 * weights[i] * target(k, i);
                if shift != 0.0 {
                    let gamma = self.gamma_t.column(n * k + i);
                    for (g, coefficient) in g[..k * m].iter_mut().zip(gamma.iter()) {
                        *g -= shift * coefficient;
                    }
                }
            }
        }
        // The first change is measured from u_{−1}.
        for c in 0..m {
            g[c] -= 2.0 * problem.ts * problem.r_rate[c] * previous_input[c];
        }
        for (((b, b0), sensitivity), scale) in b
            .iter_mut()
            .zip(&self.b0)
            .zip(self.b_state.chunks_exact(n))
            .zip(&self.row_scale)
        {
            *b = (b0 + sensitivity.iter().zip(initial_gap).map(|(s, gap)| s * gap).sum::<f64>()) * scale;
        }
        for (g, scale) in g.iter_mut().zip(&self.column_scale) {
            *g *= scale;
        }
    }

    /// The QP in the scaled unknowns z̃ = C⁻¹·z and rows R·M: E ← C·E·C and the rows of
    /// the state bounds and path constraints R·M·C (a path row's scale is 1; the input
    /// and slack rows are ±1 before and after, since an input row's scale is 1 / its
    /// input's). With no scaling it changes nothing.
    fn scale(&mut self, problem: &Problem) {
        if self
            .column_scale
            .iter()
            .chain(&self.row_scale)
            .all(|&scale| scale == 1.0)
        {
            return;
        }
        let unknowns = self.column_scale.len();
        for j in 0..unknowns {
            for i in 0..unknowns {
                self.E[(i, j)] *= self.column_scale[i] * self.column_scale[j];
            }
        }
        let first = problem.bound_rows(0);
        for j in 0..unknowns {
            for row in first..self.M.nrows() {
                self.M[(row, j)] *= self.row_scale[row] * self.column_scale[j];
            }
        }
    }

    /// The QP's solution in the unscaled unknowns: z = C·z̃.
    pub(super) fn unscale(&self, z: &mut [f64]) {
        for (value, scale) in z.iter_mut().zip(&self.column_scale) {
            *value *= scale;
        }
    }
}
