//! A table of bad inputs for each endpoint, each answered with its code; afterwards
//! the server still serves, and the session was left untouched.

use std::time::Duration;

use zmpc_control::{Controller, Reference};
use zmpc_proto::{Command, SessionConfig};
use zmpc_tests::{TempDir, error_code, http, raw_get, start_server, within, zenoh_client};

fn measurement(seq: u64, state: &str) -> Vec<u8> {
    format!(r#"{{"seq": {seq}, "state": {state}, "reference": 1.0}}"#).into_bytes()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_coded_errors_and_change_nothing() {
    let data = TempDir::new("bad-input");
    let server = start_server(data.path(), None).await;
    let zenoh = zenoh_client(&server.endpoint).await;
    let step_key = "zmpc/session/clean/step";
    raw_get(&zenoh, "zmpc/session/clean/config", Some(b"{}".to_vec()))
        .await
        .expect("configured");
    let first: Command = serde_json::from_slice(
        &raw_get(&zenoh, step_key, Some(measurement(1, "[0.01, 0, 0.01, 0]")))
            .await
            .expect("step 1"),
    )
    .expect("Command");

    let too_large = vec![b' '; 70 * 1024];
    let step_table: Vec<(&str, Vec<u8>, &str)> = vec![
        (step_key, b"not json".to_vec(), "bad_request"),
        (step_key, b"".to_vec(), "bad_request"),
        (step_key, measurement(2, "[0, 0, 0]"), "bad_measurement"),
        (step_key, measurement(2, "[1e400, 0, 0, 0]"), "bad_request"),
        (
            step_key,
            br#"{"seq": 2, "state": [0, 0, 0, 0], "reference": [1, 2]}"#.to_vec(),
            "bad_measurement",
        ),
        (
            step_key,
            br#"{"seq": 2, "state": [0, 0, 0, 0], "reference": 1, "extra": 1}"#.to_vec(),
            "bad_request",
        ),
        (
            step_key,
            br#"{"seq": -2, "state": [0, 0, 0, 0], "reference": 1}"#.to_vec(),
            "bad_request",
        ),
        (step_key, too_large.clone(), "payload_too_large"),
        (step_key, measurement(0, "[0, 0, 0, 0]"), "stale_measurement"),
        (
            "zmpc/session/nobody/step",
            measurement(1, "[0, 0, 0, 0]"),
            "unknown_session",
        ),
        (
            "zmpc/session/bad.id/step",
            measurement(1, "[0, 0, 0, 0]"),
            "bad_session_id",
        ),
        ("zmpc/session/clean/config", br#"{"nc": 0}"#.to_vec(), "bad_config"),
        ("zmpc/session/clean/config", br#"{"np": "x"}"#.to_vec(), "bad_request"),
        (
            "zmpc/session/clean/config",
            br#"{"horizon": 3}"#.to_vec(),
            "bad_request",
        ),
        ("zmpc/session/clean/config", too_large.clone(), "payload_too_large"),
        ("zmpc/session/bad.id/config", b"{}".to_vec(), "bad_session_id"),
    ];
    for (key, payload, code) in &step_table {
        match raw_get(&zenoh, key, Some(payload.clone())).await {
            Err(reply) => assert_eq!(
                error_code(&reply),
                *code,
                "{key} {}",
                String::from_utf8_lossy(&payload[..payload.len().min(80)])
            ),
            Ok(reply) => panic!("{key}: accepted: {}", String::from_utf8_lossy(&reply)),
        }
    }
    match raw_get(&zenoh, "zmpc/session/nobody/config", None).await {
        Err(reply) => assert_eq!(error_code(&reply), "unknown_session"),
        Ok(reply) => panic!("accepted: {}", String::from_utf8_lossy(&reply)),
    }

    // The stream path publishes its errors on the command key.
    let commands = within(5.0, zenoh.declare_subscriber("zmpc/session/*/command"))
        .await
        .expect("subscriber");
    for (key, payload, code) in [
        (
            "zmpc/session/clean/measurement",
            measurement(2, "[0, 0]"),
            "bad_measurement",
        ),
        ("zmpc/session/clean/measurement", b"{".to_vec(), "bad_request"),
    ] {
        within(5.0, zenoh.put(key, payload)).await.expect("put");
        let sample = within(5.0, commands.recv_async()).await.expect("an error is published");
        assert_eq!(error_code(&sample.payload().to_bytes()), code, "{key}");
    }
    // Only the server that answers a session subscribes to its Measurements: one to a
    // session that does not exist reaches no server, and nothing is published (its step
    // query is refused, above).
    within(
        5.0,
        zenoh.put("zmpc/session/ghost/measurement", measurement(1, "[0, 0, 0, 0]")),
    )
    .await
    .expect("put");
    let silence = tokio::time::timeout(Duration::from_millis(500), commands.recv_async()).await;
    assert!(silence.is_err(), "a Measurement to an unknown session was answered");

    // HTTP: the same codes, with statuses.
    let http_table: Vec<(&str, &str, Vec<u8>, u16, &str)> = vec![
        (
            "PUT",
            "/api/v1/sessions/clean",
            br#"{"nc": 0}"#.to_vec(),
            400,
            "bad_config",
        ),
        ("PUT", "/api/v1/sessions/bad.id", b"{}".to_vec(), 400, "bad_session_id"),
        (
            "PUT",
            "/api/v1/sessions/clean",
            too_large.clone(),
            413,
            "payload_too_large",
        ),
        (
            "POST",
            "/api/v1/sessions/clean/step",
            b"[]".to_vec(),
            400,
            "bad_request",
        ),
        (
            "POST",
            "/api/v1/sessions/clean/step",
            measurement(2, "[0]"),
            400,
            "bad_measurement",
        ),
        (
            "POST",
            "/api/v1/sessions/clean/step",
            measurement(0, "[0, 0, 0, 0]"),
            409,
            "stale_measurement",
        ),
        (
            "POST",
            "/api/v1/sessions/nobody/step",
            measurement(1, "[0, 0, 0, 0]"),
            404,
            "unknown_session",
        ),
        ("GET", "/api/v1/sessions/nobody", Vec::new(), 404, "unknown_session"),
        (
            "POST",
            "/api/v1/sessions/nobody/reset",
            Vec::new(),
            404,
            "unknown_session",
        ),
        ("DELETE", "/api/v1/sessions/nobody", Vec::new(), 404, "unknown_session"),
    ];
    for (method, path, body, status, code) in &http_table {
        let (got_status, reply) = http(server.http, method, path, Some(body), None).await;
        assert_eq!(
            got_status,
            *status,
            "{method} {path}: {}",
            String::from_utf8_lossy(&reply)
        );
        assert_eq!(error_code(&reply), *code, "{method} {path}");
    }

    // A repeat of the last seq gets the same Command; the session was untouched by all
    // of the above, so its second step equals the in-process controller's.
    let repeated: Command = serde_json::from_slice(
        &raw_get(&zenoh, step_key, Some(measurement(1, "[0.01, 0, 0.01, 0]")))
            .await
            .expect("repeat"),
    )
    .expect("Command");
    assert_eq!(repeated, first);
    let second: Command = serde_json::from_slice(
        &raw_get(&zenoh, step_key, Some(measurement(2, "[0.02, 0.1, 0.005, -0.1]")))
            .await
            .expect("step 2"),
    )
    .expect("Command");
    let mut reference = Controller::new(&SessionConfig::default()).expect("valid");
    reference
        .step(&[0.01, 0.0, 0.01, 0.0], Reference::SetPoint(1.0), None)
        .expect("step");
    let expected = reference
        .step(&[0.02, 0.1, 0.005, -0.1], Reference::SetPoint(1.0), None)
        .expect("step");
    assert_eq!(second.u, expected.u);
    assert_eq!(second.u_plan, expected.u_plan);

    let (status, body) = http(server.http, "GET", "/metrics", None, None).await;
    assert_eq!(status, 200);
    let metrics = String::from_utf8_lossy(&body).to_string();
    assert!(metrics.contains("zmpc_errors_total{code=\"bad_request\"}"));
    assert!(
        !metrics.contains("zmpc_errors_total{code=\"bad_measurement\"} 0\n"),
        "{metrics}"
    );

    within(10.0, zenoh.close()).await.expect("close");
    tokio::time::timeout(Duration::from_secs(20), server.server.shutdown())
        .await
        .expect("shutdown");
}
