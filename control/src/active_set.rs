//! An exact dual active-set QP solver (Goldfarb–Idnani), warm-started from the previous
//! step's active set. Opt in with `"solver": {"kind": "active_set"}`.
//!
//! For the QP of [`crate::qp`] it keeps a working set W of constraints held as
//! equalities, with multipliers λ_W ≥ 0, and x = −E⁻¹·(g + M_Wᵀ·λ_W), so that x is the
//! optimum of the problem restricted to W. Each iteration takes the most violated
//! constraint p ∉ W and raises its multiplier t ≥ 0 while W stays tight:
//!
//! ```text
//! r = −H_WW⁻¹·H_Wp,   z = −E⁻¹·(m_p + M_Wᵀ·r),   s = H_pp + H_pWᵀ·r   (Schur complement ≥ 0)
//! full step  t₁ = (m_pᵀ·x − b_p) / s          makes p tight: add p to W
//! partial    t₂ = min_{r_j < 0} λ_j / (−r_j)  a multiplier reaches 0: drop j from W
//! ```
//!
//! It stops when no constraint is violated (`optimal`: an exact KKT point), or when p
//! cannot be satisfied (s = 0 and no r_j < 0: the constraints are `infeasible`; the
//! last iterate is returned with its violation), or after `max_iterations` changes of W
//! (`iteration_limit`). A warm start re-solves λ_W for the previous W with the new
//! (g, b), dropping rows until λ_W ≥ 0, so that it starts dual feasible.
//!
//! With nc unknowns at most nc constraints are linearly independent, so W has at most
//! nc rows. The Cholesky factor of H_WW is kept row by row in the order of W: adding a
//! row computes one new factor row (O(q²)), dropping row j recomputes the rows after j,
//! each exactly as a factorisation from scratch would. Nothing is allocated per solve.
#![allow(non_snake_case)]

use crate::dual::{DualQp, DualSolution, QpSetupError, QpSolution, RefillScratch, multiply};
use zmpc_proto::SolveStatus;

/// The dual active-set solver with its buffers.
#[derive(Debug, Clone)]
pub struct ActiveSet {
    /// The precomputed matrices, and the last solve's multipliers λ (one per row) and
    /// active set (the final working set, sorted).
    solution: DualSolution,
    /// Largest number of working-set changes per solve.
    max_iterations: usize,
    /// The working set W, in the order added.
    working: Vec<usize>,
    /// Whether each row is in W (rows), set while the most violated row is sought.
    in_working: Vec<bool>,
    /// λ of each row of `working`.
    lambda_working: Vec<f64>,
    /// The working set of the last solve, to warm-start the next one.
    warm: Vec<usize>,
    /// `warm` as it was before the last solve, for [`ActiveSet::discard_last_solve`].
    warm_before: Vec<usize>,
    /// Cholesky factor of H_WW, lower triangle, row stride n.
    factor: Vec<f64>,
    /// Work buffer (n): right-hand sides and solutions with H_WW.
    r: Vec<f64>,
    /// Work buffer (n): the primal step direction z.
    z: Vec<f64>,
}

impl ActiveSet {
    /// The solver over prepared matrices.
    pub fn from_dual(dual: DualQp, max_iterations: usize) -> Self {
        let n = dual.n_variables();
        let rows = dual.n_constraints();
        Self {
            solution: DualSolution::new(dual, n + 1),
            max_iterations,
            working: Vec::with_capacity(n + 1),
            in_working: vec![false; rows],
            lambda_working: Vec::with_capacity(n + 1),
            warm: Vec::with_capacity(n + 1),
            warm_before: Vec::with_capacity(n + 1),
            factor: vec![0.0; (n + 1) * (n + 1)],
            r: vec![0.0; n + 1],
            z: vec![0.0; n],
        }
    }

    /// The last solve's multipliers λ and active set, and the precomputed matrices.
    pub fn solution(&self) -> &DualSolution {
        &self.solution
    }

    /// Replaces E and M by matrices of the same dimensions ([`DualQp::refill`]); the
    /// warm start is kept, as a guess for the new QP. Allocates nothing.
    pub(crate) fn refill(
        &mut self,
        E: &nalgebra::DMatrix<f64>,
        M: &nalgebra::DMatrix<f64>,
        scratch: &mut RefillScratch,
    ) -> Result<(), QpSetupError> {
        self.solution.dual.refill(E, M, scratch)
    }

    /// Factorises H_WW; false if it is not positive definite (dependent rows).
    fn factorise(&mut self) -> bool {
        self.factorise_from(0)
    }

    /// Recomputes the factor's rows `first..q`, the rows before being those of H_WW's
    /// factor already; false if H_WW is not positive definite (dependent rows).
    fn factorise_from(&mut self, first: usize) -> bool {
        let q = self.working.len();
        let stride = self.solution.dual.n_variables() + 1;
        let H = &self.solution.dual.H;
        for i in first..q {
            for j in 0..=i {
                let mut sum = H[(self.working[i], self.working[j])];
                for k in 0..j {
                    sum -= self.factor[i * stride + k] * self.factor[j * stride + k];
                }
                if i == j {
                    if sum <= 1e-12 * H[(self.working[i], self.working[i])].max(f64::MIN_POSITIVE) {
                        return false;
                    }
                    self.factor[i * stride + i] = sum.sqrt();
                } else {
                    self.factor[i * stride + j] = sum / self.factor[j * stride + j];
                }
            }
        }
        true
    }

    /// Solves H_WW·y = r in place (r holds the right-hand side on entry).
    fn solve_factorised(&mut self) {
        let q = self.working.len();
        let stride = self.solution.dual.n_variables() + 1;
        for i in 0..q {
            let mut sum = self.r[i];
            for k in 0..i {
                sum -= self.factor[i * stride + k] * self.r[k];
            }
            self.r[i] = sum / self.factor[i * stride + i];
        }
        for i in (0..q).rev() {
            let mut sum = self.r[i];
            for k in i + 1..q {
                sum -= self.factor[k * stride + i] * self.r[k];
            }
            self.r[i] = sum / self.factor[i * stride + i];
        }
    }

    /// λ_W = −H_WW⁻¹·K_W for the current working set (which must be factorised).
    fn multipliers_of_working_set(&mut self) {
        for (j, &row) in self.working.iter().enumerate() {
            self.r[j] = -self.solution.K[row];
        }
        self.solve_factorised();
        self.lambda_working.clear();
        self.lambda_working.extend_from_slice(&self.r[..self.working.len()]);
    }

    /// Warm start: the previous working set, less dependent rows and rows whose
    /// multiplier is negative for the new (g, b).
    /// Restores the warm start that the last solve replaced, as if it had not run: for
    /// a step that the controller refuses after solving. Allocates nothing.
    pub fn discard_last_solve(&mut self) {
        std::mem::swap(&mut self.warm, &mut self.warm_before);
    }

    /// Takes over the working set another solver of a QP with the same rows ended its
    /// last solve with, as the next solve's warm start.
    pub(crate) fn warm_start_from(&mut self, other: &ActiveSet) {
        self.warm.clone_from(&other.warm);
    }

    fn warm_start(&mut self) {
        let rows = self.solution.dual.n_constraints();
        self.working.clear();
        let n = self.solution.dual.n_variables();
        self.working
            .extend(self.warm.iter().copied().filter(|&row| row < rows).take(n));
        loop {
            if self.working.is_empty() {
                self.lambda_working.clear();
                return;
            }
            if !self.factorise() {
                self.working.pop();
                continue;
            }
            self.multipliers_of_working_set();
            let most_negative = self
                .lambda_working
                .iter()
                .enumerate()
                .filter(|(_, lambda)| **lambda < 0.0)
                .min_by(|a, b| a.1.total_cmp(b.1))
                .map(|(j, _)| j);
            match most_negative {
                Some(j) => {
                    self.working.remove(j);
                }
                None => return,
            }
        }
    }

    /// Solves for (g, b), writing the solution to `x`. Allocates nothing.
    ///
    /// # Panics
    /// If a slice has the wrong length: that is a bug in the caller.
    pub fn solve(&mut self, g: &[f64], b: &[f64], x: &mut [f64]) -> QpSolution {
        let n = self.solution.dual.n_variables();
        let rows = self.solution.dual.n_constraints();
        assert!(g.len() == n && x.len() == n && b.len() == rows, "QP dimensions");
        self.warm_before.clear();
        self.warm_before.extend_from_slice(&self.warm);
        // The unconstrained optimum, returned when feasible (as Hildreth does).
        if let Some(unconstrained) = self.solution.start(g, b, x) {
            self.warm.clear();
            return unconstrained;
        }

        self.warm_start();
        for (j, &row) in self.working.iter().enumerate() {
            let lambda = self.lambda_working[j];
            for (value, coefficient) in x.iter_mut().zip(self.solution.dual.E_inv_Mt.column(row).as_slice()) {
                *value -= coefficient * lambda;
            }
        }

        let mut iterations = 0;
        let status = 'outer: loop {
            multiply(&self.solution.dual.M, x, &mut self.solution.Mx);
            for &row in &self.working {
                self.in_working[row] = true;
            }
            let violated = (0..rows)
                .filter(|&row| !self.in_working[row])
                .map(|row| (row, self.solution.Mx[row] - b[row]))
                .filter(|&(row, excess)| excess > 1e-9 * (1.0 + b[row].abs()))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            for &row in &self.working {
                self.in_working[row] = false;
            }
            let Some((p, mut excess)) = violated else {
                break SolveStatus::Optimal;
            };
            if iterations >= self.max_iterations {
                break SolveStatus::IterationLimit;
            }
            let mut lambda_p = 0.0;
            loop {
                iterations += 1;
                let q = self.working.len();
                for (j, &row) in self.working.iter().enumerate() {
                    self.r[j] = -self.solution.dual.H[(row, p)];
                }
                self.solve_factorised();
                let mut schur = self.solution.dual.H[(p, p)];
                for (j, &row) in self.working.iter().enumerate() {
                    schur += self.solution.dual.H[(row, p)] * self.r[j];
                }
                // z = −E⁻¹·(m_p + M_Wᵀ·r)
                for (value, coefficient) in self.z.iter_mut().zip(self.solution.dual.E_inv_Mt.column(p).as_slice()) {
                    *value = -coefficient;
                }
                for (j, &row) in self.working.iter().enumerate() {
                    let scale = self.r[j];
                    for (value, coefficient) in self
                        .z
                        .iter_mut()
                        .zip(self.solution.dual.E_inv_Mt.column(row).as_slice())
                    {
                        *value -= coefficient * scale;
                    }
                }
                // With n unknowns at most n rows are independent: when W is full, p is
                // dependent on it whatever rounding makes of its Schur complement.
                let independent = q < n && schur > 1e-12 * self.solution.dual.H[(p, p)].max(f64::MIN_POSITIVE);
                // A step that is not a number (huge bounds overflow the excess) is no step.
                let finite_or_none = |step: f64| if step.is_nan() { f64::INFINITY } else { step };
                let full_step = finite_or_none(if independent { excess / schur } else { f64::INFINITY });
                let blocking = (0..q)
                    .filter(|&j| self.r[j] < 0.0)
                    .map(|j| (finite_or_none(self.lambda_working[j] / -self.r[j]), j))
                    .filter(|(step, _)| step.is_finite())
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                let partial_step = blocking.map_or(f64::INFINITY, |(step, _)| step);
                if full_step.is_infinite() && partial_step.is_infinite() {
                    break 'outer SolveStatus::Infeasible;
                }
                let step = full_step.min(partial_step);
                for (value, direction) in x.iter_mut().zip(&self.z) {
                    *value += step * direction;
                }
                for j in 0..q {
                    self.lambda_working[j] += step * self.r[j];
                }
                lambda_p += step;
                excess -= step * schur;
                if full_step <= partial_step {
                    self.working.push(p);
                    self.lambda_working.push(lambda_p);
                    if !self.factorise_from(q) {
                        // p is independent of W when its Schur complement is positive;
                        // a failure here is numerical: stop with what we have.
                        self.working.pop();
                        self.lambda_working.pop();
                        break 'outer SolveStatus::Infeasible;
                    }
                    break;
                }
                // partial_step < full_step, so it is finite and a blocking row exists.
                let Some((_, blocking)) = blocking else {
                    break 'outer SolveStatus::Infeasible;
                };
                self.working.remove(blocking);
                self.lambda_working.remove(blocking);
                self.factorise_from(blocking);
                if iterations >= self.max_iterations {
                    break 'outer SolveStatus::IterationLimit;
                }
            }
        };

        for (j, &row) in self.working.iter().enumerate() {
            self.solution.lambda[row] = self.lambda_working[j];
        }
        self.solution.active.extend_from_slice(&self.working);
        self.solution.active.sort_unstable();
        self.warm.clear();
        self.warm.extend_from_slice(&self.working);
        QpSolution {
            status,
            iterations,
            violation: self.solution.violation(x, b),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    fn solver(E: &DMatrix<f64>, M: &DMatrix<f64>) -> ActiveSet {
        ActiveSet::from_dual(DualQp::new(E, M).expect("valid"), 50)
    }

    #[test]
    fn one_active_bound_is_found_exactly() {
        // min (x0−1)² + (x1−2)²  s.t. x0 + x1 ≤ 1  →  x = (0, 1), λ = 2 (for E = 2I).
        let E = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 2.0]);
        let M = DMatrix::from_row_slice(1, 2, &[1.0, 1.0]);
        let mut qp = solver(&E, &M);
        let mut x = vec![0.0; 2];
        let solution = qp.solve(&[-2.0, -4.0], &[1.0], &mut x);
        assert_eq!(solution.status, SolveStatus::Optimal);
        assert!(x[0].abs() < 1e-14 && (x[1] - 1.0).abs() < 1e-14, "{x:?}");
        assert!((qp.solution().multipliers()[0] - 2.0).abs() < 1e-14);
        assert_eq!(qp.solution().active_set(), &[0]);
    }

    #[test]
    fn contradictory_bounds_are_infeasible_with_the_violation_reported() {
        // x ≤ −1 and −x ≤ −1 (x ≥ 1) cannot both hold.
        let E = DMatrix::identity(1, 1);
        let M = DMatrix::from_row_slice(2, 1, &[1.0, -1.0]);
        let mut qp = solver(&E, &M);
        let mut x = vec![0.0];
        let solution = qp.solve(&[0.0], &[-1.0, -1.0], &mut x);
        assert_eq!(solution.status, SolveStatus::Infeasible);
        assert!(solution.violation > 1.0 - 1e-12);
        assert!(x[0].is_finite());
    }

    #[test]
    fn a_warm_start_reaches_the_same_optimum_in_fewer_changes() {
        let E = DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.5, 1.0]);
        let M = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        let mut qp = solver(&E, &M);
        let mut cold = vec![0.0; 2];
        let first = qp.solve(&[-4.0, -4.0], &[1.0, 1.0, 1.5], &mut cold);
        let mut warm = vec![0.0; 2];
        let second = qp.solve(&[-4.0, -4.0], &[1.0, 1.0, 1.5], &mut warm);
        assert_eq!(
            (first.status, second.status),
            (SolveStatus::Optimal, SolveStatus::Optimal)
        );
        assert!(
            second.iterations < first.iterations,
            "{} vs {}",
            second.iterations,
            first.iterations
        );
        assert!((cold[0] - warm[0]).abs() < 1e-14 && (cold[1] - warm[1]).abs() < 1e-14);
    }
}
