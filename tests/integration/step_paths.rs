//! The paths a step can take through the server, each closed loop on the paper's
//! constrained scenario against the in-process controller: the low-latency transport
//! (both ends asking), an ordinary client of a low-latency server (the link falls back
//! to the ordinary transport), and a heavy session, whose steps leave zenoh's receive
//! thread for the blocking pool and, streamed, for its ordered worker.

use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::LinkMode as Mode;
use zmpc_proto::{Scenario, SessionConfig, SolverSettings};
use zmpc_server::RunningServer;
use zmpc_tests::{TempDir, assert_matches_offline, free_port, server_config, within};

/// Runs `scenario` through `mode` on session `id`; every force must equal the offline
/// run's.
async fn run_matching_offline(endpoint: &str, scenario: &Scenario, mode: Mode, id: &str, low_latency: bool) {
    let options = AgentOptions {
        mode,
        low_latency,
        // Generous: on a loaded 2-core CI machine a round trip can take milliseconds.
        deadline: Some(std::time::Duration::from_millis(500)),
        ..AgentOptions::new(vec![endpoint.to_string()], id, scenario.clone())
    };
    assert_matches_offline(&options).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn low_latency_and_ordinary_clients_of_a_low_latency_server_and_a_heavy_session() {
    let data = TempDir::new("step-paths");
    let port = free_port();
    let server = within(
        20.0,
        RunningServer::start(&server_config(port, data.path(), &["--low-latency"], None)),
    )
    .await
    .expect("server starts");
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let paper = scenario::builtin("paper-constrained").expect("built-in");
    for (mode, name) in [(Mode::Query, "query"), (Mode::Stream, "stream")] {
        run_matching_offline(&endpoint, &paper, mode, &format!("low-latency-{name}"), true).await;
        run_matching_offline(&endpoint, &paper, mode, &format!("ordinary-{name}"), false).await;
    }

    // nc = 20 with the Δu bounds: 40 QP rows, whose worst case, 500 full Hildreth
    // sweeps, is heavy.
    let heavy = Scenario {
        session: SessionConfig {
            nc: 20,
            solver: SolverSettings {
                max_iterations: 500,
                ..paper.session.solver
            },
            ..paper.session.clone()
        },
        ..paper.clone()
    };
    for (mode, name) in [(Mode::Query, "query"), (Mode::Stream, "stream")] {
        let id = format!("heavy-{name}");
        run_matching_offline(&endpoint, &heavy, mode, &id, false).await;
        let heavy = server.steps_on_blocking_pool(&id).expect("configured");
        assert!(heavy, "{id} takes the blocking-pool path");
    }
    within(20.0, server.shutdown()).await;
}
