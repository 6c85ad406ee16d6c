//! Identification from the two recordings of one real run: the edge agent's
//! (`run --record`) and the server's (`GET …/recording`), of a lab cart 30 % off the
//! datasheet, excited by the agent's PRBS over Zenoh and estimated from x and θ.

use std::time::Duration;

use zmpc_agent::{AgentOptions, IdentifyOptions, PlantKind, identify, scenario};
use zmpc_client::LinkMode;
use zmpc_identify::CartOptions;
use zmpc_proto::Plant;
use zmpc_recording::Recording;
use zmpc_tests::{TempDir, http, server_config, within};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_edge_and_the_server_recordings_of_an_excited_run_identify_the_cart() {
    let data = TempDir::new("identify");
    let port = zmpc_tests::free_port();
    // The server keeps the whole 120 s run, stepped faster than real time.
    let flags = ["--recording-seconds", "150", "--step-rate-factor", "0"];
    let server = zmpc_tests::TestServer::start(port, &server_config(port, data.path(), &flags, None)).await;
    let lab = scenario::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../agent/scenarios/lab-cart-identify.json"
    ))
    .expect("scenario");
    let Some(Plant::CartPendulum(truth)) = lab.plant else {
        panic!("the lab cart");
    };
    let edge_file = data.path().join("edge.mcap");
    let options = AgentOptions {
        mode: LinkMode::Stream,
        deadline: Some(Duration::from_millis(500)),
        record: Some(edge_file.clone()),
        ..AgentOptions::new(vec![server.endpoint.clone()], "lab-cart", lab)
    };
    let report = within(120.0, zmpc_agent::run(&options)).await.expect("runs");
    assert_eq!(report.trajectory.samples.len(), 1200);

    let (status, bytes) = http(server.http, "GET", "/api/v1/sessions/lab-cart/recording", None, None).await;
    assert_eq!(status, 200);
    let at_server = Recording::from_mcap(&bytes).expect("the server's MCAP");
    let at_edge = Recording::from_mcap(&std::fs::read(&edge_file).expect("the edge's file")).expect("the edge's MCAP");
    // Each Measurement reports the force applied, excitation included.
    assert!(
        at_edge
            .steps
            .iter()
            .skip(1)
            .all(|step| step.measurement.u_applied.is_some())
    );

    let options = IdentifyOptions {
        plant: Some(PlantKind::CartPendulum),
        cart: CartOptions {
            fixed: ["gravity", "length", "pendulum_friction"].map(String::from).to_vec(),
            ..CartOptions::default()
        },
    };
    for (recording, name) in [(&at_edge, "edge"), (&at_server, "server")] {
        assert_eq!(recording.steps.len(), 1200, "{name}");
        assert!(recording.steps.iter().all(|step| step.command.is_some()), "{name}");
        let identified = identify(recording, &options).expect("identifies");
        let Plant::CartPendulum(found) = identified.identification.plant else {
            panic!("{name}: a cart");
        };
        for (parameter, value, true_value) in [
            ("cart_mass", found.cart_mass, truth.cart_mass),
            ("pendulum_mass", found.pendulum_mass, truth.pendulum_mass),
            ("inertia", found.inertia, truth.inertia),
            ("cart_friction", found.cart_friction, truth.cart_friction),
        ] {
            assert!(
                (value / true_value - 1.0).abs() < 0.05,
                "{name}: {parameter} {value} against {true_value}"
            );
        }
        let noise = identified
            .config()
            .estimator
            .and_then(|estimator| estimator.measurement_noise);
        let noise = noise.expect("the measurement noise");
        assert!((noise[0].sqrt() / 2e-4 - 1.0).abs() < 0.2, "{name}: {noise:?}");
        assert!((noise[1].sqrt() / 2.05e-3 - 1.0).abs() < 0.2, "{name}: {noise:?}");
    }
    within(20.0, server.server.shutdown()).await;
}
