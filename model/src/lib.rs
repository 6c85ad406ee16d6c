//! zmpc-model: the expression language of users' plant models.
//!
//! A model arrives as data: its states, inputs and parameters by name, named
//! definitions (shared intermediate values), and dx/dt of every state as an expression
//! in them. [`Model::compile`] parses each expression (errors name the field and the
//! column), checks every name, orders the definitions (a cycle is refused), builds one
//! graph in which every distinct subexpression is a single node, differentiates it
//! symbolically on that graph, and compiles the outputs into flat tapes: one for
//! f(x, u; p), one for f with ∂f/∂x and ∂f/∂u together. Evaluating a tape into a
//! [`Workspace`] allocates nothing. Nothing of a model is executed but these
//! arithmetic instructions.
//!
//! # Layout
//! - `parse`: the grammar (numbers, names, `+ - * /`, unary minus, `^` and `**`, calls),
//!   with a bound on nesting and a node budget shared by the model's expressions.
//! - `graph`: the hash-consed graph, its simplifications, and differentiation.
//! - `tape`: the instructions of an output set on reused slots, and their evaluation.
//! - `model`: compiling a [`ModelSource`] within [`Limits`], and evaluating it.
//! - `error`: [`ModelError`], naming the field and, for an expression, the column.
//!
//! Invariants: no input makes it panic, recurse without bound (left-deep sums are
//! parsed by loops, everything after the parser sweeps node ids in order), or allocate
//! beyond what [`Limits`] allows; it knows nothing of zmpc's other crates.

mod error;
mod graph;
mod model;
mod parse;
mod tape;

pub use error::ModelError;
pub use model::{Limits, Model, ModelSizes, ModelSource, Workspace};
