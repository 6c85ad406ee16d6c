//! The control core against numbers derived independently by
//! `tests/reference/derive_reference.py` (numpy and scipy; see that script for how each
//! quantity is derived differently from the Rust code).

mod common;

use common::{assert_close, numbers, row_major};
use serde_json::Value;
use zmpc_control::{Controller, Increment, Reference, SolveStatus};
use zmpc_proto::{Constraints, SessionConfig, decode_json};

fn reference() -> Value {
    serde_json::from_str(include_str!("../../tests/reference/paper_reference.json")).expect("reference JSON")
}

fn unconstrained_paper() -> SessionConfig {
    SessionConfig {
        constraints: Constraints::default(),
        ..SessionConfig::default()
    }
}

#[test]
fn linearisation_and_zero_order_hold_match() {
    let expected = reference();
    let model = zmpc_control::linear_model(&SessionConfig::default().plant).expect("valid");
    assert_close("A", &row_major(&model.a), &numbers(&expected["a_continuous"]), 1e-12);
    assert_close("B", model.b.as_slice(), &numbers(&expected["b_continuous"]), 1e-12);
    let controller = Controller::new(&SessionConfig::default()).expect("valid");
    let (am, bm) = controller.discrete_model();
    assert_close("Am", &row_major(am), &numbers(&expected["am"]), 1e-12);
    assert_close("Bm", bm.as_slice(), &numbers(&expected["bm"]), 1e-12);
}

#[test]
fn prediction_matrices_match() {
    let expected = reference();
    let controller = Controller::new(&SessionConfig::default()).expect("valid");
    let (f, phi) = controller.prediction_matrices();
    assert_eq!((f.nrows(), f.ncols()), (20, 5));
    assert_eq!((phi.nrows(), phi.ncols()), (20, 3));
    assert_close("F", &row_major(f), &numbers(&expected["f"]), 1e-10);
    assert_close("Phi", &row_major(phi), &numbers(&expected["phi"]), 1e-10);
}

#[test]
fn gains_and_spectral_radius_match() {
    let expected = reference();
    let controller = Controller::new(&SessionConfig::default()).expect("valid");
    let gains = controller.gains();
    assert_close("ky", &[gains.ky[0][0]], &[expected["ky"].as_f64().expect("ky")], 1e-9);
    assert_close("kmpc", &gains.kmpc[0], &numbers(&expected["kmpc"]), 1e-9);
    // K_y is the last entry of K_mpc, since F's last column and R̄s are all ones.
    assert!((gains.ky[0][0] - gains.kmpc[0][4]).abs() < 1e-9 * gains.ky[0][0].abs());
    let radius = controller.spectral_radius().expect("computed");
    assert_close(
        "rho(0.001)",
        &[radius],
        &[expected["spectral_radius"]["0.001"].as_f64().expect("rho")],
        1e-9,
    );
    assert!(controller.warnings().is_empty());

    let unstable = Controller::new(&SessionConfig {
        rw: Some(0.1),
        ..SessionConfig::default()
    })
    .expect("valid");
    let radius = unstable.spectral_radius().expect("computed");
    assert_close(
        "rho(0.1)",
        &[radius],
        &[expected["spectral_radius"]["0.1"].as_f64().expect("rho")],
        1e-9,
    );
    assert!(radius > 1.0);
    assert_eq!(unstable.warnings().len(), 1, "an unstable loop is reported");
}

/// Brings a controller to x(k−1) = previous_state, then steps it at `state` with
/// u(k−1) = previous_u.
fn step_from(controller: &mut Controller, case: &Value) -> (Vec<f64>, SolveStatus, usize, f64) {
    let previous = numbers(&case["previous_state"]);
    let state = numbers(&case["state"]);
    let reference = case["reference"].as_f64().expect("reference");
    controller
        .step(&previous, Reference::SetPoint(0.0), None)
        .expect("first step");
    let previous_u = case["previous_u"].as_f64().expect("previous_u");
    let output = controller
        .step(&state, Reference::SetPoint(reference), Some(&[previous_u]))
        .expect("step");
    let delta_u: Vec<f64> = output
        .u_plan
        .iter()
        .scan(previous_u, |last, u| {
            let delta = u - *last;
            *last = *u;
            Some(delta)
        })
        .collect();
    assert!((output.u[0] - previous_u - output.delta_u[0]).abs() < 1e-12);
    (delta_u, output.status, output.iterations, output.cost)
}

#[test]
fn unconstrained_step_and_cost_match() {
    let expected = reference();
    let case = &expected["one_step"];
    let mut controller = Controller::new(&unconstrained_paper()).expect("valid");
    let (delta_u, status, iterations, cost) = step_from(&mut controller, case);
    assert_eq!(status, SolveStatus::Unconstrained);
    assert_eq!(iterations, 0);
    assert_close("delta_u", &delta_u, &numbers(&case["delta_u"]), 1e-9);
    assert_close("cost", &[cost], &[case["cost"].as_f64().expect("cost")], 1e-9);
}

#[test]
fn bounded_step_builds_the_same_qp_and_truncates_hildreth_identically() {
    let expected = reference();
    let case = &expected["bounded_step"];
    let config: SessionConfig = decode_json(case["config"].to_string().as_bytes(), usize::MAX).expect("config");
    let mut controller = Controller::new(&config).expect("valid");
    let (delta_u, status, iterations, _) = step_from(&mut controller, case);
    let m = controller.qp().constraint_matrix();
    assert_eq!(m.nrows(), 6 + 6 + 40 + 40);
    assert_close("M", &row_major(m), &numbers(&case["m"]), 1e-10);
    let (g, b) = controller.last_qp_data();
    assert_close("g", g, &numbers(&case["g"]), 1e-9);
    assert_close("b", b, &numbers(&case["b"]), 1e-9);
    assert_eq!(status.as_str(), case["status"].as_str().expect("status"));
    assert_eq!(iterations as u64, case["iterations"].as_u64().expect("iterations"));
    assert_close("delta_u", &delta_u, &numbers(&case["delta_u"]), 1e-7);
}

/// After a gap the step estimates x(k−1) from the model: when the plant moved exactly
/// as the discrete model says, x(k) = Am·x(k−1) + Bm·u(k−1), the step after the gap
/// equals the step that saw x(k−1).
#[test]
fn a_step_after_a_gap_recovers_the_increment_from_the_model() {
    let config = SessionConfig::default();
    let mut continuous = Controller::new(&config).expect("valid");
    let (am, bm) = continuous.discrete_model();
    let previous = nalgebra::DVector::from_column_slice(&[0.3, 0.2, -0.01, 0.1]);
    let u_previous = 2.0;
    let state = am * &previous + bm.column(0) * u_previous;
    continuous
        .step(previous.as_slice(), Reference::SetPoint(1.0), None)
        .expect("step");
    let expected = continuous
        .step(state.as_slice(), Reference::SetPoint(1.0), Some(&[u_previous]))
        .expect("step")
        .u[0];
    let mut resumed = Controller::new(&config).expect("valid");
    resumed
        .step(&[-0.4, 0.0, 0.05, 0.0], Reference::SetPoint(0.0), None)
        .expect("step");
    let after_gap = resumed
        .step_with(
            state.as_slice(),
            Reference::SetPoint(1.0),
            Some(&[u_previous]),
            Increment::AcrossGap,
        )
        .expect("step")
        .u[0];
    assert!(
        (after_gap - expected).abs() < 1e-9 * expected.abs().max(1.0),
        "{after_gap} vs {expected}"
    );
}

/// The set-point path is precomputed (g = r·g_r + G_x·x_aug, J expanded); it must give
/// what the general path gives for the same value previewed over the whole horizon
/// (Rs − F·x_aug and Φ·ΔU formed in full), at the paper's horizons and at the load
/// configuration's np = 200, nc = 10, with and without active constraints.
#[test]
fn a_set_point_and_the_same_value_previewed_give_the_same_step() {
    let load = SessionConfig {
        ts: 0.01,
        np: 200,
        nc: 10,
        constraints: Constraints::paper(),
        ..SessionConfig::default()
    };
    for config in [unconstrained_paper(), SessionConfig::default(), load] {
        let mut by_set_point = Controller::new(&config).expect("valid");
        let mut by_preview = Controller::new(&config).expect("valid");
        let mut state = vec![0.1, 0.0, 0.05, 0.0];
        for k in 0..40 {
            let r = if k < 10 { 0.0 } else { 1.5 - 0.01 * k as f64 };
            let preview = vec![r; config.np];
            let u_applied = (k % 7 == 3).then_some(&[0.5][..]);
            let a = by_set_point
                .step(&state, Reference::SetPoint(r), u_applied)
                .expect("step");
            let (a_plan, a_cost, a_status) = (a.u_plan.to_vec(), a.cost, a.status);
            let g_set_point = by_set_point.last_qp_data().0.to_vec();
            let b = by_preview
                .step(&state, Reference::Preview(&preview), u_applied)
                .expect("step");
            let (b_plan, b_cost, b_status) = (b.u_plan.to_vec(), b.cost, b.status);
            assert_eq!(a_status, b_status, "np {} step {k}", config.np);
            assert_close("g", &g_set_point, by_preview.last_qp_data().0, 1e-11);
            // An unconstrained step is exact; Hildreth's constrained points are not (it stops
            // at its tolerance or its sweep cap), so a rounding-level difference in g moves
            // them further (up to 1e-10 seen at np = 200).
            let tolerance = if a_status == SolveStatus::Unconstrained {
                1e-11
            } else {
                1e-8
            };
            assert_close("u_plan", &a_plan, &b_plan, tolerance);
            assert_close("cost", &[a_cost], &[b_cost], 10.0 * tolerance);
            // A state that moves, so that Δx ≠ 0 and y ≠ r.
            state = vec![state[0] + 0.02, 0.2 * (k as f64).sin(), 0.9 * state[2], -0.01];
        }
    }
}
