//! Several inputs and outputs, against `tests/reference/derive_mimo.py` (numpy), the
//! KKT conditions and Clarabel; and a retune between two steps against a controller
//! built with the new settings that took over the memory.

#![allow(non_snake_case)]

mod common;

use common::{ClarabelQp, assert_close, numbers, row_major};
use nalgebra::DVector;
use serde_json::Value;
use zmpc_control::{Controller, Reference, SessionController, SimulatedPlant, SolveStatus};
use zmpc_proto::{Measurement, SessionConfig, SessionTune, decode_json};

fn reference() -> Value {
    serde_json::from_str(include_str!("../../tests/reference/mimo_reference.json")).expect("reference JSON")
}

fn config_of(case: &Value) -> SessionConfig {
    serde_json::from_value(case["config"].clone()).expect("config")
}

/// F, Φ, K_y, K_mpc, the spectral radius and the unconstrained closed loop, for the
/// coupled 2 × 2 plant and the cart with outputs [x, θ].
#[test]
fn prediction_gains_and_closed_loops_match_numpy() {
    let expected = reference();
    for name in ["coupled", "cart_x_theta"] {
        let case = &expected[name];
        let config = config_of(case);
        let mut controller = Controller::new(&config).expect("valid");
        let (F, phi) = controller.prediction_matrices();
        assert_close(&format!("{name} F"), &row_major(F), &numbers(&case["f"]), 1e-10);
        assert_close(&format!("{name} Phi"), &row_major(phi), &numbers(&case["phi"]), 1e-10);
        let gains = controller.gains().clone();
        let ky: Vec<f64> = gains.ky.concat();
        let kmpc: Vec<f64> = gains.kmpc.concat();
        assert_close(&format!("{name} ky"), &ky, &numbers(&case["ky"]), 1e-8);
        assert_close(&format!("{name} kmpc"), &kmpc, &numbers(&case["kmpc"]), 1e-8);
        let radius = controller.spectral_radius().expect("computed");
        assert_close(
            &format!("{name} rho"),
            &[radius],
            &[case["spectral_radius"].as_f64().expect("rho")],
            1e-9,
        );

        let plant = SimulatedPlant::new(&config.plant).expect("valid");
        let rows = case["closed_loop"].as_array().expect("rows");
        let mut state = numbers(&rows[0]["state"]);
        for (k, row) in rows.iter().enumerate() {
            let set_points = match name {
                "coupled" if k >= 5 => vec![1.0, -0.5],
                "cart_x_theta" if k >= 10 => vec![1.0, 0.0],
                _ => vec![0.0, 0.0],
            };
            assert_close(&format!("{name} k={k} state"), &state, &numbers(&row["state"]), 1e-8);
            let output = controller
                .step(&state, Reference::SetPoints(&set_points), None)
                .expect("step");
            assert_eq!(output.status, SolveStatus::Unconstrained);
            assert_close(&format!("{name} k={k} u"), output.u, &numbers(&row["u"]), 1e-8);
            let u = output.u.to_vec();
            plant.advance(&mut state, &u, config.ts, 10);
        }
    }
}

/// The coupled plant with per-input u and Δu bounds and an output bound over the
/// horizon: 6 unknowns, 44 rows. Every step's solution satisfies the KKT conditions of
/// its QP and agrees with Clarabel's.
#[test]
fn the_active_set_solves_the_larger_qp_exactly() {
    let mut config = config_of(&reference()["coupled"]);
    config.constraints = serde_json::from_value(serde_json::json!({
        "u": [[-1.2, 1.2], [-0.8, 0.8]], "du": [-0.4, 0.4],
        "states": [{"output": 1, "min": -0.3, "max": 0.3}]
    }))
    .expect("constraints");
    config.solver.kind = zmpc_proto::SolverKind::ActiveSet;
    let mut controller = Controller::new(&config).expect("valid");
    let E = controller
        .qp()
        .dual()
        .hessian_inverse()
        .clone()
        .try_inverse()
        .expect("E");
    let M = controller.qp().constraint_matrix().clone();
    assert_eq!((M.nrows(), M.ncols()), (2 * 6 + 2 * 6 + 2 * 20, 6));
    let plant = SimulatedPlant::new(&config.plant).expect("valid");
    let mut state = vec![0.2, -0.1, 0.05];
    let mut active_steps = 0;
    for k in 0..60 {
        let set_points = if k >= 5 { [1.0, -0.5] } else { [0.0, 0.0] };
        let output = controller
            .step(&state, Reference::SetPoints(&set_points), None)
            .expect("step");
        let (u, status) = (output.u.to_vec(), output.status);
        let previous_u: Vec<f64> = output.u.iter().zip(output.delta_u).map(|(u, du)| u - du).collect();
        let plan = output.u_plan.to_vec();
        assert!(
            matches!(status, SolveStatus::Optimal | SolveStatus::Unconstrained),
            "k={k}: {status}"
        );
        let (g, b) = controller.last_qp_data();
        let lambda = controller.qp().solution().multipliers().to_vec();
        let x = DVector::from_column_slice(&common::plan_moves(&plan, &previous_u));
        // Stationarity E·x + g + Mᵀλ = 0, primal and dual feasibility, complementarity.
        let stationarity =
            &E * &x + DVector::from_column_slice(g) + M.transpose() * DVector::from_column_slice(&lambda);
        let scale = E.amax() * (1.0 + x.amax());
        assert!(
            stationarity.amax() < 1e-9 * scale,
            "k={k}: stationarity {}",
            stationarity.amax()
        );
        let slack = DVector::from_column_slice(b) - &M * &x;
        assert!(slack.min() > -1e-9, "k={k}: infeasible by {}", -slack.min());
        assert!(lambda.iter().all(|l| *l >= -1e-12), "k={k}: negative multiplier");
        let complementarity = lambda
            .iter()
            .zip(slack.iter())
            .map(|(l, s)| (l * s).abs())
            .fold(0.0, f64::max);
        assert!(complementarity < 1e-8, "k={k}: complementarity {complementarity}");
        if status == SolveStatus::Optimal {
            active_steps += 1;
            let (clarabel, _) = ClarabelQp::new(&E, &M, g, b, true).solve(g, b);
            for (a, c) in x.iter().zip(&clarabel) {
                assert!((a - c).abs() < 1e-5, "k={k}: {a} vs Clarabel's {c}");
            }
        }
        plant.advance(&mut state, &u, config.ts, 1);
    }
    assert!(active_steps >= 5, "steps with active bounds: {active_steps}");
}

/// A tune at k = 50 continues exactly as a controller built with the new settings that
/// took over x(49) and u(49); a replaced config (PUT) would instead start from Δx = 0.
#[test]
fn a_tune_between_steps_keeps_the_memory() {
    let before: SessionConfig = decode_json(
        br#"{"constraints": {"du": [-10, 10], "u": [-30, 30]}, "solver": {"kind": "active_set"}}"#,
        usize::MAX,
    )
    .expect("config");
    let tune: SessionTune = decode_json(
        br#"{"rw": 0.004, "constraints": {"du": [-6, 6], "states": [{"index": 2, "min": -0.2, "max": 0.2}]}}"#,
        usize::MAX,
    )
    .expect("tune");
    let after = before.tuned(&tune).expect("applies");
    let plant = SimulatedPlant::new(&before.plant).expect("valid");
    let measurement = |seq: u64, state: &[f64]| Measurement::new(seq, state.to_vec(), if seq > 10 { 1.0 } else { 0.0 });

    let mut tuned = SessionController::new(Controller::new(&before).expect("valid")).expect("session");
    let mut states = Vec::new();
    let mut forces = Vec::new();
    let mut state = vec![0.0, 0.0, 0.03, 0.0];
    for k in 0..100u64 {
        if k == 50 {
            tuned
                .retune(Controller::new(&after).expect("valid"))
                .expect("same dimensions");
            assert_eq!(
                tuned.controller().config(),
                Controller::new(&after).expect("valid").config()
            );
        }
        let command = tuned.answer(&measurement(k + 1, &state)).expect("answer").command;
        states.push(state.clone());
        forces.push(command.u.clone());
        plant.advance(&mut state, &command.u, before.ts, 10);
    }

    // A controller with the new settings, given the memory the tune kept: x(49) by a
    // step at x(49), and u(49) as the input applied.
    let mut fresh = Controller::new(&after).expect("valid");
    fresh.step(&states[49], Reference::SetPoint(1.0), None).expect("step");
    for k in 50..100 {
        let u_applied = (k == 50).then_some(forces[49].as_slice());
        let output = fresh
            .step(&states[k], Reference::SetPoint(1.0), u_applied)
            .expect("step");
        assert_close(&format!("k={k}"), output.u, &forces[k], 1e-12);
    }
    // A new controller instead (what a PUT does) starts over: Δx = 0, u(k−1) = 0.
    let mut replaced = Controller::new(&after).expect("valid");
    let restarted = replaced
        .step(&states[50], Reference::SetPoint(1.0), None)
        .expect("step")
        .u[0];
    assert!(
        (restarted - forces[50][0]).abs() > 1e-3,
        "{restarted} vs {:?}",
        forces[50]
    );
}

/// A tune of other dimensions is handed back and changes nothing.
#[test]
fn a_tune_of_other_dimensions_is_refused() {
    let mut session =
        SessionController::new(Controller::new(&SessionConfig::default()).expect("valid")).expect("session");
    session
        .answer(&Measurement::new(1, vec![0.0, 0.0, 0.02, 0.0], 1.0))
        .expect("answer");
    let other = SessionConfig {
        np: 30,
        ..SessionConfig::default()
    };
    let before = session.controller().linear().expect("linear").memory().clone();
    assert!(session.retune(Controller::new(&other).expect("valid")).is_err());
    assert_eq!(session.controller().linear().expect("linear").memory(), &before);
    assert_eq!(session.controller().config().np, 20);
}
