//! A plant written as equations: the paper's cart written as a model
//! (`agent/scenarios/models/cart-pendulum.json`) against the built-in cart, in its
//! derivatives, its linearisation, its simulation and a linear session's Commands; and
//! a model's refusals as a config names them.

mod common;

use common::numbers;
use zmpc_control::{CartPendulum, ConfigError, Controller, Reference, SimulatedPlant, linear_model};
use zmpc_proto::{CartPendulumParams, Plant, SessionConfig, decode_json, limits::MAX_PAYLOAD_BYTES};

fn model_plant() -> Plant {
    decode_json(
        include_str!("../../agent/scenarios/models/cart-pendulum.json").as_bytes(),
        MAX_PAYLOAD_BYTES,
    )
    .expect("the model file decodes")
}

fn with_plant(plant: Plant) -> SessionConfig {
    SessionConfig {
        plant,
        ..SessionConfig::default()
    }
}

fn close(a: f64, b: f64, tolerance: f64) -> bool {
    (a - b).abs() <= tolerance * a.abs().max(b.abs()).max(1.0)
}

#[test]
fn the_cart_as_a_model_has_the_built_in_carts_derivatives_to_1e_12() {
    let Plant::Model(plant) = model_plant() else {
        panic!("a model plant");
    };
    let model = zmpc_control::compile_model(&plant).expect("compiles");
    let cart = CartPendulum::new(CartPendulumParams::default()).expect("paper");
    let mut workspace = model.workspace();
    let (mut f, mut f_x, mut f_u) = ([0.0; 4], [0.0; 16], [0.0; 4]);
    let mut worst: f64 = 0.0;
    // Hanging, upright, on the way, fast.
    for (state, force) in [
        ([0.0, 0.0, std::f64::consts::PI, 0.0], 0.0),
        ([0.2, 0.5, 0.05, -0.3], -15.0),
        ([-0.4, 1.3, 1.9, 6.0], 40.0),
        ([0.7, -2.0, -4.2, -9.0], -40.0),
    ] {
        let (expected, expected_s, expected_f) = cart.derivative_and_jacobian(&state, force);
        model.derivative_and_jacobian(&mut workspace, &state, &[force], &mut f, &mut f_x, &mut f_u);
        for i in 0..4 {
            assert!(
                close(f[i], expected[i], 1e-12),
                "f_{i} at {state:?}: {} against {}",
                f[i],
                expected[i]
            );
            assert!(
                close(f_u[i], expected_f[i], 1e-12),
                "∂f_{i}/∂F: {} against {}",
                f_u[i],
                expected_f[i]
            );
            for j in 0..4 {
                let (got, want) = (f_x[i * 4 + j], expected_s[i][j]);
                assert!(
                    close(got, want, 1e-12),
                    "∂f_{i}/∂s_{j} at {state:?}: {got} against {want}"
                );
                worst = worst.max((got - want).abs() / want.abs().max(1.0));
            }
        }
    }
    println!("largest relative difference of the Jacobian: {worst:e}");
}

/// Against CasADi's independent transcriptions (tests/reference/derive_models.py) of
/// (5)–(6) and of do-mpc's CSTR, and CasADi's own derivatives, at twelve points each
/// over a wide range.
#[test]
fn the_model_files_match_casadi_at_random_points_to_1e_12() {
    let reference: serde_json::Value =
        serde_json::from_str(include_str!("../../tests/reference/models_reference.json")).expect("reference JSON");
    for (name, text) in [
        (
            "cart-pendulum",
            include_str!("../../agent/scenarios/models/cart-pendulum.json"),
        ),
        ("cstr", include_str!("../../agent/scenarios/models/cstr.json")),
        (
            "double-pendulum",
            include_str!("../../agent/scenarios/models/double-pendulum.json"),
        ),
    ] {
        let Plant::Model(plant) = decode_json(text.as_bytes(), MAX_PAYLOAD_BYTES).expect("the model file decodes")
        else {
            panic!("{name}: a model plant");
        };
        let model = zmpc_control::compile_model(&plant).expect("compiles");
        let (n, m) = (model.n_states(), model.n_inputs());
        let mut workspace = model.workspace();
        let (mut f, mut f_x, mut f_u) = (vec![0.0; n], vec![0.0; n * n], vec![0.0; n * m]);
        let points = reference[name]["points"].as_array().expect("points");
        assert_eq!(points.len(), 12);
        for point in points {
            let (state, input) = (numbers(&point["state"]), numbers(&point["input"]));
            model.derivative_and_jacobian(&mut workspace, &state, &input, &mut f, &mut f_x, &mut f_u);
            for (part, got, want) in [
                ("f", &f[..], numbers(&point["f"])),
                ("f_x", &f_x[..], numbers(&point["f_x"])),
                ("f_u", &f_u[..], numbers(&point["f_u"])),
            ] {
                assert_eq!(got.len(), want.len());
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        close(*g, *w, 1e-12),
                        "{name}: {part}[{i}] at {state:?}, {input:?}: {g} against {w}"
                    );
                }
            }
        }
    }
}

#[test]
fn its_linearisation_is_equation_7_and_its_session_gives_the_built_in_commands() {
    let model = linear_model(&model_plant()).expect("linearises");
    let paper = linear_model(&Plant::default()).expect("paper");
    for (name, got, want) in [
        ("A", &model.a, &paper.a),
        ("B", &model.b, &paper.b),
        ("C", &model.c, &paper.c),
    ] {
        assert_eq!(got.shape(), want.shape(), "{name}");
        for (g, w) in got.iter().zip(want.iter()) {
            assert!(close(*g, *w, 1e-12), "{name}: {g} against {w}");
        }
    }
    // The paper's constrained experiment, both sessions on the same simulated cart.
    let mut built_in = Controller::new(&SessionConfig::default()).expect("paper");
    let mut modelled = Controller::new(&with_plant(model_plant())).expect("model session");
    let plant = SimulatedPlant::new(&Plant::default()).expect("paper");
    let mut state = vec![0.0, 0.0, 0.02, 0.0];
    let mut largest: f64 = 0.0;
    for _ in 0..150 {
        let u = built_in
            .step(&state, Reference::SetPoint(1.0), None)
            .expect("steps")
            .u
            .to_vec();
        let v = modelled
            .step(&state, Reference::SetPoint(1.0), None)
            .expect("steps")
            .u
            .to_vec();
        largest = largest.max((u[0] - v[0]).abs());
        plant.advance(&mut state, &u, 0.1, 10);
    }
    assert!(largest <= 1e-9, "largest |u − u_model| = {largest:e}");
    assert!(
        (state[0] - 1.0).abs() < 0.05,
        "the cart reaches the set-point: {state:?}"
    );
}

#[test]
fn the_model_simulates_as_the_built_in_cart() {
    let built_in = SimulatedPlant::new(&Plant::default()).expect("paper");
    let modelled = SimulatedPlant::new(&model_plant()).expect("model");
    assert_eq!((modelled.n_states(), modelled.n_inputs()), (4, 1));
    let (mut a, mut b) = (vec![0.1, -0.3, 2.5, 1.7], vec![0.1, -0.3, 2.5, 1.7]);
    for k in 0..200 {
        let force = [12.0 * (k as f64 * 0.1).sin()];
        built_in.advance(&mut a, &force, 0.05, 4);
        modelled.advance(&mut b, &force, 0.05, 4);
    }
    for i in 0..4 {
        assert!(close(a[i], b[i], 1e-10), "state {i}: {} against {}", a[i], b[i]);
    }
}

fn refused(json: &str) -> (String, String) {
    let config: SessionConfig = decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("decodes");
    match Controller::new(&config) {
        Err(ConfigError::Field { field, reason }) => (field, reason),
        other => panic!("{json}: {other:?}"),
    }
}

#[test]
fn a_models_refusals_name_the_config_field() {
    let point = r#""linearise_at": {"states": [0], "inputs": [0]}"#;
    for (json, field, reason) in [
        (
            format!(r#"{{"plant": {{"model": {{"states": ["x"], "inputs": ["u"], "ode": {{"x": "u + y"}}}}, {point}}}}}"#),
            "plant.model.ode.x",
            "unknown name `y` at column 5",
        ),
        (
            r#"{"plant": {"model": {"states": ["x"], "inputs": ["u"], "ode": {"x": "u"}}}}"#.to_string(),
            "plant.linearise_at",
            "needs the point",
        ),
        (
            r#"{"plant": {"model": {"states": ["x"], "inputs": ["u"], "ode": {"x": "u"}}, "linearise_at": {"states": [0, 1], "inputs": [0]}}}"#.to_string(),
            "plant.linearise_at.states",
            "must have 1 entries",
        ),
        (
            format!(r#"{{"plant": {{"model": {{"states": ["x"], "inputs": ["u"], "ode": {{"x": "log(x) + u"}}}}, {point}}}}}"#),
            "plant.model.ode.x",
            "is -inf at linearise_at",
        ),
        (
            format!(r#"{{"plant": {{"model": {{"states": ["x"], "inputs": ["u"], "ode": {{"x": "u"}}}}, {point}, "outputs": [1]}}}}"#),
            "plant.outputs[0]",
            "below the number of plant states 1",
        ),
        (
            format!(
                r#"{{"plant": {{"model": {{"states": ["x"], "inputs": ["u"], "parameters": {{"k": 1, "k": 2}}, "ode": {{"x": "k*u"}}}}, {point}}}}}"#
            ),
            "plant.model.parameters.k",
            "used twice",
        ),
    ] {
        let (got_field, got_reason) = refused(&json);
        assert_eq!(got_field, field, "{json}: {got_reason}");
        assert!(got_reason.contains(reason), "{json}: {got_reason} should say {reason}");
    }
}

#[test]
fn a_linear_session_on_an_unstable_first_order_model_holds_its_set_point() {
    // ẋ = a·x + b·u linearised anywhere is itself; the session must hold x at 1 against
    // the instability, with its affine rest cancelled by the incremental model.
    let json = r#"{"plant": {"model": {"states": ["x"], "inputs": ["u"], "parameters": {"a": 0.5, "b": 2},
        "ode": {"x": "a*x + b*u + 0.3"}}, "linearise_at": {"states": [0.4], "inputs": [0.1]}},
        "ts": 0.1, "np": 20, "nc": 3, "constraints": {}}"#;
    let config: SessionConfig = decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("decodes");
    let mut controller = Controller::new(&config).expect("valid");
    let plant = SimulatedPlant::new(&config.plant).expect("simulates");
    let mut state = vec![0.0];
    for _ in 0..100 {
        let u = controller
            .step(&state, Reference::SetPoint(1.0), None)
            .expect("steps")
            .u
            .to_vec();
        plant.advance(&mut state, &u, 0.1, 10);
    }
    assert!((state[0] - 1.0).abs() < 1e-6, "x = {}", state[0]);
}
