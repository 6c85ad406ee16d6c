//! zmpc-client: the Rust client of the zmpc MPC service over Zenoh, and the IO-free
//! edge policy that decides what a cart applies when Commands are late or lost.
//!
//! # Layout
//! - `client`: [`Client`] (connect, configure, step, stream), its [`ClientBuilder`],
//!   the per-session [`SessionHandle`] that numbers Measurements, and the lower-level
//!   [`Stepper`], [`CommandStream`] and [`SessionLink`] for edge loops.
//! - `policy`: [`EdgePolicy`], the state machine of what the edge applies and when
//!   ([`Policy`]), and the [`Source`] of each force.
//! - `fallback`: the [`PlanBuffer`] and the local gain law ([`FallbackLaw`]).
//!
//! Invariants: every wire format comes from `zmpc-proto`, every number from
//! `zmpc-control`. The policy does no IO and reads no clock; a late command is never
//! applied, nor a non-finite force. Nothing here parses a command line or draws a plot.
//!
//! ```no_run
//! # async fn example() -> Result<(), zmpc_client::ClientError> {
//! use zmpc_client::Client;
//!
//! let client = Client::connect(["tcp/127.0.0.1:7447"]).await?;
//! let mut cart = client.session("cart-1")?;
//! cart.configure(&Default::default()).await?;
//! let command = cart.step(&[0.0, 0.0, 0.02, 0.0], 1.0).await?;
//! println!("apply {} N", command.u[0]);
//! # Ok(()) }
//! ```

#![warn(missing_docs)]
mod client;
mod fallback;
mod policy;

pub use client::{
    CONNECT_TIMEOUT_MS, Client, ClientBuilder, ClientError, CommandStream, DEFAULT_ENDPOINT, DEFAULT_PREFIX,
    DEFAULT_TIMEOUT, LinkMode, SendRequest, SessionHandle, SessionLink, StepRequest, Stepper, StreamReply,
    UnknownLinkMode, set_low_latency,
};
pub use fallback::{FallbackLaw, PlanBuffer};
pub use policy::{EdgePolicy, MAX_LEAD, Policy, SampleAction, Source, UnknownPolicy};
