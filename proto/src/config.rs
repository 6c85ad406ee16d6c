//! `SessionConfig`: everything that defines one MPC controller.
//!
//! Every field is optional on the wire and defaults to the values of the seed paper
//! (Joshi & Paulose, Table I and Section V). Unknown fields are rejected. Units are SI.
//!
//! ```json
//! {"plant": {"cart_pendulum": {"cart_mass": 4.0, "pendulum_mass": 0.36, "length": 0.42,
//!            "inertia": 0.08433, "cart_friction": 6.5, "pendulum_friction": 0.00652,
//!            "gravity": 9.81}},
//!  "ts": 0.1, "np": 20, "nc": 3, "rw": 0.001,
//!  "constraints": {"du": [-10, 10], "u": [-50, 50],
//!                  "states": [{"index": 0, "min": -0.8, "max": 0.8}]},
//!  "solver": {"max_iterations": 38, "tolerance": 1e-7}}
//! ```
//!
//! A plant has m ≥ 1 inputs and p ≥ 1 outputs (`docs/protocol.md` has an example of
//! each shape). [`SessionTune`] is the part of a config that can change on a live
//! session.

use serde::{Deserialize, Serialize};

use crate::model::{ModelPlant, ModelSpec, OperatingPoint};

/// The complete description of one controller. See the module docs for the JSON form.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "SessionConfigFields")]
pub struct SessionConfig {
    /// The plant the controller is designed for.
    #[serde(default)]
    pub plant: Plant,
    /// Sampling period in seconds. Default 0.1 s (paper, Section V).
    #[serde(default = "default_ts")]
    pub ts: f64,
    /// Prediction horizon Np in samples. Default 20.
    #[serde(default = "default_np")]
    pub np: usize,
    /// Control horizon Nc in samples, 1 ≤ nc ≤ np. Default 3.
    #[serde(default = "default_nc")]
    pub nc: usize,
    /// Weight rw of R̄ = rw·I on ΔU (eq. 16). Default 0.001 unless `weights.du` is
    /// given, which replaces it (giving both is an error): the paper gives no value,
    /// and with Np=20, Nc=3, Ts=0.1 the unconstrained loop is stable only for rw below
    /// about 0.04 (see `docs/control.md`). A controller's config has it filled in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rw: Option<f64>,
    /// A weight per output and per input move: Q = diag(outputs), R̄ = I_Nc ⊗ diag(du).
    /// Absent: Q = I and R̄ = rw·I.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<Weights>,
    /// Constraints over the horizon. A missing field means the paper's −10 ≤ Δu ≤ 10;
    /// an explicit `{}` means unconstrained.
    #[serde(default = "Constraints::paper")]
    pub constraints: Constraints,
    /// Settings of the QP solver: Hildreth's by default, the active-set method
    /// ([`SolverSettings::nonlinear`]) for a nonlinear session.
    #[serde(default)]
    pub solver: SolverSettings,
    /// A state estimator at the server, for an edge that measures only some states.
    /// Absent: every Measurement carries the full state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<EstimatorConfig>,
    /// Nonlinear MPC on the plant's nonlinear equations instead of Wang's linear MPC
    /// (`docs/control.md`, "Nonlinear MPC"); `np`, `nc`, `rw` and `weights` then do not
    /// apply. With it, `ts` defaults to 0.05 s and `constraints` to |F| ≤ 40 N with the
    /// soft track bound |x| ≤ 0.8 m ([`Constraints::swing_up`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nonlinear: Option<NonlinearConfig>,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            plant: Plant::default(),
            ts: default_ts(),
            np: default_np(),
            nc: default_nc(),
            rw: None,
            weights: None,
            constraints: Constraints::paper(),
            solver: SolverSettings::default(),
            estimator: None,
            nonlinear: None,
        }
    }
}

/// The wire form of a [`SessionConfig`]: the defaults of `ts` and `constraints` depend on
/// whether the session is nonlinear, so both are resolved after the whole object is read.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionConfigFields {
    #[serde(default)]
    plant: Plant,
    #[serde(default)]
    ts: Option<f64>,
    #[serde(default = "default_np")]
    np: usize,
    #[serde(default = "default_nc")]
    nc: usize,
    #[serde(default)]
    rw: Option<f64>,
    #[serde(default)]
    weights: Option<Weights>,
    #[serde(default)]
    constraints: Option<Constraints>,
    #[serde(default)]
    solver: Option<SolverSettings>,
    #[serde(default)]
    estimator: Option<EstimatorConfig>,
    #[serde(default)]
    nonlinear: Option<NonlinearConfig>,
}

impl From<SessionConfigFields> for SessionConfig {
    fn from(fields: SessionConfigFields) -> Self {
        let nonlinear = fields.nonlinear.is_some();
        Self {
            plant: fields.plant,
            ts: fields.ts.unwrap_or(if nonlinear {
                NonlinearConfig::DEFAULT_TS
            } else {
                default_ts()
            }),
            np: fields.np,
            nc: fields.nc,
            rw: fields.rw,
            weights: fields.weights,
            constraints: fields.constraints.unwrap_or_else(|| {
                if nonlinear {
                    Constraints::swing_up()
                } else {
                    Constraints::paper()
                }
            }),
            solver: fields.solver.unwrap_or(if nonlinear {
                SolverSettings::nonlinear()
            } else {
                SolverSettings::default()
            }),
            estimator: fields.estimator,
            nonlinear: fields.nonlinear,
        }
    }
}

/// A nonlinear MPC session (`docs/control.md`, "Nonlinear MPC"): multiple shooting on
/// the RK4 map of the plant's nonlinear equations, solved by the real-time iteration.
///
/// ```json
/// {"horizon": 60, "substeps": 4,
///  "weights": {"states": [10, 1, 10, 0.1], "input": [0.001], "terminal": [100, 10, 100, 10]},
///  "iterations": 1}
/// ```
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NonlinearConfig {
    /// The horizon N in samples. Default 60 (3 s at 0.05 s).
    #[serde(default = "NonlinearConfig::default_horizon")]
    pub horizon: usize,
    /// Equal RK4 steps per sample in the prediction model. Default 4.
    #[serde(default = "NonlinearConfig::default_substeps")]
    pub substeps: usize,
    /// The cost's weights Q, R and Q_N.
    #[serde(default)]
    pub weights: NonlinearWeights,
    /// SQP iterations per sample; 1 is the real-time iteration. Default 1.
    #[serde(default = "NonlinearConfig::default_iterations")]
    pub iterations: usize,
    /// u_ref, one per input: the input the cost's `input` term is measured from, so that
    /// a plant whose steady state needs an input is held there. Default (empty): 0.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub input_reference: Vec<f64>,
    /// The scales the QP measures states and inputs in (do-mpc's `scaling`): each
    /// input change is solved for in units of its scale, and each state bound's rows in
    /// units of its state's. The solution is the same; the QP is better conditioned when
    /// quantities differ by orders of magnitude. Default: 1 for all.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scaling: Option<Scaling>,
}

/// The scales of a nonlinear session's QP, one per state and one per input.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scaling {
    /// One positive scale per state. Default (empty): 1.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub states: Vec<f64>,
    /// One positive scale per input. Default (empty): 1.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inputs: Vec<f64>,
}

impl NonlinearConfig {
    /// The sampling period of a nonlinear session that gives none.
    pub const DEFAULT_TS: f64 = 0.05;

    fn default_horizon() -> usize {
        60
    }
    fn default_substeps() -> usize {
        4
    }
    fn default_iterations() -> usize {
        1
    }
}

impl Default for NonlinearConfig {
    fn default() -> Self {
        Self {
            horizon: Self::default_horizon(),
            substeps: Self::default_substeps(),
            weights: NonlinearWeights::default(),
            iterations: Self::default_iterations(),
            input_reference: Vec::new(),
            scaling: None,
        }
    }
}

/// The diagonal weights of a nonlinear session's cost
/// J = Ts·Σ_{k<N} [(s_k − s_ref)ᵀQ(s_k − s_ref) + (u_k − u_ref)ᵀR(u_k − u_ref)
/// + (u_k − u_{k−1})ᵀR_Δ(u_k − u_{k−1})] + (s_N − s_ref)ᵀQ_N(s_N − s_ref).
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NonlinearWeights {
    /// diag(Q), one per state. Default [10, 1, 10, 0.1].
    #[serde(default = "NonlinearWeights::default_states")]
    pub states: Vec<f64>,
    /// diag(R), one per input. Default [0.001].
    #[serde(default = "NonlinearWeights::default_input")]
    pub input: Vec<f64>,
    /// diag(Q_N), one per state. Default [100, 10, 100, 10].
    #[serde(default = "NonlinearWeights::default_terminal")]
    pub terminal: Vec<f64>,
    /// diag(R_Δ), one per input: the price of each input's change from the sample
    /// before (u_{−1} is the input applied last). Default (empty): 0.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub input_rate: Vec<f64>,
}

impl NonlinearWeights {
    fn default_states() -> Vec<f64> {
        vec![10.0, 1.0, 10.0, 0.1]
    }
    fn default_input() -> Vec<f64> {
        vec![0.001]
    }
    fn default_terminal() -> Vec<f64> {
        vec![100.0, 10.0, 100.0, 10.0]
    }
}

impl Default for NonlinearWeights {
    fn default() -> Self {
        Self {
            states: Self::default_states(),
            input: Self::default_input(),
            terminal: Self::default_terminal(),
            input_rate: Vec::new(),
        }
    }
}

fn default_ts() -> f64 {
    0.1
}
fn default_np() -> usize {
    20
}
fn default_nc() -> usize {
    3
}

impl SessionConfig {
    /// The weight rw when neither `rw` nor `weights.du` is given.
    pub const DEFAULT_RW: f64 = 0.001;

    /// The weight on every input move when `weights.du` is absent: `rw`, else
    /// [`SessionConfig::DEFAULT_RW`].
    pub fn rw_or_default(&self) -> f64 {
        self.rw.unwrap_or(Self::DEFAULT_RW)
    }

    /// The samples of a previewed reference: np, or a nonlinear session's horizon N.
    pub fn preview_len(&self) -> usize {
        self.nonlinear.as_ref().map_or(self.np, |nonlinear| nonlinear.horizon)
    }

    /// The width of a Measurement's reference: the plant's outputs, or for a nonlinear
    /// session on a model its states (the target state).
    pub fn reference_width(&self) -> usize {
        match (&self.nonlinear, &self.plant) {
            (Some(_), Plant::Model(plant)) => plant.model.states.len(),
            _ => self.plant.n_outputs(),
        }
    }

    /// Applies a tune: every field the tune gives replaces the config's. A tune's
    /// `parameters` must name parameters of the config's model plant.
    pub fn tuned(&self, tune: &SessionTune) -> Result<SessionConfig, TuneError> {
        let mut config = self.clone();
        if let Some(parameters) = &tune.parameters {
            let Plant::Model(plant) = &mut config.plant else {
                return Err(TuneError::new(
                    "parameters",
                    "only a model plant has parameters to tune",
                ));
            };
            plant.model.set_parameters(parameters).map_err(|error| {
                TuneError::new(
                    format!("parameters.{}", error.name),
                    format!(
                        "{}; changed equations are another model: replace the config",
                        error.reason
                    ),
                )
            })?;
        }
        if let Some(rw) = tune.rw {
            config.rw = Some(rw);
        }
        if let Some(weights) = &tune.weights {
            let merged = config.weights.get_or_insert_with(Weights::default);
            if let Some(outputs) = &weights.outputs {
                merged.outputs = Some(outputs.clone());
            }
            if let Some(du) = &weights.du {
                merged.du = Some(du.clone());
                // Per-input weights replace rw unless the tune gives rw too.
                if tune.rw.is_none() {
                    config.rw = None;
                }
            }
        }
        if let Some(constraints) = &tune.constraints {
            config.constraints = constraints.clone();
        }
        if let Some(solver) = tune.solver {
            config.solver = solver;
        }
        if let Some(nonlinear_tune) = &tune.nonlinear {
            // A linear session tuned so becomes a nonlinear one, which a retune refuses.
            let nonlinear = config.nonlinear.get_or_insert_with(NonlinearConfig::default);
            if let Some(weights) = &nonlinear_tune.weights {
                for (given, weight) in [
                    (&weights.states, &mut nonlinear.weights.states),
                    (&weights.input, &mut nonlinear.weights.input),
                    (&weights.terminal, &mut nonlinear.weights.terminal),
                    (&weights.input_rate, &mut nonlinear.weights.input_rate),
                ] {
                    if let Some(values) = given {
                        weight.clone_from(values);
                    }
                }
            }
            if let Some(iterations) = nonlinear_tune.iterations {
                nonlinear.iterations = iterations;
            }
            if let Some(input_reference) = &nonlinear_tune.input_reference {
                nonlinear.input_reference.clone_from(input_reference);
            }
        }
        Ok(config)
    }
}

/// Why a tune does not apply to a session's config: the tune's field and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct TuneError {
    /// The tune's field, e.g. `parameters.m`.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl TuneError {
    fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// A weight per output and per input move (J of `docs/control.md`).
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Weights {
    /// q_1 … q_p ≥ 0, one per output: Q = diag(q). Absent: all 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outputs: Option<Vec<f64>>,
    /// r_1 … r_m ≥ 0, one per input: R̄ = I_Nc ⊗ diag(r). Absent: rw for every input.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub du: Option<Vec<f64>>,
}

/// A retune of a live session: the fields of a [`SessionConfig`] that change neither
/// the model's dimensions nor its discretisation. Each given field replaces the
/// session's; the controller keeps its memory (`docs/protocol.md`, "Retuning").
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionTune {
    /// Replaces `rw`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rw: Option<f64>,
    /// Replaces the weights it gives (`outputs`, `du`), keeping the others. Giving
    /// `weights.du` drops the session's `rw`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<Weights>,
    /// Replaces `constraints` as a whole.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub constraints: Option<Constraints>,
    /// Replaces `solver`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solver: Option<SolverSettings>,
    /// For a nonlinear session: replaces its weights or SQP iterations (its horizon and
    /// substeps fix the model and cannot be tuned).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nonlinear: Option<NonlinearTune>,
    /// For a session on a model plant: new values of the named parameters (a
    /// re-identified mass), the others kept. The session keeps its trajectory and
    /// its estimate; changed states, inputs, definitions or equations are another
    /// model (replace the config).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(value_type = Option<std::collections::HashMap<String, f64>>))]
    pub parameters: Option<crate::NamedList<f64>>,
}

/// The part of a [`NonlinearConfig`] a live session may change.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NonlinearTune {
    /// Replaces the weights it gives (`states`, `input`, `terminal`), keeping the others.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<NonlinearWeightsTune>,
    /// Replaces `iterations`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterations: Option<usize>,
    /// Replaces `input_reference`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_reference: Option<Vec<f64>>,
}

/// Weights of a nonlinear session to replace, each optional.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NonlinearWeightsTune {
    /// Replaces diag(Q).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub states: Option<Vec<f64>>,
    /// Replaces diag(R).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input: Option<Vec<f64>>,
    /// Replaces diag(Q_N).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terminal: Option<Vec<f64>>,
    /// Replaces diag(R_Δ).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_rate: Option<Vec<f64>>,
}

impl SessionTune {
    /// The fields a tune may not change: they fix the model's dimensions, its
    /// discretisation and the estimator designed on it.
    pub const FIXED_FIELDS: [&'static str; 5] = ["plant", "ts", "np", "nc", "estimator"];

    /// The fixed field a tune payload gave, if that is why it did not decode, so that
    /// the refusal can name it as a config error rather than an unknown field.
    pub fn fixed_field(error: &crate::DecodeError) -> Option<&'static str> {
        match error {
            crate::DecodeError::Invalid { path, .. } => Self::FIXED_FIELDS.into_iter().find(|field| path == field),
            crate::DecodeError::TooLarge { .. } => None,
        }
    }
}

/// The plant model, named by its one key: `{"cart_pendulum": {...}}`,
/// `{"state_space": {...}}`, or `{"model": {...}}` with the model's `linearise_at` and
/// `outputs` beside it ([`crate::model`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PlantFields", into = "PlantFields")]
pub enum Plant {
    /// The paper's cart with an inverted pendulum, equations (5)–(7).
    CartPendulum(CartPendulumParams),
    /// A generic linear plant with m inputs and p outputs.
    StateSpace(StateSpace),
    /// A nonlinear model written as equations.
    Model(Box<ModelPlant>),
}

/// The wire form of [`Plant`]: exactly one of its kinds, and beside a model its
/// linearisation point and outputs.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlantFields {
    /// The paper's cart with an inverted pendulum, equations (5)–(7).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    cart_pendulum: Option<CartPendulumParams>,
    /// A generic linear plant with m inputs and p outputs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    state_space: Option<StateSpace>,
    /// A nonlinear model written as equations (`docs/control.md`, "Your own plant").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model: Option<ModelSpec>,
    /// With `model`: where a linear session linearises it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    linearise_at: Option<OperatingPoint>,
    /// With `model`: the state indices of a linear session's outputs (default: all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    outputs: Option<Vec<usize>>,
}

impl TryFrom<PlantFields> for Plant {
    type Error = String;

    fn try_from(fields: PlantFields) -> Result<Self, Self::Error> {
        let model_only = fields.linearise_at.is_some() || fields.outputs.is_some();
        match (fields.cart_pendulum, fields.state_space, fields.model) {
            (Some(params), None, None) if !model_only => Ok(Plant::CartPendulum(params)),
            (None, Some(model), None) if !model_only => Ok(Plant::StateSpace(model)),
            (None, None, Some(model)) => Ok(Plant::Model(Box::new(ModelPlant {
                model,
                linearise_at: fields.linearise_at,
                outputs: fields.outputs,
            }))),
            (None, None, None) => Err("must give one of `cart_pendulum`, `state_space` or `model`".into()),
            (_, _, None) if model_only => Err("`linearise_at` and `outputs` go with a `model` only".into()),
            _ => Err("must give one of `cart_pendulum`, `state_space` or `model`, not several".into()),
        }
    }
}

impl From<Plant> for PlantFields {
    fn from(plant: Plant) -> Self {
        match plant {
            Plant::CartPendulum(params) => PlantFields {
                cart_pendulum: Some(params),
                ..PlantFields::default()
            },
            Plant::StateSpace(model) => PlantFields {
                state_space: Some(model),
                ..PlantFields::default()
            },
            Plant::Model(plant) => {
                let ModelPlant {
                    model,
                    linearise_at,
                    outputs,
                } = *plant;
                PlantFields {
                    model: Some(model),
                    linearise_at,
                    outputs,
                    ..PlantFields::default()
                }
            }
        }
    }
}

#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for Plant {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        <PlantFields as utoipa::PartialSchema>::schema()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for Plant {}

impl Default for Plant {
    fn default() -> Self {
        Plant::CartPendulum(CartPendulumParams::default())
    }
}

impl Plant {
    /// Number of plant states (4 for the cart-pendulum).
    pub fn n_states(&self) -> usize {
        match self {
            Plant::CartPendulum(_) => 4,
            Plant::StateSpace(model) => model.a.len(),
            Plant::Model(plant) => plant.model.states.len(),
        }
    }

    /// Number of inputs m: the columns of `b` (1 for the cart-pendulum).
    pub fn n_inputs(&self) -> usize {
        match self {
            Plant::CartPendulum(_) => 1,
            Plant::StateSpace(model) => model.b.first().map_or(0, Vec::len),
            Plant::Model(plant) => plant.model.inputs.len(),
        }
    }

    /// Number of outputs p: the rows of `c`, or the cart-pendulum's or the model's
    /// `outputs`.
    pub fn n_outputs(&self) -> usize {
        match self {
            Plant::CartPendulum(params) => params.outputs.len(),
            Plant::StateSpace(model) => model.c.len(),
            Plant::Model(plant) => plant.outputs.as_ref().map_or(plant.model.states.len(), Vec::len),
        }
    }
}

/// Physical parameters of the cart-pendulum, Table I of the paper. State order is
/// [x, ẋ, θ, θ̇]: cart position (m), cart velocity (m/s), angle from upright (rad),
/// angular velocity (rad/s). The input is the force on the cart (N); the outputs are
/// the states listed in `outputs`.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CartPendulumParams {
    /// Cart mass M in kg. Default 4.0.
    pub cart_mass: f64,
    /// Pendulum mass m in kg. Default 0.36.
    pub pendulum_mass: f64,
    /// Distance l from the pivot to the pendulum's centre of gravity, in m. Default 0.42.
    pub length: f64,
    /// Moment of inertia I about the pivot, I = Is + m·l², in kg·m². Default 0.08433.
    pub inertia: f64,
    /// Viscous cart friction f in kg/s. Default 6.5.
    pub cart_friction: f64,
    /// Viscous pendulum friction C in kg·m²/s. Default 0.00652.
    pub pendulum_friction: f64,
    /// Gravitational acceleration g in m/s². Default 9.81.
    pub gravity: f64,
    /// The states that are outputs, in order. Default `[0]`, the cart position, as in
    /// the paper; `[0, 2]` tracks the position and regulates the angle.
    #[serde(skip_serializing_if = "CartOutputs::is_paper")]
    pub outputs: CartOutputs,
}

/// The states of the cart-pendulum that are its outputs: 1 to 4 distinct indices
/// below 4, in order. A fixed-size value, so that the parameters stay `Copy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Vec<usize>", into = "Vec<usize>")]
pub struct CartOutputs {
    len: u8,
    indices: [u8; 4],
}

impl CartOutputs {
    /// The paper's output, the cart position: `[0]`.
    pub const PAPER: CartOutputs = CartOutputs {
        len: 1,
        indices: [0; 4],
    };

    /// Whether this is the paper's `[0]`.
    pub fn is_paper(&self) -> bool {
        *self == Self::PAPER
    }

    /// Number of outputs p.
    #[allow(clippy::len_without_is_empty)]
    pub fn len(&self) -> usize {
        usize::from(self.len)
    }

    /// The state index of each output, in order.
    pub fn indices(&self) -> impl Iterator<Item = usize> + '_ {
        self.indices[..self.len()].iter().map(|&index| usize::from(index))
    }
}

impl Default for CartOutputs {
    fn default() -> Self {
        Self::PAPER
    }
}

#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for CartOutputs {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, Type};
        ArrayBuilder::new()
            .items(
                ObjectBuilder::new()
                    .schema_type(Type::Integer)
                    .minimum(Some(0))
                    .maximum(Some(3)),
            )
            .min_items(Some(1))
            .max_items(Some(4))
            .description(Some("state indices of the outputs, distinct, in order"))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for CartOutputs {}

impl TryFrom<Vec<usize>> for CartOutputs {
    type Error = String;

    fn try_from(indices: Vec<usize>) -> Result<Self, Self::Error> {
        if indices.is_empty() || indices.len() > 4 {
            return Err(format!("must list 1 to 4 states, got {}", indices.len()));
        }
        let mut outputs = CartOutputs {
            len: indices.len() as u8,
            indices: [0; 4],
        };
        for (slot, &index) in indices.iter().enumerate() {
            if index >= 4 {
                return Err(format!(
                    "state index {index} is not below 4 ([x, xdot, theta, thetadot])"
                ));
            }
            if indices[..slot].contains(&index) {
                return Err(format!("state index {index} is listed twice"));
            }
            outputs.indices[slot] = index as u8;
        }
        Ok(outputs)
    }
}

impl From<CartOutputs> for Vec<usize> {
    fn from(outputs: CartOutputs) -> Self {
        outputs.indices().collect()
    }
}

impl Default for CartPendulumParams {
    fn default() -> Self {
        Self {
            cart_mass: 4.0,
            pendulum_mass: 0.36,
            length: 0.42,
            inertia: 0.08433,
            cart_friction: 6.5,
            pendulum_friction: 0.00652,
            gravity: 9.81,
            outputs: CartOutputs::PAPER,
        }
    }
}

/// A linear plant x' = A x + B u (continuous) or x(k+1) = A x(k) + B u(k) (discrete),
/// y = C x, with m inputs and p outputs. Matrices are lists of rows.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateSpace {
    /// State matrix, n × n.
    pub a: Vec<Vec<f64>>,
    /// Input matrix, n × m with 1 ≤ m ≤ `limits::MAX_INPUTS`.
    pub b: Vec<Vec<f64>>,
    /// Output matrix, p × n with 1 ≤ p ≤ `limits::MAX_OUTPUTS`.
    pub c: Vec<Vec<f64>>,
    /// Whether A and B are already discrete with period `ts`. Default false: they are
    /// discretised by zero-order hold.
    #[serde(default)]
    pub discrete: bool,
}

/// Constraints over the horizon (eq. 18–25). All are optional.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Constraints {
    /// Input amplitude over the control horizon (eq. 18–20): `[min, max]` for every
    /// input, or one pair per input.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u: Option<InputBounds>,
    /// Input rate Δu per sample over the control horizon (eq. 21–22), as `u`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub du: Option<InputBounds>,
    /// Bounds on plant states or outputs over the whole prediction horizon (eq. 23).
    #[serde(default)]
    pub states: Vec<StateBound>,
    /// For a nonlinear session on a model: bounds on expressions h(x, u) of its
    /// states, inputs, parameters and definitions (at most
    /// `limits::MAX_PATH_CONSTRAINTS`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub path: Vec<PathBound>,
}

/// A path constraint min ≤ h(x, u) ≤ max of a model session, hard or soft: `expr` is
/// written in the model's expression language (`docs/control.md`, "Your own plant").
/// A row whose expression depends on an input holds at the nodes 0 … N−1, one on the
/// states alone at 1 … N.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathBound {
    /// h(x, u), e.g. `"x + l*sin(theta)"`.
    pub expr: String,
    /// Lower bound, in h's unit.
    pub min: f64,
    /// Upper bound, in h's unit.
    pub max: f64,
    /// Makes the bound soft, at this price; `{}` takes the default weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub soft: Option<SoftPenalty>,
}

impl Constraints {
    /// The paper's constraint set: −10 ≤ Δu ≤ 10 and nothing else.
    pub fn paper() -> Self {
        Self {
            u: None,
            du: Some(InputBounds::All(Bounds { min: -10.0, max: 10.0 })),
            states: Vec::new(),
            path: Vec::new(),
        }
    }

    /// The default of a nonlinear session: |F| ≤ 40 N and the track |x| ≤ 0.8 m as a
    /// soft bound at the default price, the first case of the swing-up study
    /// (`docs/control.md`, "Nonlinear MPC").
    pub fn swing_up() -> Self {
        Self {
            u: Some(InputBounds::All(Bounds { min: -40.0, max: 40.0 })),
            du: None,
            states: vec![StateBound::state(0, -0.8, 0.8).softened(SoftPenalty::default())],
            path: Vec::new(),
        }
    }

    /// The paper's Δu bound with its two modes of operation made explicit: track limits
    /// −0.3 ≤ x ≤ 1.2 m, angle limits |θ| ≤ 0.1 rad, and |u| ≤ 40 N (the `paper-bounded`
    /// scenario, and the hard case of the solver benchmarks).
    pub fn paper_bounded() -> Self {
        Self {
            u: Some(InputBounds::All(Bounds { min: -40.0, max: 40.0 })),
            states: vec![StateBound::state(0, -0.3, 1.2), StateBound::state(2, -0.1, 0.1)],
            ..Self::paper()
        }
    }
}

/// A closed interval, written on the wire as `[min, max]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f64; 2]", into = "[f64; 2]")]
pub struct Bounds {
    /// Lower bound.
    pub min: f64,
    /// Upper bound.
    pub max: f64,
}

#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for Bounds {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, Type};
        ArrayBuilder::new()
            .items(ObjectBuilder::new().schema_type(Type::Number))
            .min_items(Some(2))
            .max_items(Some(2))
            .description(Some("[min, max]"))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for Bounds {}

impl From<[f64; 2]> for Bounds {
    fn from([min, max]: [f64; 2]) -> Self {
        Self { min, max }
    }
}

impl From<Bounds> for [f64; 2] {
    fn from(bounds: Bounds) -> Self {
        [bounds.min, bounds.max]
    }
}

/// Bounds on a session's inputs: one pair for every input, or one per input.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InputBounds {
    /// `[min, max]`, the same for every input.
    All(Bounds),
    /// `[[min, max], …]`, one pair per input, in input order.
    PerInput(Vec<Bounds>),
}

impl InputBounds {
    /// The bounds of input `input`, if this gives them.
    pub fn of_input(&self, input: usize) -> Option<Bounds> {
        match self {
            InputBounds::All(bounds) => Some(*bounds),
            InputBounds::PerInput(per_input) => per_input.get(input).copied(),
        }
    }
}

impl From<[f64; 2]> for InputBounds {
    fn from(pair: [f64; 2]) -> Self {
        InputBounds::All(pair.into())
    }
}

impl From<Bounds> for InputBounds {
    fn from(bounds: Bounds) -> Self {
        InputBounds::All(bounds)
    }
}

/// A bound min ≤ v ≤ max over the prediction horizon, on a plant state
/// (`{"index": i, …}`) or on an output (`{"output": j, …}`), hard or soft.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "StateBoundFields", into = "StateBoundFields")]
pub struct StateBound {
    /// What is bounded.
    pub target: BoundTarget,
    /// Lower bound, in the bounded value's unit.
    pub min: f64,
    /// Upper bound, in the bounded value's unit.
    pub max: f64,
    /// Present: the bound is soft, and may be violated at this price.
    pub soft: Option<SoftPenalty>,
}

/// The price of violating a soft bound by ε ≥ 0 (the bound's largest violation over
/// the horizon, in its unit): linear·ε + quadratic·ε² is added to the cost J
/// (`docs/control.md`, "Soft bounds"). Defaults: linear 1000, quadratic 1000.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SoftPenalty {
    /// ρ₁ ≥ 0, the exact penalty's weight. The soft solution is the hard one whenever
    /// the hard problem is feasible and ρ₁ exceeds the sum of the bound's multipliers.
    pub linear: f64,
    /// ρ₂ > 0, which keeps the QP strictly convex. A large ρ₂ also keeps the slack's
    /// coupling of the bound's rows weak, which Hildreth's sweeps need to converge.
    pub quadratic: f64,
}

impl Default for SoftPenalty {
    fn default() -> Self {
        Self {
            linear: 1000.0,
            quadratic: 1000.0,
        }
    }
}

impl StateBound {
    /// min ≤ `x[index]` ≤ max, hard.
    pub fn state(index: usize, min: f64, max: f64) -> Self {
        Self {
            target: BoundTarget::State(index),
            min,
            max,
            soft: None,
        }
    }

    /// min ≤ `y[output]` ≤ max, hard.
    pub fn output(output: usize, min: f64, max: f64) -> Self {
        Self {
            target: BoundTarget::Output(output),
            min,
            max,
            soft: None,
        }
    }

    /// The same bound, soft at the price `penalty`.
    #[must_use]
    pub fn softened(mut self, penalty: SoftPenalty) -> Self {
        self.soft = Some(penalty);
        self
    }
}

/// What a [`StateBound`] bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoundTarget {
    /// Plant state `index` (0 = x, 2 = θ for the cart-pendulum).
    State(usize),
    /// Output `output`, y_j = C_j·x.
    Output(usize),
}

/// The wire form of a [`StateBound`]: exactly one of `index` and `output`.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StateBoundFields {
    /// A plant state's index (0 = x, 2 = θ for the cart-pendulum); or give `output`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    index: Option<usize>,
    /// An output's index; or give `index`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    output: Option<usize>,
    /// Lower bound, in the bounded value's unit.
    min: f64,
    /// Upper bound, in the bounded value's unit.
    max: f64,
    /// Makes the bound soft, at this price; `{}` takes the default weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    soft: Option<SoftPenalty>,
}

#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for StateBound {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        <StateBoundFields as utoipa::PartialSchema>::schema()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for StateBound {}

impl TryFrom<StateBoundFields> for StateBound {
    type Error = &'static str;

    fn try_from(fields: StateBoundFields) -> Result<Self, Self::Error> {
        let target = match (fields.index, fields.output) {
            (Some(index), None) => BoundTarget::State(index),
            (None, Some(output)) => BoundTarget::Output(output),
            _ => return Err("a bound names exactly one of `index` (a state) and `output`"),
        };
        Ok(Self {
            target,
            min: fields.min,
            max: fields.max,
            soft: fields.soft,
        })
    }
}

impl From<StateBound> for StateBoundFields {
    fn from(bound: StateBound) -> Self {
        let (index, output) = match bound.target {
            BoundTarget::State(index) => (Some(index), None),
            BoundTarget::Output(output) => (None, Some(output)),
        };
        Self {
            index,
            output,
            min: bound.min,
            max: bound.max,
            soft: bound.soft,
        }
    }
}

/// A state estimator at the server (`docs/control.md`, "Estimation"): the edge sends
/// the measured states only (Measurement `measured`), and a steady-state Kalman filter
/// on the plant model with an input-disturbance integrator estimates the full state.
///
/// ```json
/// {"kind": "kalman", "measured": [0, 2], "process_noise": [1e-8, 1e-6, 1e-8, 1e-4],
///  "measurement_noise": [1e-8, 1e-6], "disturbance_noise": [0.01]}
/// ```
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    /// The estimator. Only `kalman`.
    pub kind: EstimatorKind,
    /// The state indices the edge measures, in the order of Measurement `measured`
    /// (`[0, 2]`: the cart's position and angle).
    pub measured: Vec<usize>,
    /// Variance per sample of the noise on each state's update x(k+1) = A·x + B·(u + d),
    /// in the state's unit squared (n values). Default: `docs/control.md`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub process_noise: Option<Vec<f64>>,
    /// Variance of the noise on each measured value, in its unit squared, one per entry
    /// of `measured`. Default: a quantisation step's variance q²/12 (`docs/control.md`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measurement_noise: Option<Vec<f64>>,
    /// Variance per sample of the random walk of the disturbance d on each input, in
    /// the input's unit squared (m values). Default 0.01 (N² for the cart).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbance_noise: Option<Vec<f64>>,
}

/// The kinds of [`EstimatorConfig`].
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EstimatorKind {
    /// A steady-state Kalman filter.
    Kalman,
}

/// Which QP solver runs each step.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolverKind {
    /// Hildreth's dual coordinate descent (eq. 30–37), as in the paper. The default.
    #[default]
    Hildreth,
    /// An exact dual active-set method (Goldfarb–Idnani), warm-started from the
    /// previous step's active set; reports `infeasible` constraint sets.
    ActiveSet,
    /// For a nonlinear session: the stage-wise QP of multiple shooting, not condensed,
    /// solved by a primal-dual interior-point method with a Riccati recursion per
    /// iteration (HPIPM's scheme), for horizons up to `MAX_RICCATI_HORIZON`;
    /// `max_iterations` counts interior-point iterations.
    Riccati,
}

/// Settings of the QP solver. Defaults follow Wang's Hildreth code.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverSettings {
    /// The solver. Default `hildreth`.
    pub kind: SolverKind,
    /// Largest number of iterations per step: Hildreth's Gauss–Seidel sweeps, or the
    /// active-set method's working-set changes. Default 38.
    pub max_iterations: usize,
    /// Hildreth's sweeps stop when ‖λ − λ_prev‖² falls below this. Default 1e-7.
    /// (The active-set method is exact and does not use it.)
    pub tolerance: f64,
}

impl SolverSettings {
    /// The default of a nonlinear session, whose QP changes every sample: the exact
    /// active-set method, with room for every row to enter and leave the working set.
    pub fn nonlinear() -> Self {
        Self {
            kind: SolverKind::ActiveSet,
            max_iterations: 1000,
            ..Self::default()
        }
    }
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            kind: SolverKind::Hildreth,
            max_iterations: 38,
            tolerance: 1e-7,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::{DecodeError, decode_json};
    use crate::limits::MAX_PAYLOAD_BYTES;

    fn decode(text: &str) -> Result<SessionConfig, DecodeError> {
        decode_json(text.as_bytes(), MAX_PAYLOAD_BYTES)
    }

    #[test]
    fn empty_object_is_the_paper_configuration() {
        let config = decode("{}").expect("decodes");
        assert_eq!(config, SessionConfig::default());
        assert_eq!(
            config.constraints.du,
            Some(InputBounds::All(Bounds { min: -10.0, max: 10.0 }))
        );
        assert_eq!(config.np, 20);
        assert_eq!(config.nc, 3);
    }

    #[test]
    fn a_nonlinear_session_has_the_swing_up_defaults() {
        let config = decode(r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}}"#).expect("decodes");
        assert_eq!(config.ts, 0.05);
        assert_eq!(config.nonlinear, Some(NonlinearConfig::default()));
        assert_eq!(config.constraints, Constraints::swing_up());
        assert_eq!(config.solver, SolverSettings::nonlinear());
        let nonlinear = config.nonlinear.as_ref().expect("nonlinear");
        assert_eq!(
            (nonlinear.horizon, nonlinear.substeps, nonlinear.iterations),
            (60, 4, 1)
        );
        assert_eq!(nonlinear.weights.terminal, vec![100.0, 10.0, 100.0, 10.0]);
        // What is given is kept; what it writes reads back the same.
        let text = r#"{"plant": {"cart_pendulum": {}}, "ts": 0.02,
            "nonlinear": {"horizon": 50, "substeps": 2, "weights": {"states": [1, 1, 1, 1], "input": [0.01], "terminal": [1, 1, 1, 1]}, "iterations": 2},
            "constraints": {"u": [-20, 20], "states": [{"index": 0, "min": -0.8, "max": 0.8, "soft": {}}]}}"#;
        let config = decode(text).expect("decodes");
        assert_eq!(config.ts, 0.02);
        assert_eq!(
            config.constraints.u,
            Some(InputBounds::All(Bounds { min: -20.0, max: 20.0 }))
        );
        let encoded = serde_json::to_string(&config).expect("encodes");
        assert_eq!(decode(&encoded).expect("decodes again"), config);
        // Without `nonlinear` every default is the paper's, as before.
        assert_eq!(decode("{}").expect("decodes").nonlinear, None);
        let error = decode(r#"{"nonlinear": {"horizon": 60, "np": 3}}"#).expect_err("unknown field");
        assert!(error.to_string().contains("nonlinear"), "{error}");
    }

    #[test]
    fn explicit_empty_constraints_mean_unconstrained() {
        let config = decode(r#"{"constraints": {}}"#).expect("decodes");
        assert_eq!(config.constraints, Constraints::default());
        assert!(config.constraints.du.is_none());
    }

    #[test]
    fn issue_example_round_trips() {
        let text = r#"{"plant": {"cart_pendulum": {"cart_mass": 4.0, "pendulum_mass": 0.36, "length": 0.42, "inertia": 0.08433,
                             "cart_friction": 6.5, "pendulum_friction": 0.00652, "gravity": 9.81}},
 "ts": 0.1, "np": 20, "nc": 3, "rw": 0.001,
 "constraints": {"du": [-10, 10], "u": [-50, 50], "states": [{"index": 0, "min": -0.8, "max": 0.8}]},
 "solver": {"max_iterations": 38, "tolerance": 1e-7}}"#;
        let config = decode(text).expect("decodes");
        assert_eq!(
            config.constraints.u,
            Some(InputBounds::All(Bounds { min: -50.0, max: 50.0 }))
        );
        assert_eq!(config.constraints.states[0].target, BoundTarget::State(0));
        let encoded = serde_json::to_string(&config).expect("encodes");
        assert_eq!(decode(&encoded).expect("decodes again"), config);
    }

    #[test]
    fn soft_bounds_and_an_estimator_round_trip() {
        let text = r#"{"constraints": {"states": [{"index": 0, "min": -0.8, "max": 0.8, "soft": {"linear": 1000, "quadratic": 10}},
                                                  {"index": 2, "min": -0.1, "max": 0.1, "soft": {}}]},
                       "estimator": {"kind": "kalman", "measured": [0, 2], "process_noise": [1e-8, 1e-6, 1e-8, 1e-4],
                                     "measurement_noise": [1e-8, 1e-6]}}"#;
        let config = decode(text).expect("decodes");
        let states = &config.constraints.states;
        assert_eq!(
            states[0].soft,
            Some(SoftPenalty {
                linear: 1000.0,
                quadratic: 10.0
            })
        );
        assert_eq!(states[1].soft, Some(SoftPenalty::default()));
        let estimator = config.estimator.as_ref().expect("estimator");
        assert_eq!(
            (estimator.kind, estimator.measured.clone()),
            (EstimatorKind::Kalman, vec![0, 2])
        );
        let encoded = serde_json::to_string(&config).expect("encodes");
        assert_eq!(decode(&encoded).expect("decodes again"), config);
        // A hard bound is written as before, without `soft`.
        let hard = serde_json::to_string(&StateBound::state(0, -1.0, 1.0)).expect("encodes");
        assert_eq!(hard, r#"{"index":0,"min":-1.0,"max":1.0}"#);
    }

    #[test]
    fn state_space_round_trips() {
        let text = r#"{"plant": {"state_space": {"a": [[0, 1], [0, 0]], "b": [[0], [1]], "c": [[1, 0]]}}}"#;
        let config = decode(text).expect("decodes");
        assert_eq!(config.plant.n_states(), 2);
        let encoded = serde_json::to_string(&config).expect("encodes");
        assert_eq!(decode(&encoded).expect("decodes again"), config);
    }

    #[test]
    fn unknown_fields_are_named() {
        for (text, path, field) in [
            (r#"{"horizon": 3}"#, "horizon", "horizon"),
            (
                r#"{"plant": {"cart_pendulum": {"mass": 1}}}"#,
                "plant.cart_pendulum.mass",
                "mass",
            ),
            (r#"{"plant": {"pendulum": {}}}"#, "plant.pendulum", "pendulum"),
            (r#"{"constraints": {"dU": [-1, 1]}}"#, "constraints.dU", "dU"),
            (r#"{"solver": {"iters": 3}}"#, "solver.iters", "iters"),
            (
                r#"{"constraints": {"states": [{"index": 0, "min": 0, "max": 1, "x": 2}]}}"#,
                "constraints.states[0].x",
                "x",
            ),
        ] {
            match decode(text) {
                Err(DecodeError::Invalid { path: got, reason }) => {
                    assert_eq!(got, path, "{text}");
                    assert!(reason.contains(field), "{reason} should name {field}");
                }
                other => panic!("{text}: expected an error, got {other:?}"),
            }
        }
    }

    #[test]
    fn type_errors_name_the_field() {
        match decode(r#"{"np": -3}"#) {
            Err(DecodeError::Invalid { path, .. }) => assert_eq!(path, "np"),
            other => panic!("expected an error, got {other:?}"),
        }
        match decode(r#"{"constraints": {"du": [1, 2, 3]}}"#) {
            Err(DecodeError::Invalid { path, .. }) => assert_eq!(path, "constraints.du"),
            other => panic!("expected an error, got {other:?}"),
        }
    }

    #[test]
    fn oversized_payloads_are_not_parsed() {
        let big = vec![b' '; MAX_PAYLOAD_BYTES + 1];
        assert_eq!(
            decode_json::<SessionConfig>(&big, MAX_PAYLOAD_BYTES),
            Err(DecodeError::TooLarge {
                size: MAX_PAYLOAD_BYTES + 1,
                limit: MAX_PAYLOAD_BYTES
            })
        );
    }

    #[test]
    fn trailing_garbage_is_rejected() {
        assert!(matches!(decode("{} {}"), Err(DecodeError::Invalid { .. })));
    }
}
