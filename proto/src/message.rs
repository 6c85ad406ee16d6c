//! The messages exchanged with the service over Zenoh and HTTP (JSON).
//!
//! See `docs/protocol.md` for the key space and examples.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::config::SessionConfig;
use crate::shape::{self, Rows, Shape};

/// One sample from a cart: `{"seq": 42, "t": 4.2, "state": [x, xdot, theta, thetadot],
/// "reference": 1.0 | [np values], "u_applied": 3.1}`. With several inputs,
/// `u_applied` is a list of m numbers; with several outputs, `reference` is a list of p
/// numbers or np lists of p (see [`ReferenceValue`]).
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Measurement {
    /// Sequence number; increases within a controller's life. A repeat of the last seq
    /// gets the same Command again; an older one is refused as `stale_measurement`.
    pub seq: u64,
    /// The edge's timestamp of the sample, in seconds (optional, informational).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<f64>,
    /// The measured plant state x(k), in the plant's units. Absent (empty) for a
    /// session with an estimator, which takes `measured` instead.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub state: Vec<f64>,
    /// For a session with an estimator: the measured states, in the order of its
    /// `estimator.measured`, instead of `state`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measured: Option<Vec<f64>>,
    /// The set-point r(k), or a preview r(k+1..k+np).
    pub reference: ReferenceValue,
    /// The inputs actually applied over the last period (the force in N for the cart),
    /// when they differ from the last command (clipped at the edge, or a fallback):
    /// one number per input, a plain number for a single input. Replaces the
    /// controller's u(k−1).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        serialize_with = "shape::serialize_optional_values",
        deserialize_with = "shape::deserialize_optional_values"
    )]
    #[cfg_attr(feature = "openapi", schema(schema_with = shape::number_or_list_schema))]
    pub u_applied: Option<Vec<f64>>,
    /// Delay compensation at the server: `state` is x(k), measured `lead` samples before
    /// the sample this seq is for (k = seq − 1 − lead), and `u_applied` is the force the
    /// edge applies from sample k on. The server predicts x(seq − 1) from x(k) with the
    /// plant model through u_applied and its own Commands for the samples in between (a
    /// missing one replaced by the plan the edge falls back on), then solves for that
    /// sample. At most `limits::MAX_LEAD`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lead: Option<u32>,
}

impl Measurement {
    /// The Measurement of sample `seq` with its state and reference; the optional fields
    /// (`t`, `u_applied`, `lead`) are absent until set with the methods below.
    ///
    /// ```
    /// use zmpc_proto::Measurement;
    /// let measurement = Measurement::new(7, vec![0.0, 0.0, 0.02, 0.0], 1.0).with_u_applied(3.5);
    /// assert_eq!(measurement.u_applied, Some(vec![3.5]));
    /// ```
    pub fn new(seq: u64, state: Vec<f64>, reference: impl Into<ReferenceValue>) -> Self {
        Self {
            seq,
            t: None,
            state,
            measured: None,
            reference: reference.into(),
            u_applied: None,
            lead: None,
        }
    }

    /// The Measurement of sample `seq` for a session with an estimator: the measured
    /// states, in the order of its `estimator.measured`, and the reference.
    pub fn of_measured(seq: u64, measured: Vec<f64>, reference: impl Into<ReferenceValue>) -> Self {
        Self {
            measured: Some(measured),
            ..Self::new(seq, Vec::new(), reference)
        }
    }

    /// Sets the inputs applied over the last period: a number for a single input, or
    /// one per input.
    #[must_use]
    pub fn with_u_applied(mut self, u_applied: impl IntoInputValues) -> Self {
        self.u_applied = Some(u_applied.into_input_values());
        self
    }

    /// Sets the edge's timestamp of the sample, in seconds.
    #[must_use]
    pub fn with_t(mut self, t: f64) -> Self {
        self.t = Some(t);
        self
    }

    /// Asks the server to compensate `lead` samples of delay (see [`Measurement::lead`]).
    #[must_use]
    pub fn with_lead(mut self, lead: u32) -> Self {
        self.lead = Some(lead);
        self
    }
}

/// Input values, one per input: a plain number for a single input.
pub trait IntoInputValues {
    /// The values, in input order.
    fn into_input_values(self) -> Vec<f64>;
}

impl IntoInputValues for f64 {
    fn into_input_values(self) -> Vec<f64> {
        vec![self]
    }
}

impl IntoInputValues for Vec<f64> {
    fn into_input_values(self) -> Vec<f64> {
        self
    }
}

impl IntoInputValues for &[f64] {
    fn into_input_values(self) -> Vec<f64> {
        self.to_vec()
    }
}

impl<const M: usize> IntoInputValues for [f64; M] {
    fn into_input_values(self) -> Vec<f64> {
        self.to_vec()
    }
}

/// Where a Measurement's seq stands against the last one a controller answered: the
/// seq rules every transport applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqOrder {
    /// The first Measurement of the controller's life: any seq.
    First,
    /// The next seq: x(k−1) is one period old.
    Next,
    /// A seq past the next one: the edge ran on a fallback meanwhile.
    AfterGap,
    /// The last seq again: answered with the same Command.
    Repeat,
    /// An older seq: refused as `stale_measurement`.
    Stale,
}

impl SeqOrder {
    /// Classifies `seq` against the last answered seq, if any.
    pub fn of(seq: u64, last: Option<u64>) -> Self {
        match last {
            None => SeqOrder::First,
            Some(last) if seq == last => SeqOrder::Repeat,
            Some(last) if seq < last => SeqOrder::Stale,
            Some(last) if seq == last + 1 => SeqOrder::Next,
            Some(_) => SeqOrder::AfterGap,
        }
    }
}

/// A set-point held over the window, or a preview of np future set-points. Its meaning
/// follows the session's number of outputs p:
///
/// | shape | p = 1 | p > 1 |
/// |---|---|---|
/// | a number | r(k), held | refused |
/// | a list | r(k+1..k+np), np numbers | r(k), p numbers, held |
/// | a list of lists | r(k+1..k+np), np lists of 1 | r(k+1..k+np), np lists of p |
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum ReferenceValue {
    /// r(k) of the single output, held constant over the prediction window.
    SetPoint(f64),
    /// p = 1: the preview r(k+1..k+np); p > 1: r(k), one set-point per output, held.
    List(Vec<f64>),
    /// The preview r(k+1..k+np): np lists of p, one per sample.
    Rows(Vec<Vec<f64>>),
}

impl ReferenceValue {
    /// The reference of the first sample it gives, one value per output, for a session
    /// with `outputs` outputs: the set-points, or the preview's first sample. Empty when
    /// the shape does not fit `outputs` (a refused Measurement's).
    pub fn leading(&self, outputs: usize) -> &[f64] {
        match self {
            ReferenceValue::SetPoint(value) => std::slice::from_ref(value),
            ReferenceValue::List(values) if outputs == 1 => values.get(..1).unwrap_or(&[]),
            ReferenceValue::List(values) => values,
            ReferenceValue::Rows(rows) => rows.first().map_or(&[], Vec::as_slice),
        }
    }
}

impl<'de> Deserialize<'de> for ReferenceValue {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        Ok(match Shape::deserialize(deserializer)? {
            Shape::Number(set_point) => ReferenceValue::SetPoint(set_point),
            Shape::List(values) => ReferenceValue::List(values),
            Shape::Rows(rows) => ReferenceValue::Rows(rows),
        })
    }
}

impl From<f64> for ReferenceValue {
    fn from(set_point: f64) -> Self {
        ReferenceValue::SetPoint(set_point)
    }
}

impl From<Vec<f64>> for ReferenceValue {
    fn from(values: Vec<f64>) -> Self {
        ReferenceValue::List(values)
    }
}

impl From<&[f64]> for ReferenceValue {
    fn from(values: &[f64]) -> Self {
        ReferenceValue::List(values.to_vec())
    }
}

impl From<Vec<Vec<f64>>> for ReferenceValue {
    fn from(rows: Vec<Vec<f64>>) -> Self {
        ReferenceValue::Rows(rows)
    }
}

/// How the QP solve of one step ended.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolveStatus {
    /// The unconstrained optimum satisfied every constraint and was returned.
    Unconstrained,
    /// The solver converged: Hildreth's sweeps below the tolerance, or an exact KKT
    /// point of the active-set method.
    Optimal,
    /// The solver hit `max_iterations`; the last iterate was returned.
    IterationLimit,
    /// The active-set solver proved the constraints cannot all hold; its best-effort
    /// solution was returned, with the violation reported.
    Infeasible,
}

impl SolveStatus {
    /// Every status, in a fixed order.
    pub const ALL: [SolveStatus; 4] = [
        SolveStatus::Unconstrained,
        SolveStatus::Optimal,
        SolveStatus::IterationLimit,
        SolveStatus::Infeasible,
    ];

    /// The status as written on the wire and in CSV files.
    pub fn as_str(self) -> &'static str {
        match self {
            SolveStatus::Unconstrained => "unconstrained",
            SolveStatus::Optimal => "optimal",
            SolveStatus::IterationLimit => "iteration_limit",
            SolveStatus::Infeasible => "infeasible",
        }
    }
}

impl std::fmt::Display for SolveStatus {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str(self.as_str())
    }
}

/// The controller's answer to one Measurement. With a single input, `u` and `du` are
/// numbers and `u_plan` a list of nc numbers; with m inputs, `u` and `du` are lists of
/// m and `u_plan` nc lists of m. In Rust every input field is a vector: `u[j]` is
/// input j, and `u_plan` is flat, time-major, inputs inner (see [`Command::plan_at`]).
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, PartialEq, Deserialize)]
#[serde(try_from = "CommandFields")]
pub struct Command {
    /// The seq of the Measurement answered.
    pub seq: u64,
    /// The inputs to apply over the next period (the force in N for the cart), one per
    /// input. Always finite.
    #[cfg_attr(feature = "openapi", schema(schema_with = shape::number_or_list_schema))]
    pub u: Vec<f64>,
    /// The move Δu(k) = u(k) − u(k−1), one per input.
    #[cfg_attr(feature = "openapi", schema(schema_with = shape::number_or_list_schema))]
    pub du: Vec<f64>,
    /// The planned inputs u(k..k+nc−1), flat: sample i's input j at i·m + j. When a
    /// command is lost, the edge applies the next sample's (packetized predictive
    /// control).
    #[cfg_attr(feature = "openapi", schema(schema_with = shape::list_or_rows_schema))]
    pub u_plan: Vec<f64>,
    /// The cost J of eq. (16) at the optimum.
    pub cost: f64,
    /// How the QP solve ended.
    pub status: SolveStatus,
    /// Hildreth sweeps performed.
    pub iterations: u32,
    /// Indices of the active constraint rows (u, then Δu, then state and output bounds).
    pub active: Vec<u32>,
    /// Largest constraint violation of the solution (0 when feasible).
    pub violation: f64,
    /// Time spent in the solve step on the server, in nanoseconds.
    pub solve_ns: u64,
    /// For a session with an estimator: the state x̂(k) the step used (predicted over
    /// `lead` when the Measurement asks for it).
    pub state_estimate: Option<Vec<f64>>,
    /// For a session with soft bounds: the largest bound violation the plan accepts, in
    /// the bound's unit (0 when every soft bound holds).
    pub slack: Option<f64>,
    /// For a nonlinear session: the SQP's stationarity residual, the largest entry of
    /// the Lagrangian's gradient in the nodes and forces at the linearisation point with
    /// the QP's multipliers (0 at a KKT point of the nonlinear program).
    pub kkt: Option<f64>,
    /// The zenoh id of the server that computed it (lowercase hex, as zenoh prints it);
    /// absent from a Command computed in process.
    pub server: Option<String>,
}

impl Clone for Command {
    fn clone(&self) -> Self {
        Self {
            seq: self.seq,
            u: self.u.clone(),
            du: self.du.clone(),
            u_plan: self.u_plan.clone(),
            cost: self.cost,
            status: self.status,
            iterations: self.iterations,
            active: self.active.clone(),
            violation: self.violation,
            solve_ns: self.solve_ns,
            state_estimate: self.state_estimate.clone(),
            slack: self.slack,
            kkt: self.kkt,
            server: self.server.clone(),
        }
    }

    /// Field by field, so that a session's copy of its last Command reuses its buffers
    /// from step to step instead of allocating them anew.
    fn clone_from(&mut self, source: &Self) {
        let Self {
            seq,
            u,
            du,
            u_plan,
            cost,
            status,
            iterations,
            active,
            violation,
            solve_ns,
            state_estimate,
            slack,
            kkt,
            server,
        } = source;
        self.seq = *seq;
        self.u.clone_from(u);
        self.du.clone_from(du);
        self.u_plan.clone_from(u_plan);
        self.cost = *cost;
        self.status = *status;
        self.iterations = *iterations;
        self.active.clone_from(active);
        self.violation = *violation;
        self.solve_ns = *solve_ns;
        self.state_estimate.clone_from(state_estimate);
        self.slack = *slack;
        self.kkt = *kkt;
        self.server.clone_from(server);
    }
}

impl Command {
    /// Number of inputs m.
    pub fn n_inputs(&self) -> usize {
        self.u.len()
    }

    /// Number of planned samples (nc).
    pub fn plan_len(&self) -> usize {
        self.u_plan.len() / self.n_inputs().max(1)
    }

    /// The planned inputs of sample k + `offset`, if the plan reaches it.
    pub fn plan_at(&self, offset: usize) -> Option<&[f64]> {
        let m = self.n_inputs().max(1);
        self.u_plan.get(offset * m..(offset + 1) * m)
    }
}

/// A list of numbers written as one number when it holds one.
struct Values<'a>(&'a [f64]);

impl Serialize for Values<'_> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        shape::serialize_values(self.0, serializer)
    }
}

impl Serialize for Command {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct Wire<'a> {
            seq: u64,
            u: Values<'a>,
            du: Values<'a>,
            u_plan: Rows<'a>,
            cost: f64,
            status: SolveStatus,
            iterations: u32,
            active: &'a [u32],
            violation: f64,
            solve_ns: u64,
            #[serde(skip_serializing_if = "Option::is_none")]
            state_estimate: Option<&'a [f64]>,
            #[serde(skip_serializing_if = "Option::is_none")]
            slack: Option<f64>,
            #[serde(skip_serializing_if = "Option::is_none")]
            kkt: Option<f64>,
            #[serde(skip_serializing_if = "Option::is_none")]
            server: Option<&'a str>,
        }
        Wire {
            seq: self.seq,
            u: Values(&self.u),
            du: Values(&self.du),
            u_plan: Rows {
                values: &self.u_plan,
                width: self.u.len(),
            },
            cost: self.cost,
            status: self.status,
            iterations: self.iterations,
            active: &self.active,
            violation: self.violation,
            solve_ns: self.solve_ns,
            state_estimate: self.state_estimate.as_deref(),
            slack: self.slack,
            kkt: self.kkt,
            server: self.server.as_deref(),
        }
        .serialize(serializer)
    }
}

/// The wire form of a [`Command`], before its shapes are checked against each other.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CommandFields {
    seq: u64,
    #[serde(deserialize_with = "shape::deserialize_values")]
    u: Vec<f64>,
    #[serde(deserialize_with = "shape::deserialize_values")]
    du: Vec<f64>,
    #[serde(deserialize_with = "shape::deserialize_rows")]
    u_plan: (Vec<f64>, usize),
    cost: f64,
    status: SolveStatus,
    iterations: u32,
    active: Vec<u32>,
    violation: f64,
    solve_ns: u64,
    #[serde(default)]
    state_estimate: Option<Vec<f64>>,
    #[serde(default)]
    slack: Option<f64>,
    #[serde(default)]
    kkt: Option<f64>,
    #[serde(default)]
    server: Option<String>,
}

impl TryFrom<CommandFields> for Command {
    type Error = String;

    fn try_from(fields: CommandFields) -> Result<Self, Self::Error> {
        let m = fields.u.len();
        let (u_plan, width) = fields.u_plan;
        if m == 0 || fields.du.len() != m || (width != m && !(width == 1 && u_plan.is_empty())) {
            return Err(format!(
                "u, du and each sample of u_plan must have one value per input: u has {m}, du {}, u_plan's rows {width}",
                fields.du.len()
            ));
        }
        Ok(Command {
            seq: fields.seq,
            u: fields.u,
            du: fields.du,
            u_plan,
            cost: fields.cost,
            status: fields.status,
            iterations: fields.iterations,
            active: fields.active,
            violation: fields.violation,
            solve_ns: fields.solve_ns,
            state_estimate: fields.state_estimate,
            slack: fields.slack,
            kkt: fields.kkt,
            server: fields.server,
        })
    }
}

/// The unconstrained receding-horizon gains: Δu(k) = K_y·r(k) − K_mpc·x_aug(k), with
/// x_aug = [Δx(k); y(k)]. An edge agent can run this law locally as a fallback. On the
/// wire a single-input, single-output session has `ky` a number and `kmpc` a list of
/// n + 1; otherwise `ky` is m lists of p and `kmpc` m lists of n + p.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "GainsFields")]
pub struct Gains {
    /// K_y (m × p), the set-point gain, by rows.
    #[cfg_attr(feature = "openapi", schema(schema_with = shape::number_or_rows_schema))]
    pub ky: Vec<Vec<f64>>,
    /// K_mpc (m × (n + p)), the gain on x_aug, by rows.
    #[cfg_attr(feature = "openapi", schema(schema_with = shape::list_or_rows_schema))]
    pub kmpc: Vec<Vec<f64>>,
}

impl Gains {
    /// Whether the session has one input and one output (the wire's scalar form).
    fn is_siso(&self) -> bool {
        self.ky.len() == 1 && self.ky[0].len() == 1 && self.kmpc.len() == 1
    }
}

impl Serialize for Gains {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct Siso<'a> {
            ky: f64,
            kmpc: &'a [f64],
        }
        #[derive(Serialize)]
        struct Mimo<'a> {
            ky: &'a [Vec<f64>],
            kmpc: &'a [Vec<f64>],
        }
        if self.is_siso() {
            Siso {
                ky: self.ky[0][0],
                kmpc: &self.kmpc[0],
            }
            .serialize(serializer)
        } else {
            Mimo {
                ky: &self.ky,
                kmpc: &self.kmpc,
            }
            .serialize(serializer)
        }
    }
}

/// A number, a list (one row) or a list of rows, as read from the wire.
#[derive(Deserialize)]
#[serde(untagged)]
enum Matrix {
    Number(f64),
    Row(Vec<f64>),
    Rows(Vec<Vec<f64>>),
}

impl From<Matrix> for Vec<Vec<f64>> {
    fn from(matrix: Matrix) -> Self {
        match matrix {
            Matrix::Number(value) => vec![vec![value]],
            Matrix::Row(row) => vec![row],
            Matrix::Rows(rows) => rows,
        }
    }
}

/// The wire form of [`Gains`].
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GainsFields {
    ky: Matrix,
    kmpc: Matrix,
}

impl TryFrom<GainsFields> for Gains {
    type Error = &'static str;

    fn try_from(fields: GainsFields) -> Result<Self, Self::Error> {
        let (ky, kmpc): (Vec<Vec<f64>>, Vec<Vec<f64>>) = (fields.ky.into(), fields.kmpc.into());
        if ky.is_empty() || ky.len() != kmpc.len() {
            return Err("ky and kmpc must have one row per input");
        }
        Ok(Gains { ky, kmpc })
    }
}

/// What the service knows of a configured session.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionInfo {
    /// The session id.
    pub id: String,
    /// The configuration, with all defaults filled in.
    pub config: SessionConfig,
    /// The unconstrained gains.
    pub gains: Gains,
    /// Spectral radius of the unconstrained closed loop A − B·K_mpc (< 1: stable), or
    /// null when it could not be computed.
    pub spectral_radius: Option<f64>,
    /// Warnings about the configuration, e.g. an unstable unconstrained loop.
    pub warnings: Vec<String>,
}

/// The machine-readable reason of an error reply.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The payload could not be decoded (not JSON, wrong types, unknown fields).
    BadRequest,
    /// The Measurement decoded but does not fit the session (length, non-finite values).
    BadMeasurement,
    /// The configuration is invalid.
    BadConfig,
    /// The session id does not match `[A-Za-z0-9_-]{1,64}`.
    BadSessionId,
    /// No session has this id.
    UnknownSession,
    /// The Measurement's seq is older than the last one answered.
    StaleMeasurement,
    /// The payload is over the size limit and was not parsed.
    PayloadTooLarge,
    /// A fault of the service itself (e.g. the store could not be written).
    Internal,
    /// HTTP only: the admin API needs `Authorization: Bearer <token>`.
    Unauthorized,
    /// A new or larger session would exceed the server's session quota (`--max-sessions`)
    /// or its session memory budget (`--session-memory-mib`); nothing was changed.
    QuotaExceeded,
    /// The session is stepped faster than its limit (`--step-rate-factor` / ts, with
    /// `--step-burst`); the step was not solved.
    RateLimited,
    /// HTTP only, in a cluster: another server owns the session and answers its steps;
    /// the message names it. Nothing was solved.
    NotOwner,
    /// In a cluster: a config write is persisted on the server that took it, but not
    /// every live server confirmed it in time; write it again (writes are idempotent).
    ReplicationIncomplete,
    /// One sample of the configured session (a nonlinear one: its feedback and its next
    /// preparation) takes this server more than half the sample period; nothing was
    /// changed.
    TooSlow,
}

impl ErrorCode {
    /// Every code, in a fixed order.
    pub const ALL: [ErrorCode; 14] = [
        ErrorCode::BadRequest,
        ErrorCode::BadMeasurement,
        ErrorCode::BadConfig,
        ErrorCode::BadSessionId,
        ErrorCode::UnknownSession,
        ErrorCode::StaleMeasurement,
        ErrorCode::PayloadTooLarge,
        ErrorCode::Internal,
        ErrorCode::Unauthorized,
        ErrorCode::QuotaExceeded,
        ErrorCode::RateLimited,
        ErrorCode::NotOwner,
        ErrorCode::ReplicationIncomplete,
        ErrorCode::TooSlow,
    ];

    /// The code as written on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::BadMeasurement => "bad_measurement",
            ErrorCode::BadConfig => "bad_config",
            ErrorCode::BadSessionId => "bad_session_id",
            ErrorCode::UnknownSession => "unknown_session",
            ErrorCode::StaleMeasurement => "stale_measurement",
            ErrorCode::PayloadTooLarge => "payload_too_large",
            ErrorCode::Internal => "internal",
            ErrorCode::Unauthorized => "unauthorized",
            ErrorCode::QuotaExceeded => "quota_exceeded",
            ErrorCode::RateLimited => "rate_limited",
            ErrorCode::NotOwner => "not_owner",
            ErrorCode::ReplicationIncomplete => "replication_incomplete",
            ErrorCode::TooSlow => "too_slow",
        }
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str(self.as_str())
    }
}

/// An error reply: `{"seq": 42 | null, "error": {"code": "...", "message": "..."}}`.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorReply {
    /// The seq of the Measurement refused, when it could be read.
    pub seq: Option<u64>,
    /// What went wrong.
    pub error: ErrorBody,
}

/// The body of an [`ErrorReply`].
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorBody {
    /// The machine-readable reason.
    pub code: ErrorCode,
    /// What was wrong, in words, e.g. "state must hold 4 finite numbers, got 3".
    pub message: String,
}

impl ErrorReply {
    /// An error reply with `code` and `message`.
    pub fn new(seq: Option<u64>, code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            seq,
            error: ErrorBody {
                code,
                message: message.into(),
            },
        }
    }
}

/// Live statistics of a session, as shown by the admin API.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SessionStats {
    /// Steps answered since the server started (or the session was created).
    pub steps: u64,
    /// Measurements refused.
    pub errors: u64,
    /// The last Command sent.
    pub last_command: Option<Command>,
    /// Median solve time over the recent steps, in ns.
    pub solve_ns_p50: Option<u64>,
    /// 99th percentile of the solve time over the recent steps, in ns.
    pub solve_ns_p99: Option<u64>,
    /// What the session's steps came to, by code and status.
    #[serde(flatten)]
    pub activity: SessionActivity,
    /// For a session with an estimator: how its Kalman filter's innovations compare
    /// with what it expects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub innovation: Option<InnovationStats>,
}

/// `{"samples": 100, "nis": [1.02, 0.97]}`: each measured value's mean normalised
/// innovation squared ν²/S over the filter's last samples, in the order of
/// `estimator.measured`. Expected 1; beyond a factor 3 either way, the session's
/// warnings name the state (its `measurement_noise` or the model is wrong).
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InnovationStats {
    /// The samples averaged (at most 100; a verdict needs all 100).
    pub samples: u32,
    /// The mean NIS of each measured value.
    pub nis: Vec<f64>,
}

/// A session's steps by outcome, in its statistics and in the session list.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SessionActivity {
    /// Measurements refused, by error code (codes never seen are left out).
    #[serde(default)]
    pub errors_by_code: BTreeMap<String, u64>,
    /// Steps answered, by solve status (statuses never seen are left out).
    #[serde(default)]
    pub statuses: BTreeMap<String, u64>,
    /// Seconds since the last step was answered, if one was.
    #[serde(default)]
    pub last_step_age_s: Option<f64>,
}

/// `GET /api/v1/sessions/{id}`: the SessionInfo plus live statistics.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionStatus {
    /// What `configure` returned.
    #[serde(flatten)]
    pub info: SessionInfo,
    /// Live statistics.
    pub stats: SessionStats,
    /// The zenoh id of the server that answers the session's steps.
    pub owner: String,
}

/// One entry of `GET /api/v1/sessions`.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionListEntry {
    /// The session id.
    pub id: String,
    /// Steps answered.
    pub steps: u64,
    /// Measurements refused.
    pub errors: u64,
    /// What the session's steps came to, by code and status.
    #[serde(flatten)]
    pub activity: SessionActivity,
    /// The spectral radius of the unconstrained closed loop A − B·K_mpc, if computed.
    #[serde(default)]
    pub spectral_radius: Option<f64>,
    /// The configuration's warnings.
    #[serde(default)]
    pub warnings: Vec<String>,
    /// The zenoh id of the server that answers the session's steps.
    #[serde(default)]
    pub owner: String,
}

/// `GET /api/v1/sessions`.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionList {
    /// The sessions, ordered by id.
    pub sessions: Vec<SessionListEntry>,
}

/// `GET /api/v1/cluster`: this server and the live servers of its prefix as it sees
/// them. Ids are zenoh ids as zenoh prints them (lowercase hex).
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClusterView {
    /// This server's zenoh id.
    #[serde(rename = "self")]
    pub self_id: String,
    /// The live servers, ordered by id, this one included.
    pub servers: Vec<ClusterServer>,
}

/// One live server of a [`ClusterView`].
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClusterServer {
    /// Its zenoh id.
    pub id: String,
    /// How many sessions it owns.
    pub sessions: usize,
}

/// What a server tells the others of a config write, on the cluster's replication key:
/// the session's config after the write (`None` for a delete, which leaves a
/// tombstone), the write's HLC timestamp, which orders concurrent writes (the last
/// writer wins), and whether it was a tune, which keeps a running controller's memory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigRecord {
    /// The session id.
    pub id: String,
    /// The config, with defaults filled in; `None` once deleted.
    pub config: Option<crate::SessionConfig>,
    /// The zenoh HLC timestamp of the write, as zenoh prints it (`<ntp64>/<id>`).
    pub stamp: String,
    /// Whether the write was a tune.
    #[serde(default)]
    pub tune: bool,
}

/// A server's acknowledgement of a [`ConfigRecord`]: it holds the record, or a later
/// one, in its store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigAck {
    /// The acknowledging server's zenoh id.
    pub server: String,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::decode_json;
    use crate::limits::MAX_PAYLOAD_BYTES;
    use serde::de::DeserializeOwned;

    fn round_trip<T: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug>(text: &str) -> T {
        let value: T = decode_json(text.as_bytes(), MAX_PAYLOAD_BYTES).expect("decodes");
        let encoded = serde_json::to_vec(&value).expect("encodes");
        let again: T = decode_json(&encoded, MAX_PAYLOAD_BYTES).expect("decodes again");
        assert_eq!(again, value);
        value
    }

    #[test]
    fn measured_values_replace_the_state_and_the_command_reports_the_estimate() {
        let m: Measurement = round_trip(r#"{"seq": 7, "measured": [0.0213, 0.0015], "reference": 1.0}"#);
        assert!(m.state.is_empty());
        assert_eq!(m.measured, Some(vec![0.0213, 0.0015]));
        let text = serde_json::to_string(&m).expect("encodes");
        assert_eq!(text, r#"{"seq":7,"measured":[0.0213,0.0015],"reference":1.0}"#);
        let c: Command = round_trip(
            r#"{"seq": 7, "u": 1.5, "du": 0.5, "u_plan": [1.5, 2.0, 2.0], "cost": 1.0, "status": "optimal",
                "iterations": 2, "active": [6], "violation": 0.0, "solve_ns": 400,
                "state_estimate": [0.0213, 0.1, 0.0015, -0.2], "slack": 0.003}"#,
        );
        assert_eq!(c.state_estimate.as_deref(), Some(&[0.0213, 0.1, 0.0015, -0.2][..]));
        assert_eq!(c.slack, Some(0.003));
    }

    #[test]
    fn measurement_round_trips_in_both_reference_forms() {
        let m: Measurement =
            round_trip(r#"{"seq": 42, "t": 4.2, "state": [0.1, 0, 0.02, 0], "reference": 1.0, "u_applied": 3.1}"#);
        assert_eq!(m.reference, ReferenceValue::SetPoint(1.0));
        assert_eq!(m.u_applied, Some(vec![3.1]));
        let m: Measurement = round_trip(r#"{"seq": 1, "state": [0, 0, 0, 0], "reference": [1, 1, 1]}"#);
        assert_eq!(m.reference, ReferenceValue::List(vec![1.0; 3]));
        assert_eq!(m.t, None);
    }

    #[test]
    fn number_and_list_shapes_are_read_by_their_first_token() {
        let reference = |text: &str| serde_json::from_str::<ReferenceValue>(text);
        assert_eq!(reference("-2").expect("an integer"), ReferenceValue::SetPoint(-2.0));
        assert_eq!(
            reference("18446744073709551615").expect("a u64"),
            ReferenceValue::SetPoint(u64::MAX as f64)
        );
        assert_eq!(reference("[]").expect("empty"), ReferenceValue::List(Vec::new()));
        assert_eq!(
            reference("[[1], [2.5]]").expect("rows"),
            ReferenceValue::Rows(vec![vec![1.0], vec![2.5]])
        );
        for refused in [
            "[1, [2]]",
            "[[1], 2]",
            "\"1\"",
            "null",
            "{}",
            "[true]",
            "[[1], [\"x\"]]",
            "[[[1]]]",
        ] {
            assert!(reference(refused).is_err(), "{refused} is not a reference");
        }
        let applied = |text: &str| {
            decode_json::<Measurement>(
                format!(r#"{{"seq": 1, "state": [0], "reference": 0, "u_applied": {text}}}"#).as_bytes(),
                MAX_PAYLOAD_BYTES,
            )
            .map(|m| m.u_applied)
        };
        assert_eq!(applied("3").expect("an integer"), Some(vec![3.0]));
        assert_eq!(applied("[1, -2.5]").expect("a list"), Some(vec![1.0, -2.5]));
        for refused in ["[[1]]", "\"3\"", "null", "[1, null]"] {
            let error = applied(refused).expect_err(refused).to_string();
            assert!(error.contains("u_applied"), "{refused}: {error}");
        }
        let plan = |text: &str| {
            decode_json::<Command>(
                format!(
                    r#"{{"seq": 1, "u": 1, "du": 0, "u_plan": {text}, "cost": 0, "status": "optimal",
                        "iterations": 0, "active": [], "violation": 0, "solve_ns": 0}}"#
                )
                .as_bytes(),
                MAX_PAYLOAD_BYTES,
            )
            .map(|command| command.u_plan)
        };
        assert_eq!(plan("[1, 2]").expect("a list"), vec![1.0, 2.0]);
        assert_eq!(plan("[]").expect("empty"), Vec::<f64>::new());
        for refused in ["1", "[[1], [2, 3]]", "[1, [2]]", "[[[1]]]"] {
            let error = plan(refused).expect_err(refused).to_string();
            assert!(error.contains("u_plan"), "{refused}: {error}");
        }
    }

    #[test]
    fn a_command_cloned_into_another_equals_its_source() {
        let first: Command = round_trip(
            r#"{"seq": 2, "u": [1, 2], "du": [0.5, 0], "u_plan": [[1, 2], [1.5, 2]], "cost": 1.0,
                "status": "unconstrained", "iterations": 0, "active": [3], "violation": 0.0, "solve_ns": 1,
                "state_estimate": [0.5], "server": "ab"}"#,
        );
        let second: Command = round_trip(
            r#"{"seq": 3, "u": 1, "du": 0.5, "u_plan": [1, 1.5, 2], "cost": 2.0, "status": "optimal",
                "iterations": 4, "active": [], "violation": 0.1, "solve_ns": 7, "slack": 0.2, "kkt": 1e-9}"#,
        );
        let mut copy = first.clone();
        assert_eq!(copy, first);
        copy.clone_from(&second);
        assert_eq!(copy, second);
        copy.clone_from(&first);
        assert_eq!(copy, first);
    }

    #[test]
    fn a_single_input_measurement_is_written_as_before() {
        let m = Measurement::new(3, vec![0.0, 1.5], 2.0).with_u_applied(0.5);
        assert_eq!(
            serde_json::to_string(&m).expect("encodes"),
            r#"{"seq":3,"state":[0.0,1.5],"reference":2.0,"u_applied":0.5}"#
        );
    }

    #[test]
    fn several_inputs_and_outputs_take_lists() {
        let m: Measurement =
            round_trip(r#"{"seq": 2, "state": [0, 0], "reference": [[1, 0], [1, 0.5]], "u_applied": [0.5, -1]}"#);
        assert_eq!(m.reference, ReferenceValue::Rows(vec![vec![1.0, 0.0], vec![1.0, 0.5]]));
        assert_eq!(m.u_applied, Some(vec![0.5, -1.0]));
        let c: Command = round_trip(
            r#"{"seq": 2, "u": [1, 2], "du": [0.5, 0], "u_plan": [[1, 2], [1.5, 2], [2, 2]], "cost": 1.0,
                "status": "unconstrained", "iterations": 0, "active": [], "violation": 0.0, "solve_ns": 1}"#,
        );
        assert_eq!(c.plan_at(1), Some(&[1.5, 2.0][..]));
        assert_eq!(c.plan_len(), 3);
        let encoded = serde_json::to_value(&c).expect("encodes");
        assert_eq!(encoded["u_plan"][2][0], 2.0);
        let mismatched = r#"{"seq": 2, "u": [1, 2], "du": [0.5, 0], "u_plan": [[1], [1.5]], "cost": 1.0,
                "status": "unconstrained", "iterations": 0, "active": [], "violation": 0.0, "solve_ns": 1}"#;
        assert!(decode_json::<Command>(mismatched.as_bytes(), MAX_PAYLOAD_BYTES).is_err());
        let gains: Gains = round_trip(r#"{"ky": [[1, 0], [0, 2]], "kmpc": [[1, 2, 3], [4, 5, 6]]}"#);
        assert_eq!(gains.ky[1], vec![0.0, 2.0]);
    }

    #[test]
    fn command_round_trips() {
        let c: Command = round_trip(
            r#"{"seq": 42, "u": 3.4, "du": 0.3, "u_plan": [3.4, 3.9, 4.1], "cost": 1.23, "status": "optimal",
                "iterations": 4, "active": [0, 3], "violation": 0.0, "solve_ns": 800}"#,
        );
        assert_eq!(c.status, SolveStatus::Optimal);
        assert_eq!(c.u, vec![3.4]);
        assert_eq!(
            serde_json::to_string(&c).expect("encodes"),
            r#"{"seq":42,"u":3.4,"du":0.3,"u_plan":[3.4,3.9,4.1],"cost":1.23,"status":"optimal","iterations":4,"active":[0,3],"violation":0.0,"solve_ns":800}"#
        );
        assert_eq!(
            serde_json::to_value(SolveStatus::IterationLimit).expect("encodes"),
            "iteration_limit"
        );
    }

    #[test]
    fn session_info_round_trips() {
        let info: SessionInfo = round_trip(
            r#"{"id": "cart-1", "config": {}, "gains": {"ky": -14.1, "kmpc": [1, 2, 3, 4, -14.1]},
                "spectral_radius": 0.82, "warnings": []}"#,
        );
        assert_eq!(info.config, SessionConfig::default());
        assert_eq!(info.gains.ky, vec![vec![-14.1]]);
        let encoded = serde_json::to_string(&info.gains).expect("encodes");
        assert_eq!(encoded, r#"{"ky":-14.1,"kmpc":[1.0,2.0,3.0,4.0,-14.1]}"#);
    }

    #[test]
    fn error_reply_round_trips_and_writes_null_seq() {
        let e: ErrorReply = round_trip(r#"{"seq": null, "error": {"code": "bad_request", "message": "not JSON"}}"#);
        assert_eq!(e.error.code, ErrorCode::BadRequest);
        let text = serde_json::to_string(&ErrorReply::new(None, ErrorCode::Internal, "x")).expect("encodes");
        assert_eq!(text, r#"{"seq":null,"error":{"code":"internal","message":"x"}}"#);
        for code in ErrorCode::ALL {
            assert_eq!(serde_json::to_value(code).expect("encodes"), code.as_str());
        }
    }

    #[test]
    fn session_status_flattens_the_info() {
        let status = SessionStatus {
            info: SessionInfo {
                id: "a".into(),
                config: SessionConfig::default(),
                gains: Gains {
                    ky: vec![vec![1.0]],
                    kmpc: vec![vec![1.0, 2.0]],
                },
                spectral_radius: None,
                warnings: vec![],
            },
            stats: SessionStats::default(),
            owner: "4f2a".into(),
        };
        let value = serde_json::to_value(&status).expect("encodes");
        assert_eq!(value["id"], "a");
        assert_eq!(value["owner"], "4f2a");
        assert_eq!(value["stats"]["steps"], 0);
        let again: SessionStatus = serde_json::from_value(value).expect("decodes");
        assert_eq!(again, status);
    }

    #[test]
    fn unknown_measurement_fields_are_refused() {
        let error = decode_json::<Measurement>(
            br#"{"seq": 1, "state": [], "reference": 0, "extra": 1}"#,
            MAX_PAYLOAD_BYTES,
        )
        .expect_err("unknown field");
        assert!(error.to_string().contains("extra"));
    }
}
