//! A table of bad configurations, each refused with an error that names its field.

use zmpc_control::{ConfigError, Controller, SessionController};
use zmpc_proto::{SessionConfig, decode_json};

fn error_for(json: &str) -> ConfigError {
    let config: SessionConfig = decode_json(json.as_bytes(), usize::MAX).unwrap_or_else(|e| panic!("{json}: {e}"));
    match Controller::new(&config).and_then(SessionController::new) {
        Ok(_) => panic!("{json}: accepted"),
        Err(error) => error,
    }
}

#[test]
fn bad_configs_name_their_field() {
    let table = [
        (r#"{"nc": 0}"#, "nc", "between 1"),
        (r#"{"np": 5, "nc": 6}"#, "nc", "min(np"),
        (r#"{"np": 0}"#, "np", "between 1"),
        (r#"{"np": 1001, "constraints": {}}"#, "np", "1000"),
        (r#"{"np": 200, "nc": 101, "constraints": {}}"#, "nc", "100"),
        (r#"{"ts": 0}"#, "ts", "positive"),
        (r#"{"ts": -0.1}"#, "ts", "positive"),
        (r#"{"ts": 1e300}"#, "ts", "not finite"),
        (r#"{"rw": -1}"#, "rw", "≥ 0"),
        (
            r#"{"constraints": {"states": [{"index": 0, "min": -1, "max": 1, "soft": {"quadratic": 0}}]}}"#,
            "constraints.states[0].soft.quadratic",
            "> 0",
        ),
        (
            r#"{"constraints": {"states": [{"index": 0, "min": -1, "max": 1, "soft": {"linear": -1}}]}}"#,
            "constraints.states[0].soft.linear",
            "≥ 0",
        ),
        (
            r#"{"estimator": {"kind": "kalman", "measured": [2]}}"#,
            "estimator.measured",
            "not detectable",
        ),
        (
            r#"{"estimator": {"kind": "kalman", "measured": []}}"#,
            "estimator.measured",
            "at least one",
        ),
        (
            r#"{"estimator": {"kind": "kalman", "measured": [0, 4]}}"#,
            "estimator.measured[1]",
            "below",
        ),
        (
            r#"{"estimator": {"kind": "kalman", "measured": [0, 0]}}"#,
            "estimator.measured[1]",
            "twice",
        ),
        (
            r#"{"estimator": {"kind": "kalman", "measured": [0, 2], "measurement_noise": [0, 1e-6]}}"#,
            "estimator.measurement_noise[0]",
            "> 0",
        ),
        (
            r#"{"estimator": {"kind": "kalman", "measured": [0, 2], "process_noise": [1e-6]}}"#,
            "estimator.process_noise",
            "4 entries",
        ),
        (
            r#"{"np": 2, "nc": 2, "rw": 0, "plant": {"state_space": {"a": [[1]], "b": [[0]], "c": [[1]], "discrete": true}}}"#,
            "rw",
            "positive definite",
        ),
        (
            r#"{"constraints": {"du": [10, -10]}}"#,
            "constraints.du",
            "greater than max",
        ),
        (r#"{"constraints": {"u": [1, 0]}}"#, "constraints.u", "greater than max"),
        (
            r#"{"constraints": {"states": [{"index": 0, "min": 1, "max": 0}]}}"#,
            "constraints.states[0]",
            "greater than max",
        ),
        (
            r#"{"constraints": {"states": [{"index": 0, "min": -1, "max": 1}, {"index": 4, "min": -1, "max": 1}]}}"#,
            "constraints.states[1].index",
            "below the number of plant states 4",
        ),
        (
            r#"{"np": 300, "constraints": {"states": [{"index": 0, "min": -1, "max": 1}, {"index": 2, "min": -1, "max": 1}]}}"#,
            "constraints",
            "above the limit",
        ),
        (
            r#"{"plant": {"cart_pendulum": {"cart_mass": 0}}}"#,
            "plant.cart_pendulum.cart_mass",
            "positive",
        ),
        (
            r#"{"plant": {"cart_pendulum": {"length": -0.42}}}"#,
            "plant.cart_pendulum.length",
            "positive",
        ),
        (
            r#"{"plant": {"cart_pendulum": {"cart_friction": -1}}}"#,
            "plant.cart_pendulum.cart_friction",
            "non-negative",
        ),
        (
            r#"{"plant": {"cart_pendulum": {"inertia": 0.01}}}"#,
            "plant.cart_pendulum.inertia",
            "about the pivot",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0, 1], [0]], "b": [[0], [1]], "c": [[1, 0]]}}}"#,
            "plant.state_space.a[1]",
            "2 entries",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0, 1], [0, 0]], "b": [[0]], "c": [[1, 0]]}}}"#,
            "plant.state_space.b",
            "2 rows",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0, 1], [0, 0]], "b": [[0, 1], [1]], "c": [[1, 0]]}}}"#,
            "plant.state_space.b[1]",
            "2 entries",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0]], "b": [[1, 1, 1, 1, 1, 1, 1, 1, 1]], "c": [[1]]}}}"#,
            "plant.state_space.b[0]",
            "between 1 and 8 columns",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0]], "b": [[1]], "c": [[1], [1], [1], [1], [1], [1], [1], [1], [1]]}}}"#,
            "plant.state_space.c",
            "between 1 and 8 rows",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0]], "b": [[1, 1, 1, 1]], "c": [[1]]}}, "np": 40, "nc": 30}"#,
            "nc",
            "nc·m = 30·4",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0]], "b": [[1]], "c": [[1], [2]]}}, "np": 600}"#,
            "np",
            "np·p = 600·2",
        ),
        (r#"{"rw": 0.01, "weights": {"du": [0.01]}}"#, "rw", "not both"),
        (
            r#"{"weights": {"du": [0.01, 0.02]}}"#,
            "weights.du",
            "1 entries (one per input)",
        ),
        (
            r#"{"weights": {"outputs": [1, 2]}}"#,
            "weights.outputs",
            "1 entries (one per output)",
        ),
        (r#"{"weights": {"outputs": [-1]}}"#, "weights.outputs[0]", "≥ 0"),
        (
            r#"{"np": 2, "nc": 2, "weights": {"du": [0]}, "plant": {"state_space": {"a": [[1]], "b": [[0]], "c": [[1]], "discrete": true}}}"#,
            "weights.du",
            "positive definite",
        ),
        (
            r#"{"constraints": {"u": [[-1, 1], [-2, 2]]}}"#,
            "constraints.u",
            "got 2 pairs",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0]], "b": [[1, 1]], "c": [[1]]}}, "constraints": {"du": [[-1, 1], [2, 1]]}}"#,
            "constraints.du[1]",
            "greater than max",
        ),
        (
            r#"{"constraints": {"states": [{"output": 1, "min": -1, "max": 1}]}}"#,
            "constraints.states[0].output",
            "below the number of outputs 1",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0, 1], [0, 0]], "b": [[0], [1]], "c": [[1, 0, 0]]}}}"#,
            "plant.state_space.c[0]",
            "2 entries",
        ),
        (
            r#"{"plant": {"state_space": {"a": [[0, 1], [0, 0]], "b": [[0], [1]], "c": []}}}"#,
            "plant.state_space.c",
            "between 1",
        ),
        (
            r#"{"plant": {"state_space": {"a": [], "b": [], "c": [[1]]}}}"#,
            "plant.state_space.a",
            "between 1",
        ),
        (
            r#"{"solver": {"max_iterations": 0}}"#,
            "solver.max_iterations",
            "between 1",
        ),
        (
            r#"{"solver": {"max_iterations": 10001}}"#,
            "solver.max_iterations",
            "10000",
        ),
        (r#"{"solver": {"tolerance": 0}}"#, "solver.tolerance", "positive"),
    ];
    for (json, field, reason_part) in table {
        let ConfigError::Field { field: got, reason } = error_for(json);
        assert_eq!(got, field, "{json}: {reason}");
        assert!(
            reason.contains(reason_part),
            "{json}: reason {reason:?} should mention {reason_part:?}"
        );
    }
}

#[test]
fn shapes_the_wire_cannot_hold_are_refused_at_decoding() {
    for (json, part) in [
        (
            r#"{"constraints": {"states": [{"index": 0, "output": 0, "min": 0, "max": 1}]}}"#,
            "exactly one",
        ),
        (r#"{"constraints": {"states": [{"min": 0, "max": 1}]}}"#, "exactly one"),
        (r#"{"plant": {"cart_pendulum": {"outputs": [0, 0]}}}"#, "twice"),
        (r#"{"plant": {"cart_pendulum": {"outputs": [4]}}}"#, "below 4"),
        (r#"{"plant": {"cart_pendulum": {"outputs": []}}}"#, "1 to 4"),
    ] {
        let error = decode_json::<SessionConfig>(json.as_bytes(), usize::MAX).expect_err(json);
        assert!(error.to_string().contains(part), "{json}: {error}");
    }
}

#[test]
fn non_finite_values_built_in_rust_are_refused() {
    let config = SessionConfig {
        rw: Some(f64::NAN),
        ..SessionConfig::default()
    };
    assert!(matches!(Controller::new(&config), Err(ConfigError::Field { field, .. }) if field == "rw"));
    let mut config = SessionConfig::default();
    config.constraints.du = Some([f64::NEG_INFINITY, 1.0].into());
    assert!(matches!(Controller::new(&config), Err(ConfigError::Field { field, .. }) if field == "constraints.du"));
    let mut config = SessionConfig::default();
    if let zmpc_proto::Plant::CartPendulum(params) = &mut config.plant {
        params.gravity = f64::INFINITY;
    }
    assert!(
        matches!(Controller::new(&config), Err(ConfigError::Field { field, .. }) if field == "plant.cart_pendulum.gravity")
    );
}
