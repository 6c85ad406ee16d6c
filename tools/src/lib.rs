//! zmpc-tools: the study tools of zmpc, not a library for users (`publish = false`).
//!
//! # Layout
//! - [`faults`]: `zmpc-faults`, the fault study: the seeded network model, the fault
//!   matrix in simulated time, the UDP/TCP fault-injecting proxy, and the model
//!   validated against real runs through the proxy.
//! - [`load`]: `zmpc-load`, many carts from one process against a server (`run`) and
//!   the trivial zenoh peer of its baseline (`echo`).
//!
//! Both drive the edge through `zmpc_client::EdgePolicy` and the agent through
//! `zmpc_agent`; `src/bin/*` only call their command lines.

#![warn(missing_docs)]
pub mod faults;
pub mod load;
