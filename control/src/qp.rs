//! The QP of every step and what its solvers share.
//!
//! ```text
//! minimise ½·xᵀ·E·x + xᵀ·g   subject to   M·x ≤ b,     E symmetric positive definite
//! ```
//!
//! E and M are fixed per controller; g and b change every step. [`DualQp`] holds what
//! depends only on E and M: E⁻¹, the dual Hessian H = M·E⁻¹·Mᵀ and E⁻¹·Mᵀ. Two
//! solvers use it: [`Hildreth`] (the paper's, the default) and [`ActiveSet`] (exact,
//! warm-started). [`QpSolver`] is the one a controller was configured with.
#![allow(non_snake_case)]

use nalgebra::{Cholesky, DMatrix};
pub use zmpc_proto::SolveStatus;

use crate::active_set::ActiveSet;
use crate::hildreth::Hildreth;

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

/// The solver a controller uses.
#[derive(Debug, Clone)]
pub enum QpSolver {
    /// Hildreth's dual coordinate descent (the paper's method).
    Hildreth(Hildreth),
    /// The exact dual active-set method.
    ActiveSet(ActiveSet),
}

impl QpSolver {
    /// Solves for (g, b), writing the solution to `x`. Allocates nothing.
    pub fn solve(&mut self, g: &[f64], b: &[f64], x: &mut [f64]) -> QpSolution {
        match self {
            QpSolver::Hildreth(solver) => solver.solve(g, b, x),
            QpSolver::ActiveSet(solver) => solver.solve(g, b, x),
        }
    }

    /// Undoes what the last solve would carry into the next one (the active-set warm
    /// start; Hildreth starts every solve from λ = 0 and carries nothing), for a step
    /// that the controller refuses after solving, so that a refusal leaves no trace.
    pub fn discard_last_solve(&mut self) {
        match self {
            QpSolver::Hildreth(_) => {}
            QpSolver::ActiveSet(solver) => solver.discard_last_solve(),
        }
    }

    /// Takes over the warm start of `other` (the active set's last working set) when
    /// both QPs have the same rows and unknowns, for a retune between two steps.
    /// Hildreth starts every solve from λ = 0, so there is nothing to take.
    pub fn warm_start_from(&mut self, other: &QpSolver) {
        let same_shape =
            self.n_constraints() == other.n_constraints() && self.dual().n_variables() == other.dual().n_variables();
        if let (QpSolver::ActiveSet(solver), QpSolver::ActiveSet(previous)) = (self, other)
            && same_shape
        {
            solver.warm_start_from(previous);
        }
    }

    /// The precomputed matrices.
    pub fn dual(&self) -> &DualQp {
        match self {
            QpSolver::Hildreth(solver) => solver.dual(),
            QpSolver::ActiveSet(solver) => solver.dual(),
        }
    }

    /// Number of constraint rows.
    pub fn n_constraints(&self) -> usize {
        self.dual().n_constraints()
    }

    /// The constraint matrix M.
    pub fn constraint_matrix(&self) -> &DMatrix<f64> {
        self.dual().constraint_matrix()
    }

    /// E⁻¹.
    pub fn hessian_inverse(&self) -> &DMatrix<f64> {
        self.dual().hessian_inverse()
    }

    /// The constraints with λ_i > 0 after the last solve, in increasing order.
    pub fn active_set(&self) -> &[usize] {
        match self {
            QpSolver::Hildreth(solver) => solver.active_set(),
            QpSolver::ActiveSet(solver) => solver.active_set(),
        }
    }

    /// The multipliers λ of the last solve, one per row.
    pub fn multipliers(&self) -> &[f64] {
        match self {
            QpSolver::Hildreth(solver) => solver.multipliers(),
            QpSolver::ActiveSet(solver) => solver.multipliers(),
        }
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

/// The largest violation max(0, max_i (Mx_i − b_i)).
pub(crate) fn largest_violation(Mx: &[f64], b: &[f64]) -> f64 {
    Mx.iter()
        .zip(b)
        .fold(0.0, |worst: f64, (mx, bound)| worst.max(mx - bound))
}
