//! The fault study: how the edge policies hold up under delay, jitter, loss, outages
//! and server crashes.
//!
//! - [`rng`]: seeded counter-based draws, identical for every policy of one run.
//! - [`network`]: the network model (delay, jitter, loss, link outages, server crash).
//! - [`sim`]: one closed-loop run in simulated time, as discrete events.
//! - [`matrix`]: the fault matrix and its report tables.
//! - [`proxy`]: the real userspace proxy (UDP and TCP) that injects the same faults
//!   between a real agent and a real server.
//! - [`cli`]: the `zmpc-faults` command line.

pub mod cli;
pub mod matrix;
pub mod network;
pub mod proxy;
pub mod rng;
pub mod sim;
pub mod validate;
