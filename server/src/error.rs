//! The service's errors, each with its wire code.

use zmpc_control::{ConfigError, StepError};
use zmpc_proto::{DecodeError, ErrorCode, ErrorReply, KeyError};

/// Why the service refused a request. Every variant maps to one [`ErrorCode`].
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The payload could not be decoded.
    #[error("cannot decode {what}: {source}")]
    BadRequest {
        /// What was being decoded, e.g. "Measurement".
        what: &'static str,
        /// The decoder's reason, naming the field.
        source: DecodeError,
    },
    /// The payload is over the limit; it was not parsed.
    #[error("payload of {size} bytes exceeds the limit of {limit} bytes")]
    PayloadTooLarge {
        /// Size of the payload, in bytes.
        size: usize,
        /// The limit, in bytes.
        limit: usize,
    },
    /// The Measurement does not fit the session.
    #[error("{0}")]
    BadMeasurement(StepError),
    /// The configuration is invalid.
    #[error("{0}")]
    BadConfig(ConfigError),
    /// The session id is malformed.
    #[error("{0}")]
    BadSessionId(KeyError),
    /// No session with this id.
    #[error("no session {0:?}")]
    UnknownSession(String),
    /// The seq is older than the last one answered.
    #[error("seq {seq} is older than the last answered seq {last}")]
    StaleMeasurement {
        /// The refused seq.
        seq: u64,
        /// The last answered seq.
        last: u64,
    },
    /// The service itself failed; the details are logged, not sent.
    #[error("internal error")]
    Internal(String),
}

impl ServiceError {
    /// The wire code.
    pub fn code(&self) -> ErrorCode {
        match self {
            ServiceError::BadRequest { .. } => ErrorCode::BadRequest,
            ServiceError::PayloadTooLarge { .. } => ErrorCode::PayloadTooLarge,
            ServiceError::BadMeasurement(_) => ErrorCode::BadMeasurement,
            ServiceError::BadConfig(_) => ErrorCode::BadConfig,
            ServiceError::BadSessionId(_) => ErrorCode::BadSessionId,
            ServiceError::UnknownSession(_) => ErrorCode::UnknownSession,
            ServiceError::StaleMeasurement { .. } => ErrorCode::StaleMeasurement,
            ServiceError::Internal(_) => ErrorCode::Internal,
        }
    }

    /// A decode failure of `what`, with oversize payloads reported as such.
    pub fn decode(what: &'static str, source: DecodeError) -> Self {
        match source {
            DecodeError::TooLarge { size, limit } => ServiceError::PayloadTooLarge { size, limit },
            source => ServiceError::BadRequest { what, source },
        }
    }

    /// The error reply sent on the wire. Internal details are not included.
    pub fn reply(&self, seq: Option<u64>) -> ErrorReply {
        if let ServiceError::Internal(details) = self {
            tracing::error!(%details, "internal error");
        }
        ErrorReply::new(seq, self.code(), self.to_string())
    }
}
