//! Analysis of the unconstrained receding-horizon law.
//!
//! Without constraints, ΔU = (ΦᵀQ̄Φ + R̄)⁻¹·ΦᵀQ̄·(Rs − F·x_aug(k)) (eq. 17, weighted) and
//! only the first move, the first m entries, is applied: Δu(k) = K_y·r(k) −
//! K_mpc·x_aug(k) with
//!
//! ```text
//! K   = first m rows of (ΦᵀQ̄Φ + R̄)⁻¹·ΦᵀQ̄           (m × np·p)
//! K_y = K·(1_np ⊗ I_p)                             (m × p: K's columns summed by output)
//! K_mpc = K·F                                      (m × (n+p))
//! ```
//!
//! and the closed loop of the augmented model is x_aug(k+1) = (A − B·K_mpc)·x_aug(k) +
//! B·K_y·r(k). It is stable when the spectral radius of A − B·K_mpc is below 1.
#![allow(non_snake_case)]

use nalgebra::DMatrix;
pub use zmpc_proto::Gains;

/// Computes K_y and K_mpc from (ΦᵀQ̄Φ + R̄)⁻¹, (Q̄Φ)ᵀ and F, for m inputs and p outputs.
pub fn unconstrained_gains(
    hessian_inverse: &DMatrix<f64>,
    qphi_t: &DMatrix<f64>,
    F: &DMatrix<f64>,
    inputs: usize,
    outputs: usize,
) -> Gains {
    let np = qphi_t.ncols() / outputs;
    let mut ky = Vec::with_capacity(inputs);
    let mut kmpc = Vec::with_capacity(inputs);
    for input in 0..inputs {
        // Row `input` of (ΦᵀQ̄Φ + R̄)⁻¹·ΦᵀQ̄.
        let row = hessian_inverse.row(input) * qphi_t;
        ky.push(
            (0..outputs)
                .map(|output| (0..np).fold(0.0, |sum, i| sum + row[i * outputs + output]))
                .collect(),
        );
        kmpc.push((&row * F).iter().copied().collect());
    }
    Gains { ky, kmpc }
}

/// The closed-loop matrix A − B·K_mpc of the augmented model.
pub fn closed_loop(a: &DMatrix<f64>, b: &DMatrix<f64>, kmpc: &[Vec<f64>]) -> DMatrix<f64> {
    let gain = DMatrix::from_fn(kmpc.len(), a.ncols(), |input, j| kmpc[input][j]);
    a - b * gain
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
    use nalgebra::DVector;

    #[test]
    fn spectral_radius_of_a_rotation_and_a_scaling() {
        let rotation = DMatrix::from_row_slice(2, 2, &[0.0, -0.5, 0.5, 0.0]);
        assert!((spectral_radius(&rotation).expect("converges") - 0.5).abs() < 1e-12);
        let diagonal = DMatrix::from_diagonal(&DVector::from_column_slice(&[0.2, -1.3, 0.9]));
        assert!((spectral_radius(&diagonal).expect("converges") - 1.3).abs() < 1e-12);
    }
}
