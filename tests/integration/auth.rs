//! With an admin token, the /api/v1 routes answer 401 without it and 200 with it.

use zmpc_tests::{TempDir, error_code, http, start_server, within};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_routes_need_the_token() {
    let data = TempDir::new("auth");
    let server = start_server(data.path(), Some("s3cret-token")).await;
    for (method, path, body) in [
        ("GET", "/api/v1/sessions", None),
        ("PUT", "/api/v1/sessions/a", Some(&b"{}"[..])),
        ("GET", "/api/v1/openapi.json", None),
    ] {
        let (status, reply) = http(server.http, method, path, body, None).await;
        assert_eq!(status, 401, "{method} {path}");
        assert_eq!(error_code(&reply), "unauthorized");
        let (status, _) = http(server.http, method, path, body, Some("wrong-token")).await;
        assert_eq!(status, 401, "{method} {path} with a wrong token");
    }
    let (status, _) = http(server.http, "GET", "/api/v1/sessions", None, Some("s3cret-token")).await;
    assert_eq!(status, 200);
    let (status, _) = http(
        server.http,
        "PUT",
        "/api/v1/sessions/a",
        Some(b"{}"),
        Some("s3cret-token"),
    )
    .await;
    assert_eq!(status, 201);
    // Liveness and metrics stay open for probes and scrapers.
    assert_eq!(http(server.http, "GET", "/healthz", None, None).await.0, 200);
    assert_eq!(http(server.http, "GET", "/metrics", None, None).await.0, 200);
    within(20.0, server.server.shutdown()).await;
}
