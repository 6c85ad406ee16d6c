//! The messages exchanged with the service over Zenoh and HTTP (JSON).
//!
//! See `docs/protocol.md` for the key space and examples.

use serde::{Deserialize, Serialize};

use crate::config::SessionConfig;

/// One sample from a cart: `{"seq": 42, "t": 4.2, "state": [x, xdot, theta, thetadot],
/// "reference": 1.0 | [np values], "u_applied": 3.1}`.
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
    /// The measured plant state x(k), in the plant's units.
    pub state: Vec<f64>,
    /// The set-point r(k), or a preview r(k+1..k+np).
    pub reference: ReferenceValue,
    /// The force actually applied over the last period, in N, when it differs from the
    /// last command (clipped at the edge, or a fallback). Replaces the controller's u(k−1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u_applied: Option<f64>,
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
    /// assert_eq!(measurement.u_applied, Some(3.5));
    /// ```
    pub fn new(seq: u64, state: Vec<f64>, reference: impl Into<ReferenceValue>) -> Self {
        Self {
            seq,
            t: None,
            state,
            reference: reference.into(),
            u_applied: None,
            lead: None,
        }
    }

    /// Sets the force applied over the last period, in N.
    #[must_use]
    pub fn with_u_applied(mut self, u_applied: f64) -> Self {
        self.u_applied = Some(u_applied);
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

/// A set-point held over the window, or a preview of np future set-points.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ReferenceValue {
    /// r(k), held constant over the prediction window.
    SetPoint(f64),
    /// r(k+1..k+np).
    Preview(Vec<f64>),
}

impl From<f64> for ReferenceValue {
    fn from(set_point: f64) -> Self {
        ReferenceValue::SetPoint(set_point)
    }
}

impl From<Vec<f64>> for ReferenceValue {
    fn from(preview: Vec<f64>) -> Self {
        ReferenceValue::Preview(preview)
    }
}

impl From<&[f64]> for ReferenceValue {
    fn from(preview: &[f64]) -> Self {
        ReferenceValue::Preview(preview.to_vec())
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

/// The controller's answer to one Measurement.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Command {
    /// The seq of the Measurement answered.
    pub seq: u64,
    /// The force to apply over the next period, in N. Always finite.
    pub u: f64,
    /// The move Δu(k) = u(k) − u(k−1), in N.
    pub du: f64,
    /// The planned forces u(k..k+nc−1): when a command is lost, the edge applies the
    /// next element (packetized predictive control).
    pub u_plan: Vec<f64>,
    /// The cost J of eq. (16) at the optimum.
    pub cost: f64,
    /// How the QP solve ended.
    pub status: SolveStatus,
    /// Hildreth sweeps performed.
    pub iterations: u32,
    /// Indices of the active constraint rows (u, then Δu, then state bounds).
    pub active: Vec<u32>,
    /// Largest constraint violation of the solution (0 when feasible).
    pub violation: f64,
    /// Time spent in the solve step on the server, in nanoseconds.
    pub solve_ns: u64,
}

/// The unconstrained receding-horizon gains: Δu(k) = ky·r(k) − kmpc·x_aug(k), with
/// x_aug = [Δx(k); y(k)]. An edge agent can run this law locally as a fallback.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// K_y, the set-point gain.
    pub ky: f64,
    /// K_mpc, the gain on x_aug (n + 1 entries).
    pub kmpc: Vec<f64>,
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
}

impl ErrorCode {
    /// Every code, in a fixed order.
    pub const ALL: [ErrorCode; 11] = [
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
}

/// `GET /api/v1/sessions`.
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionList {
    /// The sessions, ordered by id.
    pub sessions: Vec<SessionListEntry>,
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
    fn measurement_round_trips_in_both_reference_forms() {
        let m: Measurement =
            round_trip(r#"{"seq": 42, "t": 4.2, "state": [0.1, 0, 0.02, 0], "reference": 1.0, "u_applied": 3.1}"#);
        assert_eq!(m.reference, ReferenceValue::SetPoint(1.0));
        assert_eq!(m.u_applied, Some(3.1));
        let m: Measurement = round_trip(r#"{"seq": 1, "state": [0, 0, 0, 0], "reference": [1, 1, 1]}"#);
        assert_eq!(m.reference, ReferenceValue::Preview(vec![1.0; 3]));
        assert_eq!(m.t, None);
    }

    #[test]
    fn command_round_trips() {
        let c: Command = round_trip(
            r#"{"seq": 42, "u": 3.4, "du": 0.3, "u_plan": [3.4, 3.9, 4.1], "cost": 1.23, "status": "optimal",
                "iterations": 4, "active": [0, 3], "violation": 0.0, "solve_ns": 800}"#,
        );
        assert_eq!(c.status, SolveStatus::Optimal);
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
                    ky: 1.0,
                    kmpc: vec![1.0],
                },
                spectral_radius: None,
                warnings: vec![],
            },
            stats: SessionStats::default(),
        };
        let value = serde_json::to_value(&status).expect("encodes");
        assert_eq!(value["id"], "a");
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
