//! The service's errors, each with its wire code.

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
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
    /// One sample of the configured session takes this server more than half its
    /// sample period; nothing was changed.
    #[error(
        "one sample of this session (its feedback and its next preparation) takes {} ms on this server, \
         more than half its sample period: {} ms; shorten the horizon, lower iterations or substeps, \
         or simplify the model",
        milliseconds(*measured),
        milliseconds(*allowed)
    )]
    TooSlow {
        /// The least time of the rehearsed samples.
        measured: Duration,
        /// Half the sample period.
        allowed: Duration,
    },
    /// Accepting the config would exceed a quota of the server; nothing was changed.
    #[error("{0}")]
    QuotaExceeded(String),
    /// The session is stepped faster than its limit; the step was not solved.
    #[error(
        "session steps at most {per_second:.1} times per second with {burst} more back to back; \
         retry in {} ms",
        retry_after.as_millis().max(1)
    )]
    RateLimited {
        /// The average rate admitted.
        per_second: f64,
        /// The steps admitted back to back above it.
        burst: u32,
        /// How long until a step is admitted again.
        retry_after: Duration,
    },
    /// HTTP step in a cluster: another server owns the session.
    #[error("server {owner} owns session {id:?} and answers its steps; this server is {this}")]
    NotOwner {
        /// The session.
        id: String,
        /// Its owner's zenoh id.
        owner: String,
        /// This server's zenoh id.
        this: String,
    },
    /// A config write is persisted here but not confirmed by every live server in time.
    #[error(
        "the write is stored on this server and {acknowledged} other(s), but {missing} did not confirm it \
         within {timeout_ms} ms; write it again"
    )]
    ReplicationIncomplete {
        /// How many other servers confirmed it.
        acknowledged: usize,
        /// The live servers that did not, by zenoh id.
        missing: String,
        /// How long the write waited.
        timeout_ms: u128,
    },
    /// An admin route without the admin token.
    #[error("this route needs Authorization: Bearer <admin token>")]
    Unauthorized,
    /// The service itself failed; the details are logged, not sent.
    #[error("internal error")]
    Internal(String),
}

/// A duration in milliseconds, to three significant digits at least (0.412, 12.3).
fn milliseconds(duration: Duration) -> String {
    let ms = duration.as_secs_f64() * 1e3;
    if ms >= 10.0 {
        format!("{ms:.1}")
    } else {
        format!("{ms:.3}")
    }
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
            ServiceError::QuotaExceeded(_) => ErrorCode::QuotaExceeded,
            ServiceError::TooSlow { .. } => ErrorCode::TooSlow,
            ServiceError::RateLimited { .. } => ErrorCode::RateLimited,
            ServiceError::NotOwner { .. } => ErrorCode::NotOwner,
            ServiceError::ReplicationIncomplete { .. } => ErrorCode::ReplicationIncomplete,
            ServiceError::Unauthorized => ErrorCode::Unauthorized,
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
        ErrorReply::new(seq, self.code(), self.to_string())
    }

    /// The details of an internal error, which are logged and never sent.
    pub fn internal_details(&self) -> Option<&str> {
        match self {
            ServiceError::Internal(details) => Some(details),
            _ => None,
        }
    }
}

/// A refused request: the error, with the seq of the refused Measurement when it could
/// be read, as every interface answers it.
#[derive(Debug, thiserror::Error)]
#[error("{error}")]
pub struct Refused {
    /// The seq of the refused Measurement, when known.
    pub seq: Option<u64>,
    /// Why it was refused.
    pub error: ServiceError,
}

impl From<ServiceError> for Refused {
    fn from(error: ServiceError) -> Self {
        Self { seq: None, error }
    }
}

impl Refused {
    /// The error reply sent on the wire.
    pub fn reply(&self) -> ErrorReply {
        self.error.reply(self.seq)
    }

    /// The HTTP status of the refusal.
    pub fn status(&self) -> StatusCode {
        match self.error.code() {
            ErrorCode::BadRequest | ErrorCode::BadMeasurement | ErrorCode::BadConfig | ErrorCode::BadSessionId => {
                StatusCode::BAD_REQUEST
            }
            ErrorCode::UnknownSession => StatusCode::NOT_FOUND,
            ErrorCode::StaleMeasurement => StatusCode::CONFLICT,
            ErrorCode::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ErrorCode::Unauthorized => StatusCode::UNAUTHORIZED,
            ErrorCode::QuotaExceeded => StatusCode::FORBIDDEN,
            ErrorCode::TooSlow => StatusCode::UNPROCESSABLE_ENTITY,
            ErrorCode::RateLimited => StatusCode::TOO_MANY_REQUESTS,
            ErrorCode::NotOwner => StatusCode::MISDIRECTED_REQUEST,
            ErrorCode::ReplicationIncomplete => StatusCode::SERVICE_UNAVAILABLE,
            ErrorCode::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// Logs the refusal where it is answered: internal errors with their details, the
    /// others (a client's mistake, not the server's) at debug level.
    pub fn log(&self, interface: &'static str, session: &str) {
        match self.error.internal_details() {
            Some(details) => tracing::error!(interface, session, details, "internal error"),
            None => tracing::debug!(
                interface,
                session,
                seq = ?self.seq,
                code = %self.error.code(),
                error = %self.error,
                "request refused"
            ),
        }
    }
}

/// Answered with its status and the ErrorReply JSON. The refusal itself rides along in
/// the response's extensions, for the logging middleware.
impl IntoResponse for Refused {
    fn into_response(self) -> Response {
        let mut response = (self.status(), Json(self.reply())).into_response();
        let headers = response.headers_mut();
        match &self.error {
            ServiceError::RateLimited { retry_after, .. } => {
                // Whole seconds, as HTTP has them; the message has the milliseconds.
                let seconds = retry_after.as_secs() + u64::from(retry_after.subsec_nanos() > 0);
                headers.insert(header::RETRY_AFTER, HeaderValue::from(seconds));
            }
            ServiceError::Unauthorized => {
                headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            _ => {}
        }
        response.extensions_mut().insert(Arc::new(self));
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limited_answers_429_with_retry_after_in_whole_seconds() {
        for (retry_after, seconds) in [(Duration::from_millis(10), "1"), (Duration::from_millis(2500), "3")] {
            let refused = Refused {
                seq: Some(4),
                error: ServiceError::RateLimited {
                    per_second: 100.0,
                    burst: 1000,
                    retry_after,
                },
            };
            assert_eq!(refused.reply().error.code, ErrorCode::RateLimited);
            assert!(refused.error.to_string().contains("100.0 times per second"));
            let response = refused.into_response();
            assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
            assert_eq!(response.headers()[axum::http::header::RETRY_AFTER], seconds);
        }
        let quota = Refused::from(ServiceError::QuotaExceeded("full".to_string())).into_response();
        assert_eq!(quota.status(), StatusCode::FORBIDDEN);
        assert!(quota.headers().get(axum::http::header::RETRY_AFTER).is_none());
    }
}
