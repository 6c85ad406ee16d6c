//! The admin token: how a request presents it (the `Authorization` header or the
//! dashboard's login cookie), and the middleware that guards the `/api/v1` routes.
//!
//! With a token, every guarded route needs `Authorization: Bearer <token>` or the
//! `zmpc_token` cookie that the dashboard's login sets (HttpOnly, SameSite=Strict). A
//! write authorised by the cookie must also carry `X-Zmpc-Dashboard: 1`, which a page
//! of another origin cannot send without a CORS preflight that this server never
//! grants. Comparisons are constant-time; the token itself is never logged.

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use crate::error::{Refused, ServiceError};

/// The cookie that carries the admin token after a login.
pub const TOKEN_COOKIE: &str = "zmpc_token";

/// The header a cookie-authorised write must carry.
pub const DASHBOARD_HEADER: &str = "x-zmpc-dashboard";

/// The admin token the server requires, if any.
#[derive(Debug, Clone, Default)]
pub struct AdminToken(Option<Arc<str>>);

impl AdminToken {
    /// Requires `token` when there is one.
    pub fn new(token: Option<&str>) -> Self {
        Self(token.map(Arc::from))
    }

    /// The token, when one is required.
    pub fn required(&self) -> Option<&str> {
        self.0.as_deref()
    }

    /// Whether `given` is the token (constant-time); always false without one.
    pub fn is(&self, given: &str) -> bool {
        self.0
            .as_deref()
            .is_some_and(|token| bool::from(given.as_bytes().ct_eq(token.as_bytes())))
    }

    /// Whether a request with `headers` may see a page: always without a token.
    pub fn admits_page(&self, headers: &HeaderMap) -> bool {
        self.required().is_none_or(|token| presented(headers, token).is_some())
    }

    /// Whether a request may use a guarded route: always without a token.
    fn admits(&self, method: &Method, headers: &HeaderMap) -> bool {
        let Some(token) = self.required() else {
            return true;
        };
        match presented(headers, token) {
            Some(Presented::Header) => true,
            // A write by cookie must come from the dashboard's own script.
            Some(Presented::Cookie) => {
                method == Method::GET || headers.get(DASHBOARD_HEADER).is_some_and(|value| value == "1")
            }
            None => false,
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

/// The cookie a login sets for `token`.
pub fn login_cookie(token: &str) -> String {
    format!(
        "{TOKEN_COOKIE}={}; Path=/; HttpOnly; SameSite=Strict",
        encode_component(token)
    )
}

/// The cookie a logout sets: the token's, expired.
pub fn logout_cookie() -> String {
    format!("{TOKEN_COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0")
}

/// Percent-encodes a text for a cookie or a query value.
pub fn encode_component(text: &str) -> String {
    text.bytes()
        .map(|byte| match byte {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'/' => (byte as char).to_string(),
            other => format!("%{other:02X}"),
        })
        .collect()
}

/// The middleware of the guarded routes: 401 `unauthorized` unless the request
/// presents the token as [`AdminToken`] admits it.
pub async fn require_token(State(token): State<AdminToken>, request: Request, next: Next) -> Response {
    if token.admits(request.method(), request.headers()) {
        next.run(request).await
    } else {
        Refused::from(ServiceError::Unauthorized).into_response()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn a_cookie_writes_only_with_the_dashboard_header() {
        let token = AdminToken::new(Some("t0k"));
        let mut headers = HeaderMap::new();
        headers.insert(header::COOKIE, login_cookie("t0k").parse().expect("cookie"));
        assert!(token.admits(&Method::GET, &headers));
        assert!(!token.admits(&Method::PUT, &headers));
        headers.insert(DASHBOARD_HEADER, "1".parse().expect("header"));
        assert!(token.admits(&Method::PUT, &headers));
        assert!(AdminToken::default().admits(&Method::PUT, &HeaderMap::new()));
        assert!(!token.admits(&Method::GET, &HeaderMap::new()));
    }
}
