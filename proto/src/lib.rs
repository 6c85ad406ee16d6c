//! The zmpc wire format.
//!
//! # Layout
//! - [`config`]: `SessionConfig`, the JSON that describes one MPC controller (plant,
//!   horizons, weight, constraints, solver settings), with the paper's defaults.
//! - [`scenario`]: the offline simulation scenario read by `zmpc-agent simulate`.
//! - [`limits`]: documented bounds that stop one message from exhausting memory or CPU.
//! - [`decode`]: the one place where bytes become typed values, with errors that name
//!   the offending field.
//!
//! Invariant: this crate is the only one that knows the serialized form of any type.
//! It has no numerics and does no IO. Every type here is a compatibility promise.

pub mod config;
pub mod decode;
pub mod limits;
pub mod scenario;

pub use config::{
    Bounds, CartPendulumParams, Constraints, Plant, SessionConfig, SolverSettings, StateBound, StateSpace,
};
pub use decode::{DecodeError, decode_json};
pub use scenario::{Scenario, SetPointChange};

/// Version of the message schema. Bumped on any incompatible change.
pub const SCHEMA_VERSION: u32 = 1;
