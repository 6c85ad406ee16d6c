//! An acknowledged configuration survives `kill -9` of the server process.

use zmpc_proto::{SessionConfig, SessionStatus};
use zmpc_tests::{ServerProcess, TempDir, free_port, http, raw_get, server_process_args, within, zenoh_client};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn configs_survive_kill_9_and_restart() {
    let data = TempDir::new("persistence");
    let zenoh_port = free_port();
    let http_port = free_port();
    let args = server_process_args(zenoh_port, http_port, data.path());
    let address = format!("127.0.0.1:{http_port}").parse().expect("address");

    let server = ServerProcess::start(&args).await;
    let (status, _) = http(
        address,
        "PUT",
        "/api/v1/sessions/kept",
        Some(br#"{"np": 25, "rw": 0.002}"#),
        None,
    )
    .await;
    assert_eq!(status, 201);
    let zenoh = zenoh_client(&format!("tcp/127.0.0.1:{zenoh_port}")).await;
    raw_get(
        &zenoh,
        "zmpc/session/also-kept/config",
        Some(br#"{"constraints": {}}"#.to_vec()),
    )
    .await
    .expect("configured");
    within(10.0, zenoh.close()).await.expect("close");
    server.kill_9().await;

    let server = ServerProcess::start(&args).await;
    let (status, body) = http(address, "GET", "/api/v1/sessions/kept", None, None).await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    let kept: SessionStatus = serde_json::from_slice(&body).expect("SessionStatus");
    assert_eq!(
        kept.info.config,
        SessionConfig {
            np: 25,
            rw: Some(0.002),
            ..SessionConfig::default()
        }
    );
    let zenoh = zenoh_client(&format!("tcp/127.0.0.1:{zenoh_port}")).await;
    let config = raw_get(&zenoh, "zmpc/session/also-kept/config", None)
        .await
        .expect("restored");
    let config: SessionConfig = serde_json::from_slice(&config).expect("SessionConfig");
    assert!(config.constraints.du.is_none());
    let command = raw_get(
        &zenoh,
        "zmpc/session/kept/step",
        Some(br#"{"seq": 1, "state": [0, 0, 0.01, 0], "reference": 0}"#.to_vec()),
    )
    .await
    .expect("the restored session steps");
    assert!(String::from_utf8_lossy(&command).contains("\"u\""));
    within(10.0, zenoh.close()).await.expect("close");
    server.kill_9().await;
}
