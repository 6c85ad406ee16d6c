//! `zmpc-load run` against a real server and against the echo peer of its baseline.

use std::time::Duration;

use zmpc_client::LinkMode as Mode;
use zmpc_tests::{TempDir, coupled_session, free_port, start_server, wire, within};
use zmpc_tools::load::{self, LoadOptions};

fn options(endpoint: &str, mode: Mode, echo: bool, low_latency: bool) -> LoadOptions {
    LoadOptions {
        connect: vec![endpoint.to_string()],
        prefix: "zmpc".to_string(),
        sessions: 4,
        // The paper's rate and configuration (Ts = 0.1 s, stable), so that falls mean
        // something; 50 ms deadlines keep the test robust on a loaded machine.
        rate_hz: 10.0,
        duration: Duration::from_millis(2000),
        mode,
        echo,
        server_pid: Some(std::process::id()),
        low_latency,
        config: None,
        deadline: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_runs_carts_against_the_server_and_the_echo_peer() {
    let data = TempDir::new("load");
    let server = start_server(data.path(), None).await;
    for mode in [Mode::Stream, Mode::Query] {
        let report = within(30.0, load::run(&options(&server.endpoint, mode, false, false)))
            .await
            .expect("load runs");
        // 4 carts × 10 Hz × 2 s, give or take the first and last tick.
        assert!((76..=84).contains(&report.sent), "{mode:?}: sent {}", report.sent);
        assert!(
            report.answered * 10 >= report.sent * 9,
            "{mode:?}: answered {} of {}",
            report.answered,
            report.sent
        );
        assert_eq!(report.answered + report.fallbacks, report.sent);
        assert_eq!(report.fallbacks, report.deadline_misses + report.errors);
        assert_eq!(report.misses_between.is_some(), report.deadline_misses > 0);
        assert_eq!(report.errors, 0);
        assert_eq!(report.falls, 0, "{mode:?}: the carts stay up");
        assert!(report.round_trip_us(0.5).expect("p50") > 0.0);
        assert!(report.server_cpu_percent.is_some() && report.server_rss_bytes.is_some());
    }
    let status = server
        .server
        .session_status("load-3")
        .expect("the carts configured their sessions");
    assert!(status.stats.steps > 0);
    within(20.0, server.server.shutdown()).await;

    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (ready, is_ready) = tokio::sync::oneshot::channel::<()>();
    let echo = tokio::spawn(async move {
        let on_ready = move || {
            let _ = ready.send(());
        };
        let echo_options = load::EchoOptions {
            listen: vec![format!("tcp/127.0.0.1:{port}")],
            prefix: "zmpc".to_string(),
            rate_hz: 10.0,
            low_latency: true,
        };
        load::echo(&echo_options, on_ready, async {
            let _ = stopped.await;
        })
        .await
    });
    within(20.0, is_ready).await.expect("the echo peer starts");
    // Both ends in the low-latency mode, so that its transport is the one used.
    let report = within(30.0, load::run(&options(&endpoint, Mode::Query, true, true)))
        .await
        .expect("load runs");
    assert!(
        report.answered * 10 >= report.sent * 9,
        "answered {} of {}",
        report.answered,
        report.sent
    );
    let _ = stop.send(());
    within(10.0, echo)
        .await
        .expect("echo task")
        .expect("echo stops cleanly");
}

/// The load carts drive a session of any plant: two inputs and two outputs here, at its
/// own rate (ts = 0.1 s), held at its set-points without a fall or an error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_runs_a_two_input_two_output_session() {
    let data = TempDir::new("load-mimo");
    let server = start_server(data.path(), None).await;
    let config: zmpc_proto::SessionConfig = wire(&coupled_session(serde_json::json!({
        "constraints": {"u": [[-2, 2], [-2, 2]]}
    })));
    let options = LoadOptions {
        sessions: 2,
        config: Some(config),
        ..options(&server.endpoint, Mode::Stream, false, false)
    };
    let report = within(30.0, load::run(&options)).await.expect("load runs");
    // 2 carts × 10 Hz × 2 s.
    assert!((36..=44).contains(&report.sent), "sent {}", report.sent);
    assert!(
        report.answered * 10 >= report.sent * 9,
        "answered {} of {}",
        report.answered,
        report.sent
    );
    assert_eq!((report.errors, report.falls), (0, 0));
    let status = server.server.session_status("load-1").expect("configured");
    assert_eq!(status.info.gains.ky.len(), 2);
    assert!(status.stats.steps > 0);
    within(20.0, server.server.shutdown()).await;
}
