//! The HTTP admin API (axum). It serves the same [`Registry`] as the Zenoh bus, so a
//! change through either is visible through both at once.
//!
//! | route | does |
//! |---|---|
//! | `GET /healthz` | liveness |
//! | `GET /metrics` | Prometheus text |
//! | `GET /api/v1/sessions` | lists sessions |
//! | `PUT /api/v1/sessions/{id}` | config body; 201 created, 200 replaced, 403 over a quota |
//! | `PATCH /api/v1/sessions/{id}` | SessionTune body: retunes, keeping the controller's memory |
//! | `GET /api/v1/sessions/{id}` | SessionInfo plus live stats |
//! | `DELETE /api/v1/sessions/{id}` | removes the session, from the store too |
//! | `POST /api/v1/sessions/{id}/step` | Measurement → Command; 429 over the step rate |
//! | `POST /api/v1/sessions/{id}/reset` | resets the controller state |
//! | `GET /api/v1/sessions/{id}/live` | Server-Sent Events: the session's samples, ten events a second |
//! | `GET /api/v1/sessions/{id}/recording` | the session's last samples, `?format=mcap` (default) or `csv` |
//! | `GET /api/v1/cluster` | this server's zenoh id and the live servers, with the sessions each owns |
//! | `GET /api/v1/openapi.json` | the OpenAPI spec, generated from the types |
//!
//! The dashboard's routes (`crate::dashboard::routes`) are merged beside them.
//!
//! With an admin token, every `/api/v1` route needs `Authorization: Bearer <token>`, or
//! the dashboard's login cookie; a write by cookie also needs `X-Zmpc-Dashboard: 1`
//! (`crate::auth`).
//!
//! Config writes (PUT, PATCH, DELETE) go through the [`Cluster`], which acknowledges
//! them once every live server holds them. A step is answered only by the session's
//! owner; another server answers 421 `not_owner`, naming it.

use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, Path, Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;
use utoipa::OpenApi;
use zmpc_proto::{
    ClusterView, Command, ErrorReply, SessionInfo, SessionList, SessionStatus, limits::MAX_PAYLOAD_BYTES,
};

use crate::auth::{AdminToken, require_token};
use crate::cluster::Cluster;
use crate::dashboard::{self, DashboardState, LiveViews};
use crate::error::{Refused, ServiceError};
use crate::metrics::{self, Transport};
use crate::registry::Registry;

/// How long one request may take before it is answered 408.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

/// What every handler of the API shares.
#[derive(Debug, Clone)]
struct AppState {
    /// The sessions and their replication.
    cluster: Arc<Cluster>,
}

/// A request body, read whole; an oversized one is refused as `payload_too_large`. The
/// one place where axum's body rejection becomes a coded error.
#[derive(Debug)]
struct Body(Bytes);

impl<S: Send + Sync> FromRequest<S> for Body {
    type Rejection = Refused;

    async fn from_request(request: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Bytes::from_request(request, state).await {
            Ok(bytes) => Ok(Body(bytes)),
            Err(rejection) if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                Err(ServiceError::PayloadTooLarge {
                    size: MAX_PAYLOAD_BYTES + 1,
                    limit: MAX_PAYLOAD_BYTES,
                }
                .into())
            }
            Err(rejection) => Err(ServiceError::Internal(format!("cannot read the request body: {rejection}")).into()),
        }
    }
}

/// Logs every refused request once, from the [`Refused`] its response carries.
async fn log_refusals(request: Request, next: Next) -> Response {
    let path = request.uri().path().to_string();
    let response = next.run(request).await;
    if let Some(refused) = response.extensions().get::<Arc<Refused>>() {
        refused.log("http", &path);
    }
    response
}

/// The router: the API and the dashboard, with the admin token `token`. Tests call it
/// with `oneshot` without a socket.
pub fn router(cluster: Arc<Cluster>, token: AdminToken, live_views: LiveViews) -> Router {
    let dashboard = dashboard::routes(DashboardState {
        registry: Arc::clone(cluster.registry()),
        token: token.clone(),
        live_views,
    });
    let api = Router::new()
        .route("/sessions", get(list_sessions))
        .route(
            "/sessions/{id}",
            get(get_session)
                .put(put_session)
                .patch(tune_session)
                .delete(delete_session),
        )
        .route("/sessions/{id}/step", post(step_session))
        .route("/sessions/{id}/reset", post(reset_session))
        .route("/cluster", get(cluster_view))
        .route("/openapi.json", get(openapi))
        .route_layer(middleware::from_fn_with_state(token, require_token));
    Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .nest("/api/v1", api)
        .with_state(AppState { cluster })
        .merge(dashboard)
        .layer(DefaultBodyLimit::max(MAX_PAYLOAD_BYTES))
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            REQUEST_TIMEOUT,
        ))
        .layer(middleware::from_fn(log_refusals))
        .layer(TraceLayer::new_for_http())
}

#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "The server is alive")))]
async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok"}))
}

#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
async fn metrics(State(state): State<AppState>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, metrics::CONTENT_TYPE)],
        state
            .cluster
            .registry()
            .metrics()
            .render(state.cluster.registry().session_metrics()),
    )
}

#[utoipa::path(get, path = "/api/v1/sessions", responses((status = 200, body = SessionList)), security(("bearer" = [])))]
async fn list_sessions(State(state): State<AppState>) -> Json<SessionList> {
    Json(state.cluster.registry().list())
}

#[utoipa::path(
    put, path = "/api/v1/sessions/{id}", request_body = zmpc_proto::SessionConfig,
    params(("id" = String, Path, description = "Session id, [A-Za-z0-9_-]{1,64}")),
    responses((status = 201, body = SessionInfo, description = "Created"), (status = 200, body = SessionInfo, description = "Replaced"),
               (status = 400, body = ErrorReply), (status = 403, body = ErrorReply, description = "quota_exceeded"),
               (status = 413, body = ErrorReply),
               (status = 422, body = ErrorReply, description = "too_slow: a sample takes more than half ts on this server")),
    security(("bearer" = []))
)]
async fn put_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
    Body(payload): Body,
) -> Result<(StatusCode, Json<SessionInfo>), Refused> {
    let (info, created) = state.cluster.configure(&id, &payload).await?;
    Ok((if created { StatusCode::CREATED } else { StatusCode::OK }, Json(info)))
}

#[utoipa::path(
    patch, path = "/api/v1/sessions/{id}", request_body = zmpc_proto::SessionTune,
    params(("id" = String, Path, description = "Session id, [A-Za-z0-9_-]{1,64}")),
    responses((status = 200, body = SessionInfo, description = "Retuned; the controller keeps its memory"),
               (status = 400, body = ErrorReply, description = "bad_config, e.g. a tune naming plant, ts, np or nc"),
               (status = 403, body = ErrorReply, description = "quota_exceeded"),
               (status = 404, body = ErrorReply), (status = 413, body = ErrorReply),
               (status = 422, body = ErrorReply, description = "too_slow: a sample takes more than half ts on this server")),
    security(("bearer" = []))
)]
async fn tune_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
    Body(payload): Body,
) -> Result<Json<SessionInfo>, Refused> {
    Ok(Json(state.cluster.tune(&id, &payload).await?))
}

#[utoipa::path(
    get, path = "/api/v1/sessions/{id}", params(("id" = String, Path)),
    responses((status = 200, body = SessionStatus), (status = 404, body = ErrorReply)), security(("bearer" = []))
)]
async fn get_session(State(state): State<AppState>, Path(id): Path<String>) -> Result<Json<SessionStatus>, Refused> {
    Ok(Json(state.cluster.registry().status(&id)?))
}

#[utoipa::path(
    delete, path = "/api/v1/sessions/{id}", params(("id" = String, Path)),
    responses((status = 204, description = "Removed"), (status = 404, body = ErrorReply)), security(("bearer" = []))
)]
async fn delete_session(State(state): State<AppState>, Path(id): Path<String>) -> Result<StatusCode, Refused> {
    state.cluster.delete(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(
    post, path = "/api/v1/sessions/{id}/step", request_body = zmpc_proto::Measurement, params(("id" = String, Path)),
    responses((status = 200, body = Command), (status = 400, body = ErrorReply), (status = 404, body = ErrorReply),
               (status = 409, body = ErrorReply, description = "stale_measurement"), (status = 413, body = ErrorReply),
               (status = 421, body = ErrorReply, description = "not_owner: another server of the cluster owns the session"),
               (status = 429, body = ErrorReply, description = "rate_limited")),
    security(("bearer" = []))
)]
async fn step_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
    Body(payload): Body,
) -> Result<impl IntoResponse, Refused> {
    let registry = state.cluster.registry();
    let membership = registry.membership();
    if !membership.owns(&id) {
        return Err(ServiceError::NotOwner {
            owner: membership.owner_of(&id),
            this: membership.self_id().to_string(),
            id,
        }
        .into());
    }
    Registry::step_on_pool(registry, &id, payload.to_vec(), Transport::Http)
        .await
        .map(|encoded| ([(header::CONTENT_TYPE, "application/json")], encoded.into_bytes()))
}

#[utoipa::path(
    post, path = "/api/v1/sessions/{id}/reset", params(("id" = String, Path)),
    responses((status = 204, description = "Reset"), (status = 404, body = ErrorReply)), security(("bearer" = []))
)]
async fn reset_session(State(state): State<AppState>, Path(id): Path<String>) -> Result<StatusCode, Refused> {
    state.cluster.registry().reset(&id)?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(get, path = "/api/v1/cluster", responses((status = 200, body = ClusterView)), security(("bearer" = [])))]
async fn cluster_view(State(state): State<AppState>) -> Json<ClusterView> {
    Json(state.cluster.view())
}

#[utoipa::path(get, path = "/api/v1/openapi.json", responses((status = 200, description = "This document")), security(("bearer" = [])))]
async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}

/// Adds the bearer-token security scheme.
struct BearerToken;

impl utoipa::Modify for BearerToken {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        if let Some(components) = openapi.components.as_mut() {
            components.add_security_scheme(
                "bearer",
                SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
            );
        }
    }
}

/// The OpenAPI document, generated from the handlers and the proto types.
#[derive(OpenApi)]
#[openapi(
    info(title = "zmpc admin API", description = "MPC sessions: configuration, status, metrics and steps over HTTP."),
    paths(healthz, metrics, list_sessions, put_session, tune_session, get_session, delete_session, step_session, reset_session, cluster_view, openapi),
    modifiers(&BearerToken)
)]
#[derive(Debug)]
pub struct ApiDoc;

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use http_body_util::BodyExt;
    use tower::ServiceExt;

    use crate::limits::Limits;
    use crate::membership::Membership;
    use crate::metrics::Metrics;
    use crate::store::Store;

    fn app(dir: &std::path::Path, token: Option<&str>) -> Router {
        let store = Arc::new(Store::open(dir).expect("store"));
        let membership = Arc::new(Membership::new("7e57"));
        let registry = Arc::new(
            Registry::restore(store, Arc::new(Metrics::default()), Limits::default(), membership).expect("registry"),
        );
        router(
            Arc::new(Cluster::local(registry)),
            AdminToken::new(token),
            LiveViews::new(tokio_util::sync::CancellationToken::new()),
        )
    }

    async fn call(
        app: &Router,
        method: &str,
        uri: &str,
        body: Vec<u8>,
        token: Option<&str>,
    ) -> (StatusCode, serde_json::Value) {
        let mut request = axum::http::Request::builder().method(method).uri(uri);
        if let Some(token) = token {
            request = request.header(header::AUTHORIZATION, format!("Bearer {token}"));
        }
        let response = app
            .clone()
            .oneshot(request.body(Body::from(body)).expect("request"))
            .await
            .expect("response");
        let status = response.status();
        let bytes = response.into_body().collect().await.expect("body").to_bytes();
        (
            status,
            serde_json::from_slice(&bytes).unwrap_or(serde_json::Value::Null),
        )
    }

    fn temp_dir(label: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("zmpc-http-{label}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[tokio::test]
    async fn create_step_reset_and_delete() {
        let dir = temp_dir("crud");
        let app = app(&dir, None);
        let (status, info) = call(&app, "PUT", "/api/v1/sessions/a", br#"{"np": 10}"#.to_vec(), None).await;
        assert_eq!(status, StatusCode::CREATED);
        assert_eq!(info["config"]["np"], 10);
        let (status, _) = call(&app, "PUT", "/api/v1/sessions/a", b"{}".to_vec(), None).await;
        assert_eq!(status, StatusCode::OK);
        let step = br#"{"seq": 1, "state": [0, 0, 0.01, 0], "reference": 0}"#.to_vec();
        let (status, command) = call(&app, "POST", "/api/v1/sessions/a/step", step.clone(), None).await;
        assert_eq!(status, StatusCode::OK);
        assert!(command["u"].as_f64().expect("u").is_finite());
        let (status, session) = call(&app, "GET", "/api/v1/sessions/a", Vec::new(), None).await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(session["stats"]["steps"], 1);
        assert_eq!(session["stats"]["last_command"], command);
        let (status, _) = call(&app, "POST", "/api/v1/sessions/a/reset", Vec::new(), None).await;
        assert_eq!(status, StatusCode::NO_CONTENT);
        // After a reset any seq is accepted again.
        let (status, _) = call(&app, "POST", "/api/v1/sessions/a/step", step, None).await;
        assert_eq!(status, StatusCode::OK);
        let (status, _) = call(&app, "DELETE", "/api/v1/sessions/a", Vec::new(), None).await;
        assert_eq!(status, StatusCode::NO_CONTENT);
        let (status, error) = call(&app, "GET", "/api/v1/sessions/a", Vec::new(), None).await;
        assert_eq!(status, StatusCode::NOT_FOUND);
        assert_eq!(error["error"]["code"], "unknown_session");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[tokio::test]
    async fn oversized_bodies_get_413_with_the_error_json() {
        let dir = temp_dir("limit");
        let app = app(&dir, None);
        let (status, error) = call(
            &app,
            "PUT",
            "/api/v1/sessions/a",
            vec![b' '; MAX_PAYLOAD_BYTES + 1],
            None,
        )
        .await;
        assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
        assert_eq!(error["error"]["code"], "payload_too_large");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[tokio::test]
    async fn token_is_required_on_the_api_only() {
        let dir = temp_dir("token");
        let app = app(&dir, Some("t0ken"));
        let (status, error) = call(&app, "GET", "/api/v1/sessions", Vec::new(), None).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED);
        assert_eq!(error["error"]["code"], "unauthorized");
        assert_eq!(
            call(&app, "GET", "/api/v1/sessions", Vec::new(), Some("t0ken")).await.0,
            StatusCode::OK
        );
        assert_eq!(call(&app, "GET", "/healthz", Vec::new(), None).await.0, StatusCode::OK);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
