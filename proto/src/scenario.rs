//! The closed-loop scenario read by `zmpc-agent simulate` (offline) and `zmpc-agent run`
//! (against the service).
//!
//! ```json
//! {"session": {}, "x0": [0, 0, 0, 0], "steps": 150, "substeps": 10,
//!  "reference": [[0.0, 0.0], [1.0, 1.0], [8.0, 0.0]], "preview": false}
//! ```
//!
//! A scenario may also simulate a plant other than the session's model (`plant`), a
//! constant force on it (`disturbance`) and an edge that reads only some states,
//! quantised and noisy (`measurement`):
//!
//! ```json
//! {"plant": {"cart_pendulum": {"pendulum_mass": 0.432}},
//!  "disturbance": {"force": 1.0, "from": 3.0},
//!  "measurement": {"measured": [0, 2], "quantise": [2e-5, 0.0015], "noise": [1e-4, 1e-3], "seed": 7}}
//! ```
//!
//! For a model plant, `"plant_parameters": {"m": 0.432}` changes only the simulated
//! plant's named parameters,
//! and a pseudo-random binary force on top of the controller's (`"excite": "prbs:2"`),
//! so that a closed-loop recording identifies the plant (`zmpc-agent identify`).

use serde::{Deserialize, Serialize};

use crate::config::{Plant, SessionConfig};
use crate::shape;

/// One closed-loop experiment: a controller configuration, an initial state and a
/// piecewise-constant reference for the tracked output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// The controller configuration, with the same defaults as on the wire.
    #[serde(default)]
    pub session: SessionConfig,
    /// Initial plant state. Default: all zeros, of the plant's dimension.
    #[serde(default)]
    pub x0: Option<Vec<f64>>,
    /// Number of samples to simulate; row k of the output is taken at t = k·ts. Default 150.
    #[serde(default = "default_steps")]
    pub steps: usize,
    /// Equal RK4 steps per sample for the continuous plant. Default 10.
    #[serde(default = "default_substeps")]
    pub substeps: usize,
    /// Piecewise-constant reference: `[t_from, value]` pairs in increasing `t_from`.
    /// Before the first `t_from` the reference is 0. Default: a 1 m step at t = 1 s.
    #[serde(default = "default_reference")]
    pub reference: Vec<SetPointChange>,
    /// Whether the controller sees the future reference r(k+1..k+np) (a pre-calculated
    /// trajectory) instead of the current set-point held over the window. Default false,
    /// as in the paper.
    #[serde(default)]
    pub preview: bool,
    /// The simulated plant, in the session's plant format, when it differs from the
    /// session's model (a model error). Default: the session's plant.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<Plant>,
    /// For a model plant (`plant`, else the session's): new values of its named
    /// parameters in the simulated plant only, so that the plant differs from the
    /// controller's model (`{"m": 0.432}`). Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant_parameters: Option<crate::NamedList<f64>>,
    /// A constant force on the simulated plant from a given time. Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbance: Option<Disturbance>,
    /// What the edge reads of the plant. Default: the full state, exactly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measurement: Option<MeasurementModel>,
    /// An excitation added to the controller's force at the edge, and reported in
    /// `u_applied` with it. Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub excite: Option<Excitation>,
}

/// `prbs:AMPLITUDE`: a pseudo-random binary sequence of ±AMPLITUDE (N on the cart; for
/// a `state_space` plant, on each input) added to the controller's inputs, a new value
/// each sample. The sequence is the same in every run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Excitation {
    /// ±amplitude, switching at random sample instants.
    Prbs {
        /// The amplitude, finite and positive.
        amplitude: f64,
    },
}

/// Why an excitation does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("an excitation is `prbs:AMPLITUDE` with a finite, positive amplitude, got {0:?}")]
pub struct BadExcitation(String);

impl std::str::FromStr for Excitation {
    type Err = BadExcitation;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let amplitude = text
            .strip_prefix("prbs:")
            .and_then(|amplitude| amplitude.trim().parse::<f64>().ok())
            .filter(|amplitude| amplitude.is_finite() && *amplitude > 0.0)
            .ok_or_else(|| BadExcitation(text.chars().take(64).collect()))?;
        Ok(Excitation::Prbs { amplitude })
    }
}

impl TryFrom<String> for Excitation {
    type Error = BadExcitation;

    fn try_from(text: String) -> Result<Self, Self::Error> {
        text.parse()
    }
}

impl From<Excitation> for String {
    fn from(excitation: Excitation) -> Self {
        excitation.to_string()
    }
}

impl std::fmt::Display for Excitation {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Excitation::Prbs { amplitude } => write!(formatter, "prbs:{amplitude}"),
        }
    }
}

/// `{"force": 1.0, "from": 3.0}`: a constant force added to the plant's inputs from
/// `from` seconds on (N on the cart; for a `state_space` plant, on its inputs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disturbance {
    /// The force: one number for every input, or one per input.
    #[serde(
        serialize_with = "shape::serialize_values",
        deserialize_with = "shape::deserialize_values"
    )]
    pub force: Vec<f64>,
    /// The time in seconds from which it acts. Default 0.
    #[serde(default)]
    pub from: f64,
}

/// `{"measured": [0, 2], "quantise": [2e-5, 0.0015], "noise": [1e-4, 1e-3], "seed": 7}`:
/// the edge reads the states `measured`, each rounded to a multiple of its `quantise`
/// step (0: not quantised) after Gaussian noise of standard deviation `noise` is added.
/// The same seed gives the same noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeasurementModel {
    /// The state indices read, in the order of the session's `estimator.measured`.
    pub measured: Vec<usize>,
    /// The quantisation step of each, in its unit. Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quantise: Option<Vec<f64>>,
    /// The standard deviation of the noise on each, in its unit. Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<Vec<f64>>,
    /// The noise generator's seed. Default 0.
    #[serde(default)]
    pub seed: u64,
}

/// A reference change `[t_from, r]`: from time `t_from` (s) the reference is r, a
/// number for a single output or a list of p numbers, in the outputs' units.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(from = "SetPointChangeFields")]
pub struct SetPointChange {
    /// Time in seconds from which `value` holds.
    pub t_from: f64,
    /// The reference of each output.
    pub value: Vec<f64>,
}

impl SetPointChange {
    /// A change of a single output's reference.
    pub fn scalar(t_from: f64, value: f64) -> Self {
        Self {
            t_from,
            value: vec![value],
        }
    }
}

/// The wire form `[t_from, r]` of a [`SetPointChange`].
#[derive(Deserialize)]
struct SetPointChangeFields(f64, #[serde(deserialize_with = "shape::deserialize_values")] Vec<f64>);

impl From<SetPointChangeFields> for SetPointChange {
    fn from(SetPointChangeFields(t_from, value): SetPointChangeFields) -> Self {
        Self { t_from, value }
    }
}

impl Serialize for SetPointChange {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        struct Value<'a>(&'a [f64]);
        impl Serialize for Value<'_> {
            fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
                shape::serialize_values(self.0, serializer)
            }
        }
        let mut tuple = serializer.serialize_tuple(2)?;
        tuple.serialize_element(&self.t_from)?;
        tuple.serialize_element(&Value(&self.value))?;
        tuple.end()
    }
}

fn default_steps() -> usize {
    150
}
fn default_substeps() -> usize {
    10
}
fn default_reference() -> Vec<SetPointChange> {
    vec![SetPointChange::scalar(0.0, 0.0), SetPointChange::scalar(1.0, 1.0)]
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            session: SessionConfig::default(),
            x0: None,
            steps: default_steps(),
            substeps: default_substeps(),
            reference: default_reference(),
            preview: false,
            plant: None,
            plant_parameters: None,
            disturbance: None,
            measurement: None,
            excite: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::decode_json;

    #[test]
    fn issue_example_decodes_and_round_trips() {
        let text = r#"{"session": {"np": 20}, "x0": [0, 0, 0, 0], "steps": 150, "substeps": 10,
                       "reference": [[0.0, 0.0], [1.0, 1.0], [8.0, 0.0]]}"#;
        let scenario: Scenario = decode_json(text.as_bytes(), usize::MAX).expect("decodes");
        assert_eq!(scenario.reference.len(), 3);
        assert_eq!(scenario.reference[2], SetPointChange::scalar(8.0, 0.0));
        let encoded = serde_json::to_vec(&scenario).expect("encodes");
        let again: Scenario = decode_json(&encoded, usize::MAX).expect("decodes again");
        assert_eq!(again, scenario);
    }

    #[test]
    fn a_change_of_several_outputs_is_a_list() {
        let text = br#"{"reference": [[0, 1.5], [2, [1.0, 0.0]]]}"#;
        let scenario: Scenario = decode_json(text, usize::MAX).expect("decodes");
        assert_eq!(scenario.reference[1].value, vec![1.0, 0.0]);
        let encoded = serde_json::to_string(&scenario.reference).expect("encodes");
        assert_eq!(encoded, "[[0.0,1.5],[2.0,[1.0,0.0]]]");
    }

    #[test]
    fn plant_disturbance_and_measurement_decode() {
        let text = br#"{"plant": {"cart_pendulum": {"pendulum_mass": 0.432}},
                        "disturbance": {"force": 1.0, "from": 3.0},
                        "measurement": {"measured": [0, 2], "quantise": [2e-5, 0.0015], "noise": [1e-4, 1e-3], "seed": 7}}"#;
        let scenario: Scenario = decode_json(text, usize::MAX).expect("decodes");
        assert_eq!(scenario.disturbance.as_ref().map(|d| d.force.clone()), Some(vec![1.0]));
        let measurement = scenario.measurement.as_ref().expect("given");
        assert_eq!(measurement.measured, vec![0, 2]);
        assert_eq!(measurement.seed, 7);
        let encoded = serde_json::to_vec(&scenario).expect("encodes");
        let again: Scenario = decode_json(&encoded, usize::MAX).expect("decodes again");
        assert_eq!(again, scenario);
    }

    #[test]
    fn an_excitation_is_prbs_with_a_positive_amplitude() {
        let scenario: Scenario = decode_json(br#"{"excite": "prbs:2.5"}"#, usize::MAX).expect("decodes");
        assert_eq!(scenario.excite, Some(Excitation::Prbs { amplitude: 2.5 }));
        assert_eq!(
            serde_json::to_string(&scenario.excite).expect("encodes"),
            r#""prbs:2.5""#
        );
        for bad in ["prbs:0", "prbs:-1", "prbs:nan", "prbs:", "sine:2", "2"] {
            assert!(bad.parse::<Excitation>().is_err(), "{bad}");
            let text = format!(r#"{{"excite": "{bad}"}}"#);
            let error = decode_json::<Scenario>(text.as_bytes(), usize::MAX).expect_err(bad);
            assert!(error.to_string().contains("prbs:AMPLITUDE"), "{error}");
        }
    }

    #[test]
    fn defaults_are_the_paper_step() {
        let scenario: Scenario = decode_json(b"{}", usize::MAX).expect("decodes");
        assert_eq!(scenario, Scenario::default());
        assert_eq!(scenario.steps, 150);
    }
}
