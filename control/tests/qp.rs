//! Hildreth's results against the KKT conditions and against a second solver
//! (Clarabel, an interior-point method) on random strictly convex QPs and on the
//! controller's own QPs.
#![allow(non_snake_case)]

mod common;

use common::{ClarabelQp, Random};
use nalgebra::{DMatrix, DVector};
use zmpc_control::{ActiveSet, Controller, DualQp, Hildreth, Reference, SolveStatus, StepOutput};
use zmpc_proto::{Constraints, SessionConfig, SolverKind};

/// Checks the KKT conditions (eq. 28) of (x, λ) within `tolerance`.
fn assert_kkt(E: &DMatrix<f64>, M: &DMatrix<f64>, g: &[f64], b: &[f64], x: &[f64], lambda: &[f64], tolerance: f64) {
    let x = DVector::from_column_slice(x);
    let lambda_v = DVector::from_column_slice(lambda);
    let stationarity = E * &x + DVector::from_column_slice(g) + M.transpose() * &lambda_v;
    assert!(stationarity.amax() < tolerance, "stationarity {}", stationarity.amax());
    let slack = M * &x - DVector::from_column_slice(b);
    for i in 0..b.len() {
        assert!(lambda[i] >= 0.0, "dual feasibility λ[{i}] = {}", lambda[i]);
        assert!(slack[i] < tolerance, "primal feasibility row {i}: {}", slack[i]);
        assert!(
            (lambda[i] * slack[i]).abs() < tolerance,
            "complementarity row {i}: {}",
            lambda[i] * slack[i]
        );
    }
}

/// E = 2(ΦᵀΦ + rw·I) of a controller.
fn hessian_of(controller: &Controller) -> DMatrix<f64> {
    let (_, phi) = controller.prediction_matrices();
    let nc = phi.ncols();
    (phi.transpose() * phi + DMatrix::identity(nc, nc) * controller.config().rw_or_default()) * 2.0
}

/// ΔU agrees with Clarabel's to 1e-3 N: on the controller's ill-conditioned Hessian
/// (rw = 0.001) Clarabel's interior-point tolerance shows in x long before it shows in
/// the objective or the KKT conditions, which the callers check tightly.
fn assert_near_clarabel(k: usize, delta_u: &[f64], x_reference: &[f64]) {
    for (j, (ours, theirs)) in delta_u.iter().zip(x_reference).enumerate() {
        assert!((ours - theirs).abs() < 1e-3, "k={k} ΔU[{j}] {ours} vs {theirs}");
    }
}

/// x is Clarabel's solution of the same random QP, to 1e-6.
fn assert_solves_like_clarabel(case: usize, E: &DMatrix<f64>, M: &DMatrix<f64>, g: &[f64], b: &[f64], x: &[f64]) {
    let (x_reference, status) = ClarabelQp::new(E, M, g, b, true).solve(g, b);
    assert_eq!(status, clarabel::solver::SolverStatus::Solved, "case {case}");
    assert_eq!(x_reference.len(), x.len(), "case {case}");
    for (i, (ours, theirs)) in x.iter().zip(&x_reference).enumerate() {
        assert!((ours - theirs).abs() < 1e-6, "case {case}: x[{i}] {ours} vs {theirs}");
    }
}

/// ΔU from a step's plan: u(k+j) − u(k+j−1), with u(k−1) = u(k) − Δu(k).
fn delta_u_of(output: &StepOutput<'_>) -> Vec<f64> {
    let mut last = output.u[0] - output.delta_u[0];
    output
        .u_plan
        .iter()
        .map(|planned| {
            let delta = planned - last;
            last = *planned;
            delta
        })
        .collect()
}

#[test]
fn random_qps_agree_with_clarabel_and_satisfy_kkt() {
    let mut random = Random::new(0x5eed);
    let mut constrained = 0;
    for case in 0..200 {
        let n = 1 + case % 6;
        let rows = 1 + (case * 7) % 12;
        let L = random.matrix(n, n);
        let E = &L * L.transpose() + DMatrix::identity(n, n);
        let M = random.matrix(rows, n);
        let g = random.vector(n).iter().map(|v| 4.0 * v).collect::<Vec<_>>();
        // b > 0 makes x = 0 strictly feasible, so every problem has a solution.
        let b = random.vector(rows).iter().map(|v| 0.2 + v.abs()).collect::<Vec<_>>();

        let mut qp = Hildreth::new(&E, &M, 100_000, 1e-24).expect("valid");
        let mut x = vec![0.0; n];
        let solution = qp.solve(&g, &b, &mut x);
        assert_ne!(solution.status, SolveStatus::IterationLimit, "case {case}");
        constrained += usize::from(solution.status == SolveStatus::Optimal);
        assert_kkt(&E, &M, &g, &b, &x, qp.solution().multipliers(), 1e-7);

        assert_solves_like_clarabel(case, &E, &M, &g, &b, &x);
    }
    assert!(constrained > 50, "enough cases have active constraints: {constrained}");
}

/// Along the bounded paper scenario, every QP the controller builds is solved to the
/// same ΔU by Clarabel, when Hildreth is run to convergence.
#[test]
fn controller_qps_agree_with_clarabel() {
    let mut config = SessionConfig {
        constraints: Constraints::paper_bounded(),
        ..SessionConfig::default()
    };
    config.solver.max_iterations = 10_000;
    config.solver.tolerance = 1e-22;
    let mut controller = Controller::new(&config).expect("valid");
    let plant = zmpc_control::SimulatedPlant::new(&config.plant).expect("valid");
    let E = hessian_of(&controller);
    let M = controller.qp().constraint_matrix().clone();
    let mut state = vec![0.0; 4];
    let mut clarabel: Option<ClarabelQp> = None;
    let mut compared = 0;
    for k in 0..80 {
        let r = if k >= 10 { 1.0 } else { 0.0 };
        let output = controller.step(&state, Reference::SetPoint(r), None).expect("step");
        let (u, status) = (output.u.to_vec(), output.status);
        let delta_u = delta_u_of(&output);
        if status == SolveStatus::Optimal {
            let (g, b) = controller.last_qp_data();
            let solver = clarabel.get_or_insert_with(|| ClarabelQp::new(&E, &M, g, b, true));
            let (x_reference, clarabel_status) = solver.solve(g, b);
            assert_eq!(clarabel_status, clarabel::solver::SolverStatus::Solved, "k={k}");
            let lambda = controller.qp().solution().multipliers().to_vec();
            let kkt_tolerance = 1e-7 * (1.0 + b.iter().fold(0.0f64, |a, v| a.max(v.abs())));
            assert_kkt(&E, &M, g, b, &delta_u, &lambda, kkt_tolerance);
            let x_ref = DVector::from_column_slice(&x_reference);
            let objective = |x: &DVector<f64>| 0.5 * x.dot(&(&E * x)) + x.dot(&DVector::from_column_slice(g));
            // The controller's Hessian is ill-conditioned (rw = 0.001), so Clarabel's
            // interior-point tolerance shows in x long before it shows in the objective:
            // compare the objective tightly (and Hildreth against KKT), x only to 1e-3 N.
            let (hildreth_objective, clarabel_objective) =
                (objective(&DVector::from_column_slice(&delta_u)), objective(&x_ref));
            assert!(
                (hildreth_objective - clarabel_objective).abs() <= 1e-10 * clarabel_objective.abs().max(1.0),
                "k={k} objective {hildreth_objective} vs {clarabel_objective}"
            );
            assert_near_clarabel(k, &delta_u, &x_reference);
            compared += 1;
        }
        plant.advance(&mut state, &u, config.ts, 10);
    }
    assert!(compared >= 5, "constrained steps compared: {compared}");
}

/// The active-set solver is exact: on random strictly convex QPs its result satisfies
/// the KKT conditions tightly and equals Clarabel's, and a contradictory constraint set
/// is reported `infeasible`.
#[test]
fn active_set_is_exact_on_random_qps_and_detects_infeasibility() {
    let mut random = Random::new(0xac71fe);
    let mut constrained = 0;
    for case in 0..300 {
        let n = 1 + case % 6;
        let rows = 1 + (case * 7) % 14;
        let L = random.matrix(n, n);
        let E = &L * L.transpose() + DMatrix::identity(n, n);
        let M = random.matrix(rows, n);
        let g: Vec<f64> = random.vector(n).iter().map(|v| 4.0 * v).collect();
        let b: Vec<f64> = random.vector(rows).iter().map(|v| 0.2 + v.abs()).collect();
        let mut qp = ActiveSet::from_dual(DualQp::new(&E, &M).expect("valid"), 100);
        let mut x = vec![0.0; n];
        let solution = qp.solve(&g, &b, &mut x);
        assert!(
            matches!(solution.status, SolveStatus::Optimal | SolveStatus::Unconstrained),
            "case {case}: {:?}",
            solution.status
        );
        constrained += usize::from(solution.status == SolveStatus::Optimal);
        assert_kkt(&E, &M, &g, &b, &x, qp.solution().multipliers(), 1e-9);
        assert_solves_like_clarabel(case, &E, &M, &g, &b, &x);
        // Warm-started from this active set, the same problem needs no change at all.
        let again = qp.solve(&g, &b, &mut x);
        if solution.status == SolveStatus::Optimal {
            assert_eq!(again.iterations, 0, "case {case}");
        }
    }
    assert!(constrained > 80, "cases with active constraints: {constrained}");

    // a·x ≤ −1 and −a·x ≤ −1 together are infeasible.
    for case in 0..20 {
        let n = 1 + case % 4;
        let E = DMatrix::identity(n, n);
        let a = random.matrix(1, n);
        let M = DMatrix::from_fn(2, n, |i, j| if i == 0 { a[(0, j)] } else { -a[(0, j)] });
        let mut qp = ActiveSet::from_dual(DualQp::new(&E, &M).expect("valid"), 100);
        let mut x = vec![0.0; n];
        let solution = qp.solve(&random.vector(n), &[-1.0, -1.0], &mut x);
        assert_eq!(solution.status, SolveStatus::Infeasible, "case {case}");
        assert!(solution.violation >= 1.0 - 1e-9 && x.iter().all(|v| v.is_finite()));
    }
}

/// With state bounds over the horizon, Hildreth stops at its sweep cap where the
/// active-set solver reaches the exact optimum: closed loop, the active-set controller
/// keeps the bounds within 1e-9 and matches Clarabel at every constrained step.
#[test]
fn active_set_controller_solves_the_hard_bounded_qps_exactly() {
    let mut config = SessionConfig {
        constraints: Constraints::paper_bounded(),
        ..SessionConfig::default()
    };
    config.solver.kind = SolverKind::ActiveSet;
    let mut controller = Controller::new(&config).expect("valid");
    let plant = zmpc_control::SimulatedPlant::new(&config.plant).expect("valid");
    let E = hessian_of(&controller);
    let M = controller.qp().constraint_matrix().clone();
    let mut clarabel: Option<ClarabelQp> = None;
    let mut state = vec![0.0; 4];
    let mut compared = 0;
    for k in 0..150 {
        let r = if k >= 10 { 1.0 } else { 0.0 };
        let output = controller.step(&state, Reference::SetPoint(r), None).expect("step");
        let (u, status, violation) = (output.u.to_vec(), output.status, output.violation);
        assert!(
            matches!(status, SolveStatus::Optimal | SolveStatus::Unconstrained),
            "k={k}: {status}"
        );
        assert!(violation < 1e-9, "k={k}: violation {violation}");
        if status == SolveStatus::Optimal {
            let delta_u = delta_u_of(&output);
            let (g, b) = controller.last_qp_data();
            let lambda = controller.qp().solution().multipliers().to_vec();
            assert_kkt(
                &E,
                &M,
                g,
                b,
                &delta_u,
                &lambda,
                1e-7 * (1.0 + b.iter().fold(0.0f64, |a, v| a.max(v.abs()))),
            );
            let solver = clarabel.get_or_insert_with(|| ClarabelQp::new(&E, &M, g, b, true));
            let (x_reference, _) = solver.solve(g, b);
            assert_near_clarabel(k, &delta_u, &x_reference);
            compared += 1;
        }
        plant.advance(&mut state, &u, config.ts, 10);
    }
    assert!(compared >= 10, "constrained steps: {compared}");
}

/// Found by the 10⁵-case config fuzz run: bounds at the edge of f64 overflow the active
/// set's step to NaN, which once chose a blocking row that did not exist (a panic).
#[test]
fn bounds_near_the_largest_float_end_in_a_status_not_a_panic() {
    let mut config = SessionConfig {
        np: 32,
        nc: 26,
        constraints: Constraints {
            u: Some(zmpc_proto::Bounds { min: 1e308, max: 1e308 }.into()),
            du: None,
            states: Vec::new(),
            path: Vec::new(),
        },
        ..SessionConfig::default()
    };
    for kind in [SolverKind::ActiveSet, SolverKind::Hildreth] {
        config.solver.kind = kind;
        let mut controller = Controller::new(&config).expect("valid");
        for state in [[0.01, 0.0, 0.01, 0.0], [0.5, -1.0, 0.1, 0.3]] {
            match controller.step(&state, Reference::SetPoint(1.0), None) {
                Ok(output) => assert!(output.u[0].is_finite(), "{kind:?}: {:?}", output.u),
                Err(error) => assert_eq!(error, zmpc_control::StepError::NonFiniteResult, "{kind:?}"),
            }
        }
    }
}
