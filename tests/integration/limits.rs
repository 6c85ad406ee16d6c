//! The limits on what tenants use, over HTTP and Zenoh: the session quota, the memory
//! budget and the step rate, each refused with its code and status, leaving the
//! sessions as they were.

use serde_json::{Value, json};
use zmpc_server::RunningServer;
use zmpc_tests::{TempDir, error_code, free_port, http, raw_get, server_config, within, zenoh_client};

fn measurement(seq: u64) -> Vec<u8> {
    json!({"seq": seq, "state": [0.0, 0.0, 0.02, 0.0], "reference": 1.0})
        .to_string()
        .into_bytes()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quotas_and_step_rates_are_refused_with_their_codes() {
    let data = TempDir::new("limits");
    let port = free_port();
    let config = server_config(
        port,
        data.path(),
        // 1/ts = 10 steps per second: a step's debt takes 100 ms to repay, far longer
        // than the few requests below take even on a loaded machine.
        &[
            "--max-sessions",
            "2",
            "--step-burst",
            "2",
            "--step-rate-factor",
            "1",
            "--session-memory-mib",
            "8",
            // The controllers alone: the large sessions below would need up to 16 MiB
            // of recording each on top (server/src/recorder.rs), checked on its own.
            "--recording-seconds",
            "0",
        ],
        None,
    );
    let server = within(20.0, RunningServer::start(&config)).await.expect("starts");
    let address = server.http_addr();
    let zenoh = zenoh_client(&format!("tcp/127.0.0.1:{port}")).await;

    // Two sessions fit; a third is refused, by HTTP and by Zenoh, and creates nothing.
    for id in ["a", "b"] {
        let (status, _) = http(address, "PUT", &format!("/api/v1/sessions/{id}"), Some(b"{}"), None).await;
        assert_eq!(status, 201, "{id}");
    }
    let (status, body) = http(address, "PUT", "/api/v1/sessions/c", Some(b"{}"), None).await;
    assert_eq!((status, error_code(&body).as_str()), (403, "quota_exceeded"));
    let refused = raw_get(&zenoh, "zmpc/session/c/config", Some(b"{}".to_vec()))
        .await
        .expect_err("over the quota");
    assert_eq!(error_code(&refused), "quota_exceeded");
    assert_eq!(http(address, "GET", "/api/v1/sessions/c", None, None).await.0, 404);
    // Replacing a session at the quota is allowed; after a delete, a new one fits.
    let (status, _) = http(address, "PUT", "/api/v1/sessions/b", Some(br#"{"rw": 0.01}"#), None).await;
    assert_eq!(status, 200);
    assert_eq!(http(address, "DELETE", "/api/v1/sessions/b", None, None).await.0, 204);

    // The largest session (about 10 MiB) does not fit in the 8 MiB budget next
    // to "a", and "a" is untouched.
    let largest = json!({
        "np": 300, "nc": 100, "ts": 0.01, "rw": 1.0,
        "constraints": {"u": [-40, 40], "du": [-10, 10], "states": [{"index": 2, "min": -0.2, "max": 0.2}]},
    });
    let fits = json!({"np": 300, "nc": 100, "ts": 0.01, "rw": 1.0, "constraints": {"du": [-10, 10]}});
    let (status, body) = http(
        address,
        "PUT",
        "/api/v1/sessions/c",
        Some(largest.to_string().as_bytes()),
        None,
    )
    .await;
    assert_eq!((status, error_code(&body).as_str()), (403, "quota_exceeded"));
    let message = serde_json::from_slice::<Value>(&body).expect("json")["error"]["message"].clone();
    assert!(
        message.as_str().expect("text").contains("--session-memory-mib"),
        "{message}"
    );
    let (status, _) = http(
        address,
        "PUT",
        "/api/v1/sessions/c",
        Some(fits.to_string().as_bytes()),
        None,
    )
    .await;
    assert_eq!(status, 201, "a smaller QP fits");
    let (status, body) = http(address, "GET", "/api/v1/sessions/a", None, None).await;
    assert_eq!(status, 200);
    assert_eq!(
        serde_json::from_slice::<Value>(&body).expect("json")["config"]["np"],
        20
    );

    // Steps: the burst of 2 on top of the first, then rate_limited (with the seq) by
    // HTTP and by Zenoh. The session's memory is untouched: the next admitted step
    // follows the last admitted one.
    for seq in 1..=3 {
        let (status, _) = http(
            address,
            "POST",
            "/api/v1/sessions/a/step",
            Some(&measurement(seq)),
            None,
        )
        .await;
        assert_eq!(status, 200, "seq {seq}");
    }
    let (status, body) = http(address, "POST", "/api/v1/sessions/a/step", Some(&measurement(4)), None).await;
    assert_eq!((status, error_code(&body).as_str()), (429, "rate_limited"));
    assert_eq!(serde_json::from_slice::<Value>(&body).expect("json")["seq"], 4);
    let refused = raw_get(&zenoh, "zmpc/session/a/step", Some(measurement(4)))
        .await
        .expect_err("over the rate");
    assert_eq!(error_code(&refused), "rate_limited");
    // Replacing the config keeps the debt: a client cannot refill its burst that way.
    let (status, _) = http(address, "PUT", "/api/v1/sessions/a", Some(b"{}"), None).await;
    assert_eq!(status, 200);
    let (status, _) = http(address, "POST", "/api/v1/sessions/a/step", Some(&measurement(1)), None).await;
    assert_eq!(status, 429, "the burst is not refilled by a PUT");
    // At 1/ts = 10 steps per second, one is admitted again within 100 ms.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let (status, body) = http(address, "POST", "/api/v1/sessions/a/step", Some(&measurement(1)), None).await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));

    // Both codes are counted in the metrics.
    let (_, metrics) = http(address, "GET", "/metrics", None, None).await;
    let metrics = String::from_utf8(metrics).expect("text");
    for code in ["quota_exceeded", "rate_limited"] {
        assert!(
            metrics.contains(&format!("zmpc_errors_total{{code=\"{code}\"}}")),
            "{code} missing from the metrics"
        );
    }
    // The budget's use is exported: "a" and "c", each of which holds at least 20 KB.
    let memory = metrics
        .lines()
        .find_map(|line| line.strip_prefix("zmpc_session_memory_bytes "))
        .and_then(|value| value.parse::<u64>().ok())
        .expect("zmpc_session_memory_bytes");
    assert!((40_000..8 << 20).contains(&memory), "{memory} bytes");
    within(10.0, zenoh.close()).await.expect("close");
    within(20.0, server.shutdown()).await;
}

/// A nonlinear session whose sample does not fit in half its sample period on this
/// server is refused as `too_slow`, at configure and at tune, before it owns anything;
/// every session's CPU time is exported by session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_too_slow_for_its_period_is_refused_and_each_sessions_cpu_is_exported() {
    let data = TempDir::new("too-slow");
    let port = free_port();
    let config = server_config(port, data.path(), &[], None);
    let server = within(20.0, RunningServer::start(&config)).await.expect("starts");
    let address = server.http_addr();
    let zenoh = zenoh_client(&format!("tcp/127.0.0.1:{port}")).await;

    // 5 SQP iterations over 100 samples of the cart take milliseconds; half of 2 ms is
    // 1 ms. Refused by HTTP and by Zenoh, naming both times, and nothing is created.
    let slow = json!({"ts": 0.002, "nonlinear": {"horizon": 100, "iterations": 5}});
    let (status, body) = http(
        address,
        "PUT",
        "/api/v1/sessions/slow",
        Some(slow.to_string().as_bytes()),
        None,
    )
    .await;
    assert_eq!((status, error_code(&body).as_str()), (422, "too_slow"));
    let message = serde_json::from_slice::<Value>(&body).expect("json")["error"]["message"].clone();
    let message = message.as_str().expect("text");
    assert!(
        message.contains("more than half its sample period: 1.000 ms"),
        "{message}"
    );
    let refused = raw_get(&zenoh, "zmpc/session/slow/config", Some(slow.to_string().into_bytes()))
        .await
        .expect_err("too slow");
    assert_eq!(error_code(&refused), "too_slow");
    assert_eq!(http(address, "GET", "/api/v1/sessions/slow", None, None).await.0, 404);

    // The cart as a model at 20 samples (a few tenths of a millisecond) fits in half of
    // 4 ms; 50 iterations a sample do not: the tune is refused and the session keeps
    // its config.
    let plant: Value = serde_json::from_str(
        &std::fs::read_to_string(zmpc_tests::scenario_file("models/cart-pendulum.json")).expect("model file"),
    )
    .expect("json");
    let model = json!({"ts": 0.004, "plant": plant, "nonlinear": {"horizon": 20}});
    let (status, body) = http(
        address,
        "PUT",
        "/api/v1/sessions/model",
        Some(model.to_string().as_bytes()),
        None,
    )
    .await;
    assert_eq!(status, 201, "{}", String::from_utf8_lossy(&body));
    let tune = json!({"nonlinear": {"iterations": 50}});
    let (status, body) = http(
        address,
        "PATCH",
        "/api/v1/sessions/model",
        Some(tune.to_string().as_bytes()),
        None,
    )
    .await;
    assert_eq!((status, error_code(&body).as_str()), (422, "too_slow"));
    let (_, body) = http(address, "GET", "/api/v1/sessions/model", None, None).await;
    assert_eq!(
        serde_json::from_slice::<Value>(&body).expect("json")["config"]["nonlinear"]["iterations"],
        1
    );

    // Steps of the model session and of a linear one count CPU time, each its own.
    let (status, _) = http(address, "PUT", "/api/v1/sessions/linear", Some(b"{}"), None).await;
    assert_eq!(status, 201);
    for seq in 1..=5 {
        let step = json!({"seq": seq, "state": [0.0, 0.0, 0.05, 0.0], "reference": [0.0, 0.0, 0.0, 0.0]});
        let (status, body) = http(
            address,
            "POST",
            "/api/v1/sessions/model/step",
            Some(step.to_string().as_bytes()),
            None,
        )
        .await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
        let (status, _) = http(
            address,
            "POST",
            "/api/v1/sessions/linear/step",
            Some(&measurement(seq)),
            None,
        )
        .await;
        assert_eq!(status, 200);
    }
    let (_, metrics) = http(address, "GET", "/metrics", None, None).await;
    let metrics = String::from_utf8(metrics).expect("text");
    let cpu_seconds = |session: &str| -> f64 {
        let prefix = format!("zmpc_session_cpu_seconds_total{{session=\"{session}\"}} ");
        let line = metrics.lines().find(|line| line.starts_with(&prefix));
        line.and_then(|line| line[prefix.len()..].parse().ok())
            .unwrap_or_else(|| panic!("no CPU seconds of {session} in\n{metrics}"))
    };
    let (model, linear) = (cpu_seconds("model"), cpu_seconds("linear"));
    // Five real-time iterations of 20 RK4 nodes with sensitivities take well over the
    // few microseconds of five linear steps, and neither is nothing.
    assert!(linear > 0.0 && model > linear, "model {model} s, linear {linear} s");
    assert!(model < 5.0, "model {model} s");
    within(20.0, server.shutdown()).await;
}
