//! The QP solver a controller was configured with ([`QpSolver`]): [`Hildreth`] (the
//! paper's, the default) or [`ActiveSet`] (exact, warm-started), both over the same
//! [`DualQp`] (`crate::dual`).

use nalgebra::DMatrix;
pub use zmpc_proto::SolveStatus;

use crate::active_set::ActiveSet;
use crate::dual::{DualQp, DualSolution, QpSolution};
use crate::hildreth::Hildreth;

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

    /// The last solve's multipliers and active set, and the precomputed matrices.
    pub fn solution(&self) -> &DualSolution {
        match self {
            QpSolver::Hildreth(solver) => solver.solution(),
            QpSolver::ActiveSet(solver) => solver.solution(),
        }
    }

    /// The precomputed matrices.
    pub fn dual(&self) -> &DualQp {
        self.solution().dual()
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
}
