//! The optimal control problem of a nonlinear session, validated from its config, and
//! the layout of its QP: the unknowns and the constraint rows.
//!
//! Unknowns: the input changes Δu_0 … Δu_{N−1} (m each, by node with the inputs inner),
//! then one slack ε_s ≥ 0 per soft bound.
//! Rows, in this order (as in a linear session):
//! 1. the input bounds: −Δu_k[j] ≤ u_k[j] − u_min[j] at row k·m + j for k = 0 … N−1,
//!    then Δu_k[j] ≤ u_max[j] − u_k[j] at N·m + k·m + j;
//! 2. for every soft bound, in configuration order, its slack's −ε_s ≤ 0;
//! 3. for every state bound, in configuration order, at the nodes k = 1 … N: its lower
//!    rows −Δs_k[i] − ε_s ≤ s_k[i] − v_min, then its upper rows Δs_k[i] − ε_s ≤ v_max − s_k[i]
//!    (without ε_s for a hard bound), Δs_k being the condensed linear prediction;
//! 4. for every path constraint min ≤ h(x, u) ≤ max, in configuration order, at its N
//!    nodes (0 … N−1 when h depends on an input, else 1 … N), linearised at the
//!    iterate: its lower rows −(H_x·Δs_k + H_u·Δu_k) − ε_s ≤ h(s_k, u_k) − min, then its
//!    upper rows H_x·Δs_k + H_u·Δu_k − ε_s ≤ max − h(s_k, u_k).
//!
//! The slacks are numbered in the same order: the soft state bounds', then the soft
//! path constraints'.

use zmpc_proto::{
    BoundTarget, Bounds, NonlinearConfig, Plant, SessionConfig, SoftPenalty, SolverKind,
    limits::{
        MAX_CONSTRAINT_ROWS, MAX_ITERATIONS, MAX_NONLINEAR_HORIZON, MAX_NONLINEAR_SUBSTEPS, MAX_RICCATI_HORIZON,
        MAX_RICCATI_ROWS, MAX_SQP_ITERATIONS,
    },
};

use super::rk4::Rk4Map;
use crate::controller::{input_bounds, validate_bounds, validate_penalty};
use crate::dynamics::{Dynamics, ModelDynamics};
use crate::equations::{compile_model_with_path, model_outputs};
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

/// A path constraint min ≤ h_p(x, u) ≤ max, h_p the model's further expression p.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct PathRow {
    pub(super) bounds: Bounds,
    /// For a soft constraint: its slack's index among the slacks, and its price.
    pub(super) soft: Option<(usize, SoftPenalty)>,
    /// The first of its N nodes: 0 when h depends on an input, else 1.
    pub(super) first_node: usize,
}

/// What a Measurement's reference gives the cost's target state s_ref.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Target {
    /// The built-in cart's: the cart's position x, the other states' targets 0.
    Position,
    /// A model plant's: the whole state.
    State,
}

/// The validated problem.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Problem {
    /// The horizon N.
    pub(super) horizon: usize,
    pub(super) ts: f64,
    /// The numbers of states n and inputs m.
    pub(super) n: usize,
    pub(super) m: usize,
    /// SQP iterations per sample.
    pub(super) iterations: usize,
    /// Ts·diag(Q) (the weights of the nodes k < N) and diag(Q_N).
    stage_weights: Vec<f64>,
    terminal_weights: Vec<f64>,
    /// diag(R), u_ref and diag(R_Δ), each m.
    pub(super) r: Vec<f64>,
    pub(super) u_ref: Vec<f64>,
    pub(super) r_rate: Vec<f64>,
    pub(super) target: Target,
    /// The QP's scales of the states and inputs (n and m).
    pub(super) state_scale: Vec<f64>,
    pub(super) input_scale: Vec<f64>,
    pub(super) u_bounds: Option<Vec<Bounds>>,
    pub(super) bounds: Vec<NodeBound>,
    pub(super) path: Vec<PathRow>,
    pub(super) n_soft: usize,
    /// Largest number of working-set changes (interior-point iterations) per QP.
    pub(super) max_qp_iterations: usize,
    /// The QP's form and solver: condensed (`active_set`) or stage-wise (`riccati`).
    pub(super) solver: SolverKind,
}

impl Problem {
    /// Validates a config with `nonlinear` and returns the problem with its model.
    pub(super) fn new(config: &SessionConfig, nonlinear: &NonlinearConfig) -> Result<(Self, Rk4Map), ConfigError> {
        // The plant, its outputs, its target, and whether each path expression depends on
        // an input.
        let (dynamics, outputs, target, path_inputs): (Box<dyn Dynamics>, Vec<usize>, Target, Vec<bool>) = match &config
            .plant
        {
            Plant::CartPendulum(params) => (
                Box::new(CartPendulum::new(*params)?),
                params.outputs.indices().collect(),
                Target::Position,
                Vec::new(),
            ),
            Plant::Model(plant) => {
                let model = compile_model_with_path(plant, &config.constraints.path)?;
                let outputs = model_outputs(plant)?;
                let path_inputs = (0..model.n_expressions())
                    .map(|index| model.expression_uses_inputs(index))
                    .collect();
                (Box::new(ModelDynamics::new(model)), outputs, Target::State, path_inputs)
            }
            Plant::StateSpace(_) => {
                return Err(ConfigError::field(
                    "nonlinear",
                    "needs a plant with nonlinear equations (cart_pendulum or model); a state_space plant is linear: leave out `nonlinear` and use np, nc and rw",
                ));
            }
        };
        let (n, m) = (dynamics.n_states(), dynamics.n_inputs());
        if path_inputs.len() != config.constraints.path.len() {
            return Err(ConfigError::field(
                "constraints.path",
                "needs a model plant: its expressions are written in the model's names",
            ));
        }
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
        let solver = config.solver;
        let horizon_limit = match solver.kind {
            SolverKind::Riccati => MAX_RICCATI_HORIZON,
            SolverKind::ActiveSet | SolverKind::Hildreth => MAX_NONLINEAR_HORIZON,
        };
        in_range("horizon", nonlinear.horizon, horizon_limit)?;
        in_range("substeps", nonlinear.substeps, MAX_NONLINEAR_SUBSTEPS)?;
        in_range("iterations", nonlinear.iterations, MAX_SQP_ITERATIONS)?;
        let weights = &nonlinear.weights;
        let q = diagonal("nonlinear.weights.states", &weights.states, n, 0.0)?;
        let terminal_weights = diagonal("nonlinear.weights.terminal", &weights.terminal, n, 0.0)?;
        let r = diagonal("nonlinear.weights.input", &weights.input, m, f64::MIN_POSITIVE)?;
        let r_rate = optional_list("nonlinear.weights.input_rate", &weights.input_rate, m, Some(0.0))?;
        let u_ref = optional_list("nonlinear.input_reference", &nonlinear.input_reference, m, None)?;
        let scaling = nonlinear.scaling.clone().unwrap_or_default();
        let state_scale = scales("nonlinear.scaling.states", &scaling.states, n)?;
        let input_scale = scales("nonlinear.scaling.inputs", &scaling.inputs, m)?;

        if solver.kind == SolverKind::Hildreth {
            return Err(ConfigError::field(
                "solver.kind",
                "a nonlinear session's QP changes every sample and is solved exactly: give active_set (condensed, the default) or riccati (stage-wise), or leave out solver",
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
                "a nonlinear session plans inputs, not moves: bound them with constraints.u",
            ));
        }
        let u_bounds = input_bounds("constraints.u", constraints.u.as_ref(), m)?;
        let mut bounds = Vec::with_capacity(constraints.states.len());
        let mut n_soft = 0;
        for (index, bound) in constraints.states.iter().enumerate() {
            let field = format!("constraints.states[{index}]");
            let state = match bound.target {
                BoundTarget::State(state) if state < n => state,
                BoundTarget::State(state) => {
                    return Err(ConfigError::field(
                        format!("{field}.index"),
                        format!("must be below the number of plant states {n}, got {state}"),
                    ));
                }
                BoundTarget::Output(output) => match outputs.get(output) {
                    Some(&state) => state,
                    None => {
                        return Err(ConfigError::field(
                            format!("{field}.output"),
                            format!("must be below the number of outputs {}, got {output}", outputs.len()),
                        ));
                    }
                },
            };
            let (pair, soft) = checked_bound(&field, bound.min, bound.max, bound.soft, &mut n_soft)?;
            bounds.push(NodeBound {
                state,
                bounds: pair,
                soft,
            });
        }
        let mut path = Vec::with_capacity(constraints.path.len());
        for (index, bound) in constraints.path.iter().enumerate() {
            let field = format!("constraints.path[{index}]");
            let (pair, soft) = checked_bound(&field, bound.min, bound.max, bound.soft, &mut n_soft)?;
            path.push(PathRow {
                bounds: pair,
                soft,
                first_node: usize::from(!path_inputs[index]),
            });
        }
        let problem = Self {
            horizon: nonlinear.horizon,
            ts: config.ts,
            n,
            m,
            iterations: nonlinear.iterations,
            stage_weights: q.iter().map(|weight| config.ts * weight).collect(),
            terminal_weights,
            r,
            u_ref,
            r_rate,
            target,
            state_scale,
            input_scale,
            u_bounds,
            bounds,
            path,
            n_soft,
            max_qp_iterations: solver.max_iterations,
            solver: solver.kind,
        };
        if solver.kind == SolverKind::Riccati {
            if problem.stage_rows() > MAX_RICCATI_ROWS {
                return Err(ConfigError::field(
                    "constraints",
                    format!(
                        "make {} rows of the stage-wise QP (per node one per bounded input, state bound and path constraint, two for a soft one), above the limit of {MAX_RICCATI_ROWS}",
                        problem.stage_rows()
                    ),
                ));
            }
        } else if problem.rows() > MAX_CONSTRAINT_ROWS {
            return Err(ConfigError::field(
                "constraints",
                format!(
                    "make {} QP rows (2·horizon per bounded input, per state bound and per path constraint, 1 per soft bound), above the limit of {MAX_CONSTRAINT_ROWS}",
                    problem.rows()
                ),
            ));
        }
        Ok((problem, Rk4Map::new(dynamics, config.ts, nonlinear.substeps)))
    }

    /// The QP's input unknowns, N·m.
    pub(super) fn inputs(&self) -> usize {
        self.horizon * self.m
    }

    /// The QP's unknowns: N·m inputs and the slacks.
    pub(super) fn unknowns(&self) -> usize {
        self.inputs() + self.n_soft
    }

    /// The QP's rows.
    pub(super) fn rows(&self) -> usize {
        2 * self.horizon * (self.m * usize::from(self.u_bounds.is_some()) + self.bounds.len() + self.path.len())
            + self.n_soft
    }

    /// The rows of the stage-wise QP: per node, one per bounded input, per state bound
    /// and per path constraint (two for a soft one), and one per slack.
    pub(super) fn stage_rows(&self) -> usize {
        let sides = |soft: bool| 1 + usize::from(soft);
        let bounds: usize = self.bounds.iter().map(|bound| sides(bound.soft.is_some())).sum();
        let path: usize = self.path.iter().map(|row| sides(row.soft.is_some())).sum();
        self.horizon * (self.m * usize::from(self.u_bounds.is_some()) + bounds + path) + self.n_soft
    }

    /// The first row of the slacks' rows.
    pub(super) fn slack_rows(&self) -> usize {
        2 * self.inputs() * usize::from(self.u_bounds.is_some())
    }

    /// The first row of bound `index`: its N lower rows, then its N upper rows.
    pub(super) fn bound_rows(&self, index: usize) -> usize {
        self.slack_rows() + self.n_soft + 2 * self.horizon * index
    }

    /// The first row of path constraint `index`: its N lower rows, then its N upper rows.
    pub(super) fn path_rows(&self, index: usize) -> usize {
        self.bound_rows(self.bounds.len() + index)
    }

    /// Every soft bound's slack index and price: the state bounds', then the path
    /// constraints'.
    pub(super) fn soft_bounds(&self) -> impl Iterator<Item = (usize, SoftPenalty)> + '_ {
        self.bounds
            .iter()
            .filter_map(|bound| bound.soft)
            .chain(self.path.iter().filter_map(|row| row.soft))
    }

    /// (DᵀD·v) at `index` (input c of node k) for inputs `v` by node, D the first
    /// difference with v_{−1} = 0: (v_k − v_{k−1}) − (v_{k+1} − v_k), without the second
    /// term at the last node. The input rate's Hessian is 2·Ts·R_Δ·DᵀD.
    pub(super) fn rate_product(&self, v: &[f64], index: usize) -> f64 {
        let m = self.m;
        let before = if index >= m { v[index - m] } else { 0.0 };
        let after = if index + m < v.len() {
            v[index + m] - v[index]
        } else {
            0.0
        };
        v[index] - before - after
    }

    /// The weights of node k: Ts·Q for k < N, Q_N at k = N.
    pub(super) fn node_weights(&self, k: usize) -> &[f64] {
        if k < self.horizon {
            &self.stage_weights
        } else {
            &self.terminal_weights
        }
    }
}

/// The checked bounds min ≤ · ≤ max of the bound `field` and, if `soft` makes it soft,
/// its slack: the next of the `n_soft` slacks numbered so far, with its checked price.
fn checked_bound(
    field: &str,
    min: f64,
    max: f64,
    soft: Option<SoftPenalty>,
    n_soft: &mut usize,
) -> Result<(Bounds, Option<(usize, SoftPenalty)>), ConfigError> {
    let bounds = Bounds { min, max };
    validate_bounds(field, bounds)?;
    let Some(penalty) = soft else {
        return Ok((bounds, None));
    };
    validate_penalty(&format!("{field}.soft"), penalty)?;
    *n_soft += 1;
    Ok((bounds, Some((*n_soft - 1, penalty))))
}

/// A diagonal of `n` entries, each finite and at least `least`.
fn diagonal(field: &str, values: &[f64], n: usize, least: f64) -> Result<Vec<f64>, ConfigError> {
    if values.len() != n {
        return Err(ConfigError::field(
            field,
            format!(
                "must have {n} entries, one per {}, got {}",
                if field.ends_with("input") { "input" } else { "state" },
                values.len()
            ),
        ));
    }
    match values.iter().position(|value| !(value.is_finite() && *value >= least)) {
        Some(index) => Err(ConfigError::field(
            format!("{field}[{index}]"),
            format!(
                "must be a finite number {}, got {}",
                if least > 0.0 { "> 0" } else { "≥ 0" },
                values[index]
            ),
        )),
        None => Ok(values.to_vec()),
    }
}

/// A list of `m` finite values, one per input, each at least `least` if given; empty
/// means m zeros.
fn optional_list(field: &str, values: &[f64], m: usize, least: Option<f64>) -> Result<Vec<f64>, ConfigError> {
    if values.is_empty() {
        return Ok(vec![0.0; m]);
    }
    if values.len() != m {
        return Err(ConfigError::field(
            field,
            format!("must have {m} entries, one per input, got {}", values.len()),
        ));
    }
    match values
        .iter()
        .position(|value| !(value.is_finite() && least.is_none_or(|least| *value >= least)))
    {
        Some(index) => Err(ConfigError::field(
            format!("{field}[{index}]"),
            format!(
                "must be a finite number{}, got {}",
                if least.is_some() { " ≥ 0" } else { "" },
                values[index]
            ),
        )),
        None => Ok(values.to_vec()),
    }
}

/// `n` positive finite scales; empty means n ones.
fn scales(field: &str, values: &[f64], n: usize) -> Result<Vec<f64>, ConfigError> {
    if values.is_empty() {
        return Ok(vec![1.0; n]);
    }
    diagonal(field, values, n, f64::MIN_POSITIVE)
}
