//! zmpc-control: the pure model-predictive-control core of zmpc.
//!
//! # Layout
//! - `plant`: the cart-pendulum of the paper (nonlinear eq. 5–6, linearisation eq. 7)
//!   and generic linear state-space plants.
//! - `discretise`: zero-order-hold discretisation by the matrix exponential.
//! - `prediction`: Wang's augmented incremental model (eq. 10–11) and the prediction
//!   matrices F and Φ (eq. 15).
//! - `dual`: the QP of every step in its dual form, the matrices its solvers share
//!   and the solution type both return ([`DualSolution`]).
//! - `qp`: the solver chosen by configuration ([`QpSolver`]).
//! - `hildreth`: Hildreth's dual quadratic-programming method (eq. 30–37), the default.
//! - `active_set`: an exact dual active-set method (Goldfarb–Idnani), warm-started.
//! - `controller`: the receding-horizon controller built from a validated
//!   `SessionConfig`: `Controller::step`, with the config's validation, the constraint
//!   rows (eq. 18–25) and the cost (eq. 16) in submodules of their own.
//! - `analysis`: unconstrained gains K_y, K_mpc and the closed-loop spectral radius.
//! - `simulation`: the plant integrated by RK4 for offline closed-loop runs and the
//!   edge, the reference schedule of a run, the fall angle, and a quantised, noisy
//!   sensor with its seeded noise.
//! - `excitation`: the pseudo-random binary force of an identification experiment.
//! - `dynamics`: a plant as ẋ = f(x, u) with exact Jacobians, one trait
//!   ([`Dynamics`]) that the built-in cart-pendulum and a compiled model implement.
//! - `nonlinear`: nonlinear MPC on a plant's own equations (the cart's (5)–(6) or a
//!   model's): multiple shooting, the RK4 map with exact sensitivities, the real-time
//!   iteration's preparation and feedback phases over a condensed QP or a stage-wise one.
//! - `riccati`: the stage-wise QP of an optimal control problem and its primal-dual
//!   interior-point solver with a Riccati recursion per iteration (`riccati` sessions).
//! - `law`: a session's control law as its config chooses it, linear or nonlinear
//!   ([`ControlLaw`]), behind one surface for the hosts.
//! - `lead`: delay compensation at the server: a state predicted over `lead` samples.
//! - `session`: a controller behind the protocol's seq rules and `lead`, as every
//!   transport answers a Measurement.
//! - `estimator`: the steady-state Kalman filter of a session whose edge measures
//!   only some states.
//! - `equations`: a plant written as equations (zmpc-model), compiled within the
//!   protocol's limits, linearised for a linear session, integrated for a simulation.
//! - `error`: configuration and step-input errors.
//!
//! The modules are private: a user takes the items re-exported below, each by one path
//! (`zmpc_control::Controller`, `zmpc_control::linear_model`).
//!
//! Invariants: this crate does no IO, no async, and knows nothing of zenoh or axum.
//! Everything constant is computed once in `Controller::new`; `Controller::step`
//! performs no heap allocation. A solver outcome is a [`SolveStatus`] value, never an
//! error; only malformed inputs are errors.

#![warn(missing_docs)]
mod active_set;
mod analysis;
mod controller;
mod discretise;
mod dual;
mod dynamics;
mod equations;
mod error;
mod estimator;
mod excitation;
mod hildreth;
mod law;
mod lead;
mod nonlinear;
mod plant;
mod prediction;
mod qp;
mod riccati;
mod session;
mod simulation;

pub use active_set::ActiveSet;
pub use analysis::Gains;
pub use controller::{Controller, Increment, Memory, Reference, StepOutput};
pub use dual::{DualQp, DualSolution, QpSolution};
pub use dynamics::{Dynamics, ModelDynamics};
pub use equations::compile_model;
pub use error::{ConfigError, StepError};
pub use estimator::{Estimator, NIS_WINDOW, NisVerdict};
pub use excitation::Prbs;
pub use hildreth::Hildreth;
pub use law::ControlLaw;
pub use nonlinear::{CondensedQp, NonlinearController, NonlinearStep, Rk4Map};
pub use plant::{CartPendulum, LinearModel, linear_model};
pub use qp::{QpSolver, SolveStatus};
pub use session::{Answer, Refusal, RetuneError, SessionController};
pub use simulation::{FALL_ANGLE, Noise, ReferenceSchedule, Sensor, SimulatedPlant};
