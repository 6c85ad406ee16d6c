//! The dashboard in the browser and what it reads: the pages, the login that sets the
//! token cookie, the live view of a session (Server-Sent Events), and its recording.
//!
//! | route | does |
//! |---|---|
//! | `GET /` | the sessions at a glance |
//! | `GET /sessions/{id}` | one session: live plots, its config, a form to tune or replace it |
//! | `GET /assets/{file}` | the pages' script and style, compiled into the binary |
//! | `GET /login`, `POST /login` | a form that takes the admin token and sets it as a cookie |
//! | `POST /logout` | clears the cookie |
//! | `GET /api/v1/sessions/{id}/live` | SSE: ten `update` events a second ([`LiveUpdate`]) |
//! | `GET /api/v1/sessions/{id}/recording?format=mcap\|csv` | the session's last samples as a file |
//!
//! Auth follows the API's: with an admin token, the pages need the token as the API
//! does, by the `Authorization` header or by the `zmpc_token` cookie that the login
//! sets (HttpOnly, SameSite=Strict). A write authorised by the cookie must also carry
//! the header `X-Zmpc-Dashboard: 1`, which a page of another origin cannot send
//! without a CORS preflight that this server never grants.
//!
//! The live view costs the control path one lock of the session per event (ten a
//! second), held to share at most [`zmpc_proto::limits::MAX_LIVE_POINTS`] samples; the
//! points are built after it is released. At most [`MAX_LIVE_VIEWS`] views are open at
//! once on a server.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Redirect, Response};
use futures_util::Stream;
use serde::Deserialize;
use subtle::ConstantTimeEq;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use zmpc_proto::{DecodeError, LiveUpdate};

use crate::error::{Refused, ServiceError};
use crate::http::AppState;

/// The most live views open at once on one server.
pub const MAX_LIVE_VIEWS: usize = 32;

/// How often a live view sends an event.
const LIVE_PERIOD: Duration = Duration::from_millis(100);

/// The cookie that carries the admin token after a login.
pub const TOKEN_COOKIE: &str = "zmpc_token";

/// The header a cookie-authorised write must carry.
pub const DASHBOARD_HEADER: &str = "x-zmpc-dashboard";

const INDEX_HTML: &str = include_str!("../assets/index.html");
const SESSION_HTML: &str = include_str!("../assets/session.html");
const LOGIN_HTML: &str = include_str!("../assets/login.html");
const DASHBOARD_JS: &str = include_str!("../assets/dashboard.js");
const PLOT_JS: &str = include_str!("../assets/plot.js");
const DASHBOARD_CSS: &str = include_str!("../assets/dashboard.css");

/// The open live views and the server's stop, which ends them.
#[derive(Debug, Clone)]
pub struct LiveViews {
    slots: Arc<Semaphore>,
    stop: CancellationToken,
}

impl LiveViews {
    /// Views that end when `stop` is cancelled.
    pub fn new(stop: CancellationToken) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(MAX_LIVE_VIEWS)),
            stop,
        }
    }
}

/// How a request presented the admin token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Presented {
    /// `Authorization: Bearer <token>`.
    Header,
    /// The login's cookie.
    Cookie,
}

/// Whether `headers` carry `token`, and how.
pub fn presented(headers: &HeaderMap, token: &str) -> Option<Presented> {
    let matches = |given: &str| bool::from(given.as_bytes().ct_eq(token.as_bytes()));
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|value| value.to_str().ok())
        .and_then(|value| value.strip_prefix("Bearer "));
    if bearer.is_some_and(matches) {
        return Some(Presented::Header);
    }
    let cookie = headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|value| value.to_str().ok())
        .flat_map(|value| value.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == TOKEN_COOKIE)
        .map(|(_, value)| value);
    // The cookie holds the token percent-encoded, as the login set it.
    cookie
        .is_some_and(|value| bool::from(value.as_bytes().ct_eq(encode_component(token).as_bytes())))
        .then_some(Presented::Cookie)
}

/// A page, or the login when the server has a token that the request does not carry.
fn page(state: &AppState, headers: &HeaderMap, html: &'static str, path: &str) -> Response {
    match &state.admin_token {
        Some(token) if presented(headers, token).is_none() => {
            Redirect::to(&format!("/login?next={}", encode_component(path))).into_response()
        }
        _ => Html(html).into_response(),
    }
}

/// `GET /`.
pub async fn index(State(state): State<AppState>, headers: HeaderMap) -> Response {
    page(&state, &headers, INDEX_HTML, "/")
}

/// `GET /sessions/{id}`.
pub async fn session_page(State(state): State<AppState>, Path(id): Path<String>, headers: HeaderMap) -> Response {
    if zmpc_proto::validate_session_id(&id).is_err() {
        return (StatusCode::NOT_FOUND, "no such session page").into_response();
    }
    page(&state, &headers, SESSION_HTML, &format!("/sessions/{id}"))
}

/// `GET /assets/{file}`: the script and the style, which hold no data.
pub async fn asset(Path(file): Path<String>) -> Response {
    let (content_type, body) = match file.as_str() {
        "dashboard.js" => ("text/javascript; charset=utf-8", DASHBOARD_JS),
        "plot.js" => ("text/javascript; charset=utf-8", PLOT_JS),
        "dashboard.css" => ("text/css; charset=utf-8", DASHBOARD_CSS),
        _ => return (StatusCode::NOT_FOUND, "no such asset").into_response(),
    };
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// The query of the login page.
#[derive(Debug, Deserialize)]
pub struct LoginQuery {
    next: Option<String>,
}

/// `GET /login`.
pub async fn login_page() -> Html<&'static str> {
    Html(LOGIN_HTML)
}

/// The login form.
#[derive(Debug, Deserialize)]
pub struct LoginForm {
    token: String,
    next: Option<String>,
}

/// Only a path of this server may follow a login, never another site.
fn local_path(next: Option<&str>) -> &str {
    match next {
        Some(path) if path.starts_with('/') && !path.starts_with("//") && !path.contains('\\') => path,
        _ => "/",
    }
}

/// `POST /login`: sets the cookie if the token is right; a wrong one is refused with
/// 401 and the form again.
pub async fn login(
    State(state): State<AppState>,
    Query(query): Query<LoginQuery>,
    axum::Form(form): axum::Form<LoginForm>,
) -> Response {
    let next = local_path(form.next.as_deref().or(query.next.as_deref())).to_string();
    let Some(token) = &state.admin_token else {
        return Redirect::to(&next).into_response();
    };
    if !bool::from(form.token.as_bytes().ct_eq(token.as_bytes())) {
        tracing::warn!("dashboard login refused: wrong token");
        return (
            StatusCode::UNAUTHORIZED,
            Html(LOGIN_HTML.replace("<!--refused-->", REFUSED_NOTE)),
        )
            .into_response();
    }
    let cookie = format!(
        "{TOKEN_COOKIE}={}; Path=/; HttpOnly; SameSite=Strict",
        encode_component(token)
    );
    ([(header::SET_COOKIE, cookie)], Redirect::to(&next)).into_response()
}

const REFUSED_NOTE: &str = r#"<p class="refused" id="refused">Wrong token: refused.</p>"#;

/// `POST /logout`.
pub async fn logout() -> Response {
    let cookie = format!("{TOKEN_COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0");
    ([(header::SET_COOKIE, cookie)], Redirect::to("/login")).into_response()
}

/// Percent-encodes a path for a query value.
fn encode_component(text: &str) -> String {
    text.bytes()
        .map(|byte| match byte {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'/' => (byte as char).to_string(),
            other => format!("%{other:02X}"),
        })
        .collect()
}

/// `GET /api/v1/sessions/{id}/live`: an `update` event every 100 ms with the samples
/// answered since the last one; an `end` event when the session is gone.
pub async fn live(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, Refused> {
    let registry = Arc::clone(state.cluster.registry());
    registry.hosted(&id)?;
    let permit = Arc::clone(&state.live_views.slots).try_acquire_owned().map_err(|_| {
        ServiceError::QuotaExceeded(format!(
            "{MAX_LIVE_VIEWS} live views are open on this server, its limit; close one"
        ))
    })?;
    let stop = state.live_views.stop.clone();
    let mut ticks = tokio::time::interval(LIVE_PERIOD);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let view = LiveView {
        from: 0,
        ended: false,
        _permit: permit,
    };
    let stream = futures_util::stream::unfold((view, ticks), move |(mut view, mut ticks)| {
        let registry = Arc::clone(&registry);
        let id = id.clone();
        let stop = stop.clone();
        async move {
            if view.ended {
                return None;
            }
            tokio::select! {
                () = stop.cancelled() => return None,
                _ = ticks.tick() => {}
            }
            let event = match registry.live(&id, view.from) {
                Ok((update, next)) => {
                    view.from = next;
                    update_event(&update)
                }
                Err(error) => {
                    view.ended = true;
                    Event::default().event("end").data(error.to_string())
                }
            };
            Some((Ok(event), (view, ticks)))
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// Where a live view is, and its slot.
struct LiveView {
    from: u64,
    ended: bool,
    _permit: OwnedSemaphorePermit,
}

fn update_event(update: &LiveUpdate) -> Event {
    match serde_json::to_string(update) {
        Ok(json) => Event::default().event("update").data(json),
        Err(error) => Event::default().event("end").data(error.to_string()),
    }
}

/// The query of a recording download.
#[derive(Debug, Deserialize)]
pub struct RecordingQuery {
    format: Option<String>,
}

/// `GET /api/v1/sessions/{id}/recording?format=mcap|csv` (mcap by default).
pub async fn recording(
    State(state): State<AppState>,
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
    let recording = state.cluster.registry().recording(&id)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_login_returns_only_to_this_server() {
        assert_eq!(local_path(Some("/sessions/a")), "/sessions/a");
        for foreign in ["//evil.example", "https://evil.example", "/\\evil", "sessions"] {
            assert_eq!(local_path(Some(foreign)), "/", "{foreign}");
        }
        assert_eq!(local_path(None), "/");
    }

    #[test]
    fn the_token_is_read_from_the_header_or_the_cookie() {
        let mut headers = HeaderMap::new();
        assert_eq!(presented(&headers, "t0k;"), None);
        headers.insert(header::COOKIE, "a=1; zmpc_token=t0k%3B".parse().expect("cookie"));
        assert_eq!(presented(&headers, "t0k;"), Some(Presented::Cookie));
        assert_eq!(presented(&headers, "other"), None);
        headers.insert(header::AUTHORIZATION, "Bearer other".parse().expect("header"));
        assert_eq!(presented(&headers, "other"), Some(Presented::Header));
    }
}
