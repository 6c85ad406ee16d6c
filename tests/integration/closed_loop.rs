//! The paper's constrained scenario closed loop through the query and the stream paths:
//! the forces equal those of the in-process controller.

use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::LinkMode as Mode;
use zmpc_tests::{TempDir, assert_matches_offline, start_server, within};

fn options(endpoint: &str, mode: Mode, session_id: &str) -> AgentOptions {
    AgentOptions {
        mode,
        // Generous: on a loaded 2-core CI machine a round trip can take milliseconds.
        deadline: Some(std::time::Duration::from_millis(500)),
        ..AgentOptions::new(
            vec![endpoint.to_string()],
            session_id,
            scenario::builtin("paper-constrained").expect("built-in"),
        )
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn paper_scenario_over_query_and_stream_matches_the_in_process_controller() {
    let data = TempDir::new("closed-loop");
    let server = start_server(data.path(), None).await;
    for (mode, id) in [(Mode::Query, "paper-query"), (Mode::Stream, "paper-stream")] {
        let report = assert_matches_offline(&options(&server.endpoint, mode, id)).await;
        assert_eq!(report.round_trip_ns.len(), 150);
        let status = server.server.registry().status(id).expect("session exists");
        assert_eq!(status.stats.steps, 150);
        assert_eq!(status.stats.errors, 0);
    }
    within(20.0, server.server.shutdown()).await;
}
