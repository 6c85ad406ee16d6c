//! The closed-loop scenario read by `zmpc-agent simulate` (offline) and `zmpc-agent run`
//! (against the service).
//!
//! ```json
//! {"session": {}, "x0": [0, 0, 0, 0], "steps": 150, "substeps": 10,
//!  "reference": [[0.0, 0.0], [1.0, 1.0], [8.0, 0.0]], "preview": false}
//! ```

use serde::{Deserialize, Serialize};

use crate::config::SessionConfig;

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
}

/// A reference change `[t_from, value]`: from time `t_from` (s) the reference is `value`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f64; 2]", into = "[f64; 2]")]
pub struct SetPointChange {
    /// Time in seconds from which `value` holds.
    pub t_from: f64,
    /// The reference value, in the tracked output's unit.
    pub value: f64,
}

impl From<[f64; 2]> for SetPointChange {
    fn from([t_from, value]: [f64; 2]) -> Self {
        Self { t_from, value }
    }
}

impl From<SetPointChange> for [f64; 2] {
    fn from(change: SetPointChange) -> Self {
        [change.t_from, change.value]
    }
}

fn default_steps() -> usize {
    150
}
fn default_substeps() -> usize {
    10
}
fn default_reference() -> Vec<SetPointChange> {
    vec![
        SetPointChange {
            t_from: 0.0,
            value: 0.0,
        },
        SetPointChange {
            t_from: 1.0,
            value: 1.0,
        },
    ]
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
        assert_eq!(
            scenario.reference[2],
            SetPointChange {
                t_from: 8.0,
                value: 0.0
            }
        );
        let encoded = serde_json::to_vec(&scenario).expect("encodes");
        let again: Scenario = decode_json(&encoded, usize::MAX).expect("decodes again");
        assert_eq!(again, scenario);
    }

    #[test]
    fn defaults_are_the_paper_step() {
        let scenario: Scenario = decode_json(b"{}", usize::MAX).expect("decodes");
        assert_eq!(scenario, Scenario::default());
        assert_eq!(scenario.steps, 150);
    }
}
