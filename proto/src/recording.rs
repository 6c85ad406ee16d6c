//! The messages of a recording and of the dashboard's live view, besides the
//! Measurements and Commands themselves.
//!
//! A recording (an MCAP file, see `docs/recording.md`) has one channel per message
//! type, each with the JSON schema below: [`CHANNEL_CONFIG`] carries [`ConfigEvent`]s,
//! [`CHANNEL_MEASUREMENT`] the Measurements as received, [`CHANNEL_COMMAND`] the
//! Commands as sent, and, in an edge recording of a simulated plant, [`CHANNEL_PLANT`]
//! carries [`PlantSample`]s with the plant's true state.

use serde::{Deserialize, Serialize};

use crate::config::SessionConfig;

/// The topic of the session's configuration changes.
pub const CHANNEL_CONFIG: &str = "/zmpc/config";
/// The topic of the Measurements, logged when the server received them (at the edge:
/// when they were sent).
pub const CHANNEL_MEASUREMENT: &str = "/zmpc/measurement";
/// The topic of the Commands, logged when the server sent them (at the edge: when they
/// arrived).
pub const CHANNEL_COMMAND: &str = "/zmpc/command";
/// The topic of the plant's true state, in an edge recording.
pub const CHANNEL_PLANT: &str = "/zmpc/plant";

/// What changed a session's controller at a point of a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConfigChange {
    /// The session was created or replaced: a new controller with no memory.
    Configure,
    /// The session was retuned: the new controller took over the running one's memory.
    Tune,
    /// The controller's memory was reset (`POST …/reset`).
    Reset,
    /// This server took the session over from another one: the next Measurement is
    /// answered as after a gap.
    TakeOver,
}

/// `{"change": "configure" | "tune" | "reset" | "take_over", "config": {…}}`: the
/// session's configuration from this point of the recording on, with every default
/// filled in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigEvent {
    /// What happened.
    pub change: ConfigChange,
    /// The configuration in effect after it.
    pub config: SessionConfig,
}

/// One sample of a simulated plant at the edge: what the controller did not see.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSample {
    /// The seq of the sample's Measurement.
    pub seq: u64,
    /// The sample's time t = k·ts, in seconds.
    pub t: f64,
    /// The plant's true state x(k).
    pub state: Vec<f64>,
    /// The inputs applied over [t, t + ts), one per input.
    pub u: Vec<f64>,
    /// Where they came from: the solve status of the Command applied, or
    /// `fallback_plan`, `fallback_law`, `fallback_hold`.
    pub source: String,
}

/// One event of `GET /api/v1/sessions/{id}/live` (Server-Sent Events): the samples
/// answered since the previous event, decimated to at most `limits`'
/// [`crate::limits::MAX_LIVE_POINTS`], and the session's counters.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiveUpdate {
    /// Steps answered so far.
    pub steps: u64,
    /// Measurements refused so far.
    pub errors: u64,
    /// The server's clock when the event was made, in Unix milliseconds.
    pub now_ms: f64,
    /// Samples, oldest first.
    pub points: Vec<LivePoint>,
}

/// One answered sample, as the dashboard plots it.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LivePoint {
    /// The Measurement's seq.
    pub seq: u64,
    /// When the server received it, in Unix milliseconds.
    pub at_ms: f64,
    /// The outputs y = C·x of the state the step used, one per output.
    pub y: Vec<f64>,
    /// The reference r(k), one per output (the first sample of a preview).
    pub r: Vec<f64>,
    /// The state the step used: the Measurement's, or the estimate for a session with
    /// an estimator.
    pub x: Vec<f64>,
    /// For a session with an estimator: the Measurement's `measured` values, in the
    /// order of its `estimator.measured`. Absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measured: Option<Vec<f64>>,
    /// The inputs commanded, one per input.
    pub u: Vec<f64>,
    /// The moves Δu, one per input.
    pub du: Vec<f64>,
    /// The solve time, in µs.
    pub solve_us: f64,
    /// How the solve ended.
    pub status: crate::SolveStatus,
}

/// The JSON schema (draft 2020-12) of each recorded topic's messages, by topic, for
/// viewers such as Foxglove.
pub fn json_schema(topic: &str) -> Option<&'static str> {
    match topic {
        CHANNEL_CONFIG => Some(CONFIG_SCHEMA),
        CHANNEL_MEASUREMENT => Some(MEASUREMENT_SCHEMA),
        CHANNEL_COMMAND => Some(COMMAND_SCHEMA),
        CHANNEL_PLANT => Some(PLANT_SCHEMA),
        _ => None,
    }
}

/// The schema name of each recorded topic.
pub fn schema_name(topic: &str) -> Option<&'static str> {
    match topic {
        CHANNEL_CONFIG => Some("zmpc.ConfigEvent"),
        CHANNEL_MEASUREMENT => Some("zmpc.Measurement"),
        CHANNEL_COMMAND => Some("zmpc.Command"),
        CHANNEL_PLANT => Some("zmpc.PlantSample"),
        _ => None,
    }
}

const CONFIG_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "zmpc.ConfigEvent",
  "type": "object",
  "required": ["change", "config"],
  "additionalProperties": false,
  "properties": {
    "change": {"enum": ["configure", "tune", "reset", "take_over"]},
    "config": {"type": "object", "description": "SessionConfig, every default filled in (docs/protocol.md)"}
  }
}"##;

const MEASUREMENT_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "zmpc.Measurement",
  "type": "object",
  "required": ["seq", "reference"],
  "additionalProperties": false,
  "$defs": {
    "values": {"oneOf": [{"type": "number"}, {"type": "array", "items": {"type": "number"}}]},
    "reference": {"oneOf": [
      {"type": "number"},
      {"type": "array", "items": {"type": "number"}},
      {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
    ]}
  },
  "properties": {
    "seq": {"type": "integer", "minimum": 0},
    "t": {"type": "number"},
    "state": {"type": "array", "items": {"type": "number"}},
    "measured": {"type": "array", "items": {"type": "number"}},
    "reference": {"$ref": "#/$defs/reference"},
    "u_applied": {"$ref": "#/$defs/values"},
    "lead": {"type": "integer", "minimum": 0}
  }
}"##;

const COMMAND_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "zmpc.Command",
  "type": "object",
  "required": ["seq", "u", "du", "u_plan", "cost", "status", "iterations", "active", "violation", "solve_ns"],
  "additionalProperties": false,
  "$defs": {
    "values": {"oneOf": [{"type": "number"}, {"type": "array", "items": {"type": "number"}}]}
  },
  "properties": {
    "seq": {"type": "integer", "minimum": 0},
    "u": {"$ref": "#/$defs/values"},
    "du": {"$ref": "#/$defs/values"},
    "u_plan": {"type": "array", "items": {"$ref": "#/$defs/values"}},
    "cost": {"type": "number"},
    "status": {"enum": ["unconstrained", "optimal", "iteration_limit", "infeasible"]},
    "iterations": {"type": "integer", "minimum": 0},
    "active": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    "violation": {"type": "number"},
    "solve_ns": {"type": "integer", "minimum": 0},
    "state_estimate": {"type": "array", "items": {"type": "number"}},
    "slack": {"type": "number"},
    "kkt": {"type": "number"},
    "server": {"type": "string"}
  }
}"##;

const PLANT_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "zmpc.PlantSample",
  "type": "object",
  "required": ["seq", "t", "state", "u", "source"],
  "additionalProperties": false,
  "properties": {
    "seq": {"type": "integer", "minimum": 0},
    "t": {"type": "number"},
    "state": {"type": "array", "items": {"type": "number"}},
    "u": {"type": "array", "items": {"type": "number"}},
    "source": {"type": "string"}
  }
}"##;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_has_a_schema_that_parses() {
        for topic in [CHANNEL_CONFIG, CHANNEL_MEASUREMENT, CHANNEL_COMMAND, CHANNEL_PLANT] {
            let schema: serde_json::Value = serde_json::from_str(json_schema(topic).expect("schema")).expect("JSON");
            assert_eq!(schema["title"], schema_name(topic).expect("name"));
        }
    }
}
