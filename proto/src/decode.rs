//! Decoding bytes into typed values.

use serde::de::DeserializeOwned;

/// Why a payload could not be decoded into the expected message.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DecodeError {
    /// The payload is larger than [`crate::limits::MAX_PAYLOAD_BYTES`]; it was not parsed.
    #[error("payload of {size} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        /// Size of the rejected payload in bytes.
        size: usize,
        /// The limit in force, in bytes.
        limit: usize,
    },
    /// The payload is not valid JSON for the expected type. `path` names the field
    /// where decoding failed (`.` when the problem is at the top level).
    #[error("{path}: {reason}")]
    Invalid {
        /// Dotted path of the offending field, e.g. `constraints.du`.
        path: String,
        /// What serde reported, e.g. "unknown field `foo`, expected one of ...".
        reason: String,
    },
}

/// Decodes `bytes` as JSON into `T`, refusing payloads over `limit` bytes unparsed.
pub fn decode_json<T: DeserializeOwned>(bytes: &[u8], limit: usize) -> Result<T, DecodeError> {
    if bytes.len() > limit {
        return Err(DecodeError::TooLarge {
            size: bytes.len(),
            limit,
        });
    }
    // The path is tracked only for a payload that fails: tracking it costs half again
    // the decode of every valid one (docs/benchmarks-analysis.md), and a failing payload decodes
    // the same way twice.
    if let Ok(value) = serde_json::from_slice(bytes) {
        return Ok(value);
    }
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    let value: T = serde_path_to_error::deserialize(&mut deserializer).map_err(|error| DecodeError::Invalid {
        path: error.path().to_string(),
        reason: error.inner().to_string(),
    })?;
    deserializer.end().map_err(|error| DecodeError::Invalid {
        path: ".".to_string(),
        reason: error.to_string(),
    })?;
    Ok(value)
}
