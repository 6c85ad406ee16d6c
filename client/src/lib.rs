//! zmpc-client: the zmpc edge agent and its offline tools.
//!
//! # Layout
//! - [`scenario`]: built-in scenarios, loading scenario files, and the piecewise-constant
//!   reference schedule.
//! - [`simulate`]: the offline closed loop: the plant of `zmpc-control` integrated by RK4,
//!   driven by an in-process `Controller`.
//! - [`output`]: the trajectory CSV (`k,t,r,x,xdot,theta,thetadot,u,du,cost,status,iterations`)
//!   and the SVG figures.
//! - [`client`]: the Rust client of the service over Zenoh (configure, step, stream).
//! - [`agent`]: the edge agent: a plant closed loop against the server, with fallbacks.
//! - [`fallback`]: the plan buffer and the local gain law.
//! - [`plant`]: plant adapters: simulated, or a bridge process (`exec:CMD`).
//! - [`load`]: `zmpc-agent load` (many carts from one process) and `zmpc-agent echo`
//!   (the trivial zenoh peer of the baseline).
//! - [`cli`]: the `zmpc-agent` command line; `src/bin/zmpc-agent.rs` only calls it.
//!
//! Invariant: every wire or file format comes from `zmpc-proto`; every number from
//! `zmpc-control`. This crate orchestrates and does the IO.

pub mod agent;
pub mod cli;
pub mod client;
pub mod fallback;
pub mod faults;
pub mod load;
pub mod output;
pub mod plant;
pub mod policy;
pub mod scenario;
pub mod simulate;
