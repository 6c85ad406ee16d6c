//! Hildreth's dual quadratic-programming method (paper eq. 26–37; Wang 2009, §2.4).
//!
//! The problem (eq. 26–27) is
//!
//! ```text
//! minimise ½·xᵀ·E·x + xᵀ·g   subject to   M·x ≤ b,     E symmetric positive definite.
//! ```
//!
//! Its dual (eq. 32–33) is min_{λ ≥ 0} ½·λᵀ·H·λ + λᵀ·K with H = M·E⁻¹·Mᵀ and
//! K = b + M·E⁻¹·g, solved by Gauss–Seidel sweeps over the components of λ (eq. 34):
//!
//! ```text
//! w_i = K_i + Σ_{j<i} H_ij·λ_j^{m+1} + Σ_{j>i} H_ij·λ_j^m,      λ_i^{m+1} = max(0, −w_i / H_ii)
//! ```
//!
//! and the primal solution is recovered by eq. (31): x = −E⁻¹·(g + Mᵀ·λ).
//!
//! As in Wang's `QPhild`, the unconstrained optimum −E⁻¹·g is tested first and
//! returned when it is feasible; otherwise the sweeps start from λ = 0 and stop when
//! ‖λ^{m+1} − λ^m‖² < `tolerance` or after `max_iterations` sweeps. Unlike Wang's code,
//! hitting the cap is reported as [`SolveStatus::IterationLimit`] instead of passing
//! silently.
//!
//! Deviation from Wang's code: a constraint row that x cannot move (H_ii = 0, e.g. a
//! state that the first input move does not reach within one sample of a discrete
//! model) would divide by zero there. Here its multiplier stays 0; if such a row is
//! violated, the violation is reported.
//!
//! All matrices that do not depend on (g, b) are computed once ([`DualQp`]);
//! [`Hildreth::solve`] allocates nothing.
#![allow(non_snake_case)]

use nalgebra::DMatrix;

use crate::dual::{DualQp, DualSolution, QpSetupError, QpSolution};
use zmpc_proto::SolveStatus;

/// A QP with fixed E and M, ready to be solved for many (g, b) by Hildreth's method.
#[derive(Debug, Clone)]
pub struct Hildreth {
    /// The precomputed matrices shared with the other solvers, and the last solve's
    /// multipliers λ and active set.
    solution: DualSolution,
    /// 1 / H_ii, or 0 for rows that x cannot move (their λ stays 0).
    H_diag_inv: Vec<f64>,
    /// Largest number of sweeps per solve.
    max_iterations: usize,
    /// The sweeps stop when ‖λ^{m+1} − λ^m‖² falls below this.
    tolerance: f64,
}

impl Hildreth {
    /// Prepares the QP with Hessian `E` (n × n) and constraint matrix `M` (rows × n).
    pub fn new(
        E: &DMatrix<f64>,
        M: &DMatrix<f64>,
        max_iterations: usize,
        tolerance: f64,
    ) -> Result<Self, QpSetupError> {
        Ok(Self::from_dual(DualQp::new(E, M)?, max_iterations, tolerance))
    }

    /// Hildreth's method over already prepared matrices.
    pub fn from_dual(dual: DualQp, max_iterations: usize, tolerance: f64) -> Self {
        let rows = dual.n_constraints();
        let H = &dual.H;
        let largest_diagonal = (0..rows).map(|i| H[(i, i)]).fold(0.0, f64::max);
        let H_diag_inv = (0..rows)
            .map(|i| {
                let h = H[(i, i)];
                if h > f64::EPSILON * largest_diagonal {
                    1.0 / h
                } else {
                    0.0
                }
            })
            .collect();
        Self {
            solution: DualSolution::new(dual, rows),
            H_diag_inv,
            max_iterations,
            tolerance,
        }
    }

    /// The last solve's multipliers λ (all 0 when it was unconstrained) and active
    /// set, and the precomputed matrices.
    pub fn solution(&self) -> &DualSolution {
        &self.solution
    }

    /// Solves for the linear term `g` (n) and right-hand side `b` (rows), writing the
    /// solution to `x` (n). Allocates nothing.
    ///
    /// # Panics
    /// If a slice has the wrong length: that is a bug in the caller, not an input error.
    pub fn solve(&mut self, g: &[f64], b: &[f64], x: &mut [f64]) -> QpSolution {
        // The unconstrained optimum x = −E⁻¹·g (eq. 17 in this scaling), when feasible.
        if let Some(unconstrained) = self.solution.start(g, b, x) {
            return unconstrained;
        }
        // The sweeps read H and K and write λ only: borrowed apart, so that nothing is
        // reloaded through `self` in the inner loop.
        let DualSolution { dual, lambda, K, .. } = &mut self.solution;
        let (H, H_diag_inv) = (&dual.H, &self.H_diag_inv);
        let rows = H.nrows();
        let mut iterations = 0;
        let mut converged = false;
        while iterations < self.max_iterations {
            iterations += 1;
            let mut change = 0.0;
            for i in 0..rows {
                if H_diag_inv[i] == 0.0 {
                    continue;
                }
                let column = H.column(i);
                let mut w = K[i];
                for (h, lambda) in column.iter().zip(lambda.iter()) {
                    w += h * lambda;
                }
                let previous = lambda[i];
                w -= column[i] * previous;
                let updated = f64::max(0.0, -w * H_diag_inv[i]);
                lambda[i] = updated;
                change += (updated - previous) * (updated - previous);
            }
            if change < self.tolerance {
                converged = true;
                break;
            }
        }

        // Eq. (31): x = −E⁻¹·g − E⁻¹·Mᵀ·λ.
        for (i, &lambda) in self.solution.lambda.iter().enumerate() {
            if lambda > 0.0 {
                self.solution.active.push(i);
                for (value, coefficient) in x.iter_mut().zip(self.solution.dual.E_inv_Mt.column(i).as_slice()) {
                    *value -= coefficient * lambda;
                }
            }
        }
        let violation = self.solution.violation(x, b);
        QpSolution {
            status: if converged {
                SolveStatus::Optimal
            } else {
                SolveStatus::IterationLimit
            },
            iterations,
            violation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solve(E: &DMatrix<f64>, M: &DMatrix<f64>, g: &[f64], b: &[f64]) -> (Vec<f64>, QpSolution, Vec<usize>) {
        let mut qp = Hildreth::new(E, M, 1000, 1e-14).expect("valid QP");
        let mut x = vec![0.0; E.nrows()];
        let solution = qp.solve(g, b, &mut x);
        (x, solution, qp.solution().active_set().to_vec())
    }

    #[test]
    fn feasible_unconstrained_optimum_is_returned_as_is() {
        let E = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 2.0]);
        let M = DMatrix::from_row_slice(1, 2, &[1.0, 0.0]);
        let (x, solution, active) = solve(&E, &M, &[-2.0, -4.0], &[5.0]);
        assert_eq!(solution.status, SolveStatus::Unconstrained);
        assert_eq!(solution.iterations, 0);
        assert!((x[0] - 1.0).abs() < 1e-15 && (x[1] - 2.0).abs() < 1e-15);
        assert!(active.is_empty());
    }

    #[test]
    fn one_active_bound_is_found_exactly() {
        // min (x0−1)² + (x1−2)²  s.t. x0 + x1 ≤ 1  →  x = (0, 1), λ = 2 (for E = 2I).
        let E = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 2.0]);
        let M = DMatrix::from_row_slice(1, 2, &[1.0, 1.0]);
        let (x, solution, active) = solve(&E, &M, &[-2.0, -4.0], &[1.0]);
        assert_eq!(solution.status, SolveStatus::Optimal);
        assert!(x[0].abs() < 1e-12 && (x[1] - 1.0).abs() < 1e-12, "{x:?}");
        assert_eq!(active, vec![0]);
        assert!(solution.violation < 1e-12);
    }

    #[test]
    fn iteration_cap_is_reported() {
        // Two nearly parallel constraints make Gauss–Seidel converge slowly.
        let E = DMatrix::identity(2, 2);
        let M = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0001]);
        let mut qp = Hildreth::new(&E, &M, 3, 1e-14).expect("valid QP");
        let mut x = vec![0.0; 2];
        let solution = qp.solve(&[-3.0, -3.0], &[1.0, 1.0], &mut x);
        assert_eq!(solution.status, SolveStatus::IterationLimit);
        assert_eq!(solution.iterations, 3);
    }

    #[test]
    fn an_unmovable_row_keeps_a_zero_multiplier_and_reports_its_violation() {
        let E = DMatrix::identity(1, 1);
        let M = DMatrix::from_row_slice(2, 1, &[0.0, 1.0]);
        let (x, solution, active) = solve(&E, &M, &[-2.0], &[-1.0, 1.0]);
        assert!((x[0] - 1.0).abs() < 1e-12);
        assert_eq!(active, vec![1]);
        assert!((solution.violation - 1.0).abs() < 1e-12);
    }

    #[test]
    fn non_positive_definite_hessian_is_refused() {
        let E = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        let M = DMatrix::zeros(0, 2);
        assert_eq!(
            Hildreth::new(&E, &M, 10, 1e-7).err(),
            Some(QpSetupError::HessianNotPositiveDefinite)
        );
    }
}
