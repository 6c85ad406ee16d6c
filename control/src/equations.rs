//! A plant written as equations (`Plant::Model`), compiled by zmpc-model within the
//! protocol's limits, and its linearisation for a linear session.
//!
//! With `linearise_at` (x*, u*), a linear session takes A = ∂f/∂x and B = ∂f/∂u there
//! (exact, from the model's Jacobian tape) and discretises them by zero-order hold as
//! any continuous state-space plant (eq. 7's route for the cart). The affine rest,
//! f(x*, u*) − A·x* − B·u*, needs no handling: Wang's augmented model works in the
//! increments Δx and Δu, in which a constant term cancels, and the outputs
//! y = (x_i, i ∈ `outputs`) are measured absolutely.

use std::sync::Arc;

use nalgebra::DMatrix;
use zmpc_model::{Limits, Model, ModelSource};
use zmpc_proto::limits::{
    MAX_INPUTS, MAX_MODEL_EXPRESSION_BYTES, MAX_MODEL_EXPRESSION_NODES, MAX_MODEL_GRAPH_NODES, MAX_MODEL_PARAMETERS,
    MAX_MODEL_STATES, MAX_PATH_CONSTRAINTS,
};
use zmpc_proto::{ModelPlant, PathBound};

use crate::controller::validate_state_indices;
use crate::error::ConfigError;
use crate::plant::{LinearModel, finite_values};

/// The protocol's limits on a model plant.
const LIMITS: Limits = Limits {
    max_states: MAX_MODEL_STATES,
    max_inputs: MAX_INPUTS,
    max_parameters: MAX_MODEL_PARAMETERS,
    max_expression_nodes: MAX_MODEL_EXPRESSION_NODES,
    max_expression_bytes: MAX_MODEL_EXPRESSION_BYTES,
    max_graph_nodes: MAX_MODEL_GRAPH_NODES,
};

/// The field of a model error, as the config names it: a path constraint's own, the
/// model's under `plant.model`.
fn config_error(error: zmpc_model::ModelError) -> ConfigError {
    let field = error.field();
    if field.starts_with(PATH_FIELD) {
        ConfigError::field(field, error.reason())
    } else {
        ConfigError::field(format!("plant.model.{field}"), error.reason())
    }
}

/// The config's field of the path constraints.
const PATH_FIELD: &str = "constraints.path";

/// Compiles the model of `plant`.
pub fn compile_model(plant: &ModelPlant) -> Result<Arc<Model>, ConfigError> {
    compile_model_with_path(plant, &[])
}

/// Compiles the model of `plant` with the expressions of the path constraints `path`
/// as its further expressions, in order.
pub(crate) fn compile_model_with_path(plant: &ModelPlant, path: &[PathBound]) -> Result<Arc<Model>, ConfigError> {
    if path.len() > MAX_PATH_CONSTRAINTS {
        return Err(ConfigError::field(
            PATH_FIELD,
            format!(
                "must have at most {MAX_PATH_CONSTRAINTS} constraints, got {}",
                path.len()
            ),
        ));
    }
    let expressions: Vec<(String, String)> = path
        .iter()
        .enumerate()
        .map(|(index, bound)| (format!("{PATH_FIELD}[{index}].expr"), bound.expr.clone()))
        .collect();
    let spec = &plant.model;
    let source = ModelSource {
        states: &spec.states,
        inputs: &spec.inputs,
        parameters: &spec.parameters.0,
        definitions: &spec.definitions.0,
        ode: &spec.ode.0,
        expressions: &expressions,
    };
    Model::compile(&source, &LIMITS).map(Arc::new).map_err(config_error)
}

/// The state indices of `plant`'s outputs, checked against its states.
pub(crate) fn model_outputs(plant: &ModelPlant) -> Result<Vec<usize>, ConfigError> {
    let n = plant.model.states.len();
    let indices = plant.output_indices();
    if indices.is_empty() || indices.len() > zmpc_proto::limits::MAX_OUTPUTS {
        return Err(ConfigError::field(
            "plant.outputs",
            format!(
                "must list between 1 and {} states, got {}",
                zmpc_proto::limits::MAX_OUTPUTS,
                indices.len()
            ),
        ));
    }
    validate_state_indices("plant.outputs", &indices, n)?;
    Ok(indices)
}

/// The continuous linear model of `plant` at its `linearise_at`, y = its outputs.
pub fn linearised(plant: &ModelPlant) -> Result<LinearModel, ConfigError> {
    let Some(point) = &plant.linearise_at else {
        return Err(ConfigError::field(
            "plant.linearise_at",
            "a linear session on a model needs the point to linearise at ({\"states\": [...], \"inputs\": [...]})",
        ));
    };
    let model = compile_model(plant)?;
    let (nx, nu) = (model.n_states(), model.n_inputs());
    finite_values("plant.linearise_at.states", &point.states, nx)?;
    finite_values("plant.linearise_at.inputs", &point.inputs, nu)?;
    model
        .check_finite_at(&point.states, &point.inputs, "linearise_at")
        .map_err(config_error)?;
    let outputs = model_outputs(plant)?;
    let mut workspace = model.workspace();
    let (mut f, mut f_x, mut f_u) = (vec![0.0; nx], vec![0.0; nx * nx], vec![0.0; nx * nu]);
    model.derivative_and_jacobian(&mut workspace, &point.states, &point.inputs, &mut f, &mut f_x, &mut f_u);
    Ok(LinearModel {
        a: DMatrix::from_row_slice(nx, nx, &f_x),
        b: DMatrix::from_row_slice(nx, nu, &f_u),
        c: DMatrix::from_fn(
            outputs.len(),
            nx,
            |row, column| {
                if outputs[row] == column { 1.0 } else { 0.0 }
            },
        ),
        discrete: false,
    })
}

/// Integrates ẋ = f(x, u) of `model` over `ts` with the inputs held, in `substeps`
/// classical RK4 steps.
pub(crate) fn advance(model: &Model, state: &mut [f64], inputs: &[f64], ts: f64, substeps: usize) {
    let n = model.n_states();
    let mut workspace = model.workspace();
    let h = ts / substeps as f64;
    let (mut k1, mut k2, mut k3, mut k4) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut point = vec![0.0; n];
    for _ in 0..substeps {
        model.derivative(&mut workspace, state, inputs, &mut k1);
        for i in 0..n {
            point[i] = state[i] + h / 2.0 * k1[i];
        }
        model.derivative(&mut workspace, &point, inputs, &mut k2);
        for i in 0..n {
            point[i] = state[i] + h / 2.0 * k2[i];
        }
        model.derivative(&mut workspace, &point, inputs, &mut k3);
        for i in 0..n {
            point[i] = state[i] + h * k3[i];
        }
        model.derivative(&mut workspace, &point, inputs, &mut k4);
        for i in 0..n {
            state[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
    }
}
