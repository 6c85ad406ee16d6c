//! Nonlinear path constraints h(x, u) of a model session: the converged SQP against
//! IPOPT's optimum with two of them active (`tests/reference/derive_path.py`), the rows
//! of a path constraint on one state or one input against the state and input bounds
//! they restate, the real-time swing-up within them, and their refusals.

use std::f64::consts::PI;

use serde_json::Value;
use zmpc_control::{ConfigError, Controller, NonlinearController, Reference, SimulatedPlant, SolveStatus};
use zmpc_proto::{SessionConfig, decode_json, limits::MAX_PAYLOAD_BYTES};

const CART: &str = include_str!("../../agent/scenarios/models/cart-pendulum.json");
const UPRIGHT: [f64; 4] = [0.0; 4];

fn reference() -> Value {
    serde_json::from_str(include_str!("../../tests/reference/path_reference.json")).expect("reference JSON")
}

fn numbers(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .expect("array")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect()
}

/// The cart as a model at horizon `horizon` with the swing-up's weights, |F| ≤ 40 N,
/// the soft track bound and `constraints` (JSON fields after those two).
fn config(horizon: usize, constraints: &str) -> SessionConfig {
    let json = format!(
        r#"{{"ts": 0.05, "plant": {CART},
             "nonlinear": {{"horizon": {horizon}, "substeps": 4,
                            "weights": {{"states": [10, 1, 10, 0.1], "input": [0.001], "terminal": [100, 10, 100, 10]}}}},
             "constraints": {{"u": [-40, 40], "states": [{{"index": 0, "min": -0.8, "max": 0.8, "soft": {{}}}}]{constraints}}}}}"#
    );
    decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES).expect("config")
}

/// The reference's two soft path constraints.
fn tip_and_power() -> String {
    let problem = &reference()["problem"];
    let number = |key: &str| problem[key].as_f64().expect("number");
    let (tip, power, floor) = (number("tip"), number("power"), number("power_floor"));
    format!(
        r#", "path": [{{"expr": "x + l*sin(theta)", "min": {}, "max": {tip}, "soft": {{}}}},
                     {{"expr": "F*xdot", "min": {floor}, "max": {power}, "soft": {{}}}}]"#,
        -tip
    )
}

/// At 12 states along IPOPT's own swing-up within a tip bound and a power bound (the
/// samples 16 … 38, of which at least 6 optima touch a path bound), the SQP iterated to
/// convergence from IPOPT's guess reaches IPOPT's optimum: the first force within
/// 1e-6 relative (7e-9 N measured), the cost within 1e-6 relative, the slacks within
/// 1e-6.
///
/// The samples 1 … 15 are not among them: there the full-step Gauss–Newton SQP falls
/// into a 2-cycle on the bilinear power bound instead of converging, as an independent
/// full-step Gauss–Newton SQP with qpOASES does from the same guesses (at sample 2 both
/// alternate between first forces of −27.94 and −34.11 N, equal to 1e-10). Converging
/// there needs a globalisation (docs/control.md, "Path constraints").
#[test]
fn converged_sqp_with_path_constraints_is_the_ipopt_optimum() {
    let reference = reference();
    let horizon = reference["problem"]["horizon"].as_u64().expect("integer") as usize;
    let mut controller = NonlinearController::new(&config(horizon, &tip_and_power())).expect("valid");
    let checks = reference["checks"].as_array().expect("checks");
    assert_eq!(checks.len(), 12);
    let (mut active, mut worst_force, mut worst_cost) = (0, 0.0_f64, 0.0_f64);
    for check in checks {
        let sample = check["sample"].as_u64().expect("integer");
        let state = numbers(&check["state"]);
        let guess_states: Vec<f64> = check["guess_states"]
            .as_array()
            .expect("nodes")
            .iter()
            .flat_map(numbers)
            .collect();
        let guess_forces = numbers(&check["guess_forces"]);
        assert!(controller.set_iterate(&guess_states, &guess_forces));
        let step = controller
            .converge(&state, Reference::SetPoints(&UPRIGHT), 200, 1e-11)
            .expect("converges");
        assert!(step.sqp_iterations < 200, "sample {sample}: not converged");
        assert_ne!(step.status, SolveStatus::Infeasible, "sample {sample}");
        let (force, cost) = (
            check["force"].as_f64().expect("number"),
            check["cost"].as_f64().expect("number"),
        );
        let slacks = numbers(&check["slacks"]);
        let largest_slack = slacks.iter().fold(0.0_f64, |a, &b| a.max(b));
        println!(
            "sample {sample:2}: F {:10.6} (IPOPT {force:10.6}), J {:.8} (IPOPT {cost:.8}), slack {:?} (IPOPT {slacks:?}), {} SQP iterations",
            step.u[0], step.cost, step.slack, step.sqp_iterations
        );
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
        let slack = step.slack.expect("soft bounds");
        assert!(
            (slack - largest_slack).abs() <= 1e-6,
            "sample {sample}: slack {slack} against {slacks:?}"
        );
        assert!(step.kkt <= 1e-6, "sample {sample}: stationarity residual {}", step.kkt);
        worst_force = worst_force.max((step.u[0] - force).abs());
        worst_cost = worst_cost.max((step.cost - cost).abs() / cost.abs());
        // Whether the optimum touches a path bound: a node's tip at ±tip or power at its max.
        let (nodes, inputs) = controller.iterate_nodes();
        let tip = nodes
            .chunks_exact(4)
            .skip(1)
            .map(|s| (s[0] + 0.42 * s[2].sin()).abs())
            .fold(0.0_f64, f64::max);
        let power = nodes
            .chunks_exact(4)
            .zip(inputs)
            .map(|(s, f)| s[1] * f)
            .fold(f64::MIN, f64::max);
        if tip > 0.6 - 1e-6 || power > 40.0 - 1e-6 {
            active += 1;
        }
    }
    println!(
        "worst first-force error {worst_force:.1e} N, worst relative cost error {worst_cost:.1e}, {active} optima on a path bound"
    );
    assert!(active >= 6, "only {active} of the 12 optima touch a path bound");
}

/// The largest difference of the first forces of `a` and `b` over `samples` of a
/// swing-up from hanging closed by `a`.
fn commands_difference(a: &mut NonlinearController, b: &mut NonlinearController, samples: usize) -> f64 {
    let simulated = SimulatedPlant::new(&a.config().plant).expect("plant");
    let mut state = vec![0.0, 0.0, PI, 0.0];
    let mut worst = 0.0_f64;
    for _ in 0..samples {
        let u = a.step(&state, Reference::SetPoints(&UPRIGHT), None).expect("step").u[0];
        let other = b.step(&state, Reference::SetPoints(&UPRIGHT), None).expect("step").u[0];
        worst = worst.max((u - other).abs());
        a.prepare();
        b.prepare();
        simulated.advance(&mut state, &[u], 0.05, 10);
    }
    worst
}

/// A path constraint on one state makes the rows of the state bound it restates, and
/// one on the force the rows of the input bound at the nodes 0 … N−1.
#[test]
fn a_path_constraint_on_a_state_or_an_input_is_the_bound_it_restates() {
    let track_as_path =
        r#", "path": [{"expr": "theta", "min": -3.5, "max": 3.5, "soft": {"linear": 10, "quadratic": 20}}]"#;
    let by_path = config(20, track_as_path);
    let mut by_state = config(20, "");
    by_state.constraints.states.push(
        zmpc_proto::StateBound::state(2, -3.5, 3.5).softened(zmpc_proto::SoftPenalty {
            linear: 10.0,
            quadratic: 20.0,
        }),
    );
    let difference = commands_difference(
        &mut NonlinearController::new(&by_path).expect("valid"),
        &mut NonlinearController::new(&by_state).expect("valid"),
        80,
    );
    println!("θ as a path constraint against the state bound: {difference:.1e} N");
    assert!(difference <= 1e-12, "{difference}");

    let force_as_path = config(20, r#", "path": [{"expr": "F", "min": -25, "max": 25}]"#);
    let mut by_input = config(20, "");
    by_input.constraints.u = Some(zmpc_proto::Bounds { min: -25.0, max: 25.0 }.into());
    let difference = commands_difference(
        &mut NonlinearController::new(&force_as_path).expect("valid"),
        &mut NonlinearController::new(&by_input).expect("valid"),
        80,
    );
    println!("F as a path constraint against the input bound: {difference:.1e} N");
    assert!(difference <= 1e-8, "{difference}");
}

/// The real-time iteration (one SQP iteration a sample) swings the cart up from hanging
/// with the tip and power bounds of the reference, as IPOPT's loop does, and holds them
/// but for the linearisation's error.
#[test]
fn the_real_time_swing_up_keeps_within_its_path_constraints() {
    let reference = reference();
    let horizon = reference["problem"]["horizon"].as_u64().expect("integer") as usize;
    let mut controller = NonlinearController::new(&config(horizon, &tip_and_power())).expect("valid");
    let simulated = SimulatedPlant::new(&controller.config().plant).expect("plant");
    let mut state = vec![0.0, 0.0, PI, 0.0];
    let (mut tip, mut power) = (0.0_f64, f64::MIN);
    for _ in 0..100 {
        let u = controller
            .step(&state, Reference::SetPoints(&UPRIGHT), None)
            .expect("step")
            .u[0];
        tip = tip.max((state[0] + 0.42 * state[2].sin()).abs());
        power = power.max(u * state[1]);
        controller.prepare();
        simulated.advance(&mut state, &[u], 0.05, 10);
    }
    let ipopt = &reference["closed_loop"];
    println!(
        "real-time iteration: largest |tip| {tip:.4} m, power {power:.2} W (IPOPT's loop: {}, {}; without the constraints {}, {})",
        ipopt["with_path"]["max_abs_tip"],
        ipopt["with_path"]["max_power"],
        ipopt["without_path"]["max_abs_tip"],
        ipopt["without_path"]["max_power"]
    );
    assert!(state[2].abs() < 0.05 && state[3].abs() < 0.5, "not upright: {state:?}");
    assert!(tip <= 0.6 + 0.02, "tip {tip}");
    assert!(power <= 40.0 + 2.0, "power {power}");
}

#[test]
fn path_constraints_are_refused_where_they_do_not_apply_or_are_wrong() {
    let field = |config: &SessionConfig| match NonlinearController::new(config) {
        Err(ConfigError::Field { field, reason }) => format!("{field}: {reason}"),
        Ok(_) => panic!("{config:?} was accepted"),
    };
    let path = r#", "path": [{"expr": "x + l*sin(thta)", "min": -1, "max": 1}]"#;
    let refused = field(&config(20, path));
    assert!(
        refused.starts_with("constraints.path[0].expr:") && refused.contains("thta") && refused.contains("column 11"),
        "{refused}"
    );
    let refused = field(&config(20, r#", "path": [{"expr": "x", "min": 1, "max": -1}]"#));
    assert!(refused.starts_with("constraints.path[0]:"), "{refused}");
    let refused = field(&config(
        20,
        r#", "path": [{"expr": "x", "min": -1, "max": 1, "soft": {"quadratic": 0}}]"#,
    ));
    assert!(refused.starts_with("constraints.path[0].soft"), "{refused}");
    let many = format!(
        r#", "path": [{}]"#,
        vec![r#"{"expr": "x", "min": -1, "max": 1}"#; 33].join(", ")
    );
    assert!(field(&config(20, &many)).starts_with("constraints.path:"));

    // The built-in cart has no names to write them in; a linear session has no place.
    let builtin: SessionConfig = decode_json(
        br#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}, "constraints": {"path": [{"expr": "x", "min": -1, "max": 1}]}}"#,
        MAX_PAYLOAD_BYTES,
    )
    .expect("config");
    assert!(field(&builtin).starts_with("constraints.path:"));
    let linear: SessionConfig = decode_json(
        format!(
            r#"{{"plant": {}, "constraints": {{"path": [{{"expr": "x", "min": -1, "max": 1}}]}}}}"#,
            CART
        )
        .as_bytes(),
        MAX_PAYLOAD_BYTES,
    )
    .expect("config");
    match Controller::new(&linear) {
        Err(ConfigError::Field { field, .. }) => assert_eq!(field, "constraints.path"),
        other => panic!("a linear session took a path constraint: {other:?}"),
    }
}
