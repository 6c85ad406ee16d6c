//! The line protocol between `zmpc-agent run --plant exec:CMD` and a real cart's bridge
//! process: one JSON object per line on the bridge's stdin and stdout.
//!
//! 1. The bridge prints a [`StateLine`] with the state measured at start.
//! 2. The agent writes a [`ForceLine`]; the bridge applies the force for one period, then
//!    prints the next [`StateLine`].
//! 3. When the run ends, the agent closes the bridge's stdin; the bridge should then
//!    apply zero force and exit.

use serde::{Deserialize, Serialize};

/// Agent → bridge: `{"u": F}`, the force in N to hold over the next period; with
/// several inputs `{"u": [u_0, …]}`, one value per input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForceLine {
    /// The inputs (the force in N for the cart). Always finite.
    #[serde(
        serialize_with = "crate::shape::serialize_values",
        deserialize_with = "crate::shape::deserialize_values"
    )]
    pub u: Vec<f64>,
}

/// Bridge → agent: `{"state": [x, xdot, theta, thetadot]}`, the measured state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateLine {
    /// The measured state, in the plant's units.
    pub state: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_round_trip() {
        let force: ForceLine = serde_json::from_str(r#"{"u": -3.5}"#).expect("decodes");
        assert_eq!(serde_json::to_string(&force).expect("encodes"), r#"{"u":-3.5}"#);
        let state: StateLine = serde_json::from_str(r#"{"state": [0, 0.1, 0.02, 0]}"#).expect("decodes");
        assert_eq!(state.state.len(), 4);
        let forces: ForceLine = serde_json::from_str(r#"{"u": [1, -2]}"#).expect("decodes");
        assert_eq!(serde_json::to_string(&forces).expect("encodes"), r#"{"u":[1.0,-2.0]}"#);
        assert!(serde_json::from_str::<StateLine>(r#"{"state": [0], "x": 1}"#).is_err());
    }
}
