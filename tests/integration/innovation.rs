//! The innovation monitor of an estimating session on the real server: a session
//! told its encoders' true noise raises no warning; told a noise 10× off (in σ) either
//! way, its status and the session list name the measured states, and
//! `zmpc_estimator_nis` exports every session's NIS.

use std::time::Duration;

use serde_json::Value;
use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::LinkMode;
use zmpc_proto::Scenario;
use zmpc_tests::{TempDir, http, server_config, within};

/// The lab cart of `lab-cart-identify.json` with the datasheet's plant (no model
/// error), regulated without excitation, its session told `scale`² × the encoders'
/// true noise variances.
fn lab(scale: f64) -> Scenario {
    let mut lab = scenario::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../agent/scenarios/lab-cart-identify.json"
    ))
    .expect("scenario");
    lab.plant = None;
    lab.excite = None;
    lab.steps = 300;
    let (quantise, noise) = ([2e-5, 0.0015], [2e-4, 2e-3]);
    let truth: Vec<f64> = quantise
        .iter()
        .zip(noise)
        .map(|(q, sigma): (&f64, f64)| sigma * sigma + q * q / 12.0)
        .collect();
    if let Some(estimator) = &mut lab.session.estimator {
        estimator.measurement_noise = Some(truth.iter().map(|variance| scale * scale * variance).collect());
    }
    lab
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_measurement_noise_is_named_and_the_true_one_is_not() {
    let data = TempDir::new("innovation");
    let port = zmpc_tests::free_port();
    let flags = ["--step-rate-factor", "0"];
    let server = zmpc_tests::TestServer::start(port, &server_config(port, data.path(), &flags, None)).await;
    for (id, scale) in [
        ("told-the-truth", 1.0),
        ("told-too-little", 0.1),
        ("told-too-much", 10.0),
    ] {
        let options = AgentOptions {
            mode: LinkMode::Stream,
            deadline: Some(Duration::from_millis(500)),
            ..AgentOptions::new(vec![server.endpoint.clone()], id, lab(scale))
        };
        within(60.0, zmpc_agent::run(&options)).await.expect("runs");
    }
    let status = |id: &'static str| async move {
        let (code, body) = http(server.http, "GET", &format!("/api/v1/sessions/{id}"), None, None).await;
        assert_eq!(code, 200);
        serde_json::from_slice::<Value>(&body).expect("JSON")
    };
    let warnings = |status: &Value| -> Vec<String> {
        status["warnings"]
            .as_array()
            .expect("warnings")
            .iter()
            .filter_map(|warning| warning.as_str().map(str::to_string))
            .filter(|warning| warning.starts_with("estimator:"))
            .collect()
    };
    let right = status("told-the-truth").await;
    eprintln!("{}", right["stats"]["innovation"]);
    assert_eq!(right["stats"]["innovation"]["samples"], 100);
    assert!(warnings(&right).is_empty(), "{:?}", warnings(&right));
    for (id, says) in [
        ("told-too-little", "noisier than"),
        ("told-too-much", "less noisy than"),
    ] {
        let wrong = status(id).await;
        eprintln!("{id}: {}", wrong["stats"]["innovation"]);
        let named = warnings(&wrong);
        assert_eq!(named.len(), 2, "{id}: {named:?}");
        assert!(
            named[0].contains("innovations of x (state 0)") && named[0].contains(says),
            "{named:?}"
        );
        assert!(
            named[1].contains("innovations of theta (state 2)") && named[1].contains(says),
            "{named:?}"
        );
    }
    // The list names them too.
    let (_, body) = http(server.http, "GET", "/api/v1/sessions", None, None).await;
    let list: Value = serde_json::from_slice(&body).expect("JSON");
    let listed = list["sessions"].as_array().expect("sessions");
    let of = |id: &str| listed.iter().find(|entry| entry["id"] == id).expect("listed").clone();
    assert!(warnings(&of("told-too-much")).len() == 2);
    assert!(warnings(&of("told-the-truth")).is_empty());
    // And the metrics export each session's NIS by state.
    let (code, body) = http(server.http, "GET", "/metrics", None, None).await;
    assert_eq!(code, 200);
    let text = String::from_utf8(body).expect("text");
    assert!(text.contains("# TYPE zmpc_estimator_nis gauge"), "{text}");
    for id in ["told-the-truth", "told-too-little", "told-too-much"] {
        for state in ["x", "theta"] {
            let prefix = format!("zmpc_estimator_nis{{session=\"{id}\",state=\"{state}\"}} ");
            let line = text
                .lines()
                .find(|line| line.starts_with(&prefix))
                .unwrap_or_else(|| panic!("{prefix}"));
            let value: f64 = line[prefix.len()..].parse().expect("a number");
            assert!(value.is_finite() && value > 0.0, "{line}");
        }
    }
    within(20.0, server.server.shutdown()).await;
}
