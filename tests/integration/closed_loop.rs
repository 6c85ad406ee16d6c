//! The paper's constrained scenario closed loop through the query and the stream paths:
//! the forces equal those of the in-process controller.

use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::LinkMode as Mode;
use zmpc_tests::{TempDir, assert_matches_offline, coupled_session, start_server, wire, within};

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
        let status = server.server.session_status(id).expect("session exists");
        assert_eq!(status.stats.steps, 150);
        assert_eq!(status.stats.errors, 0);
    }
    within(20.0, server.server.shutdown()).await;
}

/// A two-input, two-output scenario through the agent: the forces equal the offline
/// simulation's, the CSV has a column per reference, output, state, input and move,
/// and the outputs settle at their set-points.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_two_input_two_output_scenario_runs_through_the_agent() {
    let data = TempDir::new("closed-loop-mimo");
    let server = start_server(data.path(), None).await;
    let scenario: zmpc_proto::Scenario = wire(&serde_json::json!({
        "session": coupled_session(serde_json::json!({
            "constraints": {"u": [[-1.2, 1.2], [-1.5, 1.5]], "du": [-0.4, 0.4]}
        })),
        "steps": 80, "reference": [[0, [0, 0]], [1, [1.0, -0.5]]], "preview": true
    }));
    let options = AgentOptions {
        deadline: Some(std::time::Duration::from_millis(500)),
        ..AgentOptions::new(vec![server.endpoint.clone()], "mimo-agent", scenario)
    };
    let report = assert_matches_offline(&options).await;
    let last = report.trajectory.samples.last().expect("samples");
    assert!(
        (last.y[0] - 1.0).abs() < 1e-3 && (last.y[1] + 0.5).abs() < 1e-3,
        "{:?}",
        last.y
    );
    let mut csv = Vec::new();
    zmpc_agent::write_csv(&report.trajectory, &mut csv).expect("CSV");
    let header = String::from_utf8(csv)
        .expect("UTF-8")
        .lines()
        .next()
        .expect("header")
        .to_string();
    assert_eq!(header, "k,t,r0,r1,y0,y1,x0,x1,x2,u0,u1,du0,du1,cost,status,iterations");
    within(20.0, server.server.shutdown()).await;
}

/// do-mpc's CSTR on its own model (`agent/scenarios/models/cstr-setpoint.json`: four
/// states, two inputs, written as equations in the config) through a real server, by
/// query and by stream: every force equals the in-process controller's, the session
/// runs on the blocking pool, and c_b reaches its set-point 0.6 mol/l.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cstr_on_its_own_model_over_zenoh_matches_the_in_process_controller() {
    let data = TempDir::new("closed-loop-cstr");
    let server = start_server(data.path(), None).await;
    let scenario = scenario::load(
        zmpc_tests::scenario_file("models/cstr-setpoint.json")
            .to_str()
            .expect("a path"),
    )
    .expect("loads");
    for (mode, id) in [(Mode::Query, "cstr-query"), (Mode::Stream, "cstr-stream")] {
        let options = AgentOptions {
            mode,
            deadline: Some(std::time::Duration::from_millis(500)),
            ..AgentOptions::new(vec![server.endpoint.clone()], id, scenario.clone())
        };
        let report = assert_matches_offline(&options).await;
        let last = report.trajectory.samples.last().expect("samples");
        assert!((last.state[1] - 0.6).abs() < 0.005, "{id}: c_b {}", last.state[1]);
        assert_eq!(server.server.steps_on_blocking_pool(id), Some(true), "{id}");
        let status = server.server.session_status(id).expect("session exists");
        assert_eq!((status.stats.steps, status.stats.errors), (100, 0), "{id}");
    }
    within(20.0, server.server.shutdown()).await;
}
