//! Analysis of the unconstrained receding-horizon law.
//!
//! Without constraints, only the first move of ΔU = (ΦᵀΦ + R)⁻¹·Φᵀ·(R̄s·r(k) − F·x(k))
//! (eq. 17) is applied, so Δu(k) = K_y·r(k) − K_mpc·x_aug(k) with
//!
//! ```text
//! K_y   = first row of (ΦᵀΦ + R)⁻¹·Φᵀ·R̄s,     R̄s = [1 … 1]ᵀ (np)
//! K_mpc = first row of (ΦᵀΦ + R)⁻¹·Φᵀ·F
//! ```
//!
//! and the closed loop of the augmented model is x_aug(k+1) = (A − B·K_mpc)·x_aug(k) +
//! B·K_y·r(k). It is stable when the spectral radius of A − B·K_mpc is below 1.
#![allow(non_snake_case)]

use nalgebra::{DMatrix, DVector, RowDVector};
pub use zmpc_proto::Gains;

/// Computes K_y and K_mpc from (ΦᵀΦ + R)⁻¹, Φ and F.
pub fn unconstrained_gains(hessian_inverse: &DMatrix<f64>, phi: &DMatrix<f64>, F: &DMatrix<f64>) -> Gains {
    // First row of (ΦᵀΦ + R)⁻¹·Φᵀ.
    let first_row: RowDVector<f64> = hessian_inverse.row(0) * phi.transpose();
    let ky = first_row.sum();
    let kmpc = (&first_row * F).iter().copied().collect();
    Gains { ky, kmpc }
}

/// The closed-loop matrix A − B·K_mpc of the augmented model.
pub fn closed_loop(a: &DMatrix<f64>, b: &DVector<f64>, kmpc: &[f64]) -> DMatrix<f64> {
    a - b * RowDVector::from_row_slice(kmpc)
}

/// The spectral radius max |λ_i(a)|, or `None` if the eigenvalue iteration did not
/// converge (then stability is unknown).
pub fn spectral_radius(a: &DMatrix<f64>) -> Option<f64> {
    let schur = a.clone().try_schur(1e-14, 10_000)?;
    let eigenvalues = schur.complex_eigenvalues();
    let radius = eigenvalues.iter().map(|value| value.norm()).fold(0.0, f64::max);
    radius.is_finite().then_some(radius)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spectral_radius_of_a_rotation_and_a_scaling() {
        let rotation = DMatrix::from_row_slice(2, 2, &[0.0, -0.5, 0.5, 0.0]);
        assert!((spectral_radius(&rotation).expect("converges") - 0.5).abs() < 1e-12);
        let diagonal = DMatrix::from_diagonal(&DVector::from_column_slice(&[0.2, -1.3, 0.9]));
        assert!((spectral_radius(&diagonal).expect("converges") - 1.3).abs() < 1e-12);
    }
}
