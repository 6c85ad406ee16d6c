//! The extended Kalman filter of a nonlinear session: the augmented state ξ = [s; d]
//! of the steady-state filter, d a constant force disturbance, predicted through the
//! RK4 map φ of the cart's nonlinear equations (5)–(6) and corrected with the
//! covariance that it carries from sample to sample.
//!
//! ```text
//! ξ⁻ = [φ(ŝ, u + d̂); d̂],   P⁻ = A_e·P·A_eᵀ + Q_w,   A_e = [∂φ/∂s  ∂φ/∂F; 0  1] at (ŝ, u + d̂)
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
//! steady-state filter on the upright linearisation of φ, to which the filter returns
//! whenever it is held there.
#![allow(non_snake_case)]

use crate::nonlinear::model::{CartModel, NX};

/// The augmented state's size: the cart's four states and the force disturbance.
pub(super) const NE: usize = NX + 1;

/// A covariance of ξ, by rows.
pub(super) type Covariance = [[f64; NE]; NE];

/// The EKF's model and covariances; the state ξ is the [`super::Estimator`]'s.
#[derive(Debug, Clone)]
pub(super) struct ExtendedFilter {
    model: CartModel,
    /// Q_w's diagonal: the process noise of each state, then of the disturbance.
    process: [f64; NE],
    /// R's diagonal, by measured value.
    measurement: Vec<f64>,
    /// P₀.
    initial: Covariance,
    /// P after the last committed measurement.
    committed: Covariance,
    /// P of the estimator's candidate.
    candidate: Covariance,
}

impl ExtendedFilter {
    /// A filter of `model` with the noise variances `process` (Q_w's diagonal) and
    /// `measurement` (R's), starting from the covariance `initial`.
    pub(super) fn new(model: CartModel, process: [f64; NE], measurement: Vec<f64>, initial: Covariance) -> Self {
        Self {
            model,
            process,
            measurement,
            initial,
            committed: initial,
            candidate: initial,
        }
    }

    /// P of the candidate.
    pub(super) fn covariance(&self) -> &Covariance {
        &self.candidate
    }

    /// Starts the candidate's covariance at P₀.
    pub(super) fn initialise(&mut self) {
        self.candidate = self.initial;
    }

    /// Starts the candidate's covariance at the committed one.
    pub(super) fn resume(&mut self) {
        self.candidate = self.committed;
    }

    /// Makes the candidate's covariance the committed one.
    pub(super) fn commit(&mut self) {
        self.committed = self.candidate;
    }

    /// Predicts ξ (NE values) one sample on under the force `u`.
    pub(super) fn predict(&mut self, xi: &mut [f64], u: f64) {
        let state: [f64; NX] = std::array::from_fn(|i| xi[i]);
        let linearisation = self.model.linearise(&state, u + xi[NX]);
        xi[..NX].copy_from_slice(&linearisation.next);
        let mut A_e = [[0.0; NE]; NE];
        for ((row, A_row), B_entry) in A_e.iter_mut().zip(&linearisation.A).zip(&linearisation.B) {
            row[..NX].copy_from_slice(A_row);
            row[NX] = *B_entry;
        }
        A_e[NX][NX] = 1.0;
        let P = &self.candidate;
        let AP: Covariance =
            std::array::from_fn(|i| std::array::from_fn(|j| (0..NE).map(|l| A_e[i][l] * P[l][j]).sum()));
        self.candidate = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                let propagated: f64 = (0..NE).map(|l| AP[i][l] * A_e[j][l]).sum();
                if i == j {
                    propagated + self.process[i]
                } else {
                    propagated
                }
            })
        });
        symmetrise(&mut self.candidate);
    }

    /// Corrects ξ with the values `measured` of the states `indices`, writing each
    /// value's ν_i²/S_ii to `nis`.
    pub(super) fn correct(&mut self, xi: &mut [f64], indices: &[usize], measured: &[f64], nis: &mut [f64]) {
        for (slot, (&index, &value)) in indices.iter().zip(measured).enumerate() {
            let innovation = value - xi[index];
            nis[slot] = innovation * innovation / (self.candidate[index][index] + self.measurement[slot]);
        }
        for (slot, (&index, &value)) in indices.iter().zip(measured).enumerate() {
            let P = &self.candidate;
            let R = self.measurement[slot];
            let S = P[index][index] + R;
            let k: [f64; NE] = std::array::from_fn(|i| P[i][index] / S);
            let innovation = value - xi[index];
            for (estimate, gain) in xi.iter_mut().zip(&k) {
                *estimate += gain * innovation;
            }
            // (I − k·e_iᵀ)·P: row r loses k_r times row `index`.
            let reduced: Covariance = std::array::from_fn(|r| std::array::from_fn(|c| P[r][c] - k[r] * P[index][c]));
            // …·(I − k·e_iᵀ)ᵀ: column c loses k_c times column `index`; then + R·k·kᵀ.
            self.candidate = std::array::from_fn(|r| {
                std::array::from_fn(|c| reduced[r][c] - reduced[r][index] * k[c] + R * k[r] * k[c])
            });
            symmetrise(&mut self.candidate);
        }
    }
}

/// P ← (P + Pᵀ)/2, against rounding.
fn symmetrise(P: &mut Covariance) {
    *P = std::array::from_fn(|i| std::array::from_fn(|j| 0.5 * (P[i][j] + P[j][i])));
}
