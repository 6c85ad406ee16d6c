//! The dashboard in the browser and what it reads: the pages, the login that sets the
//! token cookie, the live view of a session (Server-Sent Events), and its recording.
//!
//! | route | does |
//! |---|---|
//! | `GET /` | the sessions at a glance |
//! | `GET /sessions/{id}` | one session: live plots, its config, a form to tune or replace it |
//! | `GET /assets/{file}` | the pages' scripts and styles and the vendored uPlot, compiled into the binary |
//! | `GET /login`, `POST /login` | a form that takes the admin token and sets it as a cookie |
//! | `POST /logout` | clears the cookie |
//! | `GET /api/v1/sessions/{id}/live` | SSE: ten `update` events a second ([`LiveUpdate`]) |
//! | `GET /api/v1/sessions/{id}/recording?format=mcap\|csv` | the session's last samples as a file |
//!
//! Auth is the API's (`crate::auth`): with an admin token, the pages need the token by
//! the `Authorization` header or by the `zmpc_token` cookie that the login sets, and the
//! two API routes here are guarded as every `/api/v1` route is. [`routes`] is the whole
//! dashboard, which the HTTP module merges with the API.
//!
//! # Layout
//! - this file: the pages, the assets, the login, the routes;
//! - `live`: the live view (SSE), its points built from the recording;
//! - `download`: the recording as an MCAP or CSV file.

mod download;
mod live;

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware;
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use serde::Deserialize;

pub use live::LiveViews;

use crate::auth::{AdminToken, encode_component, login_cookie, logout_cookie, require_token};
use crate::registry::Registry;

const INDEX_HTML: &str = include_str!("../../assets/index.html");
const SESSION_HTML: &str = include_str!("../../assets/session.html");
const LOGIN_HTML: &str = include_str!("../../assets/login.html");
const DASHBOARD_JS: &str = include_str!("../../assets/dashboard.js");
const SCOPE_JS: &str = include_str!("../../assets/scope.js");
const DASHBOARD_CSS: &str = include_str!("../../assets/dashboard.css");
/// uPlot 1.6.32 (MIT), vendored as released: `server/assets/vendor/uplot/`.
const UPLOT_JS: &str = include_str!("../../assets/vendor/uplot/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("../../assets/vendor/uplot/uPlot.min.css");
const UPLOT_LICENSE: &str = include_str!("../../assets/vendor/uplot/LICENSE");

/// What the dashboard's handlers share.
#[derive(Debug, Clone)]
pub struct DashboardState {
    /// The sessions.
    pub registry: Arc<Registry>,
    /// The admin token, if one is required.
    pub token: AdminToken,
    /// The open live views.
    pub live_views: LiveViews,
}

/// The dashboard's routes: the pages, the assets, the login, and the live view and the
/// recording download under `/api/v1`, guarded by the admin token.
pub fn routes(state: DashboardState) -> Router {
    let api = Router::new()
        .route("/api/v1/sessions/{id}/live", get(live::live))
        .route("/api/v1/sessions/{id}/recording", get(download::recording))
        .route_layer(middleware::from_fn_with_state(state.token.clone(), require_token));
    Router::new()
        .route("/", get(index))
        .route("/sessions/{id}", get(session_page))
        .route("/assets/{file}", get(asset))
        .route("/login", get(login_page).post(login))
        .route("/logout", post(logout))
        .merge(api)
        .with_state(state)
}

/// A page, or the login when the server has a token that the request does not carry.
fn page(state: &DashboardState, headers: &HeaderMap, html: &'static str, path: &str) -> Response {
    if state.token.admits_page(headers) {
        Html(html).into_response()
    } else {
        Redirect::to(&format!("/login?next={}", encode_component(path))).into_response()
    }
}

/// `GET /`.
async fn index(State(state): State<DashboardState>, headers: HeaderMap) -> Response {
    page(&state, &headers, INDEX_HTML, "/")
}

/// `GET /sessions/{id}`.
async fn session_page(State(state): State<DashboardState>, Path(id): Path<String>, headers: HeaderMap) -> Response {
    if zmpc_proto::validate_session_id(&id).is_err() {
        return (StatusCode::NOT_FOUND, "no such session page").into_response();
    }
    page(&state, &headers, SESSION_HTML, &format!("/sessions/{id}"))
}

/// `GET /assets/{file}`: the scripts, the styles and uPlot's licence, which hold no data.
async fn asset(Path(file): Path<String>) -> Response {
    let (content_type, body) = match file.as_str() {
        "dashboard.js" => ("text/javascript; charset=utf-8", DASHBOARD_JS),
        "scope.js" => ("text/javascript; charset=utf-8", SCOPE_JS),
        "dashboard.css" => ("text/css; charset=utf-8", DASHBOARD_CSS),
        "uPlot.iife.min.js" => ("text/javascript; charset=utf-8", UPLOT_JS),
        "uPlot.min.css" => ("text/css; charset=utf-8", UPLOT_CSS),
        "uPlot-LICENSE.txt" => ("text/plain; charset=utf-8", UPLOT_LICENSE),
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
struct LoginQuery {
    next: Option<String>,
}

/// `GET /login`.
async fn login_page() -> Html<&'static str> {
    Html(LOGIN_HTML)
}

/// The login form.
#[derive(Debug, Deserialize)]
struct LoginForm {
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
async fn login(
    State(state): State<DashboardState>,
    Query(query): Query<LoginQuery>,
    axum::Form(form): axum::Form<LoginForm>,
) -> Response {
    let next = local_path(form.next.as_deref().or(query.next.as_deref())).to_string();
    let Some(token) = state.token.required() else {
        return Redirect::to(&next).into_response();
    };
    if !state.token.is(&form.token) {
        tracing::warn!("dashboard login refused: wrong token");
        return (
            StatusCode::UNAUTHORIZED,
            Html(LOGIN_HTML.replace("<!--refused-->", REFUSED_NOTE)),
        )
            .into_response();
    }
    ([(header::SET_COOKIE, login_cookie(token))], Redirect::to(&next)).into_response()
}

const REFUSED_NOTE: &str = r#"<p class="refused" id="refused">Wrong token: refused.</p>"#;

/// `POST /logout`.
async fn logout() -> Response {
    ([(header::SET_COOKIE, logout_cookie())], Redirect::to("/login")).into_response()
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
}
