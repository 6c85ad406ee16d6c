//! The QP of every step in its dual form, and what both solvers share.
//!
//! ```text
//! minimise ½·xᵀ·E·x + xᵀ·g   subject to   M·x ≤ b,     E symmetric positive definite
//! ```
//!
//! E and M are fixed per controller; g and b change every step. [`DualQp`] holds what
//! depends only on E and M: E⁻¹, the dual Hessian H = M·E⁻¹·Mᵀ and E⁻¹·Mᵀ.
//! [`DualSolution`] is what a solver keeps of a solve: the multipliers λ and the
//! active set, with the steps every dual method starts and ends with.
#![allow(non_snake_case)]

use nalgebra::{Cholesky, DMatrix};
use zmpc_proto::SolveStatus;

/// The outcome of one solve; the solution itself is written to `x`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpSolution {
    /// How the solve ended.
    pub status: SolveStatus,
    /// Iterations performed: Hildreth sweeps, or active-set changes (0 when the
    /// unconstrained optimum was feasible).
    pub iterations: usize,
    /// Largest constraint violation max(0, max_i (M·x − b)_i) of the returned x.
    pub violation: f64,
}

/// Why a QP could not be set up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum QpSetupError {
    /// E is not symmetric positive definite (its Cholesky factorisation failed).
    #[error("the Hessian is not positive definite")]
    HessianNotPositiveDefinite,
    /// E is not square, or M does not have as many columns as E.
    #[error("the Hessian and the constraint matrix do not have matching dimensions")]
    DimensionMismatch,
}

/// The matrices of a QP that do not depend on (g, b).
#[derive(Debug, Clone)]
pub struct DualQp {
    /// E⁻¹ (n × n), for the unconstrained optimum −E⁻¹·g.
    pub(crate) E_inv: DMatrix<f64>,
    /// The constraint matrix M (rows × n).
    pub(crate) M: DMatrix<f64>,
    /// The dual Hessian H = M·E⁻¹·Mᵀ (rows × rows). Symmetric, so column i is row i.
    pub(crate) H: DMatrix<f64>,
    /// E⁻¹·Mᵀ (n × rows), to recover x from λ: x = −E⁻¹·g − E⁻¹·Mᵀ·λ (eq. 31).
    pub(crate) E_inv_Mt: DMatrix<f64>,
}

impl DualQp {
    /// Prepares the QP with Hessian `E` (n × n) and constraint matrix `M` (rows × n).
    pub fn new(E: &DMatrix<f64>, M: &DMatrix<f64>) -> Result<Self, QpSetupError> {
        let n = E.nrows();
        if E.ncols() != n || M.ncols() != n {
            return Err(QpSetupError::DimensionMismatch);
        }
        let E_inv = Cholesky::new(E.clone())
            .ok_or(QpSetupError::HessianNotPositiveDefinite)?
            .inverse();
        let E_inv_Mt = &E_inv * M.transpose();
        let H = M * &E_inv_Mt;
        Ok(Self {
            E_inv,
            M: M.clone(),
            H,
            E_inv_Mt,
        })
    }

    /// Replaces E and M by matrices of the same dimensions, reusing every buffer, for a
    /// QP whose matrices change between solves (a nonlinear session's linearisation):
    /// E⁻¹, E⁻¹·Mᵀ and H are written in place, with `scratch`'s buffers
    /// ([`RefillScratch`]). Allocates nothing but the packing buffers of nalgebra's
    /// matrix products. After an error the QP is unusable until the next successful
    /// refill.
    ///
    /// The rows that were signed units (a single entry ±1: bounds on one unknown) when
    /// `scratch` was made ([`DualQp::refill_scratch`]) must be the same in `M`; they cost
    /// no products: for such a row i = s·e_aᵀ, E⁻¹·m_i = s·E⁻¹[:, a] and
    /// H[i, j] = s·(E⁻¹·Mᵀ)[a, j]. Only the other rows G go through E⁻¹·M_Gᵀ and
    /// M_G·(E⁻¹·M_Gᵀ).
    ///
    /// # Panics
    /// If a matrix has other dimensions than this QP's: a bug in the caller.
    pub(crate) fn refill(
        &mut self,
        E: &DMatrix<f64>,
        M: &DMatrix<f64>,
        scratch: &mut RefillScratch,
    ) -> Result<(), QpSetupError> {
        let (rows, n) = self.M.shape();
        assert!(
            E.shape() == (n, n) && M.shape() == (rows, n) && scratch.factor.shape() == (n, n),
            "QP dimensions"
        );
        scratch.factor.copy_from(E);
        if !cholesky_inverse(&mut scratch.factor, &mut self.E_inv) {
            return Err(QpSetupError::HessianNotPositiveDefinite);
        }
        self.M.copy_from(M);
        debug_assert!(
            scratch.units.iter().all(|&(i, column, sign)| M
                .row(i)
                .iter()
                .enumerate()
                .all(|(j, value)| *value == if j == column { sign } else { 0.0 })),
            "a unit row of the scratch's M is no longer one"
        );
        let g = scratch.general.len();
        // M_G and M_Gᵀ, then Y_G = E⁻¹·M_Gᵀ (n × g).
        for (slot, &row) in scratch.general.iter().enumerate() {
            for j in 0..n {
                scratch.gathered[(slot, j)] = M[(row, j)];
                scratch.transposed[(j, slot)] = M[(row, j)];
            }
        }
        scratch
            .product
            .columns_mut(0, g)
            .gemm(1.0, &self.E_inv, &scratch.transposed.columns(0, g), 0.0);
        for (i, unit) in scratch.unit.iter().enumerate() {
            if let Some((column, sign)) = *unit {
                let mut target = self.E_inv_Mt.column_mut(i);
                target.copy_from(&self.E_inv.column(column));
                target *= sign;
            }
        }
        for (slot, &row) in scratch.general.iter().enumerate() {
            self.E_inv_Mt.column_mut(row).copy_from(&scratch.product.column(slot));
        }
        // H_GG = M_G·Y_G (g × g); H's column j of a unit row j = t·e_bᵀ is t·(M·E⁻¹)[:, b],
        // a column of (E⁻¹·Mᵀ)ᵀ; of a general row, (E⁻¹·Mᵀ)[a, j] for the unit rows
        // and H_GG for the others.
        scratch.gram.view_mut((0, 0), (g, g)).gemm(
            1.0,
            &scratch.gathered.rows(0, g),
            &scratch.product.columns(0, g),
            0.0,
        );
        self.E_inv_Mt.transpose_to(&mut scratch.product_t);
        let mut general_slot = 0;
        for j in 0..rows {
            let mut column = self.H.column_mut(j);
            match scratch.unit[j] {
                Some((b, sign)) => {
                    column.copy_from(&scratch.product_t.column(b));
                    column *= sign;
                }
                None => {
                    let y = self.E_inv_Mt.column(j);
                    for &(i, a, sign) in &scratch.units {
                        column[i] = sign * y[a];
                    }
                    let gram = scratch.gram.column(general_slot);
                    for (&i, &value) in scratch.general.iter().zip(gram.iter()) {
                        column[i] = value;
                    }
                    general_slot += 1;
                }
            }
        }
        Ok(())
    }

    /// Buffers for [`DualQp::refill`] of this QP's dimensions, and which rows of its M are
    /// signed units: those rows must stay the same units in every refill (the constant
    /// rows of a bound on one unknown), and the others may change.
    pub(crate) fn refill_scratch(&self) -> RefillScratch {
        let (rows, n) = self.M.shape();
        let mut unit = vec![None; rows];
        let mut units = Vec::with_capacity(rows);
        let mut general = Vec::with_capacity(rows);
        for (i, row) in self.M.row_iter().enumerate() {
            let mut nonzero = row.iter().enumerate().filter(|(_, value)| **value != 0.0);
            match (nonzero.next(), nonzero.next()) {
                (Some((column, &sign)), None) if sign.abs() == 1.0 => {
                    unit[i] = Some((column, sign));
                    units.push((i, column, sign));
                }
                _ => general.push(i),
            }
        }
        RefillScratch {
            factor: DMatrix::zeros(n, n),
            unit,
            units,
            general,
            gathered: DMatrix::zeros(rows, n),
            transposed: DMatrix::zeros(n, rows),
            product: DMatrix::zeros(n, rows),
            product_t: DMatrix::zeros(rows, n),
            gram: DMatrix::zeros(rows, rows),
        }
    }

    /// Number of unknowns n.
    pub fn n_variables(&self) -> usize {
        self.E_inv.nrows()
    }

    /// Number of constraint rows.
    pub fn n_constraints(&self) -> usize {
        self.M.nrows()
    }

    /// The constraint matrix M.
    pub fn constraint_matrix(&self) -> &DMatrix<f64> {
        &self.M
    }

    /// E⁻¹.
    pub fn hessian_inverse(&self) -> &DMatrix<f64> {
        &self.E_inv
    }
}

/// The buffers [`DualQp::refill`] works in: E's Cholesky factor, which rows are signed
/// units, the other rows' M_G and M_Gᵀ, E⁻¹·M_Gᵀ, (E⁻¹·Mᵀ)ᵀ and M_G·E⁻¹·M_Gᵀ.
#[derive(Debug, Clone)]
pub(crate) struct RefillScratch {
    factor: DMatrix<f64>,
    unit: Vec<Option<(usize, f64)>>,
    /// The signed unit rows: (row, column, sign).
    units: Vec<(usize, usize, f64)>,
    general: Vec<usize>,
    gathered: DMatrix<f64>,
    transposed: DMatrix<f64>,
    product: DMatrix<f64>,
    product_t: DMatrix<f64>,
    gram: DMatrix<f64>,
}

/// Writes A⁻¹ to `inverse` for a symmetric positive definite `factor`, which is
/// overwritten by the inverse of its Cholesky factor; false, leaving `inverse`
/// undefined, when it is not positive definite. Allocates only then, to restore
/// `factor`'s buffer.
///
/// With A = L·Lᵀ, W = L⁻¹ is inverted in place column by column from the last (LAPACK's
/// dtrti2: W_jj = 1/L_jj, W[j+1.., j] = −W_jj·W[j+1.., j+1..]·L[j+1.., j]), and then
/// A⁻¹ = Wᵀ·W, (A⁻¹)_ij = Σ_{k ≥ max(i, j)} W_ki·W_kj: n³/3 multiply-adds over contiguous
/// columns, a third of solving L·Lᵀ·X = I.
fn cholesky_inverse(factor: &mut DMatrix<f64>, inverse: &mut DMatrix<f64>) -> bool {
    let n = factor.nrows();
    let matrix = std::mem::replace(factor, DMatrix::zeros(0, 0));
    let Some(cholesky) = Cholesky::new(matrix) else {
        *factor = DMatrix::zeros(n, n);
        return false;
    };
    *factor = cholesky.unpack_dirty();
    let W = factor.as_mut_slice();
    for j in (0..n).rev() {
        let diagonal = 1.0 / W[j * n + j];
        W[j * n + j] = diagonal;
        // x = L[j+1.., j] ← T·x with T = W[j+1.., j+1..] (lower, already inverted),
        // from its last entry up so that each x_k is read before it is scaled.
        let (left, right) = W.split_at_mut((j + 1) * n);
        let x = &mut left[j * n + j + 1..];
        for k in (j + 1..n).rev() {
            let column = &right[(k - j - 1) * n..(k - j) * n];
            let x_k = x[k - j - 1];
            x[k - j - 1] = column[k] * x_k;
            for (target, t) in x[k - j..].iter_mut().zip(&column[k + 1..]) {
                *target += t * x_k;
            }
        }
        x.iter_mut().for_each(|value| *value *= -diagonal);
    }
    let W = factor.as_slice();
    for j in 0..n {
        let column_j = &W[j * n + j..(j + 1) * n];
        for i in 0..=j {
            let column_i = &W[i * n + j..(i + 1) * n];
            let entry: f64 = column_i.iter().zip(column_j).map(|(a, b)| a * b).sum();
            inverse[(i, j)] = entry;
            inverse[(j, i)] = entry;
        }
    }
    true
}

/// What a dual solver keeps of its last solve, over the prepared matrices: the
/// multipliers λ (one per row) and the active set, and its row buffers.
#[derive(Debug, Clone)]
pub struct DualSolution {
    /// The precomputed matrices.
    pub(crate) dual: DualQp,
    /// The multipliers λ of the last solve (all 0 when it was unconstrained).
    pub(crate) lambda: Vec<f64>,
    /// The constraints active after the last solve, in increasing order.
    pub(crate) active: Vec<usize>,
    /// K = b + M·E⁻¹·g = b − M·x_unconstrained (rows).
    pub(crate) K: Vec<f64>,
    /// M·x (rows).
    pub(crate) Mx: Vec<f64>,
}

impl DualSolution {
    /// Buffers for `dual`, with room for `most_active` active rows.
    pub(crate) fn new(dual: DualQp, most_active: usize) -> Self {
        let rows = dual.n_constraints();
        Self {
            dual,
            lambda: vec![0.0; rows],
            active: Vec::with_capacity(most_active),
            K: vec![0.0; rows],
            Mx: vec![0.0; rows],
        }
    }

    /// Starts a solve for (g, b): clears λ and the active set and writes the
    /// unconstrained optimum x = −E⁻¹·g. Returns the solution when that x is feasible;
    /// otherwise writes K = b − M·x for the dual iterations and returns `None`.
    ///
    /// # Panics
    /// If a slice has the wrong length: that is a bug in the caller, not an input error.
    #[inline]
    pub(crate) fn start(&mut self, g: &[f64], b: &[f64], x: &mut [f64]) -> Option<QpSolution> {
        let n = self.dual.n_variables();
        let rows = self.dual.n_constraints();
        assert!(g.len() == n && x.len() == n && b.len() == rows, "QP dimensions");
        self.active.clear();
        self.lambda.fill(0.0);
        multiply(&self.dual.E_inv, g, x);
        // `0.0 - v` rather than `-v`, so that a zero move is +0 and never prints as "-0".
        x.iter_mut().for_each(|value| *value = 0.0 - *value);
        multiply(&self.dual.M, x, &mut self.Mx);
        if self.Mx.iter().zip(b).all(|(mx, bound)| mx <= bound) {
            return Some(QpSolution {
                status: SolveStatus::Unconstrained,
                iterations: 0,
                violation: 0.0,
            });
        }
        for ((k, bound), mx) in self.K.iter_mut().zip(b).zip(&self.Mx) {
            *k = bound - mx;
        }
        None
    }

    /// The largest violation max(0, max_i (M·x − b)_i) of the returned `x`.
    #[inline]
    pub(crate) fn violation(&mut self, x: &[f64], b: &[f64]) -> f64 {
        multiply(&self.dual.M, x, &mut self.Mx);
        self.Mx
            .iter()
            .zip(b)
            .fold(0.0, |worst: f64, (mx, bound)| worst.max(mx - bound))
    }

    /// The precomputed matrices.
    pub fn dual(&self) -> &DualQp {
        &self.dual
    }

    /// The constraints with λ_i > 0 after the last solve, in increasing order.
    pub fn active_set(&self) -> &[usize] {
        &self.active
    }

    /// The multipliers λ of the last solve, one per row (all 0 when it was
    /// unconstrained).
    pub fn multipliers(&self) -> &[f64] {
        &self.lambda
    }
}

/// out = A·v for a column-major A, without allocating. Each column is a contiguous
/// slice, so the inner loop vectorises; every entry still sums its terms in column
/// order, so the result does not depend on how it is vectorised.
pub(crate) fn multiply(a: &DMatrix<f64>, v: &[f64], out: &mut [f64]) {
    debug_assert!(a.ncols() == v.len() && a.nrows() == out.len());
    out.fill(0.0);
    let (rows, data) = (a.nrows(), a.as_slice());
    for (j, &scale) in v.iter().enumerate() {
        if scale != 0.0 {
            let column = &data[j * rows..(j + 1) * rows];
            for (value, coefficient) in out.iter_mut().zip(column) {
                *value += coefficient * scale;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A refill gives the matrices a fresh construction gives, for an M with signed unit
    /// rows among general ones, and refuses an E that is not positive definite.
    #[test]
    fn a_refill_is_a_fresh_construction() {
        let n = 7;
        let mut seed = 0x2545_f491_4f6c_dd1d_u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let random = DMatrix::from_fn(n, n, |_, _| next());
        let E = &random * random.transpose() + DMatrix::identity(n, n);
        let mut M = DMatrix::from_fn(12, n, |_, _| next());
        for (row, (column, sign)) in [(0, (0, -1.0)), (1, (0, 1.0)), (4, (3, 1.0)), (11, (6, -1.0))] {
            M.row_mut(row).fill(0.0);
            M[(row, column)] = sign;
        }
        let fresh = DualQp::new(&E, &M).expect("positive definite");
        // Made over M's unit rows alone, as a nonlinear session's QP is.
        let mut units_only = M.clone();
        for row in [2, 3, 5, 6, 7, 8, 9, 10] {
            units_only.row_mut(row).fill(0.0);
        }
        let mut refilled = DualQp::new(&DMatrix::identity(n, n), &units_only).expect("identity");
        let mut scratch = refilled.refill_scratch();
        assert_eq!(scratch.units.len(), 4);
        refilled.refill(&E, &M, &mut scratch).expect("positive definite");
        for (name, a, b) in [
            ("E⁻¹", &refilled.E_inv, &fresh.E_inv),
            ("E⁻¹·Mᵀ", &refilled.E_inv_Mt, &fresh.E_inv_Mt),
            ("H", &refilled.H, &fresh.H),
            ("M", &refilled.M, &fresh.M),
        ] {
            let error = (a - b).abs().max();
            assert!(error <= 1e-12, "{name} differs by {error}");
        }
        let indefinite = -DMatrix::<f64>::identity(n, n);
        assert_eq!(
            refilled.refill(&indefinite, &M, &mut scratch),
            Err(QpSetupError::HessianNotPositiveDefinite)
        );
    }
}
