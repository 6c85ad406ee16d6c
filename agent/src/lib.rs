//! zmpc-agent: the edge agent of zmpc and its offline tools.
//!
//! # Layout
//! - `agent`: [`run`], a plant closed loop against the service, deciding what to apply
//!   through `zmpc_client::EdgePolicy`; [`AgentOptions`] and [`AgentReport`].
//! - `plant`: the simulated cart, a bridge process (`exec:CMD`, JSON lines), or a ROS 2
//!   robot.
//! - `ros2`: the ROS 2 plant, a native rmw_zenoh node ([`Ros2Options`], [`Ros2Counts`]).
//! - [`scenario`]: the built-in paper experiments and scenario files.
//! - `simulate`: the offline closed loop ([`simulate()`], [`simulate_recorded`] with
//!   the run's recording), a run's [`Trajectory`] of
//!   [`Sample`]s, and its [`Summary`].
//! - `output`: the trajectory CSV
//!   (`k,t,r,x,xdot,theta,thetadot,u,du,cost,status,iterations`) and the SVG figures.
//! - `replay`: [`replay()`], a recording's Measurements through an offline controller,
//!   compared with its Commands ([`ReplayReport`]).
//! - `identify`: [`identify()`], a recording's plant and sensor noise by
//!   `zmpc-identify`, with the config they make ([`Identified`]) and its figure.
//! - [`cli`]: the `zmpc-agent` command line; `src/main.rs` only calls it.
//!
//! Invariant: every wire or file format comes from `zmpc-proto`, every number from
//! `zmpc-control` (an identification's from `zmpc-identify`), every decision about a
//! late Command from `zmpc-client`. This crate
//! orchestrates and does the IO.

#![warn(missing_docs)]
mod agent;
pub mod cli;
mod identify;
mod output;
mod plant;
mod replay;
mod ros2;
pub mod scenario;
mod simulate;

pub use agent::{AgentError, AgentOptions, AgentReport, PlantSpec, quantile_us, round_trip_histogram, run};
pub use identify::{Identified, IdentifyOptions, PlantKind, identify, write_figure};
pub use output::{OutputError, PlotError, WrittenOutputs, write_csv, write_figures, write_outputs};
pub use plant::PlantError;
pub use replay::{ReplayError, ReplayReport, ReplayedSample, replay};
pub use ros2::{DropKind, Ros2Counts, Ros2Options};
pub use simulate::{
    Sample, SimulateError, Summary, SwingUpFigures, Trajectory, simulate, simulate_recorded, state_names,
};
