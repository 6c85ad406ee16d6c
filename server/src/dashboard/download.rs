//! A session's recording as a file: `GET /api/v1/sessions/{id}/recording`, MCAP by
//! default or CSV with `?format=csv`.

use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use zmpc_proto::DecodeError;

use crate::error::{Refused, ServiceError};

use super::DashboardState;

/// The query of a recording download.
#[derive(Debug, Deserialize)]
pub(super) struct RecordingQuery {
    format: Option<String>,
}

/// `GET /api/v1/sessions/{id}/recording?format=mcap|csv` (mcap by default).
pub(super) async fn recording(
    State(state): State<DashboardState>,
    Path(id): Path<String>,
    Query(query): Query<RecordingQuery>,
) -> Result<Response, Refused> {
    let csv = match query.format.as_deref() {
        None | Some("mcap") => false,
        Some("csv") => true,
        Some(other) => {
            return Err(ServiceError::BadRequest {
                what: "the recording query",
                source: DecodeError::Invalid {
                    path: "format".to_string(),
                    reason: format!("{other:?} is neither `mcap` nor `csv`"),
                },
            }
            .into());
        }
    };
    let recording = state.registry.recording(&id)?;
    let written = tokio::task::spawn_blocking(move || {
        if csv {
            let mut out = Vec::new();
            recording
                .write_csv(&mut out)
                .map(|()| out)
                .map_err(|error| error.to_string())
        } else {
            recording
                .write_mcap(std::io::Cursor::new(Vec::new()))
                .map(std::io::Cursor::into_inner)
                .map_err(|error| error.to_string())
        }
    })
    .await
    .map_err(|error| ServiceError::Internal(error.to_string()))?
    .map_err(ServiceError::Internal)?;
    let (content_type, extension) = if csv {
        ("text/csv; charset=utf-8", "csv")
    } else {
        ("application/octet-stream", "mcap")
    };
    Ok((
        [
            (header::CONTENT_TYPE, content_type.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{id}.{extension}\""),
            ),
        ],
        written,
    )
        .into_response())
}
