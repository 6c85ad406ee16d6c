//! Bounds on what one configuration or message may ask for.
//!
//! Each bound keeps the memory and the per-step work of a single session small enough
//! that a hostile or mistaken configuration cannot exhaust the server. They are part of
//! the protocol and are documented in `docs/protocol.md`.

/// Largest accepted horizon of a nonlinear session (`nonlinear.horizon`): its QP has
/// one unknown per sample, as `MAX_MOVES`.
pub const MAX_NONLINEAR_HORIZON: usize = 100;
/// Largest horizon N of a nonlinear session solved by the Riccati solver, whose work
/// and memory grow linearly in N.
pub const MAX_RICCATI_HORIZON: usize = 400;
/// Largest number of rows of a nonlinear session's stage-wise QP (the Riccati solver's):
/// per node, one per bounded input, state bound and path constraint, two for a soft
/// one.
pub const MAX_RICCATI_ROWS: usize = 20_000;
/// Largest accepted number of RK4 steps per sample in a nonlinear session's model.
pub const MAX_NONLINEAR_SUBSTEPS: usize = 100;
/// Largest accepted number of SQP iterations per sample (`nonlinear.iterations`).
pub const MAX_SQP_ITERATIONS: usize = 50;
/// Largest accepted prediction horizon `np`.
pub const MAX_NP: usize = 1000;
/// Largest accepted control horizon `nc`.
pub const MAX_NC: usize = 100;
/// Largest accepted number of plant states for a state-space plant.
pub const MAX_STATES: usize = 32;
/// Largest accepted number of states of a model plant.
pub const MAX_MODEL_STATES: usize = 32;
/// Largest accepted number of parameters of a model plant.
pub const MAX_MODEL_PARAMETERS: usize = 64;
/// Largest accepted number of expression nodes (numbers, names, operations, calls) of
/// a model plant, over all its definitions, equations and path constraints.
pub const MAX_MODEL_EXPRESSION_NODES: usize = 20_000;
/// Largest accepted expression of a model plant, in bytes.
pub const MAX_MODEL_EXPRESSION_BYTES: usize = 16 * 1024;
/// Largest graph of a model plant with its derivatives, shared subexpressions counted
/// once: what its compilation may hold in memory (about 48 bytes a node).
pub const MAX_MODEL_GRAPH_NODES: usize = 400_000;
/// Largest accepted number of path constraints (`constraints.path`) of a model session.
pub const MAX_PATH_CONSTRAINTS: usize = 32;
/// Largest accepted number of inputs m of a plant (columns of `b`).
pub const MAX_INPUTS: usize = 8;
/// Largest accepted number of outputs p of a plant (rows of `c`, or `outputs` of the
/// cart-pendulum).
pub const MAX_OUTPUTS: usize = 8;
/// Largest accepted number of QP unknowns nc·m (the moves ΔU).
pub const MAX_MOVES: usize = 100;
/// Largest accepted number of predicted outputs np·p (the rows of F and Φ).
pub const MAX_PREDICTIONS: usize = 1000;
/// Largest accepted number of QP constraint rows: 2·nc·m for `u`, 2·nc·m for `du`, and
/// 2·np for every state or output bound. Hildreth's dual matrix is rows × rows.
pub const MAX_CONSTRAINT_ROWS: usize = 1000;
/// Largest accepted `solver.max_iterations` (Hildreth sweeps per step).
pub const MAX_ITERATIONS: usize = 10_000;
/// Largest accepted `lead` of a Measurement, in samples (delay compensation at the
/// server keeps this many past Commands per session).
pub const MAX_LEAD: u32 = 50;
/// Largest accepted number of steps in one offline scenario.
pub const MAX_SCENARIO_STEPS: usize = 10_000_000;
/// Largest accepted number of RK4 substeps per sample in one offline scenario.
pub const MAX_SUBSTEPS: usize = 10_000;
/// Largest message accepted from the network, in bytes. Larger payloads are rejected
/// before they are parsed.
pub const MAX_PAYLOAD_BYTES: usize = 64 * 1024;
/// Most samples one event of a session's live view carries (`GET …/live`, ten events a
/// second): a faster session's samples are decimated to this many, evenly.
pub const MAX_LIVE_POINTS: usize = 25;
/// Most samples the first event of a live view carries: the session's whole recording,
/// decimated evenly to this many, so that the page can show it from the start.
pub const MAX_LIVE_HISTORY_POINTS: usize = 3000;
