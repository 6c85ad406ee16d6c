//! Condensing: the QP of one SQP iteration in the forces alone.
//!
//! At the iterate (s_0 … s_N, F_0 … F_{N−1}) with A_k, B_k the sensitivities of φ at
//! (s_k, F_k) and c_k = φ(s_k, F_k) − s_{k+1} the shooting gaps, the linearised
//! dynamics Δs_{k+1} = A_k·Δs_k + B_k·ΔF_k + c_k give every node as
//!
//! ```text
//! Δs_k = Φ_k·Δs_0 + Γ_k·ΔF + d_k,   Φ_0 = I, Φ_{k+1} = A_k·Φ_k,
//!                                  d_0 = 0, d_{k+1} = A_k·d_k + c_k,
//!                                  Γ_{k+1} = A_k·Γ_k + B_k·e_kᵀ
//! ```
//!
//! The cost Σ_k (s_k + Δs_k − s_ref)ᵀ W_k (…) + Ts·R·Σ_k (F_k + ΔF_k)², with W_k = Ts·Q
//! (k < N) and Q_N (k = N), is quadratic already, so its Gauss–Newton Hessian is exact:
//! in the form ½·zᵀ·E·z + gᵀ·z,
//!
//! ```text
//! E = 2·(Σ_k Γ_kᵀ W_k Γ_k + Ts·R·I),   g = 2·Σ_k Γ_kᵀ W_k (s_k + d_k − s_ref,k + Φ_k·Δs_0) + 2·Ts·R·F
//! ```
//!
//! with each soft bound's slack adding 2ρ₂ to E's diagonal and ρ₁ to g. E is formed in
//! O(N²) by the backward recursion S_N = W_N, S_k = W_k + A_kᵀ·S_{k+1}·A_k, since for
//! i ≤ j, E_ij = 2·Γ_{j+1}[:, i]ᵀ·S_{j+1}·B_j. Everything but
//! Δs_0 = s_measured − s_0 and the reference is known before the Measurement arrives:
//! the preparation phase ([`Condensed::prepare`]) writes E, M and the parts g₀, ∂g/∂Δs_0
//! of g and b₀, ∂b/∂Δs_0 of b; the feedback phase ([`Condensed::feedback_terms`]) adds
//! Δs_0's and the reference's share in O(N²) and allocates nothing.
#![allow(non_snake_case)]
// The loops run over the subscripts of the formulas above.
#![allow(clippy::needless_range_loop)]

use nalgebra::DMatrix;

use super::model::{Linearisation, NX};
use super::problem::Problem;

/// The condensed QP and what the feedback phase needs to finish it.
#[derive(Debug, Clone)]
pub(super) struct Condensed {
    /// Γ by columns: column NX·k + i is row i of Γ_k, ∂Δs_k[i]/∂ΔF (N entries, those
    /// at or after k zero). N × NX·(N+1).
    pub(super) gamma_t: DMatrix<f64>,
    /// Φ_k, row-major (N+1).
    phi: Vec<[[f64; NX]; NX]>,
    /// d_k (N+1).
    offset: Vec<[f64; NX]>,
    /// The weighted residual W_k·(s_k + d_k) of every node by columns of Γ (NX·(N+1)),
    /// and W_k·Φ_k (NX·(N+1) × NX), the products g₀ and ∂g/∂Δs_0 are made of.
    weighted_residual: Vec<f64>,
    weighted_phi: DMatrix<f64>,
    /// E (unknowns × unknowns) and M (rows × unknowns).
    pub(super) E: DMatrix<f64>,
    pub(super) M: DMatrix<f64>,
    /// g at Δs_0 = 0 and a zero reference (unknowns); ∂g_F/∂Δs_0 (N × NX).
    g0: Vec<f64>,
    g_state: DMatrix<f64>,
    /// b at Δs_0 = 0 (rows); ∂b/∂Δs_0 per row (zero for the force and slack rows).
    b0: Vec<f64>,
    b_state: Vec<[f64; NX]>,
}

impl Condensed {
    /// Buffers for `problem`.
    pub(super) fn new(problem: &Problem) -> Self {
        let N = problem.horizon;
        let (unknowns, rows) = (problem.unknowns(), problem.rows());
        let mut M = DMatrix::zeros(rows, unknowns);
        // The constant rows: the force bounds and ε ≥ 0.
        if problem.u_bounds.is_some() {
            for k in 0..N {
                M[(k, k)] = -1.0;
                M[(N + k, k)] = 1.0;
            }
        }
        for slot in 0..problem.n_soft {
            M[(problem.slack_rows() + slot, N + slot)] = -1.0;
        }
        Self {
            gamma_t: DMatrix::zeros(N, NX * (N + 1)),
            phi: vec![[[0.0; NX]; NX]; N + 1],
            offset: vec![[0.0; NX]; N + 1],
            weighted_residual: vec![0.0; NX * (N + 1)],
            weighted_phi: DMatrix::zeros(NX * (N + 1), NX),
            E: DMatrix::zeros(unknowns, unknowns),
            M,
            g0: vec![0.0; unknowns],
            g_state: DMatrix::zeros(N, NX),
            b0: vec![0.0; rows],
            b_state: vec![[0.0; NX]; rows],
        }
    }

    /// The preparation phase's condensing of the iterate (`states`, `forces`) with its
    /// linearisation (`linear[k]` at node k) and gaps `gaps[k]` = c_k.
    pub(super) fn prepare(
        &mut self,
        problem: &Problem,
        states: &[[f64; NX]],
        forces: &[f64],
        linear: &[Linearisation],
        gaps: &[[f64; NX]],
    ) {
        let N = problem.horizon;
        // Φ, d and Γ node by node.
        self.gamma_t.fill(0.0);
        self.phi[0] = identity();
        self.offset[0] = [0.0; NX];
        for k in 0..N {
            let Linearisation { A, B, .. } = &linear[k];
            self.phi[k + 1] = multiply(A, &self.phi[k]);
            self.offset[k + 1] =
                std::array::from_fn(|i| (0..NX).map(|l| A[i][l] * self.offset[k][l]).sum::<f64>() + gaps[k][i]);
            let (before, after) = self
                .gamma_t
                .columns_range_pair_mut(..NX * (k + 1), NX * (k + 1)..NX * (k + 2));
            let mut next = after;
            for i in 0..NX {
                for l in 0..NX {
                    let coefficient = A[i][l];
                    if coefficient != 0.0 {
                        let source = before.column(NX * k + l);
                        let mut target = next.column_mut(i);
                        for j in 0..k {
                            target[j] += coefficient * source[j];
                        }
                    }
                }
                next[(k, i)] = B[i];
            }
        }

        // The weighted residuals and W_k·Φ_k.
        for k in 1..=N {
            let weights = problem.node_weights(k);
            for i in 0..NX {
                let column = NX * k + i;
                self.weighted_residual[column] = weights[i] * (states[k][i] + self.offset[k][i]);
                for l in 0..NX {
                    self.weighted_phi[(column, l)] = weights[i] * self.phi[k][i][l];
                }
            }
        }
        // E = 2·(Σ_k Γ_kᵀ W_k Γ_k + Ts·R·I) in O(N²) by the backward recursion
        // S_N = W_N, S_k = W_k + A_kᵀ·S_{k+1}·A_k: force j moves the nodes after it by
        // Γ_k[:, j] = A_{k−1}⋯A_{j+1}·B_j, so for i ≤ j
        // E_ij = 2·Σ_{k>j} Γ_k[:, i]ᵀ W_k Γ_k[:, j] = 2·Γ_{j+1}[:, i]ᵀ·(S_{j+1}·B_j).
        let mut S = diagonal(&problem.node_weights(N));
        for j in (0..N).rev() {
            let Linearisation { A, B, .. } = &linear[j];
            let v: [f64; NX] = std::array::from_fn(|i| (0..NX).map(|l| S[i][l] * B[l]).sum());
            let gamma = self.gamma_t.columns(NX * (j + 1), NX);
            for i in 0..=j {
                let entry = 2.0 * (0..NX).map(|l| gamma[(i, l)] * v[l]).sum::<f64>();
                self.E[(i, j)] = entry;
                self.E[(j, i)] = entry;
            }
            if j > 0 {
                let weights = problem.node_weights(j);
                let SA = multiply(&S, A);
                S = std::array::from_fn(|r| {
                    std::array::from_fn(|c| {
                        let propagated: f64 = (0..NX).map(|l| A[l][r] * SA[l][c]).sum();
                        if r == c { propagated + weights[r] } else { propagated }
                    })
                });
            }
        }
        let input_weight = 2.0 * problem.ts * problem.r;
        for k in 0..N {
            self.E[(k, k)] += input_weight;
        }
        // g₀ = 2·Γᵀ·(W·(s + d)) + 2·Ts·R·F and ∂g/∂Δs_0 = 2·Γᵀ·W·Φ.
        let mut g_forces = nalgebra::DVectorViewMut::from_slice(&mut self.g0[..N], N);
        g_forces.gemv(
            2.0,
            &self.gamma_t,
            &nalgebra::DVectorView::from_slice(&self.weighted_residual, NX * (N + 1)),
            0.0,
        );
        for (g, force) in self.g0[..N].iter_mut().zip(forces) {
            *g += input_weight * force;
        }
        self.g_state.gemm(2.0, &self.gamma_t, &self.weighted_phi, 0.0);
        for bound in &problem.bounds {
            if let Some((slot, penalty)) = bound.soft {
                self.E[(N + slot, N + slot)] = 2.0 * penalty.quadratic;
                self.g0[N + slot] = penalty.linear;
            }
        }

        // b₀, ∂b/∂Δs_0 and the rows of M that follow the linearisation.
        if let Some(bounds) = problem.u_bounds {
            for (k, force) in forces.iter().enumerate() {
                self.b0[k] = force - bounds.min;
                self.b0[N + k] = bounds.max - force;
            }
        }
        for (index, bound) in problem.bounds.iter().enumerate() {
            let first = problem.bound_rows(index);
            let i = bound.state;
            for k in 1..=N {
                let (lower, upper) = (first + k - 1, first + N + k - 1);
                let predicted = states[k][i] + self.offset[k][i];
                self.b0[lower] = predicted - bound.bounds.min;
                self.b0[upper] = bound.bounds.max - predicted;
                self.b_state[lower] = self.phi[k][i];
                self.b_state[upper] = self.phi[k][i].map(|value| -value);
                let gamma = self.gamma_t.column(NX * k + i);
                for j in 0..N {
                    self.M[(lower, j)] = -gamma[j];
                    self.M[(upper, j)] = gamma[j];
                }
                if let Some((slot, _)) = bound.soft {
                    self.M[(lower, N + slot)] = -1.0;
                    self.M[(upper, N + slot)] = -1.0;
                }
            }
        }
    }

    /// The feedback phase's g and b for Δs_0 = `initial_gap` and the reference of x at
    /// the nodes, `reference(k)` for k = 1 … N. Allocates nothing.
    pub(super) fn feedback_terms(
        &self,
        problem: &Problem,
        initial_gap: &[f64; NX],
        reference: impl Fn(usize) -> f64,
        g: &mut [f64],
        b: &mut [f64],
    ) {
        let N = problem.horizon;
        g.copy_from_slice(&self.g0);
        for (j, g) in g[..N].iter_mut().enumerate() {
            for (l, gap) in initial_gap.iter().enumerate() {
                *g += self.g_state[(j, l)] * gap;
            }
        }
        // s_ref = [r_k, 0, 0, 0]: g_F −= 2·Σ_k W_k[0]·r_k·(row 0 of Γ_k).
        for k in 1..=N {
            let shift = 2.0 * problem.node_weights(k)[0] * reference(k);
            if shift != 0.0 {
                let gamma = self.gamma_t.column(NX * k);
                for (g, coefficient) in g[..k].iter_mut().zip(gamma.iter()) {
                    *g -= shift * coefficient;
                }
            }
        }
        for ((b, b0), sensitivity) in b.iter_mut().zip(&self.b0).zip(&self.b_state) {
            *b = b0 + (0..NX).map(|l| sensitivity[l] * initial_gap[l]).sum::<f64>();
        }
    }
}

fn identity() -> [[f64; NX]; NX] {
    diagonal(&[1.0; NX])
}

fn diagonal(entries: &[f64; NX]) -> [[f64; NX]; NX] {
    std::array::from_fn(|i| std::array::from_fn(|j| if i == j { entries[i] } else { 0.0 }))
}

fn multiply(a: &[[f64; NX]; NX], b: &[[f64; NX]; NX]) -> [[f64; NX]; NX] {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..NX).map(|l| a[i][l] * b[l][j]).sum()))
}
