//! Wang's augmented incremental model and the prediction matrices.
//!
//! With Δx(k) = x(k) − x(k−1), m inputs and p outputs y = C_m·x, the augmented model
//! (eq. 10–11; Wang 2009, Section 1.3 for several inputs and outputs) is
//!
//! ```text
//! ┌ Δx(k+1) ┐   ┌ Am       0  ┐ ┌ Δx(k) ┐   ┌ Bm     ┐
//! │         │ = │             │ │       │ + │        │ Δu(k),    y(k) = [0  I_p] x_aug(k)
//! └ y(k+1)  ┘   └ C_m·Am  I_p ┘ └ y(k)  ┘   └ C_m·Bm ┘
//! ```
//!
//! and the predicted outputs Y = F·x_aug(k) + Φ·ΔU (eq. 15) are stacked by sample with
//! the outputs inner: Y = [y(k+1|k); …; y(k+np|k)] (np·p), and ΔU = [Δu(k); …;
//! Δu(k+nc−1)] with the inputs inner (nc·m). Block row i of F (1-based) is C·A^i, and
//! block (i, j) of Φ is C·A^(i−j)·B for i ≥ j, for the augmented (A, B, C).
//!
//! The same construction with C_m a single row c predicts the scalar c·x over the
//! horizon, with x_aug = [Δx(k); c·x(k)]. The controller uses it for state bounds
//! (c = e_sᵀ) and output bounds (c = row j of C_m).
#![allow(non_snake_case)]

use nalgebra::DMatrix;

/// The augmented model (eq. 10) of a plant with m inputs and p outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedModel {
    /// (n+p) × (n+p) state matrix.
    pub a: DMatrix<f64>,
    /// (n+p) × m input matrix.
    pub b: DMatrix<f64>,
    /// Number of outputs p.
    pub outputs: usize,
}

/// Builds the augmented model (eq. 10) of (Am, Bm) for the outputs `c` (p × n).
pub fn augment(am: &DMatrix<f64>, bm: &DMatrix<f64>, c: &DMatrix<f64>) -> AugmentedModel {
    let (n, m, p) = (am.nrows(), bm.ncols(), c.nrows());
    let mut a = DMatrix::zeros(n + p, n + p);
    a.view_mut((0, 0), (n, n)).copy_from(am);
    a.view_mut((n, 0), (p, n)).copy_from(&(c * am));
    for j in 0..p {
        a[(n + j, n + j)] = 1.0;
    }
    let mut b = DMatrix::zeros(n + p, m);
    b.view_mut((0, 0), (n, m)).copy_from(bm);
    b.view_mut((n, 0), (p, m)).copy_from(&(c * bm));
    AugmentedModel { a, b, outputs: p }
}

/// The prediction matrices (F, Φ) of eq. (15): F is np·p × (n+p), Φ is np·p × nc·m.
pub fn prediction_matrices(model: &AugmentedModel, np: usize, nc: usize) -> (DMatrix<f64>, DMatrix<f64>) {
    let (n_aug, m, p) = (model.a.nrows(), model.b.ncols(), model.outputs);
    let mut F = DMatrix::zeros(np * p, n_aug);
    // Markov parameters C·A^i·B (p × m) for i = 0..np−1.
    let mut markov = Vec::with_capacity(np);
    // C·A^i, starting from C = [0 I_p].
    let mut c_power = DMatrix::zeros(p, n_aug);
    for j in 0..p {
        c_power[(j, n_aug - p + j)] = 1.0;
    }
    for i in 0..np {
        markov.push(&c_power * &model.b);
        c_power = &c_power * &model.a;
        F.view_mut((i * p, 0), (p, n_aug)).copy_from(&c_power);
    }
    let phi = DMatrix::from_fn(np * p, nc * m, |row, column| {
        let (i, output) = (row / p, row % p);
        let (j, input) = (column / m, column % m);
        if i >= j { markov[i - j][(output, input)] } else { 0.0 }
    });
    (F, phi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DVector;

    /// Simulating the augmented model for a given ΔU reproduces F·x + Φ·ΔU, output by
    /// output and sample by sample.
    #[test]
    fn prediction_equals_simulation_of_the_augmented_model() {
        let am = DMatrix::from_row_slice(3, 3, &[1.1, 0.2, 0.0, -0.3, 0.9, 0.1, 0.0, 0.4, 0.7]);
        let bm = DMatrix::from_row_slice(3, 2, &[0.05, 0.0, 0.4, -0.1, 0.0, 0.3]);
        let c = DMatrix::from_row_slice(2, 3, &[1.0, 0.5, 0.0, 0.0, 0.0, 1.0]);
        let model = augment(&am, &bm, &c);
        let (np, nc, m, p) = (7, 3, 2, 2);
        let (F, phi) = prediction_matrices(&model, np, nc);
        let x0 = DVector::from_column_slice(&[0.3, -0.2, 0.1, 1.5, -0.4]);
        let delta_u = DVector::from_column_slice(&[0.7, -1.1, 0.4, 0.2, -0.3, 0.9]);
        let predicted = &F * &x0 + &phi * &delta_u;
        let mut x = x0.clone();
        for i in 0..np {
            let input = if i < nc {
                delta_u.rows(i * m, m).into_owned()
            } else {
                DVector::zeros(m)
            };
            x = &model.a * &x + &model.b * input;
            for j in 0..p {
                assert!((x[3 + j] - predicted[i * p + j]).abs() < 1e-12, "step {i} output {j}");
            }
        }
    }
}
