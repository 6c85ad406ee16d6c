//! A plant written as equations: the third plant kind, beside `cart_pendulum` and
//! `state_space`.
//!
//! ```json
//! {"plant": {"model": {
//!     "states": ["x", "v", "theta", "omega"],
//!     "inputs": ["F"],
//!     "parameters": {"M": 2.4, "m": 0.23, "l": 0.36, "g": 9.81},
//!     "definitions": {"s": "sin(theta)", "c": "cos(theta)", "den": "M + m*s^2"},
//!     "ode": {"x": "v", "v": "(F + m*l*omega^2*s - m*g*s*c)/den", "theta": "omega",
//!             "omega": "((M + m)*g*s - c*(F + m*l*omega^2*s))/(l*den)"}},
//!   "linearise_at": {"states": [0, 0, 0, 0], "inputs": [0]},
//!   "outputs": [0]}}
//! ```
//!
//! The expressions are text: this crate only carries them. Their language, and every
//! check of a model, is zmpc-model's (`docs/control.md`, "Your own plant"). The
//! objects `parameters`, `definitions` and `ode` keep the order they are written in and
//! every key they are given, so that a name given twice is refused by name instead of
//! silently replaced.

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A JSON object read as the list of its entries, in order, duplicates kept.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NamedList<T>(pub Vec<(String, T)>);

impl<T> NamedList<T> {
    /// The value of `name`, the first if it is given twice.
    pub fn get(&self, name: &str) -> Option<&T> {
        self.0.iter().find(|(key, _)| key == name).map(|(_, value)| value)
    }

    /// The number of entries.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether it has no entries.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl<T: Serialize> Serialize for NamedList<T> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (key, value) in &self.0 {
            map.serialize_entry(key, value)?;
        }
        map.end()
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for NamedList<T> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Entries<T>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de>> Visitor<'de> for Entries<T> {
            type Value = NamedList<T>;
            fn expecting(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                formatter.write_str("an object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
                // The payload's size bounds the entries; no size hint is trusted.
                let mut entries = Vec::new();
                while let Some(entry) = map.next_entry()? {
                    entries.push(entry);
                }
                Ok(NamedList(entries))
            }
        }
        deserializer.deserialize_map(Entries(std::marker::PhantomData))
    }
}

/// A model's equations: dx/dt = f(x, u; p), written as expressions.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// The states' names, in state order (1 to `limits::MAX_MODEL_STATES`).
    pub states: Vec<String>,
    /// The inputs' names, in input order (1 to `limits::MAX_INPUTS`).
    pub inputs: Vec<String>,
    /// Named constants with their values (at most `limits::MAX_MODEL_PARAMETERS`); a
    /// session's tune may change their values.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = std::collections::HashMap<String, f64>))]
    pub parameters: NamedList<f64>,
    /// Named intermediate values: expressions of the states, inputs, parameters and
    /// other definitions, in any order, without a cycle.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = std::collections::HashMap<String, String>))]
    pub definitions: NamedList<String>,
    /// dx/dt of every state, by the state's name.
    #[cfg_attr(feature = "openapi", schema(value_type = std::collections::HashMap<String, String>))]
    pub ode: NamedList<String>,
}

impl ModelSpec {
    /// Replaces the values of the parameters `values` names, keeping the others.
    /// Refuses, changing nothing, a name the model does not have or a value that is not
    /// finite.
    pub fn set_parameters(&mut self, values: &NamedList<f64>) -> Result<(), ParameterError> {
        for (name, value) in &values.0 {
            if self.parameters.get(name).is_none() {
                let known: Vec<&str> = self.parameters.0.iter().map(|(known, _)| known.as_str()).collect();
                return Err(ParameterError {
                    name: name.clone(),
                    reason: format!("is not a parameter of the model (its parameters: {})", known.join(", ")),
                });
            }
            if !value.is_finite() {
                return Err(ParameterError {
                    name: name.clone(),
                    reason: format!("must be a finite number, got {value}"),
                });
            }
        }
        for (name, value) in &values.0 {
            for (known, slot) in &mut self.parameters.0 {
                if known == name {
                    *slot = *value;
                }
            }
        }
        Ok(())
    }
}

/// Why new parameter values do not apply to a model: the parameter and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{name}: {reason}")]
pub struct ParameterError {
    /// The parameter's name as given.
    pub name: String,
    /// What is wrong with it.
    pub reason: String,
}

/// The point a linear session linearises a model at.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatingPoint {
    /// x*, one value per state.
    pub states: Vec<f64>,
    /// u*, one value per input.
    pub inputs: Vec<f64>,
}

/// A plant given as a model: `{"model": {...}}`, with `linearise_at` for a linear
/// session (Wang's MPC on the zero-order hold of its Jacobians there) and `outputs`,
/// the measured outputs of a linear session.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelPlant {
    /// The equations.
    pub model: ModelSpec,
    /// Where a linear session linearises the model; a nonlinear session needs none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linearise_at: Option<OperatingPoint>,
    /// The outputs y = (x_i for i in `outputs`) of a linear session, distinct state
    /// indices. Default: every state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outputs: Option<Vec<usize>>,
}

impl ModelPlant {
    /// The state indices of the outputs: `outputs`, or every state.
    pub fn output_indices(&self) -> Vec<usize> {
        self.outputs
            .clone()
            .unwrap_or_else(|| (0..self.model.states.len()).collect())
    }
}

#[cfg(test)]
mod tests {
    use crate::{DecodeError, Plant, SessionConfig, decode_json, encode_json, limits::MAX_PAYLOAD_BYTES};

    const CART: &str = r#"{"plant": {"model": {
        "states": ["x", "v", "theta", "omega"], "inputs": ["F"],
        "parameters": {"M": 2.4, "m": 0.23, "l": 0.36, "g": 9.81},
        "definitions": {"s": "sin(theta)", "c": "cos(theta)", "den": "M + m*s^2"},
        "ode": {"x": "v", "v": "(F + m*l*omega^2*s - m*g*s*c)/den", "theta": "omega",
                "omega": "((M + m)*g*s - c*(F + m*l*omega^2*s))/(l*den)"}},
        "linearise_at": {"states": [0, 0, 0, 0], "inputs": [0]}, "outputs": [0, 2]}}"#;

    fn decode(json: &str) -> Result<SessionConfig, DecodeError> {
        decode_json(json.as_bytes(), MAX_PAYLOAD_BYTES)
    }

    #[test]
    fn a_model_plant_round_trips_in_order() {
        let config = decode(CART).expect("decodes");
        let Plant::Model(plant) = &config.plant else {
            panic!("a model plant, got {:?}", config.plant);
        };
        let names: Vec<&str> = plant.model.parameters.0.iter().map(|(name, _)| name.as_str()).collect();
        assert_eq!(names, ["M", "m", "l", "g"]);
        assert_eq!(
            plant.model.definitions.get("den").map(String::as_str),
            Some("M + m*s^2")
        );
        assert_eq!(plant.output_indices(), [0, 2]);
        assert_eq!(
            (
                config.plant.n_states(),
                config.plant.n_inputs(),
                config.plant.n_outputs()
            ),
            (4, 1, 2)
        );
        let again: SessionConfig = decode(std::str::from_utf8(&encode_json(&config)).expect("utf-8")).expect("decodes");
        assert_eq!(again, config);
    }

    #[test]
    fn a_name_given_twice_is_kept_for_the_model_to_refuse() {
        let json = r#"{"plant": {"model": {"states": ["x"], "inputs": ["u"],
            "parameters": {"k": 1, "k": 2}, "ode": {"x": "u", "x": "-u"}}}}"#;
        let Plant::Model(plant) = decode(json).expect("decodes").plant else {
            panic!("a model plant");
        };
        assert_eq!(
            plant.model.parameters.0,
            [("k".to_string(), 1.0), ("k".to_string(), 2.0)]
        );
        assert_eq!(plant.model.ode.len(), 2);
    }

    #[test]
    fn a_plant_names_exactly_one_kind() {
        for (json, path, reason) in [
            (r#"{"plant": {}}"#, "plant", "must give one of"),
            (
                r#"{"plant": {"cart_pendulum": {}, "model": {"states": ["x"], "inputs": ["u"], "ode": {"x": "u"}}}}"#,
                "plant",
                "not several",
            ),
            (
                r#"{"plant": {"cart_pendulum": {}, "linearise_at": {"states": [0], "inputs": [0]}}}"#,
                "plant",
                "with a `model` only",
            ),
            (
                r#"{"plant": {"model": {"states": ["x"], "inputs": ["u"]}}}"#,
                "plant.model",
                "missing field `ode`",
            ),
            (
                r#"{"plant": {"model": {"states": ["x"], "inputs": ["u"], "ode": {"x": 1}}}}"#,
                "plant.model.ode",
                "invalid type",
            ),
            (r#"{"plant": {"spline": {}}}"#, "plant.spline", "unknown field"),
        ] {
            match decode(json) {
                Err(DecodeError::Invalid { path: at, reason: why }) => {
                    assert!(at.starts_with(path), "{json}: at {at}, {why}");
                    assert!(why.contains(reason), "{json}: {why} should say {reason}");
                }
                other => panic!("{json}: {other:?}"),
            }
        }
        // The two other kinds keep their wire.
        let cart = decode(r#"{"plant": {"cart_pendulum": {"cart_mass": 3}}}"#).expect("decodes");
        assert!(matches!(cart.plant, Plant::CartPendulum(params) if params.cart_mass == 3.0));
        let encoded = String::from_utf8(encode_json(&SessionConfig::default())).expect("utf-8");
        assert!(encoded.contains(r#""plant":{"cart_pendulum":{"#), "{encoded}");
    }
}
