//! `SessionConfig`: everything that defines one MPC controller.
//!
//! Every field is optional on the wire and defaults to the values of the seed paper
//! (Joshi & Paulose, Table I and Section V). Unknown fields are rejected. Units are SI.
//!
//! ```json
//! {"plant": {"cart_pendulum": {"cart_mass": 4.0, "pendulum_mass": 0.36, "length": 0.42,
//!            "inertia": 0.08433, "cart_friction": 6.5, "pendulum_friction": 0.00652,
//!            "gravity": 9.81}},
//!  "ts": 0.1, "np": 20, "nc": 3, "rw": 0.001,
//!  "constraints": {"du": [-10, 10], "u": [-50, 50],
//!                  "states": [{"index": 0, "min": -0.8, "max": 0.8}]},
//!  "solver": {"max_iterations": 38, "tolerance": 1e-7}}
//! ```

use serde::{Deserialize, Serialize};

/// The complete description of one controller. See the module docs for the JSON form.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionConfig {
    /// The plant the controller is designed for.
    #[serde(default)]
    pub plant: Plant,
    /// Sampling period in seconds. Default 0.1 s (paper, Section V).
    #[serde(default = "default_ts")]
    pub ts: f64,
    /// Prediction horizon Np in samples. Default 20.
    #[serde(default = "default_np")]
    pub np: usize,
    /// Control horizon Nc in samples, 1 ≤ nc ≤ np. Default 3.
    #[serde(default = "default_nc")]
    pub nc: usize,
    /// Weight rw of R = rw·I on ΔU (eq. 16). Default 0.001: the paper gives no value,
    /// and with Np=20, Nc=3, Ts=0.1 the unconstrained loop is stable only for rw below
    /// about 0.04 (see `docs/control.md`).
    #[serde(default = "default_rw")]
    pub rw: f64,
    /// Constraints over the horizon. A missing field means the paper's −10 ≤ Δu ≤ 10;
    /// an explicit `{}` means unconstrained.
    #[serde(default = "Constraints::paper")]
    pub constraints: Constraints,
    /// Settings of Hildreth's QP solver.
    #[serde(default)]
    pub solver: SolverSettings,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            plant: Plant::default(),
            ts: default_ts(),
            np: default_np(),
            nc: default_nc(),
            rw: default_rw(),
            constraints: Constraints::paper(),
            solver: SolverSettings::default(),
        }
    }
}

fn default_ts() -> f64 {
    0.1
}
fn default_np() -> usize {
    20
}
fn default_nc() -> usize {
    3
}
fn default_rw() -> f64 {
    0.001
}

/// The plant model, externally tagged: `{"cart_pendulum": {...}}` or `{"state_space": {...}}`.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Plant {
    /// The paper's cart with an inverted pendulum, equations (5)–(7).
    CartPendulum(CartPendulumParams),
    /// A generic single-input linear plant.
    StateSpace(StateSpace),
}

impl Default for Plant {
    fn default() -> Self {
        Plant::CartPendulum(CartPendulumParams::default())
    }
}

impl Plant {
    /// Number of plant states (4 for the cart-pendulum).
    pub fn n_states(&self) -> usize {
        match self {
            Plant::CartPendulum(_) => 4,
            Plant::StateSpace(model) => model.a.len(),
        }
    }
}

/// Physical parameters of the cart-pendulum, Table I of the paper. State order is
/// [x, ẋ, θ, θ̇]: cart position (m), cart velocity (m/s), angle from upright (rad),
/// angular velocity (rad/s). The input is the force on the cart (N).
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CartPendulumParams {
    /// Cart mass M in kg. Default 4.0.
    pub cart_mass: f64,
    /// Pendulum mass m in kg. Default 0.36.
    pub pendulum_mass: f64,
    /// Distance l from the pivot to the pendulum's centre of gravity, in m. Default 0.42.
    pub length: f64,
    /// Moment of inertia I about the pivot, I = Is + m·l², in kg·m². Default 0.08433.
    pub inertia: f64,
    /// Viscous cart friction f in kg/s. Default 6.5.
    pub cart_friction: f64,
    /// Viscous pendulum friction C in kg·m²/s. Default 0.00652.
    pub pendulum_friction: f64,
    /// Gravitational acceleration g in m/s². Default 9.81.
    pub gravity: f64,
}

impl Default for CartPendulumParams {
    fn default() -> Self {
        Self {
            cart_mass: 4.0,
            pendulum_mass: 0.36,
            length: 0.42,
            inertia: 0.08433,
            cart_friction: 6.5,
            pendulum_friction: 0.00652,
            gravity: 9.81,
        }
    }
}

/// A linear plant x' = A x + B u (continuous) or x(k+1) = A x(k) + B u(k) (discrete),
/// y = C x. Matrices are lists of rows. The first row of C is the tracked output.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateSpace {
    /// State matrix, n × n.
    pub a: Vec<Vec<f64>>,
    /// Input matrix, n × 1 (one input).
    pub b: Vec<Vec<f64>>,
    /// Output matrix, p × n with p ≥ 1.
    pub c: Vec<Vec<f64>>,
    /// Whether A and B are already discrete with period `ts`. Default false: they are
    /// discretised by zero-order hold.
    #[serde(default)]
    pub discrete: bool,
}

/// Constraints over the horizon (eq. 18–25). All are optional.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Constraints {
    /// Input amplitude, [min, max] in N, over the control horizon (eq. 18–20).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u: Option<Bounds>,
    /// Input rate Δu per sample, [min, max] in N, over the control horizon (eq. 21–22).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub du: Option<Bounds>,
    /// Bounds on plant states over the whole prediction horizon (eq. 23 applied to states).
    #[serde(default)]
    pub states: Vec<StateBound>,
}

impl Constraints {
    /// The paper's constraint set: −10 ≤ Δu ≤ 10 and nothing else.
    pub fn paper() -> Self {
        Self {
            u: None,
            du: Some(Bounds { min: -10.0, max: 10.0 }),
            states: Vec::new(),
        }
    }

    /// The paper's Δu bound with its two modes of operation made explicit: track limits
    /// −0.3 ≤ x ≤ 1.2 m, angle limits |θ| ≤ 0.1 rad, and |u| ≤ 40 N (the `paper-bounded`
    /// scenario, and the hard case of the solver benchmarks).
    pub fn paper_bounded() -> Self {
        Self {
            u: Some(Bounds { min: -40.0, max: 40.0 }),
            states: vec![
                StateBound {
                    index: 0,
                    min: -0.3,
                    max: 1.2,
                },
                StateBound {
                    index: 2,
                    min: -0.1,
                    max: 0.1,
                },
            ],
            ..Self::paper()
        }
    }
}

/// A closed interval, written on the wire as `[min, max]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f64; 2]", into = "[f64; 2]")]
pub struct Bounds {
    /// Lower bound.
    pub min: f64,
    /// Upper bound.
    pub max: f64,
}

#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for Bounds {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, Type};
        ArrayBuilder::new()
            .items(ObjectBuilder::new().schema_type(Type::Number))
            .min_items(Some(2))
            .max_items(Some(2))
            .description(Some("[min, max]"))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for Bounds {}

impl From<[f64; 2]> for Bounds {
    fn from([min, max]: [f64; 2]) -> Self {
        Self { min, max }
    }
}

impl From<Bounds> for [f64; 2] {
    fn from(bounds: Bounds) -> Self {
        [bounds.min, bounds.max]
    }
}

/// A bound min ≤ x[index] ≤ max on one plant state over the prediction horizon.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateBound {
    /// Index into the plant state vector (0 = x, 2 = θ for the cart-pendulum).
    pub index: usize,
    /// Lower bound, in the state's unit.
    pub min: f64,
    /// Upper bound, in the state's unit.
    pub max: f64,
}

/// Which QP solver runs each step.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolverKind {
    /// Hildreth's dual coordinate descent (eq. 30–37), as in the paper. The default.
    #[default]
    Hildreth,
    /// An exact dual active-set method (Goldfarb–Idnani), warm-started from the
    /// previous step's active set; reports `infeasible` constraint sets.
    ActiveSet,
}

/// Settings of the QP solver. Defaults follow Wang's Hildreth code.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverSettings {
    /// The solver. Default `hildreth`.
    pub kind: SolverKind,
    /// Largest number of iterations per step: Hildreth's Gauss–Seidel sweeps, or the
    /// active-set method's working-set changes. Default 38.
    pub max_iterations: usize,
    /// Hildreth's sweeps stop when ‖λ − λ_prev‖² falls below this. Default 1e-7.
    /// (The active-set method is exact and does not use it.)
    pub tolerance: f64,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            kind: SolverKind::Hildreth,
            max_iterations: 38,
            tolerance: 1e-7,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::{DecodeError, decode_json};
    use crate::limits::MAX_PAYLOAD_BYTES;

    fn decode(text: &str) -> Result<SessionConfig, DecodeError> {
        decode_json(text.as_bytes(), MAX_PAYLOAD_BYTES)
    }

    #[test]
    fn empty_object_is_the_paper_configuration() {
        let config = decode("{}").expect("decodes");
        assert_eq!(config, SessionConfig::default());
        assert_eq!(config.constraints.du, Some(Bounds { min: -10.0, max: 10.0 }));
        assert_eq!(config.np, 20);
        assert_eq!(config.nc, 3);
    }

    #[test]
    fn explicit_empty_constraints_mean_unconstrained() {
        let config = decode(r#"{"constraints": {}}"#).expect("decodes");
        assert_eq!(config.constraints, Constraints::default());
        assert!(config.constraints.du.is_none());
    }

    #[test]
    fn issue_example_round_trips() {
        let text = r#"{"plant": {"cart_pendulum": {"cart_mass": 4.0, "pendulum_mass": 0.36, "length": 0.42, "inertia": 0.08433,
                             "cart_friction": 6.5, "pendulum_friction": 0.00652, "gravity": 9.81}},
 "ts": 0.1, "np": 20, "nc": 3, "rw": 0.001,
 "constraints": {"du": [-10, 10], "u": [-50, 50], "states": [{"index": 0, "min": -0.8, "max": 0.8}]},
 "solver": {"max_iterations": 38, "tolerance": 1e-7}}"#;
        let config = decode(text).expect("decodes");
        assert_eq!(config.constraints.u, Some(Bounds { min: -50.0, max: 50.0 }));
        assert_eq!(config.constraints.states[0].index, 0);
        let encoded = serde_json::to_string(&config).expect("encodes");
        assert_eq!(decode(&encoded).expect("decodes again"), config);
    }

    #[test]
    fn state_space_round_trips() {
        let text = r#"{"plant": {"state_space": {"a": [[0, 1], [0, 0]], "b": [[0], [1]], "c": [[1, 0]]}}}"#;
        let config = decode(text).expect("decodes");
        assert_eq!(config.plant.n_states(), 2);
        let encoded = serde_json::to_string(&config).expect("encodes");
        assert_eq!(decode(&encoded).expect("decodes again"), config);
    }

    #[test]
    fn unknown_fields_are_named() {
        for (text, path, field) in [
            (r#"{"horizon": 3}"#, "horizon", "horizon"),
            (
                r#"{"plant": {"cart_pendulum": {"mass": 1}}}"#,
                "plant.cart_pendulum.mass",
                "mass",
            ),
            (r#"{"plant": {"pendulum": {}}}"#, "plant", "pendulum"),
            (r#"{"constraints": {"dU": [-1, 1]}}"#, "constraints.dU", "dU"),
            (r#"{"solver": {"iters": 3}}"#, "solver.iters", "iters"),
            (
                r#"{"constraints": {"states": [{"index": 0, "min": 0, "max": 1, "x": 2}]}}"#,
                "constraints.states[0].x",
                "x",
            ),
        ] {
            match decode(text) {
                Err(DecodeError::Invalid { path: got, reason }) => {
                    assert_eq!(got, path, "{text}");
                    assert!(reason.contains(field), "{reason} should name {field}");
                }
                other => panic!("{text}: expected an error, got {other:?}"),
            }
        }
    }

    #[test]
    fn type_errors_name_the_field() {
        match decode(r#"{"np": -3}"#) {
            Err(DecodeError::Invalid { path, .. }) => assert_eq!(path, "np"),
            other => panic!("expected an error, got {other:?}"),
        }
        match decode(r#"{"constraints": {"du": [1, 2, 3]}}"#) {
            Err(DecodeError::Invalid { path, .. }) => assert_eq!(path, "constraints.du"),
            other => panic!("expected an error, got {other:?}"),
        }
    }

    #[test]
    fn oversized_payloads_are_not_parsed() {
        let big = vec![b' '; MAX_PAYLOAD_BYTES + 1];
        assert_eq!(
            decode_json::<SessionConfig>(&big, MAX_PAYLOAD_BYTES),
            Err(DecodeError::TooLarge {
                size: MAX_PAYLOAD_BYTES + 1,
                limit: MAX_PAYLOAD_BYTES
            })
        );
    }

    #[test]
    fn trailing_garbage_is_rejected() {
        assert!(matches!(decode("{} {}"), Err(DecodeError::Invalid { .. })));
    }
}
