//! A configuration written through either interface is read back through both.

use std::time::Duration;

use zmpc_client::{Client, ClientError};
use zmpc_proto::{Bounds, ErrorCode, SessionConfig, SessionInfo, SessionList, SessionStatus};
use zmpc_tests::{TempDir, http, start_server, within};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn config_round_trips_through_zenoh_and_http() {
    let data = TempDir::new("config");
    let server = start_server(data.path(), None).await;
    let client = within(10.0, Client::connect([server.endpoint.as_str()]))
        .await
        .expect("connects");
    let timeout = Duration::from_secs(5);

    // Written through Zenoh, read through HTTP and Zenoh.
    // With rw given, the config comes back as sent (a missing rw comes back filled in).
    let mut config = SessionConfig {
        rw: Some(SessionConfig::DEFAULT_RW),
        ..SessionConfig::default()
    };
    config.constraints.u = Some(Bounds { min: -50.0, max: 50.0 }.into());
    let info = within(10.0, client.with_timeout(timeout).configure("cart-1", &config))
        .await
        .expect("configured");
    assert_eq!(info.config, config);
    assert_eq!(info.gains.kmpc[0].len(), 5);
    assert!(info.spectral_radius.expect("computed") < 1.0);
    let (code, body) = http(server.http, "GET", "/api/v1/sessions/cart-1", None, None).await;
    assert_eq!(code, 200);
    let status: SessionStatus = serde_json::from_slice(&body).expect("SessionStatus");
    assert_eq!(status.info, info);
    assert_eq!(
        within(10.0, client.with_timeout(timeout).get_config("cart-1"))
            .await
            .expect("config"),
        config
    );

    // Written through HTTP, read through Zenoh: 201 on create, 200 on replace.
    let (code, body) = http(
        server.http,
        "PUT",
        "/api/v1/sessions/cart-2",
        Some(br#"{"np": 15, "constraints": {}}"#),
        None,
    )
    .await;
    assert_eq!(code, 201, "{}", String::from_utf8_lossy(&body));
    let created: SessionInfo = serde_json::from_slice(&body).expect("SessionInfo");
    assert_eq!(created.config.np, 15);
    assert_eq!(
        within(10.0, client.with_timeout(timeout).get_config("cart-2"))
            .await
            .expect("config"),
        created.config
    );
    let (code, _) = http(
        server.http,
        "PUT",
        "/api/v1/sessions/cart-2",
        Some(br#"{"np": 16}"#),
        None,
    )
    .await;
    assert_eq!(code, 200);
    assert_eq!(
        within(10.0, client.with_timeout(timeout).get_config("cart-2"))
            .await
            .expect("config")
            .np,
        16
    );

    let (code, body) = http(server.http, "GET", "/api/v1/sessions", None, None).await;
    assert_eq!(code, 200);
    let list: SessionList = serde_json::from_slice(&body).expect("SessionList");
    assert_eq!(
        list.sessions.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(),
        ["cart-1", "cart-2"]
    );

    // Deleted through HTTP, gone through Zenoh.
    let (code, _) = http(server.http, "DELETE", "/api/v1/sessions/cart-2", None, None).await;
    assert_eq!(code, 204);
    match within(10.0, client.with_timeout(timeout).get_config("cart-2")).await {
        Err(ClientError::Server(reply)) => assert_eq!(reply.error.code, ErrorCode::UnknownSession),
        other => panic!("expected unknown_session, got {other:?}"),
    }
    let (code, body) = http(server.http, "GET", "/metrics", None, None).await;
    assert_eq!(code, 200);
    assert!(String::from_utf8_lossy(&body).contains("zmpc_sessions 1\n"));
    let (code, body) = http(server.http, "GET", "/api/v1/openapi.json", None, None).await;
    assert_eq!(code, 200);
    let spec: serde_json::Value = serde_json::from_slice(&body).expect("OpenAPI JSON");
    assert!(spec["paths"]["/api/v1/sessions/{id}/step"]["post"].is_object());
    assert!(spec["components"]["schemas"]["Measurement"].is_object());

    // The server holds its liveliness token while it runs.
    let tokens = within(5.0, client.zenoh().liveliness().get("zmpc/server/*"))
        .await
        .expect("liveliness query");
    let token = within(5.0, tokens.recv_async()).await.expect("a token");
    let key = token.result().expect("token sample").key_expr().as_str().to_string();
    assert_eq!(key, format!("zmpc/server/{}", server.server.zenoh_id()));

    within(10.0, client.close()).await;
    within(20.0, server.server.shutdown()).await;
}
