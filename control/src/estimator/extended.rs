//! The extended Kalman filter of a nonlinear session: the augmented state ξ = [s; d]
//! of the steady-state filter, d a constant disturbance on each input, predicted through
//! the RK4 map φ of the plant's nonlinear equations and corrected with the covariance
//! that it carries from sample to sample.
//!
//! ```text
//! ξ⁻ = [φ(ŝ, u + d̂); d̂],   P⁻ = A_e·P·A_eᵀ + Q_w,   A_e = [∂φ/∂s  ∂φ/∂u; 0  I] at (ŝ, u + d̂)
//! ```
//!
//! R is diagonal, so the measured values correct one at a time, which is the joint
//! update exactly: for each measured state i, with e_i its unit vector,
//!
//! ```text
//! S_i = P_ii + R_i,   k = P·e_i / S_i,   ξ ← ξ + k·(z_i − ξ_i),
//! P ← (I − k·e_iᵀ)·P·(I − k·e_iᵀ)ᵀ + R_i·k·kᵀ     (Joseph's form: P stays symmetric and positive)
//! ```
//!
//! The normalised innovation squared is that of the joint update, ν_i²/S_ii with
//! ν = z − C·ξ⁻ and S = C·P⁻·Cᵀ + R. P starts at P₀, the prior covariance of the
//! steady-state filter on the linearisation of φ at the session's reference point (the
//! cart's upright), to which the filter returns whenever it is held there.
//!
//! Covariances are n_e × n_e (n_e = n + m), row-major, in buffers of the filter's own:
//! a prediction and a correction allocate nothing.
#![allow(non_snake_case)]

use nalgebra::DMatrix;

use crate::nonlinear::Rk4Map;

/// The EKF's model and covariances; the state ξ is the [`super::Estimator`]'s.
#[derive(Debug, Clone)]
pub(super) struct ExtendedFilter {
    model: Rk4Map,
    /// n, m and n_e = n + m.
    n: usize,
    m: usize,
    ne: usize,
    /// Q_w's diagonal: the process noise of each state, then of each disturbance.
    process: Vec<f64>,
    /// R's diagonal, by measured value.
    measurement: Vec<f64>,
    /// P₀, P after the last committed measurement, P of the estimator's candidate.
    initial: Vec<f64>,
    committed: Vec<f64>,
    candidate: Vec<f64>,
    /// Buffers: A_e, A_e·P, a Joseph product, the gain k, φ's A and B, u + d̂.
    A_e: Vec<f64>,
    product: Vec<f64>,
    reduced: Vec<f64>,
    gain: Vec<f64>,
    A: Vec<f64>,
    B: Vec<f64>,
    input: Vec<f64>,
}

impl ExtendedFilter {
    /// Takes over `from`'s covariances, committed and candidate (a filter of the same
    /// dimensions).
    pub(super) fn carry_over(&mut self, from: &ExtendedFilter) {
        self.committed.copy_from_slice(&from.committed);
        self.candidate.copy_from_slice(&from.candidate);
    }

    /// A filter of `model` with the noise variances `process` (Q_w's diagonal) and
    /// `measurement` (R's), starting from the covariance `initial` (n_e × n_e).
    pub(super) fn new(model: Rk4Map, process: Vec<f64>, measurement: Vec<f64>, initial: &DMatrix<f64>) -> Self {
        let (n, m) = (model.n_states(), model.n_inputs());
        let ne = n + m;
        let initial: Vec<f64> = (0..ne * ne).map(|index| initial[(index / ne, index % ne)]).collect();
        Self {
            model,
            n,
            m,
            ne,
            process,
            measurement,
            committed: initial.clone(),
            candidate: initial.clone(),
            initial,
            A_e: vec![0.0; ne * ne],
            product: vec![0.0; ne * ne],
            reduced: vec![0.0; ne * ne],
            gain: vec![0.0; ne],
            A: vec![0.0; n * n],
            B: vec![0.0; n * m],
            input: vec![0.0; m],
        }
    }

    /// P of the candidate (n_e × n_e, row-major).
    pub(super) fn covariance(&self) -> DMatrix<f64> {
        DMatrix::from_row_slice(self.ne, self.ne, &self.candidate)
    }

    /// Starts the candidate's covariance at P₀.
    pub(super) fn initialise(&mut self) {
        self.candidate.copy_from_slice(&self.initial);
    }

    /// Starts the candidate's covariance at the committed one.
    pub(super) fn resume(&mut self) {
        self.candidate.copy_from_slice(&self.committed);
    }

    /// Makes the candidate's covariance the committed one.
    pub(super) fn commit(&mut self) {
        self.committed.copy_from_slice(&self.candidate);
    }

    /// Predicts ξ (n_e values) one sample on under the inputs `u`.
    pub(super) fn predict(&mut self, xi: &mut [f64], u: &[f64]) {
        let (n, m, ne) = (self.n, self.m, self.ne);
        for ((input, u), d) in self.input.iter_mut().zip(u).zip(&xi[n..]) {
            *input = u + d;
        }
        let (state, _) = xi.split_at_mut(n);
        // φ into the product buffer's first row, then into ξ.
        let next = &mut self.product[..n];
        self.model.linearise(state, &self.input, next, &mut self.A, &mut self.B);
        state.copy_from_slice(next);
        self.A_e.fill(0.0);
        for i in 0..n {
            self.A_e[i * ne..i * ne + n].copy_from_slice(&self.A[i * n..(i + 1) * n]);
            self.A_e[i * ne + n..(i + 1) * ne].copy_from_slice(&self.B[i * m..(i + 1) * m]);
        }
        for j in n..ne {
            self.A_e[j * ne + j] = 1.0;
        }
        let (A_e, P) = (&self.A_e, &self.candidate);
        for i in 0..ne {
            for j in 0..ne {
                self.product[i * ne + j] = (0..ne).map(|l| A_e[i * ne + l] * P[l * ne + j]).sum();
            }
        }
        for i in 0..ne {
            for j in 0..ne {
                let propagated: f64 = (0..ne).map(|l| self.product[i * ne + l] * A_e[j * ne + l]).sum();
                self.candidate[i * ne + j] = if i == j {
                    propagated + self.process[i]
                } else {
                    propagated
                };
            }
        }
        symmetrise(&mut self.candidate, ne);
    }

    /// Corrects ξ with the values `measured` of the states `indices`, writing each
    /// value's ν_i²/S_ii to `nis`.
    pub(super) fn correct(&mut self, xi: &mut [f64], indices: &[usize], measured: &[f64], nis: &mut [f64]) {
        let ne = self.ne;
        for (slot, (&index, &value)) in indices.iter().zip(measured).enumerate() {
            let innovation = value - xi[index];
            nis[slot] = innovation * innovation / (self.candidate[index * ne + index] + self.measurement[slot]);
        }
        for (slot, (&index, &value)) in indices.iter().zip(measured).enumerate() {
            let P = &self.candidate;
            let R = self.measurement[slot];
            let S = P[index * ne + index] + R;
            for i in 0..ne {
                self.gain[i] = P[i * ne + index] / S;
            }
            let innovation = value - xi[index];
            for (estimate, gain) in xi.iter_mut().zip(&self.gain) {
                *estimate += gain * innovation;
            }
            // (I − k·e_iᵀ)·P: row r loses k_r times row `index`.
            for r in 0..ne {
                for c in 0..ne {
                    self.reduced[r * ne + c] = P[r * ne + c] - self.gain[r] * P[index * ne + c];
                }
            }
            // …·(I − k·e_iᵀ)ᵀ: column c loses k_c times column `index`; then + R·k·kᵀ.
            let k = &self.gain;
            for r in 0..ne {
                for c in 0..ne {
                    self.candidate[r * ne + c] =
                        self.reduced[r * ne + c] - self.reduced[r * ne + index] * k[c] + R * k[r] * k[c];
                }
            }
            symmetrise(&mut self.candidate, ne);
        }
    }
}

/// P ← (P + Pᵀ)/2, against rounding.
fn symmetrise(P: &mut [f64], ne: usize) {
    for i in 0..ne {
        for j in i + 1..ne {
            let mean = 0.5 * (P[i * ne + j] + P[j * ne + i]);
            P[i * ne + j] = mean;
            P[j * ne + i] = mean;
        }
    }
}
