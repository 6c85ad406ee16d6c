//! Nonlinear MPC on a model plant: the paper's cart written as a model
//! (`agent/scenarios/models/cart-pendulum.json`) against the built-in cart over a
//! swing-up, in its RK4 sensitivities and its Commands; a two-input model's input
//! reference, input rate and bounds; and the EKF on a model.

use std::f64::consts::PI;

use zmpc_control::{ConfigError, ControlLaw, NonlinearController, Reference, SessionController, SimulatedPlant};
use zmpc_proto::{
    EstimatorConfig, Measurement, Plant, ReferenceValue, SessionConfig, SessionTune, decode_json,
    limits::MAX_PAYLOAD_BYTES,
};

/// The swing-up's defaults on `plant` (a JSON object), with `extra` fields of `nonlinear`.
fn swing_up(plant: &str, extra: &str) -> SessionConfig {
    let json = format!(r#"{{"plant": {plant}, "nonlinear": {{{extra}}}}}"#);
    decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("config")
}

fn cart_model() -> String {
    include_str!("../../agent/scenarios/models/cart-pendulum.json").to_string()
}

/// The largest difference of the plans of `a` and `b` over a 5 s swing-up from hanging,
/// both given the states of the loop closed by `a`, with `b`'s state perturbed by
/// `perturbation` (relative), and whether `a` reached and held the upright.
fn swing_up_difference(
    a: &mut NonlinearController,
    b: &mut NonlinearController,
    b_reference: Reference<'_>,
    perturbation: f64,
) -> (f64, bool) {
    let ts = a.config().ts;
    let simulated = SimulatedPlant::new(&a.config().plant).expect("plant");
    let mut state = vec![0.0, 0.0, PI, 0.0];
    let mut worst = 0.0_f64;
    for _ in 0..100 {
        let step = a.step(&state, Reference::SetPoint(0.0), None).expect("step");
        let (u, plan) = (step.u[0], step.u_plan.to_vec());
        let perturbed: Vec<f64> = state.iter().map(|value| value * (1.0 + perturbation)).collect();
        let other = b.step(&perturbed, b_reference, None).expect("step");
        for (x, y) in other.u_plan.iter().zip(&plan) {
            worst = worst.max((x - y).abs());
        }
        a.prepare();
        b.prepare();
        simulated.advance(&mut state, &[u], ts, 10);
    }
    (worst, state[2].abs() < 0.05 && state[3].abs() < 0.5)
}

/// At the horizon N = 20 (κ of the condensed Hessian at the upright ≈ 1e5), the model's
/// plans are the built-in's within 1e-9 N over the swing-up. At the default N = 60
/// (κ ≈ 5e12) the condensed QP amplifies rounding: the built-in's own plans move by as
/// much when its measured state is perturbed by 1e-15 of itself, and the model's stay
/// within that amplification (the structured QP of docs/control.md's plan removes it).
#[test]
fn the_cart_as_a_model_swings_up_with_the_built_in_carts_commands() {
    let mut worst = Vec::new();
    for horizon in [20, 60] {
        let extra = format!(r#""horizon": {horizon}"#);
        let mut built_in = NonlinearController::new(&swing_up(r#"{"cart_pendulum": {}}"#, &extra)).expect("valid");
        let mut model = NonlinearController::new(&swing_up(&cart_model(), &extra)).expect("valid");
        assert_eq!((model.dimensions(), model.reference_width()), ((4, 1), 4));
        let mut twin = built_in.clone();
        let (model_difference, held) =
            swing_up_difference(&mut built_in.clone(), &mut model, Reference::SetPoints(&[0.0; 4]), 0.0);
        let (rounding, _) = swing_up_difference(&mut built_in, &mut twin, Reference::SetPoint(0.0), 1e-15);
        println!(
            "N = {horizon}: the model's plans within {model_difference:.1e} N of the built-in's; the built-in's own under a 1e-15 perturbation {rounding:.1e} N; held upright: {held}"
        );
        worst.push((horizon, model_difference, rounding, held));
    }
    let (_, short_difference, _, _) = worst[0];
    assert!(short_difference <= 1e-9, "N = 20: {short_difference:.1e} N");
    let (_, long_difference, rounding, held) = worst[1];
    assert!(held, "the default swing-up did not hold the upright");
    assert!(
        long_difference <= 10.0 * rounding.max(1e-9),
        "N = 60: {long_difference:.1e} N against the rounding amplification {rounding:.1e} N"
    );
}

#[test]
fn the_cart_models_rk4_sensitivities_are_the_built_in_carts_to_1e_12() {
    let built_in = NonlinearController::new(&swing_up(r#"{"cart_pendulum": {}}"#, "")).expect("valid");
    let model = NonlinearController::new(&swing_up(&cart_model(), "")).expect("valid");
    let (mut a, mut b) = (built_in.model().clone(), model.model().clone());
    let mut worst = 0.0_f64;
    for (state, force) in [
        ([0.0, 0.0, PI, 0.0], 0.0),
        ([0.2, 0.5, 0.05, -0.3], -15.0),
        ([-0.4, 1.3, 1.9, 6.0], 40.0),
        ([0.7, -2.0, -4.2, -9.0], -40.0),
    ] {
        let mut out = [([0.0; 4], [0.0; 16], [0.0; 4]); 2];
        a.linearise(&state, &[force], &mut out[0].0, &mut out[0].1, &mut out[0].2);
        b.linearise(&state, &[force], &mut out[1].0, &mut out[1].1, &mut out[1].2);
        let pairs = out[0]
            .0
            .iter()
            .zip(&out[1].0)
            .chain(out[0].1.iter().zip(&out[1].1))
            .chain(out[0].2.iter().zip(&out[1].2));
        for (x, y) in pairs {
            worst = worst.max((x - y).abs() / x.abs().max(1.0));
        }
    }
    assert!(worst <= 1e-12, "φ, A and B differ by {worst:.1e}");
}

/// A heated tank written as a model: T' = (u_1·P − k·(T − T_a))/c with a second,
/// mixing input u_2 that cools it, so that holding T above ambient needs a steady input.
const TANK: &str = r#"{"model": {
    "states": ["T"], "inputs": ["heat", "flow"],
    "parameters": {"k": 0.5, "c": 2.0, "Ta": 20.0, "P": 40.0, "Tc": 10.0},
    "ode": {"T": "(heat*P - k*(T - Ta) - flow*(T - Tc))/c"}}}"#;

#[test]
fn a_two_input_model_is_held_at_its_set_point_within_its_bounds() {
    let extra = r#""horizon": 30, "weights": {"states": [1], "terminal": [10], "input": [0.01, 0.01], "input_rate": [0.1, 0.1]},
                   "input_reference": [0.1875, 0.0]"#;
    let json = format!(
        r#"{{"ts": 0.5, "plant": {TANK}, "nonlinear": {{{extra}}}, "constraints": {{"u": [[0, 1], [0, 2]]}}}}"#
    );
    let config: SessionConfig = decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("config");
    let mut controller = NonlinearController::new(&config).expect("valid");
    assert_eq!(controller.dimensions(), (1, 2));
    let simulated = SimulatedPlant::new(&config.plant).expect("plant");
    let mut state = vec![20.0];
    let mut u = [0.0; 2];
    for _ in 0..120 {
        let step = controller.step(&state, Reference::SetPoint(35.0), None).expect("step");
        assert_eq!(step.u_plan.len(), 60);
        for pair in step.u_plan.chunks(2) {
            assert!(
                (0.0..=1.0).contains(&pair[0]) && (0.0..=2.0).contains(&pair[1]),
                "plan {pair:?}"
            );
        }
        let delta = step.delta_u.to_vec();
        assert!((delta[0] - (step.u[0] - u[0])).abs() < 1e-12);
        u = [step.u[0], step.u[1]];
        controller.prepare();
        simulated.advance(&mut state, &u, config.ts, 10);
    }
    // At 35 °C the heat balances the losses: heat·P = k·(T − Ta) + flow·(T − Tc).
    assert!((state[0] - 35.0).abs() < 0.05, "T = {}", state[0]);
    let balance = u[0] * 40.0 - 0.5 * 15.0 - u[1] * 25.0;
    assert!(balance.abs() < 0.1, "inputs {u:?} do not hold 35 °C");
    // u_ref is the steady input of 35 °C (0.1875·40 = 0.5·15): the controller holds
    // both inputs there, the flow at 0.
    assert!((u[0] - 0.1875).abs() < 1e-3 && u[1].abs() < 1e-3, "inputs {u:?}");
}

#[test]
fn a_models_weights_and_references_are_checked_against_its_dimensions() {
    let refused = |extra: &str, constraints: &str| {
        let json = format!(r#"{{"ts": 0.5, "plant": {TANK}, "nonlinear": {{{extra}}}{constraints}}}"#);
        let config: SessionConfig = decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("config");
        match NonlinearController::new(&config) {
            Err(ConfigError::Field { field, .. }) => field,
            Ok(_) => panic!("{json} was accepted"),
        }
    };
    let weights = r#""weights": {"states": [1], "terminal": [1], "input": [1, 1]}"#;
    // The defaults are the cart's four states.
    assert_eq!(refused("", ""), "nonlinear.weights.states");
    assert_eq!(
        refused(r#""weights": {"states": [1], "terminal": [1]}"#, ""),
        "nonlinear.weights.input"
    );
    assert_eq!(
        refused(&format!(r#"{weights}, "input_reference": [1]"#), ""),
        "nonlinear.input_reference"
    );
    assert_eq!(
        refused(
            r#""weights": {"states": [1], "terminal": [1], "input": [1, 1], "input_rate": [1, -1]}"#,
            ""
        ),
        "nonlinear.weights.input_rate[1]"
    );
    assert_eq!(refused(weights, r#", "constraints": {"u": [[0, 1]]}"#), "constraints.u");
    assert_eq!(
        refused(
            weights,
            r#", "constraints": {"states": [{"index": 1, "min": 0, "max": 1}]}"#
        ),
        "constraints.states[0].index"
    );
    let json = format!(r#"{{"ts": 0.5, "plant": {TANK}, "nonlinear": {{{weights}}}}}"#);
    let config: SessionConfig = decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("config");
    let mut controller = NonlinearController::new(&config).expect("valid");
    for reference in [Reference::SetPoints(&[1.0, 2.0]), Reference::Preview(&[1.0; 3])] {
        assert!(controller.step(&[20.0], reference, None).is_err());
    }
    assert!(
        controller
            .step(&[20.0], Reference::SetPoint(25.0), Some(&[0.0]))
            .is_err()
    );
    assert!(
        controller
            .step(&[20.0], Reference::Preview(&[25.0; 60]), Some(&[0.0, 0.0]))
            .is_ok()
    );
}

#[test]
fn the_extended_filter_on_the_cart_model_is_the_built_in_carts() {
    let estimator: EstimatorConfig = serde_json::from_str(
        r#"{"kind": "kalman", "measured": [0, 2], "process_noise": [1e-8, 1e-6, 1e-8, 1e-4],
            "measurement_noise": [3.3e-11, 2.0e-7], "disturbance_noise": [0.01]}"#,
    )
    .expect("estimator");
    let built_in = ControlLaw::new(&swing_up(r#"{"cart_pendulum": {}}"#, "")).expect("valid");
    let model = ControlLaw::new(&swing_up(&cart_model(), "")).expect("valid");
    let (mut a, mut b) = (
        built_in.estimator(&estimator).expect("filter"),
        model.estimator(&estimator).expect("filter"),
    );
    let plant = SimulatedPlant::new(&Plant::default()).expect("plant");
    let mut state = vec![0.05, 0.0, 0.1, 0.0];
    a.initialise(&[state[0], state[2]]);
    b.initialise(&[state[0], state[2]]);
    let mut worst = 0.0_f64;
    for k in 0..50 {
        let u = [3.0 * (k as f64 * 0.3).sin()];
        plant.advance(&mut state, &u, 0.05, 10);
        a.predict(&u);
        b.predict(&u);
        let measured = [state[0] + 1e-4 * (k as f64).cos(), state[2]];
        let (x, y) = (a.correct(&measured).to_vec(), b.correct(&measured).to_vec());
        a.commit();
        b.commit();
        for (x, y) in x.iter().zip(&y) {
            worst = worst.max((x - y).abs());
        }
        let (p, q) = (a.extended_covariance().expect("P"), b.extended_covariance().expect("P"));
        worst = worst.max((p - q).abs().max());
    }
    assert!(worst <= 1e-10, "the filters differ by {worst:.1e}");
}

/// A tune of a model's parameters (the pendulum re-identified 20 % heavier) between two
/// steps of a session with an extended filter: the session goes on from its estimate
/// and its covariance, plans on the new model from then on (its Commands leave those of
/// the untuned session) and holds the heavier plant upright; a parameter the model does
/// not have, or a plant without parameters, is refused by name.
#[test]
fn a_tune_of_a_models_parameters_keeps_the_trajectory_and_the_estimate() {
    let json = format!(
        r#"{{"plant": {}, "nonlinear": {{"horizon": 20}}, "estimator": {{"kind": "kalman", "measured": [0, 2]}}}}"#,
        cart_model()
    );
    let config: SessionConfig = decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("config");
    let tune: SessionTune = serde_json::from_str(r#"{"parameters": {"m": 0.432, "I": 0.1012}}"#).expect("tune");
    let heavier = config.tuned(&tune).expect("applies");
    let Plant::Model(plant) = &heavier.plant else {
        panic!("a model plant");
    };
    assert_eq!(plant.model.parameters.get("m"), Some(&0.432));
    assert_eq!(plant.model.parameters.get("M"), Some(&4.0));
    let session =
        |config: &SessionConfig| SessionController::new(ControlLaw::new(config).expect("valid")).expect("session");
    let (mut tuned, mut untouched) = (session(&config), session(&config));
    let simulated = SimulatedPlant::new(&heavier.plant).expect("plant");
    let mut state = vec![0.05, 0.0, 0.1, 0.0];
    let measurement = |seq: u64, state: &[f64]| {
        Measurement::of_measured(seq, vec![state[0], state[2]], ReferenceValue::List(vec![0.0; 4]))
    };
    let mut u = 0.0;
    for seq in 1..=40u64 {
        if seq == 21 {
            let estimate = tuned.estimator().expect("filter").state().to_vec();
            let covariance = tuned.estimator().expect("filter").extended_covariance();
            tuned
                .retune(ControlLaw::new(&heavier).expect("valid"))
                .expect("same model");
            let filter = tuned.estimator().expect("filter");
            assert_eq!(filter.state(), estimate.as_slice());
            assert_eq!(filter.extended_covariance(), covariance);
            assert_eq!(tuned.controller().config(), &heavier);
        }
        let command = tuned.answer(&measurement(seq, &state)).expect("answer").command;
        let other = untouched.answer(&measurement(seq, &state)).expect("answer").command;
        if seq <= 20 {
            assert_eq!(command.u, other.u, "seq {seq}: before the tune");
        } else if seq == 21 {
            assert_ne!(command.u, other.u, "the tune changes the model the plan is made on");
        }
        u = command.u[0];
        tuned.prepare();
        untouched.prepare();
        simulated.advance(&mut state, &[u], config.ts, 10);
    }
    assert!(u.is_finite() && state[2].abs() < 0.05, "held upright: {state:?}");

    let refused = |tune: &str, config: &SessionConfig| {
        let tune: SessionTune = serde_json::from_str(tune).expect("tune");
        config.tuned(&tune).expect_err("refused").field
    };
    assert_eq!(refused(r#"{"parameters": {"mass": 1}}"#, &config), "parameters.mass");
    let built_in = swing_up(r#"{"cart_pendulum": {}}"#, "");
    assert_eq!(refused(r#"{"parameters": {"m": 1}}"#, &built_in), "parameters");
}

/// The double inverted pendulum session of `tests/reference/derive_double_pendulum.py`.
fn double_pendulum(reference: &serde_json::Value) -> SessionConfig {
    let problem = &reference["problem"];
    let json = format!(
        r#"{{"ts": {}, "plant": {},
             "nonlinear": {{"horizon": {}, "substeps": {},
                            "weights": {{"states": {}, "input": [{}], "terminal": {}}}}},
             "constraints": {{"u": [-{u}, {u}], "states": [{{"index": 0, "min": -{x}, "max": {x}, "soft": {{}}}}]}}}}"#,
        problem["ts"],
        include_str!("../../agent/scenarios/models/double-pendulum.json"),
        problem["horizon"],
        problem["substeps"],
        problem["states_weights"],
        problem["input_weight"],
        problem["terminal_weights"],
        u = problem["u_max"],
        x = problem["x_max"],
    );
    decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("config")
}

fn values(value: &serde_json::Value) -> Vec<f64> {
    value
        .as_array()
        .expect("array")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect()
}

/// The double inverted pendulum (do-mpc's DIP, `agent/scenarios/models/double-pendulum.json`)
/// near its upright at N = 20, where the condensed QP is well conditioned: at 10 states
/// of IPOPT's own closed loop the SQP iterated to convergence from IPOPT's guess gives
/// IPOPT's first force within 1e-6 relative and its cost within 1e-6 relative; and the
/// real-time iteration (one SQP iteration a sample) brings both links upright, 1.6 s on
/// within 1e-3 of the state IPOPT's loop reaches.
#[test]
fn the_double_pendulums_converged_sqp_is_the_ipopt_optimum() {
    let reference: serde_json::Value =
        serde_json::from_str(include_str!("../../tests/reference/double_pendulum_reference.json")).expect("JSON");
    let config = double_pendulum(&reference);
    let mut controller = NonlinearController::new(&config).expect("valid");
    assert_eq!(controller.dimensions(), (6, 1));
    let upright = [0.0; 6];
    let checks = reference["checks"].as_array().expect("checks");
    assert_eq!(checks.len(), 10);
    for check in checks {
        let sample = check["sample"].as_u64().expect("integer");
        let guess: Vec<f64> = check["guess_states"]
            .as_array()
            .expect("nodes")
            .iter()
            .flat_map(values)
            .collect();
        assert!(controller.set_iterate(&guess, &values(&check["guess_forces"])));
        let step = controller
            .converge(&values(&check["state"]), Reference::SetPoints(&upright), 200, 1e-12)
            .expect("converges");
        let (force, cost) = (
            check["force"].as_f64().expect("number"),
            check["cost"].as_f64().expect("number"),
        );
        println!(
            "sample {sample:2}: F {:.9} (IPOPT {force:.9}), J {:.9} (IPOPT {cost:.9}), {} SQP iterations",
            step.u[0], step.cost, step.sqp_iterations
        );
        assert!(step.sqp_iterations < 200, "sample {sample}: not converged");
        assert!(
            (step.u[0] - force).abs() <= 1e-6 * force.abs().max(1.0),
            "sample {sample}: F {} against {force}",
            step.u[0]
        );
        assert!(
            (step.cost - cost).abs() <= 1e-6 * cost.abs(),
            "sample {sample}: J {} against {cost}",
            step.cost
        );
    }

    let mut controller = NonlinearController::new(&config).expect("valid");
    let simulated = SimulatedPlant::new(&config.plant).expect("plant");
    let mut state = values(&reference["problem"]["initial_state"]);
    for _ in 0..checks.len() * 4 {
        let u = controller
            .step(&state, Reference::SetPoints(&upright), None)
            .expect("step")
            .u[0];
        assert!(u.abs() <= 4.0, "F {u}");
        controller.prepare();
        simulated.advance(&mut state, &[u], config.ts, 10);
    }
    let ipopt = values(&reference["final_state"]);
    println!("real-time iteration's final state {state:?}, IPOPT's loop's {ipopt:?}");
    assert!(state[1].abs() < 0.01 && state[2].abs() < 0.01, "not upright: {state:?}");
    for (ours, theirs) in state.iter().zip(&ipopt) {
        assert!((ours - theirs).abs() < 1e-3, "{state:?} against IPOPT's {ipopt:?}");
    }
}
