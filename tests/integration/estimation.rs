//! An edge that measures only x and θ, against a real server over Zenoh and HTTP: the
//! agent's measured-outputs mode answers as the in-process session does, a Command
//! carries the estimate and the slack, and what does not fit the session is refused
//! with its code.

use std::time::Duration;

use serde_json::{Value, json};
use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::LinkMode;
use zmpc_proto::Scenario;
use zmpc_tests::{TempDir, assert_matches_offline, error_code, http, raw_get, start_server, within, zenoh_client};

fn lab_cart() -> Scenario {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../agent/scenarios/lab-cart-force.json");
    let mut scenario = scenario::load(path).expect("scenario");
    scenario.steps = 80;
    scenario
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_agent_in_measured_mode_matches_the_in_process_session() {
    let data = TempDir::new("estimation-agent");
    let server = start_server(data.path(), None).await;
    for (mode, id) in [
        (LinkMode::Stream, "cart-measured-stream"),
        (LinkMode::Query, "cart-measured-query"),
    ] {
        let options = AgentOptions {
            mode,
            deadline: Some(Duration::from_millis(500)),
            ..AgentOptions::new(vec![server.endpoint.clone()], id, lab_cart())
        };
        let report = assert_matches_offline(&options).await;
        let configured = server.server.session_status(id).expect("session exists");
        assert_eq!(configured.stats.errors, 0, "{id}");
        for sample in &report.trajectory.samples {
            let estimate = sample.state_estimate.as_ref().expect("the server's estimate");
            assert_eq!(estimate.len(), 4);
        }
    }
    within(20.0, server.server.shutdown()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn measured_values_in_an_estimate_and_a_slack_out_and_misfits_refused() {
    let data = TempDir::new("estimation-wire");
    let server = start_server(data.path(), None).await;
    let config = json!({
        "rw": 0.003,
        "constraints": {"du": [-10, 10], "u": [-40, 40],
                        "states": [{"index": 2, "min": -0.05, "max": 0.05, "soft": {}}]},
        "solver": {"kind": "active_set"},
        "estimator": {"kind": "kalman", "measured": [0, 2]}
    });
    let body = config.to_string().into_bytes();
    let (status, reply) = http(server.http, "PUT", "/api/v1/sessions/lab", Some(&body), None).await;
    assert!(
        matches!(status, 200 | 201),
        "{status}: {}",
        String::from_utf8_lossy(&reply)
    );
    let info: Value = serde_json::from_slice(&reply).expect("SessionInfo");
    assert_eq!(info["config"]["estimator"]["measured"], json!([0, 2]));

    let zenoh = zenoh_client(&server.endpoint).await;
    let step = |payload: Value| {
        let zenoh = &zenoh;
        async move { raw_get(zenoh, "zmpc/session/lab/step", Some(payload.to_string().into_bytes())).await }
    };
    // A pendulum tilted past the soft bound: answered, with the slack it accepts.
    let command: Value = serde_json::from_slice(
        &step(json!({"seq": 1, "measured": [0.0, 0.08], "reference": 0.0}))
            .await
            .expect("a Command"),
    )
    .expect("JSON");
    assert_eq!(
        command["state_estimate"],
        json!([0.0, 0.0, 0.08, 0.0]),
        "the first estimate is the reading"
    );
    assert!(command["slack"].as_f64().expect("slack") > 0.0, "{command}");
    assert_ne!(command["status"], "infeasible");
    let next: Value = serde_json::from_slice(
        &step(json!({"seq": 2, "measured": [0.001, 0.07], "reference": 0.0}))
            .await
            .expect("a Command"),
    )
    .expect("JSON");
    let estimate = next["state_estimate"].as_array().expect("estimate");
    assert!(
        estimate[1].as_f64().expect("xdot") != 0.0,
        "velocities are estimated: {next}"
    );

    for bad in [
        json!({"seq": 3, "state": [0.0, 0.0, 0.07, 0.0], "reference": 0.0}),
        json!({"seq": 3, "measured": [0.0], "reference": 0.0}),
        json!({"seq": 3, "measured": [0.0, 0.07], "state": [0.0, 0.0, 0.07, 0.0], "reference": 0.0}),
    ] {
        let refused = step(bad.clone()).await.expect_err("refused");
        assert_eq!(error_code(&refused), "bad_measurement", "{bad}");
    }
    // The estimator is designed on the model: a tune may not change it.
    let tune = json!({"estimator": {"kind": "kalman", "measured": [0]}})
        .to_string()
        .into_bytes();
    let (status, body) = http(server.http, "PATCH", "/api/v1/sessions/lab", Some(&tune), None).await;
    assert_eq!((status, error_code(&body).as_str()), (400, "bad_config"));
    assert!(String::from_utf8_lossy(&body).contains("estimator"));
    // An undetectable choice is refused at configuration, naming the field.
    let blind = json!({"estimator": {"kind": "kalman", "measured": [2]}})
        .to_string()
        .into_bytes();
    let (status, body) = http(server.http, "PUT", "/api/v1/sessions/blind", Some(&blind), None).await;
    assert_eq!((status, error_code(&body).as_str()), (400, "bad_config"));
    assert!(
        String::from_utf8_lossy(&body).contains("estimator.measured"),
        "{}",
        String::from_utf8_lossy(&body)
    );
    drop(zenoh);
    within(20.0, server.server.shutdown()).await;
}
