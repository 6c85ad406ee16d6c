//! Several inputs and outputs, and retuning a live session, against a real server over
//! Zenoh and HTTP: every Command equals the in-process controller's to the bit, a tune
//! keeps the controller's memory and survives a restart, a tune naming the model's
//! dimensions is refused, and a PUT resets.

use serde_json::{Value, json};
use zmpc_control::{ControlLaw, Controller, SessionController};
use zmpc_proto::{Measurement, SessionConfig, SessionTune, decode_json};
use zmpc_tests::{
    TempDir, TestServer, coupled_session, error_code, free_port, http, raw_get, server_config, start_server, wire,
    within, zenoh_client,
};

fn coupled() -> SessionConfig {
    wire(&coupled_session(json!({
        "constraints": {"u": [[-1.2, 1.2], [-0.8, 0.8]], "du": [-0.4, 0.4],
                        "states": [{"output": 1, "min": -0.3, "max": 0.3}]},
        "solver": {"kind": "active_set"}
    })))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_two_input_two_output_session_answers_as_the_controller_does() {
    let data = TempDir::new("mimo");
    let server = start_server(data.path(), None).await;
    let endpoint = server.endpoint.clone();
    let client = server.client().await;
    let config = coupled();
    let info = within(10.0, client.configure("mimo", &config))
        .await
        .expect("configured");
    assert_eq!((info.gains.ky.len(), info.gains.ky[0].len()), (2, 2));
    assert_eq!((info.gains.kmpc.len(), info.gains.kmpc[0].len()), (2, 5));
    let mut offline = SessionController::new(Controller::new(&config).expect("valid")).expect("session");

    // Set-points held (a list of p), a preview (np lists of p), and u_applied (m values).
    let zenoh = zenoh_client(&endpoint).await;
    let mut state = vec![0.2, -0.1, 0.05];
    for seq in 1..=30u64 {
        let reference: Value = if seq % 3 == 0 {
            json!(vec![vec![1.0, -0.5]; 20])
        } else {
            json!([1.0, -0.5])
        };
        let mut measurement = json!({"seq": seq, "state": state, "reference": reference});
        if seq % 5 == 0 {
            measurement["u_applied"] = json!([0.3, -0.2]);
        }
        let bytes = measurement.to_string().into_bytes();
        let reply = raw_get(&zenoh, "zmpc/session/mimo/step", Some(bytes.clone()))
            .await
            .expect("a Command");
        let wire: Value = serde_json::from_slice(&reply).expect("JSON");
        assert_eq!(wire["u"].as_array().map(Vec::len), Some(2), "u is one value per input");
        assert_eq!(wire["u_plan"].as_array().map(Vec::len), Some(3), "nc samples");
        assert_eq!(wire["u_plan"][0].as_array().map(Vec::len), Some(2), "of m inputs each");
        let expected = offline
            .answer(&decode_json::<Measurement>(&bytes, usize::MAX).expect("measurement"))
            .expect("answer")
            .command;
        let command: zmpc_proto::Command = decode_json(&reply, usize::MAX).expect("Command");
        let bits = |values: &[f64]| values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&command.u), bits(&expected.u), "seq {seq}");
        assert_eq!(bits(&command.u_plan), bits(&expected.u_plan), "seq {seq}");
        // The plant: x(k+1) = A x + B u.
        let (a, b) = (
            [[1.1, 0.2, 0.0], [0.0, 0.8, 0.1], [0.3, 0.0, 0.7]],
            [[0.5, 0.1], [0.0, 0.4], [0.2, 0.6]],
        );
        state = (0..3)
            .map(|i| {
                (0..3).map(|j| a[i][j] * state[j]).sum::<f64>() + (0..2).map(|j| b[i][j] * command.u[j]).sum::<f64>()
            })
            .collect();
    }
    // A scalar reference for two outputs, or a u_applied of one value, is a coded error.
    for bad in [
        json!({"seq": 31, "state": state, "reference": 1.0}),
        json!({"seq": 31, "state": state, "reference": [1.0, 0.0], "u_applied": 0.5}),
    ] {
        let refused = raw_get(&zenoh, "zmpc/session/mimo/step", Some(bad.to_string().into_bytes()))
            .await
            .expect_err("refused");
        assert_eq!(error_code(&refused), "bad_measurement", "{bad}");
    }
    client.close().await;
    within(20.0, server.server.shutdown()).await;
}

/// `PATCH /api/v1/sessions/tuned` with `tune`: the status and the body.
async fn patch(address: std::net::SocketAddr, tune: &Value) -> (u16, Vec<u8>) {
    http(
        address,
        "PATCH",
        "/api/v1/sessions/tuned",
        Some(tune.to_string().as_bytes()),
        None,
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tune_keeps_the_memory_is_persisted_and_a_put_resets() {
    let data = TempDir::new("tune");
    let port = free_port();
    let config = server_config(port, data.path(), &[], None);
    let server = TestServer::start(port, &config).await;
    let address = server.http;
    let endpoint = server.endpoint.clone();
    let client = server.client().await;
    let session_config = SessionConfig::default();
    let mut cart = client.session("tuned").expect("valid id");
    within(10.0, cart.configure(&session_config)).await.expect("configured");
    let mut offline = SessionController::new(Controller::new(&session_config).expect("valid")).expect("session");
    let plant = zmpc_control::SimulatedPlant::new(&session_config.plant).expect("valid");
    let mut state = vec![0.0, 0.0, 0.03, 0.0];
    let tunes = [
        (
            50,
            "http",
            json!({"rw": 0.004, "constraints": {"du": [-6, 6], "u": [-30, 30]}}),
        ),
        (
            80,
            "zenoh",
            json!({"solver": {"kind": "active_set"}, "weights": {"du": [0.002]}}),
        ),
    ];
    for k in 0..120u64 {
        if let Some((_, via, tune)) = tunes.iter().find(|(at, _, _)| *at == k) {
            let parsed: SessionTune = serde_json::from_value(tune.clone()).expect("tune");
            let info = if *via == "http" {
                let (status, body) = patch(address, tune).await;
                assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
                serde_json::from_slice::<zmpc_proto::SessionInfo>(&body).expect("SessionInfo")
            } else {
                within(10.0, cart.tune(&parsed)).await.expect("tuned")
            };
            let tuned =
                Controller::new(&offline.controller().config().tuned(&parsed).expect("applies")).expect("valid");
            assert_eq!(info, tuned.info("tuned"), "the reply is the new SessionInfo");
            offline.retune(tuned).expect("same dimensions");
        }
        let r = if k >= 10 { 1.0 } else { 0.0 };
        let command = within(10.0, cart.step(&state, r)).await.expect("step");
        let expected = offline
            .answer(&Measurement::new(k + 1, state.clone(), r))
            .expect("answer")
            .command;
        assert_eq!(command.seq, k + 1, "the seq goes on over a tune");
        assert_eq!(command.u[0].to_bits(), expected.u[0].to_bits(), "k={k}");
        plant.advance(&mut state, &command.u, session_config.ts, 10);
    }

    // A tune naming the model's dimensions is refused, naming the field; nothing changes.
    for (field, tune) in [("np", json!({"np": 30})), ("plant", json!({"plant": {}, "rw": 0.1}))] {
        let (status, body) = patch(address, &tune).await;
        assert_eq!((status, error_code(&body).as_str()), (400, "bad_config"), "{field}");
        assert!(String::from_utf8_lossy(&body).contains(field), "{field}");
    }
    let refused = raw_get(
        &zenoh_client(&endpoint).await,
        "zmpc/session/tuned/tune",
        Some(br#"{"rw": -1}"#.to_vec()),
    )
    .await
    .expect_err("refused");
    assert_eq!(error_code(&refused), "bad_config");
    let command = within(10.0, cart.step(&state, 1.0)).await.expect("step");
    let expected = offline
        .answer(&Measurement::new(121, state.clone(), 1.0))
        .expect("answer")
        .command;
    assert_eq!(
        command.u[0].to_bits(),
        expected.u[0].to_bits(),
        "a refused tune leaves the session untouched"
    );

    // Persisted: a restarted server has the tuned config.
    let tuned_config = offline.controller().config().clone();
    client.close().await;
    within(20.0, server.server.shutdown()).await;
    let server = TestServer::start(port, &config).await;
    let (status, body) = http(server.http, "GET", "/api/v1/sessions/tuned", None, None).await;
    assert_eq!(status, 200);
    let restored: Value = serde_json::from_slice(&body).expect("JSON");
    assert_eq!(restored["config"], serde_json::to_value(&tuned_config).expect("JSON"));

    // A PUT replaces the controller: any seq is accepted again, from Δx = 0.
    let (status, _) = http(server.http, "PUT", "/api/v1/sessions/tuned", Some(b"{}"), None).await;
    assert_eq!(status, 200);
    let step = json!({"seq": 1, "state": state, "reference": 1.0}).to_string();
    let (status, body) = http(
        server.http,
        "POST",
        "/api/v1/sessions/tuned/step",
        Some(step.as_bytes()),
        None,
    )
    .await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    let fresh = Controller::new(&SessionConfig::default())
        .expect("valid")
        .step(&state, zmpc_control::Reference::SetPoint(1.0), None)
        .expect("step")
        .u[0];
    let reset: Value = serde_json::from_slice(&body).expect("JSON");
    assert_eq!(reset["u"].as_f64(), Some(fresh));
    within(20.0, server.server.shutdown()).await;
}

/// A model session's parameters tuned over HTTP between two steps: the reply is the
/// new SessionInfo, every Command before and after equals the in-process session's
/// retuned alike, the stored config has the new value, and a parameter the model does
/// not have is a `bad_config` naming it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_models_parameters_are_tuned_live() {
    let data = TempDir::new("tune-model");
    let port = free_port();
    let config = server_config(port, data.path(), &[], None);
    let server = TestServer::start(port, &config).await;
    let address = server.http;
    let plant: Value =
        serde_json::from_str(include_str!("../../agent/scenarios/models/cart-pendulum.json")).expect("model");
    let session = json!({"plant": plant, "nonlinear": {"horizon": 20}});
    let (status, body) = http(
        address,
        "PUT",
        "/api/v1/sessions/remodel",
        Some(session.to_string().as_bytes()),
        None,
    )
    .await;
    assert_eq!(status, 201, "{}", String::from_utf8_lossy(&body));
    let session_config: SessionConfig = wire(&session);
    let mut offline = SessionController::new(ControlLaw::new(&session_config).expect("valid")).expect("session");
    let tune = json!({"parameters": {"m": 0.432, "I": 0.1012}});
    let heavier = session_config
        .tuned(&serde_json::from_value(tune.clone()).expect("tune"))
        .expect("applies");
    let simulated = zmpc_control::SimulatedPlant::new(&heavier.plant).expect("plant");
    let mut state = vec![0.05, 0.0, 0.1, 0.0];
    for seq in 1..=30u64 {
        if seq == 16 {
            let (status, body) = http(
                address,
                "PATCH",
                "/api/v1/sessions/remodel",
                Some(tune.to_string().as_bytes()),
                None,
            )
            .await;
            assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
            let info: zmpc_proto::SessionInfo = serde_json::from_slice(&body).expect("SessionInfo");
            assert_eq!(info.config, heavier);
            offline
                .retune(ControlLaw::new(&heavier).expect("valid"))
                .expect("same model");
        }
        let step = json!({"seq": seq, "state": state, "reference": [0, 0, 0, 0]}).to_string();
        let (status, body) = http(
            address,
            "POST",
            "/api/v1/sessions/remodel/step",
            Some(step.as_bytes()),
            None,
        )
        .await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
        let command: zmpc_proto::Command = decode_json(&body, usize::MAX).expect("Command");
        let expected = offline
            .answer(&decode_json::<Measurement>(step.as_bytes(), usize::MAX).expect("measurement"))
            .expect("answer")
            .command;
        assert_eq!(command.u[0].to_bits(), expected.u[0].to_bits(), "seq {seq}");
        offline.prepare();
        simulated.advance(&mut state, &command.u, heavier.ts, 10);
    }
    let (status, body) = http(
        address,
        "PATCH",
        "/api/v1/sessions/remodel",
        Some(br#"{"parameters": {"mass": 1}}"#),
        None,
    )
    .await;
    assert_eq!((status, error_code(&body).as_str()), (400, "bad_config"));
    assert!(String::from_utf8_lossy(&body).contains("parameters.mass"));
    let (status, body) = http(address, "GET", "/api/v1/sessions/remodel", None, None).await;
    assert_eq!(status, 200);
    let stored: Value = serde_json::from_slice(&body).expect("JSON");
    assert_eq!(stored["config"]["plant"]["model"]["parameters"]["m"], json!(0.432));
    within(20.0, server.server.shutdown()).await;
}
