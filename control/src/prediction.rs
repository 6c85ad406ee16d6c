//! Wang's augmented incremental model and the prediction matrices.
//!
//! With Δx(k) = x(k) − x(k−1) and the output row c, the augmented model (eq. 10–11) is
//!
//! ```text
//! ┌ Δx(k+1) ┐   ┌ Am    0 ┐ ┌ Δx(k) ┐   ┌ Bm   ┐
//! │         │ = │         │ │       │ + │      │ Δu(k),    y(k) = [0 … 0 1] x_aug(k)
//! └ y(k+1)  ┘   └ c·Am  1 ┘ └ y(k)  ┘   └ c·Bm ┘
//! ```
//!
//! and the predicted outputs Y = [y(k+1|k) … y(k+np|k)]ᵀ are Y = F·x_aug(k) + Φ·ΔU
//! (eq. 15), with F row i = C·A^i and Φ[i][j] = C·A^(i−j)·B (i ≥ j, 1-based i) for the
//! augmented (A, B, C).
//!
//! The same construction with c = e_sᵀ predicts plant state s over the horizon: then
//! x_aug = [Δx(k); x_s(k)]. The controller uses it for state constraints.
#![allow(non_snake_case)]

use nalgebra::{DMatrix, DVector, RowDVector};

/// The augmented model (eq. 10) for one output row.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedModel {
    /// (n+1) × (n+1) state matrix.
    pub a: DMatrix<f64>,
    /// (n+1) input vector.
    pub b: DVector<f64>,
}

/// Builds the augmented model (eq. 10) of (Am, Bm) for the output row `c`.
pub fn augment(am: &DMatrix<f64>, bm: &DVector<f64>, c: &RowDVector<f64>) -> AugmentedModel {
    let n = am.nrows();
    let mut a = DMatrix::zeros(n + 1, n + 1);
    a.view_mut((0, 0), (n, n)).copy_from(am);
    a.view_mut((n, 0), (1, n)).copy_from(&(c * am));
    a[(n, n)] = 1.0;
    let mut b = DVector::zeros(n + 1);
    b.rows_mut(0, n).copy_from(bm);
    b[n] = (c * bm)[0];
    AugmentedModel { a, b }
}

/// The prediction matrices (F, Φ) of eq. (15): F is np × (n+1), Φ is np × nc.
pub fn prediction_matrices(model: &AugmentedModel, np: usize, nc: usize) -> (DMatrix<f64>, DMatrix<f64>) {
    let n_aug = model.a.nrows();
    let mut F = DMatrix::zeros(np, n_aug);
    // Markov parameters h_i = C·A^i·B for i = 0..np−1.
    let mut markov = vec![0.0; np];
    // C·A^i, starting from C = [0 … 0 1].
    let mut c_power = RowDVector::zeros(n_aug);
    c_power[n_aug - 1] = 1.0;
    for (i, h) in markov.iter_mut().enumerate() {
        *h = (&c_power * &model.b)[0];
        c_power = &c_power * &model.a;
        F.set_row(i, &c_power);
    }
    let phi = DMatrix::from_fn(np, nc, |i, j| if i >= j { markov[i - j] } else { 0.0 });
    (F, phi)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Simulating the augmented model for a given ΔU reproduces F·x + Φ·ΔU.
    #[test]
    fn prediction_equals_simulation_of_the_augmented_model() {
        let am = DMatrix::from_row_slice(2, 2, &[1.1, 0.2, -0.3, 0.9]);
        let bm = DVector::from_column_slice(&[0.05, 0.4]);
        let c = RowDVector::from_row_slice(&[1.0, 0.5]);
        let model = augment(&am, &bm, &c);
        let (np, nc) = (7, 3);
        let (F, phi) = prediction_matrices(&model, np, nc);
        let x0 = DVector::from_column_slice(&[0.3, -0.2, 1.5]);
        let delta_u = DVector::from_column_slice(&[0.7, -1.1, 0.4]);
        let predicted = &F * &x0 + &phi * &delta_u;
        let mut x = x0.clone();
        for i in 0..np {
            let input = if i < nc { delta_u[i] } else { 0.0 };
            x = &model.a * &x + &model.b * input;
            assert!((x[2] - predicted[i]).abs() < 1e-12, "step {i}");
        }
    }
}
