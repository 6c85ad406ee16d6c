//! The Rust client's per-session handle against a real server: it numbers
//! Measurements as the Python client does, by query and on the stream alike, starts
//! again at 1 after `configure`, and every force equals the in-process controller's.

use std::time::Duration;

use zmpc_client::{Client, ClientError};
use zmpc_control::{Controller, Reference};
use zmpc_proto::{ErrorCode, SessionConfig};
use zmpc_tests::{TempDir, start_server, within};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_handle_numbers_measurements_and_its_forces_are_the_controllers() {
    let data = TempDir::new("handle");
    let server = start_server(data.path(), None).await;
    let client = within(
        10.0,
        Client::builder()
            .endpoints([server.endpoint.as_str()])
            .timeout(Duration::from_secs(5))
            .connect(),
    )
    .await
    .expect("connects");
    let config = SessionConfig::default();
    let mut cart = client.session("handle-1").expect("a valid id");
    assert_eq!(cart.last_seq(), None);
    within(10.0, cart.configure(&config)).await.expect("configured");
    let mut controller = Controller::new(&config).expect("valid");

    // By query: seq 1, then seq 2 with the force the edge applied instead.
    let states = [
        [0.0, 0.0, 0.02, 0.0],
        [0.001, 0.01, 0.018, -0.02],
        [0.003, 0.02, 0.015, -0.03],
    ];
    let first = within(10.0, cart.step(&states[0], 1.0)).await.expect("step 1");
    let expected = controller
        .step(&states[0], Reference::SetPoint(1.0), None)
        .expect("step")
        .u
        .to_vec();
    assert_eq!((first.seq, &first.u), (1, &expected));
    let clipped = first.u[0].clamp(-2.0, 2.0);
    let second = within(10.0, cart.step(&states[1], 1.0).u_applied(clipped).t(0.1))
        .await
        .expect("step 2");
    let expected = controller
        .step(&states[1], Reference::SetPoint(1.0), Some(&[clipped]))
        .expect("step")
        .u
        .to_vec();
    assert_eq!((second.seq, second.u), (2, expected));

    // On the stream, the numbering goes on: seq 3, answered by its Command.
    let seq = within(10.0, cart.send(&states[2], 1.0)).await.expect("sent");
    assert_eq!(seq, 3);
    let streamed = within(10.0, cart.recv()).await.expect("its command");
    let expected = controller
        .step(&states[2], Reference::SetPoint(1.0), None)
        .expect("step")
        .u
        .to_vec();
    assert_eq!((streamed.seq, streamed.u), (3, expected));
    assert_eq!(cart.last_seq(), Some(3));

    // An older seq given by hand is refused as stale, with its code.
    match within(10.0, cart.step(&states[2], 1.0).seq(2)).await {
        Err(ClientError::Server(reply)) => {
            assert_eq!((reply.error.code, reply.seq), (ErrorCode::StaleMeasurement, Some(2)));
        }
        other => panic!("a stale seq must be refused, got {other:?}"),
    }

    // Configuring again starts a new controller, and the numbering starts at 1 again.
    within(10.0, cart.configure(&config)).await.expect("configured again");
    assert_eq!(cart.last_seq(), None);
    let restarted = within(10.0, cart.step(&states[0], 1.0)).await.expect("step");
    assert_eq!(restarted.seq, 1);

    // Another session's handle has its own numbering; an unknown one is refused.
    let mut unknown = client.session("handle-unknown").expect("a valid id");
    match within(10.0, unknown.step(&states[0], 0.0)).await {
        Err(ClientError::Server(reply)) => assert_eq!(reply.error.code, ErrorCode::UnknownSession),
        other => panic!("an unknown session must be refused, got {other:?}"),
    }
    assert!(matches!(client.session("not/valid"), Err(ClientError::BadSessionId(_))));
    within(10.0, client.close()).await;
    within(20.0, server.server.shutdown()).await;
}
