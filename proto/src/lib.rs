//! The zmpc wire format.
//!
//! # Layout
//! - [`config`]: `SessionConfig`, the JSON that describes one MPC controller (plant,
//!   horizons, weight, constraints, solver settings), with the paper's defaults.
//! - [`scenario`]: the offline simulation scenario read by `zmpc-agent simulate`.
//! - [`bridge`]: the JSON-lines protocol between `zmpc-agent run --plant exec:CMD` and a
//!   cart's bridge process.
//! - [`limits`]: documented bounds that stop one message from exhausting memory or CPU.
//! - [`model`]: a plant written as equations (`ModelPlant`), carried as text.
//! - [`message`]: Measurement, Command, SessionInfo, ErrorReply and the admin views.
//! - [`keys`]: the Zenoh key space and session-id rules.
//! - [`recording`]: the config events and plant samples of a recording, the topics and
//!   JSON schemas of its MCAP channels, and the dashboard's live events.
//! - [`transport`]: zenoh transport settings both ends must share (low-latency mode).
//! - [`decode`]: the one place where bytes become typed values, with errors that name
//!   the offending field; [`encode`], the one place where typed values become bytes.
//!
//! Invariant: this crate is the only one that knows the serialized form of any type.
//! It has no numerics and does no IO. Every type here is a compatibility promise.

#![warn(missing_docs)]
pub mod bridge;
pub mod config;
pub mod decode;
pub mod encode;
pub mod keys;
pub mod limits;
pub mod message;
pub mod model;
pub mod recording;
pub mod scenario;
mod shape;
pub mod transport;

pub use config::{
    BoundTarget, Bounds, CartOutputs, CartPendulumParams, Constraints, EstimatorConfig, EstimatorKind, InputBounds,
    NonlinearConfig, NonlinearTune, NonlinearWeights, NonlinearWeightsTune, PathBound, Plant, Scaling, SessionConfig,
    SessionTune, SoftPenalty, SolverKind, SolverSettings, StateBound, StateSpace, TuneError, Weights,
};
pub use decode::{DecodeError, decode_json};
pub use encode::encode_json;
pub use keys::{Channel, KeyError, KeySpace, validate_session_id};
pub use message::{
    ClusterServer, ClusterView, Command, ConfigAck, ConfigRecord, ErrorBody, ErrorCode, ErrorReply, Gains,
    InnovationStats, IntoInputValues, Measurement, ReferenceValue, SeqOrder, SessionActivity, SessionInfo, SessionList,
    SessionListEntry, SessionStats, SessionStatus, SolveStatus,
};
pub use model::{ModelPlant, ModelSpec, NamedList, OperatingPoint, ParameterError};
pub use recording::{ConfigChange, ConfigEvent, LivePoint, LiveUpdate, PlantSample};
pub use scenario::{Disturbance, Excitation, MeasurementModel, Scenario, SetPointChange};

/// Version of the message schema. Bumped on any incompatible change.
pub const SCHEMA_VERSION: u32 = 1;
