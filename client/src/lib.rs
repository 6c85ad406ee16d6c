//! zmpc-client: the zmpc edge agent and its offline tools.
//!
//! # Layout
//! - [`scenario`]: built-in scenarios, loading scenario files, and the piecewise-constant
//!   reference schedule.
//! - [`simulate`]: the offline closed loop: the plant of `zmpc-control` integrated by RK4,
//!   driven by an in-process `Controller`.
//! - [`output`]: the trajectory CSV (`k,t,r,x,xdot,theta,thetadot,u,du,cost,status,iterations`)
//!   and the SVG figures.
//! - [`cli`]: the `zmpc-agent` command line; `src/bin/zmpc-agent.rs` only calls it.
//!
//! Invariant: every wire or file format comes from `zmpc-proto`; every number from
//! `zmpc-control`. This crate orchestrates and does the IO.

pub mod cli;
pub mod output;
pub mod scenario;
pub mod simulate;
