//! Helpers shared by the control core's tests and benchmark: a second QP solver
//! (Clarabel, interior point), a small seeded random generator, and the comparisons
//! with the numpy references.
#![allow(dead_code, non_snake_case)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};
use nalgebra::DMatrix;

/// Clarabel set up once for min ½xᵀEx + gᵀx s.t. Mx ≤ b, then re-solved for new (g, b).
pub struct ClarabelQp {
    solver: DefaultSolver<f64>,
}

impl ClarabelQp {
    /// Sets up the QP. `tight` asks for 1e-10 tolerances instead of Clarabel's defaults.
    pub fn new(E: &DMatrix<f64>, M: &DMatrix<f64>, g: &[f64], b: &[f64], tight: bool) -> Self {
        let mut settings = DefaultSettingsBuilder::default();
        settings.verbose(false).presolve_enable(false);
        if tight {
            settings.tol_gap_abs(1e-10).tol_gap_rel(1e-10).tol_feas(1e-10);
        }
        let settings = settings.build().expect("settings");
        let cones = [NonnegativeConeT(M.nrows())];
        let solver =
            DefaultSolver::new(&csc(&E.upper_triangle()), g, &csc(M), b, &cones, settings).expect("Clarabel setup");
        Self { solver }
    }

    /// Replaces g and b and solves; returns x and Clarabel's status.
    pub fn solve(&mut self, g: &[f64], b: &[f64]) -> (Vec<f64>, SolverStatus) {
        self.solver.update_q(&g.to_vec()).expect("update q");
        self.solver.update_b(&b.to_vec()).expect("update b");
        self.solver.solve();
        (self.solver.solution.x.clone(), self.solver.solution.status)
    }
}

/// A dense matrix in compressed-sparse-column form, keeping every entry so that the
/// structure never changes between updates.
fn csc(matrix: &DMatrix<f64>) -> CscMatrix<f64> {
    let (rows, columns) = matrix.shape();
    let colptr = (0..=columns).map(|j| j * rows).collect();
    let rowval = (0..columns).flat_map(|_| 0..rows).collect();
    CscMatrix::new(rows, columns, colptr, rowval, matrix.as_slice().to_vec())
}

/// xorshift64*: a small, seeded, reproducible generator for test data.
pub struct Random(u64);

impl Random {
    pub fn new(seed: u64) -> Self {
        Self(seed.max(1))
    }

    /// Uniform in [−1, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let bits = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11;
        bits as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    pub fn matrix(&mut self, rows: usize, columns: usize) -> DMatrix<f64> {
        DMatrix::from_fn(rows, columns, |_, _| self.uniform())
    }

    pub fn vector(&mut self, len: usize) -> Vec<f64> {
        (0..len).map(|_| self.uniform()).collect()
    }
}

/// Every number of a JSON value (nested arrays flattened, in order).
pub fn numbers(value: &serde_json::Value) -> Vec<f64> {
    match value {
        serde_json::Value::Array(items) => items.iter().flat_map(numbers).collect(),
        serde_json::Value::Number(number) => vec![number.as_f64().expect("f64")],
        other => panic!("not a number: {other}"),
    }
}

/// Asserts |a − b| ≤ tolerance·max(1, |b|) element-wise.
pub fn assert_close(name: &str, actual: &[f64], expected: &[f64], tolerance: f64) {
    assert_eq!(actual.len(), expected.len(), "{name}: length");
    for (i, (a, b)) in actual.iter().zip(expected).enumerate() {
        assert!(
            (a - b).abs() <= tolerance * b.abs().max(1.0),
            "{name}[{i}]: {a} vs {b} (tolerance {tolerance})"
        );
    }
}

/// A matrix's entries row by row, as numpy writes them.
pub fn row_major(matrix: &DMatrix<f64>) -> Vec<f64> {
    matrix.transpose().iter().copied().collect()
}

/// ΔU from a plan u(k..k+nc−1) and u(k−1), inputs inner: u_i − u_{i−1}.
pub fn plan_moves(plan: &[f64], previous_u: &[f64]) -> Vec<f64> {
    let m = previous_u.len();
    (0..plan.len())
        .map(|i| plan[i] - if i < m { previous_u[i] } else { plan[i - m] })
        .collect()
}

/// A Kalman filter on the cart's x and θ with the default noises.
pub fn kalman_on_x_and_theta() -> zmpc_proto::EstimatorConfig {
    zmpc_proto::EstimatorConfig {
        kind: zmpc_proto::EstimatorKind::Kalman,
        measured: vec![0, 2],
        process_noise: None,
        measurement_noise: None,
        disturbance_noise: None,
    }
}
