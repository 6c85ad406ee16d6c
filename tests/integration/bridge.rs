//! `--plant exec:CMD`: the agent drives a bridge process over the JSON line protocol,
//! here the example bridge that simulates the cart in Python.

use zmpc_agent::{AgentOptions, PlantSpec, scenario, simulate};
use zmpc_client::{LinkMode as Mode, Source};
use zmpc_tests::{TempDir, start_server, within};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agent_drives_a_bridge_process() {
    let data = TempDir::new("bridge");
    let server = start_server(data.path(), None).await;
    let bridge = concat!(env!("CARGO_MANIFEST_DIR"), "/../agent/bridges/sim_cart.py");
    let scenario = scenario::builtin("paper-constrained").expect("built-in");
    let options = AgentOptions {
        mode: Mode::Query,
        deadline: Some(std::time::Duration::from_millis(500)),
        plant: PlantSpec::Exec(format!("python3 {bridge}")),
        ..AgentOptions::new(vec![server.endpoint.clone()], "bridged", scenario.clone())
    };
    let report = within(60.0, zmpc_agent::run(&options)).await.expect("agent runs");
    let offline = simulate(&scenario).expect("runs");
    assert_eq!(report.trajectory.samples.len(), 150);
    for (bridged, local) in report.trajectory.samples.iter().zip(&offline.samples) {
        assert!(matches!(bridged.source, Source::Controller(_)));
        // The bridge integrates the same equations in Python: the runs agree closely.
        for (a, b) in bridged.state.iter().zip(&local.state) {
            assert!(
                (a - b).abs() < 1e-9,
                "k={}: {:?} vs {:?}",
                bridged.k,
                bridged.state,
                local.state
            );
        }
    }
    within(20.0, server.server.shutdown()).await;
}
