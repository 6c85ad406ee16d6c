//! zmpc-recording: what a session did, as a file.
//!
//! # Layout
//! - `recording`: [`Recording`], a session's configuration changes, its
//!   [`RecordedStep`]s (a Measurement, its Command and when each was logged) and, at the
//!   edge, the plant's true state.
//! - `mcap_file`: the MCAP form, [`McapWriter`] (incremental, for the edge) and
//!   [`Recording::from_mcap`]; one channel per message type with its JSON schema, so
//!   that Foxglove opens it.
//! - `table`: the CSV form, with the agent's columns ([`write_table`]), and what it
//!   needs of the plant: [`state_names`] and [`OutputMap`].
//!
//! Invariant: every message inside a file is the wire JSON of `zmpc-proto`; this crate
//! adds the container and the table, no numerics beyond y = C·x.

#![warn(missing_docs)]
mod mcap_file;
mod recording;
mod table;

pub use mcap_file::{McapWriter, RecordingError};
pub use recording::{RecordedStep, Recording, Stamped, unix_ns};
pub use table::{OutputMap, TableRow, state_names, write_table};
