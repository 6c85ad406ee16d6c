//! The network model against reality, in CI: the target cell of the fault matrix
//! (ts = 0.025 s, 40 ms round trip, 13 % loss each way) run for real, a real-time agent
//! over zenoh `udp/` through the fault proxy to a real server process, next to the
//! model's seeded runs of the same cell and task. `zmpc-faults validate` runs more
//! cells and runs; docs/reliability-validation.md has its table.

use zmpc_client::Policy;
use zmpc_tests::{ServerProcess, TempDir, free_port, udp_server_args, within};
use zmpc_tools::faults::matrix::{self, Cell, Variant};
use zmpc_tools::faults::network::{Conditions, OutageClass};
use zmpc_tools::faults::sim::Task;
use zmpc_tools::faults::validate;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_target_cell_through_the_real_proxy_agrees_with_the_model() {
    let data = TempDir::new("model-vs-proxy");
    let udp_port = free_port();
    let server = ServerProcess::start(&udp_server_args(udp_port, data.path())).await;
    let cell = Cell {
        ts: 0.025,
        conditions: Conditions {
            round_trip: 0.040,
            jitter_fraction: matrix::JITTER_FRACTION,
            loss: 0.13,
            outage: OutageClass::None,
        },
    };
    let task = Task {
        duration: 5.0,
        ..Task::default()
    };
    let variant = Variant::plain(Policy::ServerCompensated);
    let model = matrix::run_cell(&cell, &[variant], 100, &task)
        .expect("model runs")
        .variants[0]
        .1;
    let address = format!("127.0.0.1:{udp_port}").parse().expect("address");
    let real = within(60.0, validate::real_run(address, &cell, variant, &task, 1, "proxy-run"))
        .await
        .expect("the real run completes");

    assert!(!real.outcome.fallen(), "the real run fell: {real:?}");
    let samples = real.outcome.sources.iter().sum::<usize>();
    assert_eq!(samples, 200);
    let commands_real = 100.0 * real.outcome.sources[0] as f64 / samples as f64;
    let commands_model = model.source_percent()[0];
    println!(
        "commands: real {commands_real:.1} %, model {commands_model:.1} %; real {:?}, proxy {:?}, RTT p50 {:?} ms",
        real.outcome.sources, real.proxy, real.round_trip_p50_ms
    );
    // 200 samples: the binomial standard error of a share near 75 % is 3 points.
    assert!(
        (commands_real - commands_model).abs() <= 12.0,
        "the share of samples on a Command differs: real {commands_real:.1} %, model {commands_model:.1} %"
    );
    let dropped = 100.0 * real.proxy.dropped as f64 / (real.proxy.dropped + real.proxy.forwarded) as f64;
    assert!((6.0..=22.0).contains(&dropped), "the proxy dropped {dropped:.1} %");
    // The proxy holds every datagram 20 ms each way (± 2 ms of jitter): a functional
    // check that the delay is injected, not a performance bound.
    let p50 = real.round_trip_p50_ms.expect("Commands arrived");
    assert!(p50 >= 38.0, "round trip p50 {p50} ms: the proxy's delay is missing");
    server.kill_9().await;
}
