//! The optimal control problem of a nonlinear session, validated from its config, and
//! the layout of its QP: the unknowns and the constraint rows.
//!
//! Unknowns: the force changes ΔF_0 … ΔF_{N−1}, then one slack ε_s ≥ 0 per soft bound.
//! Rows, in this order (as in a linear session):
//! 1. the force bounds: −ΔF_k ≤ F_k − u_min for k = 0 … N−1, then ΔF_k ≤ u_max − F_k;
//! 2. for every soft bound, in configuration order, its slack's −ε_s ≤ 0;
//! 3. for every state bound, in configuration order, at the nodes k = 1 … N: its lower
//!    rows −Δs_k[i] − ε_s ≤ s_k[i] − v_min, then its upper rows Δs_k[i] − ε_s ≤ v_max − s_k[i]
//!    (without ε_s for a hard bound), Δs_k being the condensed linear prediction.

use zmpc_proto::{
    BoundTarget, Bounds, NonlinearConfig, Plant, SessionConfig, SoftPenalty, SolverKind,
    limits::{MAX_CONSTRAINT_ROWS, MAX_ITERATIONS, MAX_NONLINEAR_HORIZON, MAX_NONLINEAR_SUBSTEPS, MAX_SQP_ITERATIONS},
};

use super::model::{CartModel, NX};
use crate::controller::{input_bounds, validate_bounds, validate_penalty};
use crate::error::ConfigError;
use crate::plant::CartPendulum;

/// A bound on one state at the nodes 1 … N.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct NodeBound {
    /// The bounded state.
    pub(super) state: usize,
    pub(super) bounds: Bounds,
    /// For a soft bound: its slack's index among the slacks, and its price.
    pub(super) soft: Option<(usize, SoftPenalty)>,
}

/// The validated problem.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Problem {
    /// The horizon N.
    pub(super) horizon: usize,
    pub(super) ts: f64,
    /// SQP iterations per sample.
    pub(super) iterations: usize,
    /// diag(Q), R and diag(Q_N).
    pub(super) q: [f64; NX],
    pub(super) r: f64,
    pub(super) q_terminal: [f64; NX],
    pub(super) u_bounds: Option<Bounds>,
    pub(super) bounds: Vec<NodeBound>,
    pub(super) n_soft: usize,
    /// Largest number of working-set changes per QP.
    pub(super) max_qp_iterations: usize,
}

impl Problem {
    /// Validates a config with `nonlinear` and returns the problem with its model.
    pub(super) fn new(config: &SessionConfig, nonlinear: &NonlinearConfig) -> Result<(Self, CartModel), ConfigError> {
        let Plant::CartPendulum(params) = &config.plant else {
            return Err(ConfigError::field(
                "nonlinear",
                if matches!(config.plant, Plant::Model(_)) {
                    "runs on the cart_pendulum plant's own equations (5)–(6); a model plant runs a linear session: give its `linearise_at` and use np, nc and rw (docs/control.md, \"Your own plant\")"
                } else {
                    "needs the cart_pendulum plant, whose nonlinear equations (5)–(6) it predicts with; a state_space plant is linear: leave out `nonlinear` and use np, nc and rw"
                },
            ));
        };
        let plant = CartPendulum::new(*params)?;
        if config.rw.is_some() || config.weights.is_some() {
            return Err(ConfigError::field(
                if config.rw.is_some() { "rw" } else { "weights" },
                "does not apply to a nonlinear session: its weights are nonlinear.weights",
            ));
        }
        if !(config.ts.is_finite() && config.ts > 0.0) {
            return Err(ConfigError::field(
                "ts",
                format!("must be a positive finite number of seconds, got {}", config.ts),
            ));
        }
        let in_range = |field: &str, value: usize, max: usize| {
            if value == 0 || value > max {
                Err(ConfigError::field(
                    format!("nonlinear.{field}"),
                    format!("must be between 1 and {max}, got {value}"),
                ))
            } else {
                Ok(())
            }
        };
        in_range("horizon", nonlinear.horizon, MAX_NONLINEAR_HORIZON)?;
        in_range("substeps", nonlinear.substeps, MAX_NONLINEAR_SUBSTEPS)?;
        in_range("iterations", nonlinear.iterations, MAX_SQP_ITERATIONS)?;
        let weights = &nonlinear.weights;
        let q = diagonal("nonlinear.weights.states", &weights.states, 0.0)?;
        let q_terminal = diagonal("nonlinear.weights.terminal", &weights.terminal, 0.0)?;
        let [r] = diagonal::<1>("nonlinear.weights.input", &weights.input, f64::MIN_POSITIVE)?;

        let solver = config.solver;
        if solver.kind != SolverKind::ActiveSet {
            return Err(ConfigError::field(
                "solver.kind",
                "a nonlinear session's QP changes every sample and is solved by the exact active-set method: give active_set or leave out solver",
            ));
        }
        if solver.max_iterations == 0 || solver.max_iterations > MAX_ITERATIONS {
            return Err(ConfigError::field(
                "solver.max_iterations",
                format!("must be between 1 and {MAX_ITERATIONS}, got {}", solver.max_iterations),
            ));
        }

        let constraints = &config.constraints;
        if constraints.du.is_some() {
            return Err(ConfigError::field(
                "constraints.du",
                "a nonlinear session plans forces, not moves: bound them with constraints.u",
            ));
        }
        let u_bounds = input_bounds("constraints.u", constraints.u.as_ref(), 1)?.map(|bounds| bounds[0]);
        let mut bounds = Vec::with_capacity(constraints.states.len());
        let mut n_soft = 0;
        for (index, bound) in constraints.states.iter().enumerate() {
            let field = format!("constraints.states[{index}]");
            let state = match bound.target {
                BoundTarget::State(state) if state < NX => state,
                BoundTarget::State(state) => {
                    return Err(ConfigError::field(
                        format!("{field}.index"),
                        format!("must be below the number of plant states {NX}, got {state}"),
                    ));
                }
                BoundTarget::Output(output) => match params.outputs.indices().nth(output) {
                    Some(state) => state,
                    None => {
                        return Err(ConfigError::field(
                            format!("{field}.output"),
                            format!(
                                "must be below the number of outputs {}, got {output}",
                                params.outputs.len()
                            ),
                        ));
                    }
                },
            };
            let pair = Bounds {
                min: bound.min,
                max: bound.max,
            };
            validate_bounds(&field, pair)?;
            let soft = match bound.soft {
                Some(penalty) => {
                    validate_penalty(&format!("{field}.soft"), penalty)?;
                    n_soft += 1;
                    Some((n_soft - 1, penalty))
                }
                None => None,
            };
            bounds.push(NodeBound {
                state,
                bounds: pair,
                soft,
            });
        }
        let problem = Self {
            horizon: nonlinear.horizon,
            ts: config.ts,
            iterations: nonlinear.iterations,
            q,
            r,
            q_terminal,
            u_bounds,
            bounds,
            n_soft,
            max_qp_iterations: solver.max_iterations,
        };
        if problem.rows() > MAX_CONSTRAINT_ROWS {
            return Err(ConfigError::field(
                "constraints",
                format!(
                    "make {} QP rows (2·horizon for the force bound and per state bound, 1 per soft bound), above the limit of {MAX_CONSTRAINT_ROWS}",
                    problem.rows()
                ),
            ));
        }
        Ok((problem, CartModel::new(plant, config.ts, nonlinear.substeps)))
    }

    /// The QP's unknowns: N forces and the slacks.
    pub(super) fn unknowns(&self) -> usize {
        self.horizon + self.n_soft
    }

    /// The QP's rows.
    pub(super) fn rows(&self) -> usize {
        2 * self.horizon * (usize::from(self.u_bounds.is_some()) + self.bounds.len()) + self.n_soft
    }

    /// The first row of the slacks' rows.
    pub(super) fn slack_rows(&self) -> usize {
        2 * self.horizon * usize::from(self.u_bounds.is_some())
    }

    /// The first row of bound `index`: its N lower rows, then its N upper rows.
    pub(super) fn bound_rows(&self, index: usize) -> usize {
        self.slack_rows() + self.n_soft + 2 * self.horizon * index
    }

    /// The weights of node k: Ts·Q for k < N, Q_N at k = N.
    pub(super) fn node_weights(&self, k: usize) -> [f64; NX] {
        if k < self.horizon {
            self.q.map(|weight| self.ts * weight)
        } else {
            self.q_terminal
        }
    }
}

/// A diagonal of `D` entries, each finite and at least `least`.
fn diagonal<const D: usize>(field: &str, values: &[f64], least: f64) -> Result<[f64; D], ConfigError> {
    let Ok(diagonal) = <[f64; D]>::try_from(values) else {
        return Err(ConfigError::field(
            field,
            format!("must have {D} entries, got {}", values.len()),
        ));
    };
    match diagonal
        .iter()
        .position(|value| !(value.is_finite() && *value >= least))
    {
        Some(index) => Err(ConfigError::field(
            format!("{field}[{index}]"),
            format!(
                "must be a finite number {}, got {}",
                if least > 0.0 { "> 0" } else { "≥ 0" },
                diagonal[index]
            ),
        )),
        None => Ok(diagonal),
    }
}
