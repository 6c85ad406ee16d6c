//! Nonlinear MPC against an independent derivation and in closed loop on the nonlinear
//! plant: the swing-up from hanging down (`tests/reference/derive_nonlinear.py`), and
//! its extended Kalman filter (`tests/reference/derive_nonlinear_estimation.py`).

use std::f64::consts::PI;

use serde_json::Value;
use zmpc_control::{
    ControlLaw, NonlinearController, Reference, Sensor, SessionController, SimulatedPlant, SolveStatus,
};
use zmpc_proto::{
    CartPendulumParams, EstimatorConfig, EstimatorKind, Measurement, MeasurementModel, Plant, ReferenceValue,
    SessionConfig,
};

fn reference() -> Value {
    serde_json::from_str(include_str!("../../tests/reference/nonlinear_reference.json")).expect("reference JSON")
}

/// The session of the reference: every default of a nonlinear cart session.
fn swing_up_config() -> SessionConfig {
    serde_json::from_str(r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}}"#).expect("config")
}

fn numbers(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .expect("array")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect()
}

#[test]
fn the_defaults_are_the_reference_problem() {
    let config = swing_up_config();
    let problem = &reference()["problem"];
    let nonlinear = config.nonlinear.as_ref().expect("nonlinear");
    assert_eq!(config.ts, problem["ts"].as_f64().expect("number"));
    assert_eq!(nonlinear.horizon as u64, problem["horizon"].as_u64().expect("integer"));
    assert_eq!(
        nonlinear.substeps as u64,
        problem["substeps"].as_u64().expect("integer")
    );
    assert_eq!(nonlinear.weights.states, numbers(&problem["states_weights"]));
    assert_eq!(
        nonlinear.weights.input,
        vec![problem["input_weight"].as_f64().expect("number")]
    );
    assert_eq!(nonlinear.weights.terminal, numbers(&problem["terminal_weights"]));
    let bound = &config.constraints.states[0];
    let soft = bound.soft.expect("soft track bound");
    assert_eq!([bound.min, bound.max], [-0.8, 0.8]);
    assert_eq!(vec![soft.linear, soft.quadratic], numbers(&problem["soft"]));
    assert_eq!(
        config.constraints.u,
        Some(zmpc_proto::InputBounds::All(zmpc_proto::Bounds {
            min: -40.0,
            max: 40.0
        }))
    );
}

/// At 20 states along IPOPT's own swing-up, the SQP iterated to convergence from the
/// guess IPOPT started from reaches IPOPT's optimum: the first force within 1e-4 N and
/// the cost within 1e-6 relative.
#[test]
fn converged_sqp_is_the_ipopt_optimum() {
    let reference = reference();
    let mut controller = NonlinearController::new(&swing_up_config()).expect("valid");
    let checks = reference["checks"].as_array().expect("checks");
    assert_eq!(checks.len(), 20);
    let (mut worst_force, mut worst_cost) = (0.0_f64, 0.0_f64);
    for check in checks {
        let sample = check["sample"].as_u64().expect("integer");
        let state = numbers(&check["state"]);
        let guess_states: Vec<f64> = check["guess_states"]
            .as_array()
            .expect("nodes")
            .iter()
            .flat_map(numbers)
            .collect();
        assert!(controller.set_iterate(&guess_states, &numbers(&check["guess_forces"])));
        let step = controller
            .converge(&state, Reference::SetPoint(0.0), 200, 1e-11)
            .expect("converges");
        assert!(
            step.sqp_iterations < 200,
            "sample {sample}: not converged after 200 iterations"
        );
        assert_ne!(step.status, SolveStatus::Infeasible, "sample {sample}");
        let (force, cost) = (
            check["force"].as_f64().expect("number"),
            check["cost"].as_f64().expect("number"),
        );
        let force_error = (step.u[0] - force).abs();
        let cost_error = (step.cost - cost).abs() / cost.abs();
        println!(
            "sample {sample:2}: F {:10.6} (IPOPT {force:10.6}, {force_error:.1e}), J {:.8} ({cost_error:.1e}), {} SQP iterations, kkt {:.1e}",
            step.u[0], step.cost, step.sqp_iterations, step.kkt
        );
        assert!(
            force_error <= 1e-4,
            "sample {sample}: F {} against IPOPT's {force}",
            step.u[0]
        );
        assert!(
            cost_error <= 1e-6,
            "sample {sample}: J {} against IPOPT's {cost}",
            step.cost
        );
        assert!(step.kkt <= 1e-6, "sample {sample}: stationarity residual {}", step.kkt);
        worst_force = worst_force.max(force_error);
        worst_cost = worst_cost.max(cost_error);
    }
    println!("worst first-force error {worst_force:.2e} N, worst relative cost error {worst_cost:.2e}");
}

/// What a closed loop of the real-time iteration did.
struct Run {
    ts: f64,
    states: Vec<Vec<f64>>,
    forces: Vec<f64>,
    plans_within_bounds: bool,
}

impl Run {
    fn new(ts: f64) -> Self {
        Self {
            ts,
            states: Vec::new(),
            forces: Vec::new(),
            plans_within_bounds: true,
        }
    }

    /// The first time from which |θ| < 0.05 rad for good.
    fn up(&self) -> Option<f64> {
        self.holding_from(|state| state[2].abs() < 0.05)
    }

    /// The first time from which |θ| < 0.05 rad and |x| < 1 cm for good.
    fn settled(&self) -> Option<f64> {
        self.holding_from(|state| state[2].abs() < 0.05 && state[0].abs() < 0.01)
    }

    fn holding_from(&self, holds: impl Fn(&[f64]) -> bool) -> Option<f64> {
        let last_failure = self.states.iter().rposition(|state| !holds(state));
        match last_failure {
            Some(k) if k + 1 == self.states.len() => None,
            Some(k) => Some((k + 1) as f64 * self.ts),
            None => Some(0.0),
        }
    }

    fn max_abs(&self, index: usize) -> f64 {
        self.states.iter().map(|state| state[index].abs()).fold(0.0, f64::max)
    }
}

/// The real-time iteration (one SQP iteration a sample, the preparation after each
/// Command) on `plant`, integrated by RK4 with 10 substeps a sample.
fn swing_up(plant: &Plant, seconds: f64) -> Run {
    let config = swing_up_config();
    let mut controller = NonlinearController::new(&config).expect("valid");
    let simulated = SimulatedPlant::new(plant).expect("plant");
    let mut state = vec![0.0, 0.0, PI, 0.0];
    let mut run = Run::new(config.ts);
    for _ in 0..(seconds / config.ts).round() as usize {
        let step = controller.step(&state, Reference::SetPoint(0.0), None).expect("step");
        assert_eq!(step.sqp_iterations, 1);
        run.plans_within_bounds &= step.u_plan.len() == 60 && step.u_plan.iter().all(|force| force.abs() <= 40.0);
        let u = step.u[0];
        run.states.push(state.clone());
        run.forces.push(u);
        controller.prepare();
        simulated.advance(&mut state, &[u], config.ts, 10);
    }
    run
}

fn heavier_pendulum() -> Plant {
    let nominal = CartPendulumParams::default();
    Plant::CartPendulum(CartPendulumParams {
        pendulum_mass: 1.2 * nominal.pendulum_mass,
        inertia: 1.2 * nominal.inertia,
        ..nominal
    })
}

fn check_swing_up(run: &Run, name: &str) {
    let (up, settled) = (run.up(), run.settled());
    let (max_x, max_force) = (run.max_abs(0), run.forces.iter().map(|f| f.abs()).fold(0.0, f64::max));
    println!("{name}: up at {up:?} s, settled at {settled:?} s, max |x| {max_x:.4} m, max |F| {max_force:.3} N");
    assert!(up.is_some_and(|t| t <= 5.0), "{name}: not up within 5 s ({up:?})");
    assert!(
        settled.is_some_and(|t| t <= 6.0),
        "{name}: not settled within 6 s ({settled:?})"
    );
    assert!(
        max_x <= 0.82,
        "{name}: |x| reached {max_x} m, over the soft bound by more than 2 cm"
    );
    assert!(
        max_force <= 40.0 && run.plans_within_bounds,
        "{name}: a force beyond 40 N"
    );
}

#[test]
fn real_time_iteration_swings_the_pendulum_up() {
    check_swing_up(&swing_up(&Plant::default(), 8.0), "nominal");
}

#[test]
fn real_time_iteration_swings_a_heavier_pendulum_up() {
    check_swing_up(&swing_up(&heavier_pendulum(), 8.0), "pendulum 20 % heavier");
}

/// A Kalman filter on the cart's position and angle, with every default noise.
fn kalman_on_x_and_theta() -> EstimatorConfig {
    EstimatorConfig {
        kind: EstimatorKind::Kalman,
        measured: vec![0, 2],
        process_noise: None,
        measurement_noise: None,
        disturbance_noise: None,
    }
}

/// The extended filter is the reference's EKF, sample by sample: the same estimates
/// (the force disturbance found), covariances and NIS, from the same P₀.
#[test]
fn the_extended_filter_is_the_reference_ekf() {
    let reference: Value = serde_json::from_str(include_str!(
        "../../tests/reference/nonlinear_estimation_reference.json"
    ))
    .expect("reference JSON");
    let law = ControlLaw::new(&swing_up_config()).expect("valid");
    let mut estimator = law.estimator(&kalman_on_x_and_theta()).expect("detectable");
    let close = |ours: f64, theirs: f64| (ours - theirs).abs() <= 1e-9 * theirs.abs().max(1.0);
    // The covariances' entries are 3e-11 to 0.04: within 1e-9 of the largest.
    let close_covariance = |ours: f64, theirs: f64| (ours - theirs).abs() <= 4e-11;
    for (i, row) in reference["initial_covariance"]
        .as_array()
        .expect("P₀")
        .iter()
        .enumerate()
    {
        for (j, theirs) in numbers(row).into_iter().enumerate() {
            let ours = estimator.covariance()[(i, j)];
            assert!(close_covariance(ours, theirs), "P₀[{i}][{j}]: {ours} against {theirs}");
        }
    }
    let forces = numbers(&reference["forces"]);
    let measured = reference["measured"].as_array().expect("measured");
    let mut worst = 0.0_f64;
    for (k, z) in measured.iter().map(numbers).enumerate() {
        if k == 0 {
            estimator.initialise(&z);
        } else {
            assert!(estimator.resume());
            estimator.predict(&[forces[k - 1]]);
        }
        estimator.correct(&z);
        let covariance = estimator.extended_covariance().expect("an extended filter");
        let expected = numbers(&reference["estimates"][k]);
        let variances = numbers(&reference["variances"][k]);
        estimator.commit();
        let ours: Vec<f64> = estimator
            .state()
            .iter()
            .chain(estimator.disturbance())
            .copied()
            .collect();
        for i in 0..5 {
            worst = worst.max((ours[i] - expected[i]).abs());
            assert!(
                close(ours[i], expected[i]),
                "sample {k}: ξ̂[{i}] {} against {}",
                ours[i],
                expected[i]
            );
            assert!(
                close_covariance(covariance[(i, i)], variances[i]),
                "sample {k}: P[{i}][{i}] {} against {}",
                covariance[(i, i)],
                variances[i]
            );
        }
    }
    // The window holds the last 100 samples' ν_i²/S_ii: their mean is the reference's.
    let reference_nis: Vec<Vec<f64>> = reference["nis"].as_array().expect("nis").iter().map(numbers).collect();
    let (nis, samples) = estimator.nis();
    assert_eq!(samples, zmpc_control::NIS_WINDOW);
    for (slot, mean) in nis.iter().enumerate() {
        let theirs = reference_nis[reference_nis.len() - samples..]
            .iter()
            .map(|values| values[slot])
            .sum::<f64>()
            / samples as f64;
        assert!(
            (mean - theirs).abs() <= 1e-8 * theirs,
            "NIS of {slot}: {mean} against {theirs}"
        );
    }
    let disturbance = estimator.disturbance()[0];
    println!("worst estimate difference {worst:.2e}; d̂ {disturbance:.4} N of the reference's 2 N push");
    assert!((disturbance - 2.0).abs() < 0.05, "d̂ {disturbance}");
}

/// The swing-up from the encoders alone: the session measures x and θ (quantised to
/// 20 µm and 4096 counts a revolution, the filter's defaults), the extended filter
/// estimates the velocities, and the real-time iteration swings up on x̂ as it does on
/// the full state. Returns the run and the largest |θ̂ − θ|.
fn estimated_swing_up(plant: &Plant, seconds: f64) -> (Run, f64) {
    let config = SessionConfig {
        estimator: Some(kalman_on_x_and_theta()),
        ..swing_up_config()
    };
    let mut session = SessionController::new(ControlLaw::new(&config).expect("valid")).expect("detectable");
    let sensor = Sensor::new(
        &MeasurementModel {
            measured: vec![0, 2],
            quantise: Some(vec![2e-5, 2.0 * PI / 4096.0]),
            noise: None,
            seed: 3,
        },
        4,
    )
    .expect("sensor");
    let simulated = SimulatedPlant::new(plant).expect("plant");
    let mut state = vec![0.0, 0.0, PI, 0.0];
    let mut run = Run::new(config.ts);
    let mut worst_angle_error = 0.0_f64;
    for seq in 0..(seconds / config.ts).round() as u64 {
        let measurement = Measurement {
            seq,
            t: None,
            state: Vec::new(),
            measured: Some(sensor.read(&state, seq)),
            reference: ReferenceValue::SetPoint(0.0),
            u_applied: None,
            lead: None,
        };
        let command = session.answer(&measurement).expect("answer").command;
        let estimate = command.state_estimate.as_deref().expect("x̂");
        worst_angle_error = worst_angle_error.max((estimate[2] - state[2]).abs());
        run.plans_within_bounds &= command.u_plan.iter().all(|force| force.abs() <= 40.0);
        run.states.push(state.clone());
        run.forces.push(command.u[0]);
        session.prepare();
        simulated.advance(&mut state, &command.u, config.ts, 10);
    }
    (run, worst_angle_error)
}

#[test]
fn the_swing_up_closes_on_the_extended_filters_estimate() {
    for (plant, name) in [
        (Plant::default(), "nominal, estimated"),
        (heavier_pendulum(), "20 % heavier, estimated"),
    ] {
        let (run, worst_angle_error) = estimated_swing_up(&plant, 8.0);
        println!("{name}: largest |θ̂ − θ| {worst_angle_error:.2e} rad");
        check_swing_up(&run, name);
        assert!(worst_angle_error < 0.02, "{name}: θ̂ off by {worst_angle_error} rad");
    }
}

/// The angle alone cannot tell where the cart is: refused, as for a linear session.
#[test]
fn an_undetectable_estimator_is_refused() {
    let config = SessionConfig {
        estimator: Some(EstimatorConfig {
            measured: vec![2],
            ..kalman_on_x_and_theta()
        }),
        ..swing_up_config()
    };
    let law = ControlLaw::new(&config).expect("the controller is valid");
    match SessionController::new(law) {
        Err(zmpc_control::ConfigError::Field { field, .. }) => assert_eq!(field, "estimator.measured"),
        other => panic!("accepted: {other:?}"),
    }
}

/// Each config a nonlinear session cannot take is refused with the field and the reason.
#[test]
fn configs_a_nonlinear_session_cannot_take_are_refused() {
    let refused = |json: &str| -> (String, String) {
        let config: SessionConfig = serde_json::from_str(json).expect("decodes");
        match NonlinearController::new(&config) {
            Err(zmpc_control::ConfigError::Field { field, reason }) => (field, reason),
            Ok(_) => panic!("{json} was accepted"),
        }
    };
    let (field, reason) = refused(
        r#"{"plant": {"state_space": {"a": [[1.0]], "b": [[1.0]], "c": [[1.0]], "discrete": true}}, "nonlinear": {}}"#,
    );
    assert_eq!(field, "nonlinear");
    assert!(reason.contains("cart_pendulum"), "{reason}");
    for (json, expected) in [
        (r#"{"nonlinear": {}, "rw": 0.1}"#, "rw"),
        (
            r#"{"nonlinear": {}, "constraints": {"du": [-10, 10]}}"#,
            "constraints.du",
        ),
        (r#"{"nonlinear": {}, "solver": {"kind": "hildreth"}}"#, "solver.kind"),
        (r#"{"nonlinear": {"horizon": 0}}"#, "nonlinear.horizon"),
        (r#"{"nonlinear": {"horizon": 101}}"#, "nonlinear.horizon"),
        (r#"{"nonlinear": {"iterations": 0}}"#, "nonlinear.iterations"),
        (r#"{"nonlinear": {"substeps": 0}}"#, "nonlinear.substeps"),
        (
            r#"{"nonlinear": {"weights": {"states": [1, 1, 1]}}}"#,
            "nonlinear.weights.states",
        ),
        (
            r#"{"nonlinear": {"weights": {"input": [0]}}}"#,
            "nonlinear.weights.input[0]",
        ),
        (
            r#"{"nonlinear": {"weights": {"terminal": [1, 1, -1, 1]}}}"#,
            "nonlinear.weights.terminal[2]",
        ),
        (
            r#"{"nonlinear": {}, "constraints": {"states": [{"index": 4, "min": -1, "max": 1}]}}"#,
            "constraints.states[0].index",
        ),
        (r#"{"nonlinear": {}, "constraints": {"u": [5, -5]}}"#, "constraints.u"),
        (r#"{"nonlinear": {}, "ts": 0}"#, "ts"),
    ] {
        assert_eq!(refused(json).0, expected, "{json}");
    }
}

/// Bad step inputs are refused, and leave the controller as it was: the next step is
/// the step it would have been.
#[test]
fn bad_inputs_are_refused_and_change_nothing() {
    let config = swing_up_config();
    let mut controller = NonlinearController::new(&config).expect("valid");
    let mut twin = controller.clone();
    let state = [0.0, 0.0, PI, 0.0];
    for (state, reference) in [
        (&[0.0, 0.0, PI][..], Reference::SetPoint(0.0)),
        (&[0.0, f64::NAN, PI, 0.0][..], Reference::SetPoint(0.0)),
        (&state[..], Reference::SetPoint(f64::INFINITY)),
        (&state[..], Reference::Preview(&[0.0; 59])),
        (&state[..], Reference::SetPoints(&[0.0, 0.0])),
    ] {
        assert!(controller.step(state, reference, None).is_err());
    }
    assert!(
        controller
            .step(&state, Reference::SetPoint(0.0), Some(&[f64::NAN]))
            .is_err()
    );
    let a = controller.step(&state, Reference::SetPoint(0.0), None).expect("step").u[0];
    let b = twin.step(&state, Reference::SetPoint(0.0), None).expect("step").u[0];
    assert_eq!(a.to_bits(), b.to_bits());
    // A state too large for the model never yields a force.
    assert!(
        controller
            .step(&[1e300, 1e300, 1e300, 1e300], Reference::SetPoint(0.0), None)
            .is_err()
    );
    let after = controller
        .step(&state, Reference::SetPoint(0.0), None)
        .expect("recovers");
    assert!(after.u[0].is_finite() && after.u[0].abs() <= 40.0);
}

/// A preview equal to the set point at every node is the set point.
#[test]
fn a_constant_preview_is_the_set_point() {
    let config = swing_up_config();
    let mut set_point = NonlinearController::new(&config).expect("valid");
    let mut preview = set_point.clone();
    let state = [0.1, 0.0, 0.2, 0.0];
    let a = set_point.step(&state, Reference::SetPoint(0.3), None).expect("step");
    let (u, cost) = (a.u[0], a.cost);
    let b = preview
        .step(&state, Reference::Preview(&[0.3; 60]), None)
        .expect("step");
    assert!((b.u[0] - u).abs() <= 1e-12 * u.abs().max(1.0), "{} against {u}", b.u[0]);
    assert!((b.cost - cost).abs() <= 1e-12 * cost.abs().max(1.0));
}

/// A retune mid-swing keeps the solution it iterates from: the tuned session's next
/// Command is the one a controller built with the tuned config and handed the same
/// trajectory gives; a tune of the horizon is refused as another model.
#[test]
fn a_retune_keeps_the_trajectory() {
    use zmpc_control::{ControlLaw, SessionController};
    use zmpc_proto::{Measurement, ReferenceValue, SessionTune};
    let config = swing_up_config();
    let mut session = SessionController::new(ControlLaw::new(&config).expect("valid")).expect("session");
    let plant = SimulatedPlant::new(&config.plant).expect("plant");
    let mut state = vec![0.0, 0.0, PI, 0.0];
    for k in 0..20 {
        let command = session
            .answer(&Measurement::new(k, state.clone(), ReferenceValue::SetPoint(0.0)))
            .expect("answer")
            .command;
        session.prepare();
        plant.advance(&mut state, &command.u, config.ts, 10);
    }
    let tune: SessionTune =
        serde_json::from_str(r#"{"constraints": {"u": [-30, 30]}, "nonlinear": {"weights": {"input": [0.01]}}}"#)
            .expect("tune");
    let tuned = config.tuned(&tune).expect("applies");
    assert_eq!(tuned.nonlinear.as_ref().expect("nonlinear").weights.input, vec![0.01]);
    let mut fresh = ControlLaw::new(&tuned).expect("valid");
    assert!(fresh.carry_over(session.controller()));
    session
        .retune(ControlLaw::new(&tuned).expect("valid"))
        .expect("same model");
    let next = Measurement::new(20, state.clone(), ReferenceValue::SetPoint(0.0));
    let command = session.answer(&next).expect("answer").command;
    assert!(command.u_plan.iter().all(|force| force.abs() <= 30.0));
    let mut twin = SessionController::new(fresh).expect("session");
    assert_eq!(twin.answer(&next).expect("answer").command.u, command.u);

    let longer: SessionTune = serde_json::from_str(r#"{"constraints": {"u": [-30, 30]}}"#).expect("tune");
    let mut other = swing_up_config().tuned(&longer).expect("applies");
    other.nonlinear.as_mut().expect("nonlinear").horizon = 40;
    assert!(session.retune(ControlLaw::new(&other).expect("valid")).is_err());
}

/// The session warns when condensing through the upright leaves its QP too badly
/// conditioned for the dual solver: not at the defaults, at a horizon of 80.
#[test]
fn a_long_horizon_through_the_unstable_upright_is_warned_about() {
    let defaults = NonlinearController::new(&swing_up_config()).expect("valid");
    assert_eq!(defaults.info("t").warnings, Vec::<String>::new());
    let long: SessionConfig =
        serde_json::from_str(r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {"horizon": 80}}"#).expect("config");
    let warnings = NonlinearController::new(&long).expect("valid").info("t").warnings;
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(warnings[0].contains("horizon"), "{}", warnings[0]);
}
