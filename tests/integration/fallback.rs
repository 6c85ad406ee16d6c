//! The server stops answering mid-run; the agent keeps the pendulum up on its
//! fallbacks: the rest of the last plan, then the local gain law.

use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::{Policy, Source};
use zmpc_tests::{TempDir, start_server, within, zenoh_client};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agent_keeps_the_pendulum_up_when_the_server_stops() {
    let data = TempDir::new("fallback");
    let server = start_server(data.path(), None).await;
    let mut scenario = scenario::builtin("paper-constrained").expect("built-in");
    scenario.steps = 50;
    let options = AgentOptions {
        realtime: true,
        policy: Policy::ServerCompensated,
        ..AgentOptions::new(vec![server.endpoint.clone()], "falls-back", scenario)
    };
    // Watch the commands the server sends, to stop it at a known point.
    let watcher = zenoh_client(&server.endpoint).await;
    let commands = within(5.0, watcher.declare_subscriber("zmpc/session/falls-back/command"))
        .await
        .expect("subscriber");
    let run = tokio::spawn(async move { zmpc_agent::run(&options).await });
    // Stop the server in the middle of the step response (the step is at k = 10).
    for _ in 0..14 {
        within(10.0, commands.recv_async()).await.expect("a command");
    }
    within(20.0, server.server.shutdown()).await;
    let report = within(30.0, run)
        .await
        .expect("agent task")
        .expect("agent runs to the end");

    let samples = &report.trajectory.samples;
    assert_eq!(samples.len(), 50);
    // Stray misses before the stop are allowed on a loaded machine; what matters is what
    // follows the last command: stage 1 (the rest of its plan), then stage 2.
    let last_command = samples
        .iter()
        .rposition(|s| matches!(s.source, Source::Controller(_)))
        .expect("commands");
    assert!(
        last_command >= 12,
        "the server answered before it stopped: last command at {last_command}"
    );
    assert!(last_command + 1 < samples.len(), "the agent fell back after the stop");
    let sources: Vec<&str> = samples.iter().map(|s| s.source.as_str()).collect();
    assert_eq!(
        samples[last_command + 1].source,
        Source::PlanBuffer,
        "sources: {sources:?}"
    );
    let law_steps = samples.iter().filter(|s| s.source == Source::GainLaw).count();
    assert!(law_steps >= 20, "gain-law steps: {law_steps}");
    for sample in samples {
        assert!(sample.u[0].is_finite());
        assert!(
            sample.state[2].abs() < 0.35,
            "k={} fell: theta {}",
            sample.k,
            sample.state[2]
        );
        assert!(
            sample.state[0].abs() < 1.5,
            "k={} left the track: x {}",
            sample.k,
            sample.state[0]
        );
    }
    drop(commands);
    within(10.0, watcher.close()).await.expect("close");
    let last = samples.last().expect("samples");
    assert!(
        (last.state[0] - 1.0).abs() < 0.1,
        "the gain law tracks the set-point: x {}",
        last.state[0]
    );
}
