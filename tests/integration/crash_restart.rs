//! A real-time agent process survives `kill -9` of the server process and its restart
//! 2 s later: it stays up on its fallback, reconnects by itself and resumes on the
//! restored session without a force jump beyond the Δu bound. Asserted from the agent's
//! CSV.

use std::time::Duration;

use zmpc_tests::{AgentRow, ServerProcess, TempDir, binary, free_port, read_agent_csv, server_process_args, within};

/// The paper's Δu bound, in N per sample.
const DU_BOUND: f64 = 10.0;
/// Hildreth's truncated solution may exceed a bound by its reported violation (about
/// 1e-3 on this scenario, see docs/control.md).
const DU_TOLERANCE: f64 = 0.01;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agent_rides_out_a_server_crash_and_resumes() {
    let data = TempDir::new("crash-restart");
    let zenoh_port = free_port();
    let http_port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{zenoh_port}");
    let server_args = server_process_args(zenoh_port, http_port, data.path());
    let csv = data.path().join("agent.csv");
    let server = ServerProcess::start(&server_args).await;
    let mut agent = tokio::process::Command::new(binary("zmpc-agent"))
        .args([
            "run",
            "--connect",
            endpoint.as_str(),
            "--session",
            "crash",
            "--scenario",
            "paper-constrained",
            "--realtime",
            "--policy",
            "server-compensated",
            "--out",
        ])
        .arg(&csv)
        .env("RUST_LOG", "warn,zenoh=error")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("agent spawns");

    // The scenario runs 15 s; the crash comes 3 s in, in the step response.
    tokio::time::sleep(Duration::from_secs(3)).await;
    server.kill_9().await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let restarted = ServerProcess::start(&server_args).await;
    let status = within(40.0, agent.wait()).await.expect("agent exit status");
    assert!(status.success(), "the agent ran to the end: {status}");
    drop(restarted);

    let rows = read_agent_csv(&std::fs::read_to_string(&csv).expect("agent CSV"));
    assert_eq!(rows.len(), 150);
    for row in &rows {
        assert!(row.theta.abs() < 0.2, "k={}: |theta| = {}", row.k, row.theta.abs());
        assert!(
            row.du.abs() <= DU_BOUND + DU_TOLERANCE,
            "k={}: force jump {} beyond the du bound",
            row.k,
            row.du
        );
    }
    // The outage is the longest run of fallback samples (a lead policy also starts on
    // one sample of fallback, before its first Command).
    let is_fallback = AgentRow::is_fallback;
    let (mut outage_start, mut outage_length, mut run_start) = (0, 0, 0);
    for (i, row) in rows.iter().enumerate() {
        if !is_fallback(row) {
            run_start = i + 1;
        } else if i + 1 - run_start > outage_length {
            (outage_start, outage_length) = (run_start, i + 1 - run_start);
        }
    }
    assert!(
        outage_length >= 15,
        "the 2 s outage ran on the fallback: {outage_length} samples"
    );
    let before = rows[..outage_start].iter().filter(|row| !is_fallback(row)).count();
    assert!(before >= 20, "commands before the crash: {before}");
    let after = rows[outage_start + outage_length..]
        .iter()
        .filter(|row| !is_fallback(row))
        .count();
    assert!(
        after >= 30,
        "the agent reconnected and ran on the restored session: {after} commands after the outage at k={outage_start}..{}",
        outage_start + outage_length
    );
}
