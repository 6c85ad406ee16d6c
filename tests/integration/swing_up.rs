//! Nonlinear MPC over the network: the swing-up scenario driven by a real-time agent at
//! 20 Hz against a real server, directly, from the encoders alone (the server's
//! extended Kalman filter), and through the fault proxy with 10 % loss each way; and the
//! Command of a nonlinear session on the wire.

use std::sync::Arc;
use std::time::Duration;

use tokio::net::UdpSocket;
use zmpc_agent::{AgentOptions, Trajectory, scenario};
use zmpc_proto::{Measurement, ReferenceValue};
use zmpc_tests::{ServerProcess, TempDir, free_port, start_server, udp_server_args, within};
use zmpc_tools::faults::proxy::{self, FaultClock, FaultSpec};

/// Up within 5 s, settled at x = 0 within 1 cm by 6 s, |x| ≤ 0.82 m, |F| ≤ 40 N.
fn assert_swung_up(name: &str, trajectory: &Trajectory) {
    let zmpc_agent::SwingUpFigures {
        up,
        settled,
        max_abs_x: max_x,
        max_abs_u: max_u,
    } = trajectory.swing_up();
    println!("{name}: up at {up:?} s, settled at {settled:?} s, max |x| {max_x:.4} m, max |F| {max_u:.3} N");
    assert!(up.is_some_and(|t| t <= 5.0), "{name}: up at {up:?}");
    assert!(settled.is_some_and(|t| t <= 6.0), "{name}: settled at {settled:?}");
    assert!(max_x <= 0.82, "{name}: |x| reached {max_x}");
    assert!(max_u <= 40.0, "{name}: |F| reached {max_u}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_time_agent_swings_the_pendulum_up_over_zenoh() {
    let data = TempDir::new("swing-up");
    let server = start_server(data.path(), None).await;
    let options = AgentOptions {
        realtime: true,
        ..AgentOptions::new(
            vec![server.endpoint.clone()],
            "swing-up",
            scenario::builtin("swing-up").expect("built-in"),
        )
    };
    let report = within(60.0, zmpc_agent::run(&options)).await.expect("runs");
    assert_eq!(report.trajectory.samples.len(), 160);
    assert_swung_up("over zenoh", &report.trajectory);
    let status = server.server.session_status("swing-up").expect("session");
    assert_eq!(status.stats.errors, 0);
    assert!(status.stats.steps >= 150, "{} steps", status.stats.steps);

    // A nonlinear session's Command: the whole planned force sequence, and kkt.
    let client = server.client().await;
    let measurement = Measurement::new(10_000, vec![0.0, 0.0, 0.1, 0.0], ReferenceValue::SetPoint(0.0));
    let command = within(10.0, client.step("swing-up", &measurement))
        .await
        .expect("a Command");
    assert_eq!(command.u_plan.len(), 60);
    assert!(command.kkt.is_some_and(f64::is_finite), "{command:?}");
    assert!(command.u_plan.iter().all(|force| force.abs() <= 40.0));
    // A server-side lead is refused for a nonlinear session, with its code.
    let mut leading = Measurement::new(10_001, vec![0.0, 0.0, 0.1, 0.0], ReferenceValue::SetPoint(0.0));
    leading.lead = Some(1);
    let refused = within(10.0, client.step("swing-up", &leading))
        .await
        .expect_err("refused");
    assert!(refused.to_string().contains("lead"), "{refused}");
    within(20.0, server.server.shutdown()).await;
}

/// `zmpc-agent run --scenario agent/scenarios/swing-up-encoders.json --realtime`: the
/// agent sends only x and θ (`measured`), read off 20 µm and 4096-count encoders with
/// noise; the server's extended Kalman filter estimates the rest and its innovation
/// statistics are served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_time_agent_swings_up_from_the_encoders_alone() {
    let data = TempDir::new("swing-up-encoders");
    let server = start_server(data.path(), None).await;
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../agent/scenarios/swing-up-encoders.json");
    let options = AgentOptions {
        realtime: true,
        ..AgentOptions::new(
            vec![server.endpoint.clone()],
            "swing-up-encoders",
            scenario::load(path).expect("scenario"),
        )
    };
    let report = within(60.0, zmpc_agent::run(&options)).await.expect("runs");
    assert_eq!(report.trajectory.samples.len(), 160);
    assert_swung_up("from the encoders over zenoh", &report.trajectory);
    let estimated = report
        .trajectory
        .samples
        .iter()
        .filter_map(|sample| Some((sample.state_estimate.as_ref()?, &sample.state)))
        .map(|(estimate, state)| (estimate[2] - state[2]).abs())
        .collect::<Vec<_>>();
    assert!(estimated.len() >= 150, "{} samples carried x̂", estimated.len());
    let worst = estimated.iter().copied().fold(0.0, f64::max);
    println!("largest |θ̂ − θ| over the wire: {worst:.2e} rad");
    assert!(worst < 0.02, "θ̂ off by {worst} rad");
    let status = server.server.session_status("swing-up-encoders").expect("session");
    assert_eq!(status.stats.errors, 0, "{:?}", status.stats.activity);
    let innovation = status.stats.innovation.expect("innovation statistics");
    assert_eq!(innovation.nis.len(), 2);
    assert_eq!(innovation.samples as usize, zmpc_control::NIS_WINDOW);
    assert!(
        innovation.nis.iter().all(|nis| nis.is_finite() && *nis > 0.0),
        "{innovation:?}"
    );
    within(20.0, server.server.shutdown()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_swing_up_holds_through_ten_percent_loss() {
    let data = TempDir::new("swing-up-loss");
    let udp_port = free_port();
    let server = ServerProcess::start(&udp_server_args(udp_port, data.path())).await;
    let socket = Arc::new(UdpSocket::bind("127.0.0.1:0").await.expect("proxy socket"));
    let listen = socket.local_addr().expect("address");
    let spec = FaultSpec {
        delay: Duration::from_millis(2),
        loss: 0.10,
        seed: 29,
        ..FaultSpec::default()
    };
    // Faults from the first sample on: zenoh opens its session over a loss-free link.
    let clock = FaultClock::default();
    let loop_started = Arc::new(tokio::sync::Notify::new());
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let upstream = format!("127.0.0.1:{udp_port}").parse().expect("address");
    let proxy = tokio::spawn({
        let clock = clock.clone();
        async move { proxy::udp(socket, upstream, &spec, clock, stopped).await }
    });
    tokio::spawn({
        let loop_started = Arc::clone(&loop_started);
        async move {
            loop_started.notified().await;
            clock.arm();
        }
    });
    let options = AgentOptions {
        realtime: true,
        loop_started: Some(loop_started),
        ..AgentOptions::new(
            vec![format!("udp/{listen}")],
            "swing-up-lossy",
            scenario::builtin("swing-up").expect("built-in"),
        )
    };
    let report = within(90.0, zmpc_agent::run(&options)).await.expect("runs");
    let _ = stop.send(true);
    let counts = within(10.0, proxy).await.expect("proxy task").expect("proxy");
    let dropped = 100.0 * counts.dropped as f64 / (counts.dropped + counts.forwarded) as f64;
    let on_command = report
        .trajectory
        .samples
        .iter()
        .filter(|sample| matches!(sample.source, zmpc_client::Source::Controller(_)))
        .count();
    println!(
        "proxy dropped {dropped:.1} % of {} datagrams; {on_command} of 160 samples on a Command",
        counts.dropped + counts.forwarded
    );
    assert!((4.0..=20.0).contains(&dropped), "the proxy dropped {dropped:.1} %");
    assert!(on_command < 160, "no sample fell back: the loss did not reach the loop");
    assert_swung_up("through 10 % loss", &report.trajectory);
    server.kill_9().await;
}
