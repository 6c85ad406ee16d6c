//! The estimator and the soft bounds against the numpy reference
//! (`tests/reference/derive_estimation.py`: scipy's DARE, quadprog's QPs), and their
//! promises: the exact penalty, plans inside the hard input bounds whatever the solver
//! returns, soft QPs that are never infeasible, and the session's rules with `measured`.

mod common;

use common::{assert_close, numbers, plan_moves};
use serde_json::Value;
use zmpc_control::{
    Controller, Estimator, FALL_ANGLE, Reference, SessionController, SimulatedPlant, SolveStatus, StepError,
};
use zmpc_proto::{
    Bounds, Constraints, EstimatorConfig, InputBounds, Measurement, SessionConfig, SoftPenalty, SolverKind,
    SolverSettings, StateBound,
};

fn reference() -> Value {
    serde_json::from_str(include_str!("../../tests/reference/estimation_reference.json")).expect("reference JSON")
}

fn estimator_config(measurement_noise: Option<Vec<f64>>) -> EstimatorConfig {
    EstimatorConfig {
        measurement_noise,
        ..common::kalman_on_x_and_theta()
    }
}

fn active_set() -> SolverSettings {
    SolverSettings {
        kind: SolverKind::ActiveSet,
        max_iterations: 200,
        ..SolverSettings::default()
    }
}

#[test]
fn the_kalman_gain_and_covariance_match_scipy() {
    let reference = reference();
    let controller = Controller::new(&SessionConfig::default()).expect("valid");
    let (am, bm) = controller.discrete_model();
    for (name, given) in [("defaults", None), ("noisy_sensor", Some(()))] {
        let case = &reference["estimators"][name];
        let noise = given.map(|()| numbers(&case["measurement_noise"]));
        let estimator =
            Estimator::new(am, bm, &SessionConfig::default().plant, &estimator_config(noise)).expect("detectable");
        assert_close(
            &format!("{name} gain"),
            &common::row_major(estimator.gain()),
            &numbers(&case["gain"]),
            1e-6,
        );
        // P is of the order of the noises (1e-11 … 1e-2): compare it relative to its norm.
        let expected = numbers(&case["covariance"]);
        let scale = expected.iter().fold(0.0_f64, |largest, value| largest.max(value.abs()));
        let actual: Vec<f64> = common::row_major(estimator.covariance())
            .iter()
            .map(|p| p / scale)
            .collect();
        let expected: Vec<f64> = expected.iter().map(|p| p / scale).collect();
        assert_close(&format!("{name} covariance"), &actual, &expected, 1e-6);
    }
}

/// The session's rules with an estimator, step by step against numpy: the linearised
/// cart under a 1 N force from k = 30 that the controller does not know, measured in
/// x and θ only.
#[test]
fn the_closed_loop_with_the_estimator_matches_numpy() {
    let reference = reference();
    let case = &reference["closed_loop"];
    let config = SessionConfig {
        rw: Some(case["rw"].as_f64().expect("rw")),
        solver: active_set(),
        estimator: Some(estimator_config(None)),
        ..SessionConfig::default()
    };
    let mut session = SessionController::new(Controller::new(&config).expect("valid")).expect("valid");
    let (am, bm) = {
        let (am, bm) = session.controller().linear().expect("linear").discrete_model();
        (am.clone(), bm.clone())
    };
    let from = case["disturbance_from"].as_u64().expect("from");
    let mut x = nalgebra::DVector::<f64>::zeros(4);
    for (k, row) in case["rows"].as_array().expect("rows").iter().enumerate() {
        assert_close(&format!("x({k})"), x.as_slice(), &numbers(&row["x"]), 1e-6);
        let r = if k >= 10 { 1.0 } else { 0.0 };
        let measurement = Measurement::of_measured(k as u64, vec![x[0], x[2]], r);
        let command = session.answer(&measurement).expect("answer").command;
        let estimate = command.state_estimate.clone().expect("an estimate");
        assert_close(&format!("xhat({k})"), &estimate, &numbers(&row["xhat"]), 1e-6);
        assert_close(&format!("u({k})"), &command.u, &[row["u"].as_f64().expect("u")], 1e-6);
        let estimator = session.estimator().expect("estimator");
        assert_close(
            &format!("dhat({k})"),
            estimator.disturbance(),
            &[row["dhat"].as_f64().expect("dhat")],
            1e-6,
        );
        let force = command.u[0] + if k as u64 >= from { 1.0 } else { 0.0 };
        x = &am * &x + &bm * force;
    }
    // Offset-free: the cart is at the set-point and d̂ is the force.
    assert!((x[0] - 1.0).abs() < 1e-4, "x = {}", x[0]);
    assert!((session.estimator().expect("estimator").disturbance()[0] - 1.0).abs() < 1e-6);
}

/// The paper's cart under |u| ≤ 40, |Δu| ≤ 10 and |θ| ≤ 0.05, hard or soft.
fn angle_bounded(soft: Option<SoftPenalty>, solver: SolverSettings) -> SessionConfig {
    let bound = StateBound::state(2, -0.05, 0.05);
    SessionConfig {
        rw: Some(0.003),
        constraints: Constraints {
            u: Some(InputBounds::All(Bounds { min: -40.0, max: 40.0 })),
            states: vec![match soft {
                Some(penalty) => bound.softened(penalty),
                None => bound,
            }],
            ..Constraints::paper()
        },
        solver,
        ..SessionConfig::default()
    }
}

/// One step at `state` after a sample at rest (so Δx = x): the moves, slack, cost,
/// status and violation.
fn step_after_rest(
    config: &SessionConfig,
    state: &[f64],
) -> (Controller, Vec<f64>, Option<f64>, f64, SolveStatus, f64) {
    let mut controller = Controller::new(config).expect("valid");
    controller
        .step(&[0.0; 4], Reference::SetPoint(0.0), None)
        .expect("rest");
    let output = controller.step(state, Reference::SetPoint(0.0), None).expect("step");
    let moves = plan_moves(output.u_plan, &[0.0]);
    let (slack, cost, status, violation) = (output.slack, output.cost, output.status, output.violation);
    (controller, moves, slack, cost, status, violation)
}

#[test]
fn soft_qps_match_quadprog_with_an_explicit_slack() {
    let reference = reference();
    for case in reference["soft"]["cases"].as_array().expect("cases") {
        let name = case["name"].as_str().expect("name");
        let state = numbers(&case["state"]);
        let (_, moves, slack, cost, status, _) =
            step_after_rest(&angle_bounded(Some(SoftPenalty::default()), active_set()), &state);
        assert_ne!(status, SolveStatus::Infeasible, "{name}");
        assert_close(&format!("{name} du"), &moves, &numbers(&case["du"]), 1e-6);
        assert_close(
            &format!("{name} slack"),
            &[slack.expect("soft")],
            &[case["slack"].as_f64().expect("slack")],
            1e-6,
        );
        assert_close(
            &format!("{name} cost"),
            &[cost],
            &[case["cost"].as_f64().expect("cost")],
            1e-6,
        );

        // Hildreth on the same soft QP, given the sweeps to converge. Where the plan
        // accepts a violation of hundreds of radians (the push: the incremental model
        // extrapolates the jump), its dual converges too slowly to compare; its plan
        // still keeps to the hard input bounds.
        let hildreth = SolverSettings {
            max_iterations: 10_000,
            tolerance: 1e-14,
            ..SolverSettings::default()
        };
        let (_, moves, _, _, status, _) =
            step_after_rest(&angle_bounded(Some(SoftPenalty::default()), hildreth), &state);
        assert_ne!(status, SolveStatus::Infeasible, "{name}: Hildreth");
        if case["slack"].as_f64().expect("slack") < 1.0 {
            assert_close(&format!("{name} Hildreth du"), &moves, &numbers(&case["du"]), 1e-3);
        } else {
            assert!(
                moves.iter().all(|move_| move_.abs() <= 10.0),
                "{name}: Hildreth {moves:?}"
            );
        }

        // The hard problem: infeasible exactly where quadprog says so.
        let (_, hard_moves, _, _, hard_status, violation) = step_after_rest(&angle_bounded(None, active_set()), &state);
        if case["hard_feasible"].as_bool().expect("feasible") {
            assert_close(
                &format!("{name} hard du"),
                &hard_moves,
                &numbers(&case["hard_du"]),
                1e-6,
            );
        } else {
            assert_eq!(hard_status, SolveStatus::Infeasible, "{name}");
            assert!(violation > 0.0, "{name}: the solver's own violation is reported");
        }
    }
}

/// The exact penalty: where the hard QP is feasible, the soft solution is the hard one
/// once ρ₁ exceeds the sum of the bound's multipliers, and not below it.
#[test]
fn the_soft_solution_is_the_hard_one_above_the_multipliers() {
    let mut checked = 0;
    for step in 0..40 {
        let theta = -0.045 + 0.0025 * step as f64;
        let state = [0.02 * (step % 5) as f64, 0.0, theta, 0.05 * ((step % 7) as f64 - 3.0)];
        let (hard, hard_moves, _, _, status, _) = step_after_rest(&angle_bounded(None, active_set()), &state);
        if status == SolveStatus::Infeasible {
            continue;
        }
        let rows = hard.qp().n_constraints();
        let angle_rows = rows - 2 * 20;
        let multipliers: f64 = hard.qp().solution().multipliers()[angle_rows..].iter().sum();
        let above = SoftPenalty {
            linear: 1.01 * multipliers + 1e-6,
            quadratic: 10.0,
        };
        let (_, soft_moves, slack, ..) = step_after_rest(&angle_bounded(Some(above), active_set()), &state);
        assert_close(&format!("step {step}: soft = hard"), &soft_moves, &hard_moves, 1e-9);
        assert!(slack.expect("soft") <= 1e-12, "step {step}: slack {slack:?}");
        if multipliers > 1e-3 {
            let below = SoftPenalty {
                linear: 0.5 * multipliers,
                quadratic: 10.0,
            };
            let (_, moves, slack, ..) = step_after_rest(&angle_bounded(Some(below), active_set()), &state);
            assert!(
                slack.expect("soft") > 0.0,
                "step {step}: below the multipliers the bound gives"
            );
            assert!(moves.iter().zip(&hard_moves).any(|(a, b)| (a - b).abs() > 1e-9));
            checked += 1;
        }
    }
    assert!(checked >= 3, "only {checked} steps had an active angle bound");
}

/// Every element of a plan within the hard bounds, |Δu| ≤ `du` and |u| ≤ `u`.
fn assert_within(name: &str, plan: &[f64], previous: f64, u: f64, du: f64) {
    for (i, move_) in plan_moves(plan, &[previous]).iter().enumerate() {
        assert!(move_.abs() <= du, "{name}: move {i} is {move_}");
        assert!(plan[i].abs() <= u, "{name}: u_plan[{i}] is {}", plan[i]);
    }
}

#[test]
fn an_infeasible_step_leaves_within_the_hard_input_bounds() {
    let mut controller = Controller::new(&angle_bounded(None, active_set())).expect("valid");
    controller
        .step(&[0.0; 4], Reference::SetPoint(0.0), None)
        .expect("rest");
    let previous = controller.previous_u()[0];
    let output = controller
        .step(&[0.0, 0.0, 0.03, 0.6], Reference::SetPoint(0.0), None)
        .expect("step");
    assert_eq!(output.status, SolveStatus::Infeasible);
    assert!(output.violation > 0.0);
    assert_within("infeasible", output.u_plan, previous, 40.0, 10.0);
    assert_eq!(
        output.delta_u[0],
        output.u[0] - previous,
        "du is u0 − u(k−1) after the projection"
    );
    let u = output.u[0];
    assert_eq!(controller.previous_u(), [u], "the memory takes the projected u");
}

/// The paper-bounded scenario on Hildreth's 38 sweeps: the truncated steps show in the
/// status and the violation, never in a force.
#[test]
fn truncated_hildreth_steps_leave_within_the_hard_input_bounds() {
    let config = SessionConfig {
        constraints: Constraints::paper_bounded(),
        ..SessionConfig::default()
    };
    let mut controller = Controller::new(&config).expect("valid");
    let plant = SimulatedPlant::new(&config.plant).expect("valid");
    let mut state = vec![0.0; 4];
    let mut truncated = 0;
    for k in 0..150 {
        let r = if k >= 10 { 1.0 } else { 0.0 };
        let previous = controller.previous_u()[0];
        let output = controller.step(&state, Reference::SetPoint(r), None).expect("step");
        if output.status == SolveStatus::IterationLimit {
            truncated += 1;
        }
        assert_within(&format!("k = {k}"), output.u_plan, previous, 40.0, 10.0);
        let u = output.u.to_vec();
        plant.advance(&mut state, &u, config.ts, 10);
    }
    assert!(
        truncated >= 5,
        "only {truncated} truncated steps: the test would prove nothing"
    );
}

/// The paper-bounded scenario with soft track and angle limits: never infeasible, the
/// cart beyond its track by no more than the slack the plan accepted, the pendulum up,
/// with either solver.
#[test]
fn soft_limits_make_the_paper_bounded_scenario_always_feasible() {
    for solver in [active_set(), SolverSettings::default()] {
        let mut constraints = Constraints::paper_bounded();
        for bound in &mut constraints.states {
            bound.soft = Some(SoftPenalty::default());
        }
        // A track end the 1 m step presses against.
        constraints.states[0].max = 0.9;
        let config = SessionConfig {
            constraints,
            solver,
            ..SessionConfig::default()
        };
        let mut controller = Controller::new(&config).expect("valid");
        let plant = SimulatedPlant::new(&config.plant).expect("valid");
        let mut state = vec![0.0; 4];
        let mut largest_slack: f64 = 0.0;
        let mut beyond: f64 = 0.0;
        for k in 0..150 {
            let r = if k >= 10 { 1.0 } else { 0.0 };
            let output = controller.step(&state, Reference::SetPoint(r), None).expect("step");
            assert_ne!(output.status, SolveStatus::Infeasible, "{:?} k = {k}", solver.kind);
            largest_slack = largest_slack.max(output.slack.expect("soft"));
            let u = output.u.to_vec();
            plant.advance(&mut state, &u, config.ts, 10);
            beyond = beyond.max(state[0] - 0.9).max(-0.3 - state[0]);
            assert!(
                state[2].abs() < FALL_ANGLE,
                "{:?} k = {k}: the pendulum fell",
                solver.kind
            );
        }
        // The nonlinear plant may drift past the linear prediction by a little.
        assert!(
            beyond <= largest_slack + 0.01 && beyond <= 0.01,
            "{:?}: {beyond} m beyond the track, slack {largest_slack}",
            solver.kind
        );
    }
}

fn estimating_session() -> SessionController {
    let config = SessionConfig {
        rw: Some(0.003),
        estimator: Some(estimator_config(None)),
        ..SessionConfig::default()
    };
    SessionController::new(Controller::new(&config).expect("valid")).expect("valid")
}

#[test]
fn a_session_with_an_estimator_takes_measured_and_nothing_else() {
    let mut session = estimating_session();
    let bad = |result| matches!(result, Err(zmpc_control::Refusal::Step(StepError::BadMeasured { .. })));
    assert!(
        bad(session.answer(&Measurement::new(1, vec![0.0; 4], 0.0))),
        "a full state is refused"
    );
    assert!(
        bad(session.answer(&Measurement::of_measured(1, vec![0.0], 0.0))),
        "too few"
    );
    assert!(
        bad(session.answer(&Measurement::of_measured(1, vec![0.0, f64::NAN], 0.0))),
        "non-finite"
    );
    let mut both = Measurement::of_measured(1, vec![0.0, 0.0], 0.0);
    both.state = vec![0.0; 4];
    assert!(bad(session.answer(&both)), "both");
    assert!(session.last_command().is_none(), "nothing answered");

    let mut plain = SessionController::new(Controller::new(&SessionConfig::default()).expect("valid")).expect("valid");
    assert!(
        bad(plain.answer(&Measurement::of_measured(1, vec![0.0, 0.0], 0.0))),
        "no estimator"
    );
}

/// A refused step leaves the estimate as it was: the next good Measurement gets the
/// same Command either way.
#[test]
fn a_refused_step_leaves_the_estimate_untouched() {
    let mut session = estimating_session();
    session
        .answer(&Measurement::of_measured(1, vec![0.0, 0.01], 1.0))
        .expect("first");
    let before = session.clone();
    let mut bad_reference = Measurement::of_measured(2, vec![0.01, 0.012], 1.0);
    bad_reference.reference = zmpc_proto::ReferenceValue::SetPoint(f64::NAN);
    assert!(session.answer(&bad_reference).is_err());
    let next = Measurement::of_measured(2, vec![0.01, 0.012], 1.0);
    let mut untouched = before;
    assert_eq!(
        session.answer(&next).expect("answer").command.u,
        untouched.answer(&next).expect("answer").command.u
    );
}

/// After a gap the filter predicts through the plan the edge fell back on, then
/// corrects once: exactly the Estimator's own steps.
#[test]
fn after_a_gap_the_filter_predicts_through_the_plan() {
    let mut session = estimating_session();
    let first = session
        .answer(&Measurement::of_measured(1, vec![0.0, 0.02], 1.0))
        .expect("first")
        .command;
    let mut mirror = session.estimator().expect("estimator").clone();
    let z = [0.003, 0.015];
    let after_gap = session
        .answer(&Measurement::of_measured(4, z.to_vec(), 1.0))
        .expect("after the gap")
        .command;
    // Samples 1, 2, 3 applied the Command for 1, then its plan's elements 1 and 2.
    assert!(mirror.resume());
    for i in 0..3 {
        mirror.predict(first.plan_at(i).expect("plan"));
    }
    let expected = mirror.correct(&z).to_vec();
    assert_eq!(after_gap.state_estimate, Some(expected));
}

/// With `lead`, the filter estimates the measured sample and the lead prediction
/// carries x̂ forward: the Command's state_estimate is the predicted state.
#[test]
fn lead_predicts_from_the_estimate() {
    let mut session = estimating_session();
    session
        .answer(&Measurement::of_measured(1, vec![0.0, 0.02], 1.0))
        .expect("first");
    let mut plain = session.clone();
    let with_lead = session
        .answer(&Measurement::of_measured(3, vec![0.001, 0.019], 1.0).with_lead(1))
        .expect("lead")
        .command;
    let without = plain
        .answer(&Measurement::of_measured(2, vec![0.001, 0.019], 1.0))
        .expect("plain")
        .command;
    let (Some(predicted), Some(estimated)) = (with_lead.state_estimate, without.state_estimate) else {
        panic!("estimates");
    };
    assert_ne!(predicted, estimated, "the lead moves the state on");
    assert!(predicted.iter().all(|x| x.is_finite()));
}
