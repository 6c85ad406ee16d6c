//! A session's recording and live view over the real HTTP server: the MCAP download
//! replays to the server's own forces through a tune and a reset, the CSV has the
//! agent's columns, the live view streams while the session steps and ends with it,
//! and the dashboard's cookie follows the admin token's rules.

use std::io::BufRead;
use std::net::SocketAddr;
use std::time::Duration;

use zmpc_control::SimulatedPlant;
use zmpc_proto::{Command, LiveUpdate, Measurement, SessionConfig};
use zmpc_recording::Recording;
use zmpc_tests::{TempDir, http, http_with, start_server, within};

/// Steps session `id` over HTTP for seq `seqs`, closing the loop on a simulated cart;
/// returns the last state.
async fn drive(address: SocketAddr, id: &str, seqs: std::ops::Range<u64>, state: &mut [f64]) -> Vec<Command> {
    let config = SessionConfig::default();
    let plant = SimulatedPlant::new(&config.plant).expect("plant");
    let mut commands = Vec::new();
    for seq in seqs {
        let reference = if seq < 10 { 0.0 } else { 1.0 };
        let measurement = Measurement::new(seq, state.to_vec(), reference);
        let body = serde_json::to_vec(&measurement).expect("encode");
        let (status, reply) = http(
            address,
            "POST",
            &format!("/api/v1/sessions/{id}/step"),
            Some(&body),
            None,
        )
        .await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&reply));
        let command: Command = serde_json::from_slice(&reply).expect("command");
        plant.advance(state, &command.u, config.ts, 10);
        commands.push(command);
    }
    commands
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_downloaded_recording_replays_to_the_servers_forces_through_a_tune_and_a_reset() {
    let data = TempDir::new("recording-replay");
    let server = start_server(data.path(), None).await;
    let address = server.http;
    let (status, _) = http(address, "PUT", "/api/v1/sessions/cart", Some(b"{}"), None).await;
    assert_eq!(status, 201);
    let mut state = vec![0.0, 0.0, 0.05, 0.0];
    let mut commands = drive(address, "cart", 1..31, &mut state).await;
    let tune = br#"{"rw": 0.02, "constraints": {"du": [-4, 4]}}"#;
    let (status, _) = http(address, "PATCH", "/api/v1/sessions/cart", Some(tune), None).await;
    assert_eq!(status, 200);
    commands.extend(drive(address, "cart", 31..61, &mut state).await);
    let (status, _) = http(address, "POST", "/api/v1/sessions/cart/reset", None, None).await;
    assert_eq!(status, 204);
    commands.extend(drive(address, "cart", 61..91, &mut state).await);

    let (status, bytes) = http(
        address,
        "GET",
        "/api/v1/sessions/cart/recording?format=mcap",
        None,
        None,
    )
    .await;
    assert_eq!(status, 200);
    let recording = Recording::from_mcap(&bytes).expect("an MCAP file");
    assert_eq!(recording.steps.len(), 90);
    let changes: Vec<_> = recording.configs.iter().map(|change| change.message.change).collect();
    use zmpc_proto::ConfigChange::{Configure, Reset, Tune};
    assert_eq!(changes, [Configure, Tune, Reset]);
    for (step, sent) in recording.steps.iter().zip(&commands) {
        let recorded = step.command.as_ref().expect("the server records its Command");
        assert_eq!(recorded, sent, "the recording holds the Command as sent");
        assert!(step.sent_ns >= step.received_ns);
    }

    // With the recorded config, every force again, to the bit.
    let report = zmpc_agent::replay(&recording, None, 0.0).expect("replays");
    assert_eq!(report.compared(), 90);
    assert_eq!(report.differing().count(), 0, "{report}");
    assert_eq!(report.largest().expect("largest").1, 0.0);
    // The tune mattered: replayed without it, the forces differ after it, not before.
    let untuned = zmpc_agent::replay(&recording, Some(&SessionConfig::default()), 1e-9).expect("replays");
    assert_eq!(untuned.skipped_tunes, 1);
    let first = untuned.differing().next().expect("a difference").seq;
    assert!(first > 30, "the forces differ from the tune on, not before: {first}");

    // The CSV has the agent's columns, then the times.
    let (status, csv) = http(address, "GET", "/api/v1/sessions/cart/recording?format=csv", None, None).await;
    assert_eq!(status, 200);
    let csv = String::from_utf8(csv).expect("text");
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("k,t,r,x,xdot,theta,thetadot,u,du,cost,status,iterations,received_ns,sent_ns")
    );
    let rows: Vec<Vec<&str>> = lines.map(|line| line.split(',').collect()).collect();
    assert_eq!(rows.len(), 90);
    for (row, command) in rows.iter().zip(&commands) {
        assert_eq!(row[7].parse::<f64>().expect("u"), command.u[0]);
        assert_eq!(row[10], command.status.as_str());
    }
    let (status, reply) = http(address, "GET", "/api/v1/sessions/cart/recording?format=bag", None, None).await;
    assert_eq!(status, 400);
    assert_eq!(zmpc_tests::error_code(&reply), "bad_request");
    within(20.0, server.server.shutdown()).await;
}

/// Reads `GET path` as Server-Sent Events until `events` have arrived, an `end` event
/// arrives or the stream ends; returns (event, data) pairs.
async fn read_events(
    address: SocketAddr,
    path: &str,
    headers: Vec<(String, String)>,
    events: usize,
) -> Vec<(String, String)> {
    let url = format!("http://{address}{path}");
    let read = tokio::task::spawn_blocking(move || {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(Duration::from_secs(10)))
            .build()
            .into();
        let mut request = agent.get(&url);
        for (name, value) in &headers {
            request = request.header(name, value);
        }
        let response = request.call().expect("the live view opens");
        let reader = std::io::BufReader::new(response.into_body().into_reader());
        let mut found = Vec::new();
        let mut event = String::new();
        for line in reader.lines() {
            let Ok(line) = line else { break };
            if let Some(name) = line.strip_prefix("event: ") {
                event = name.to_string();
            } else if let Some(data) = line.strip_prefix("data: ") {
                let ended = event == "end";
                found.push((std::mem::take(&mut event), data.to_string()));
                if found.len() == events || ended {
                    break;
                }
            }
        }
        found
    });
    within(15.0, read).await.expect("reader")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_view_streams_the_steps_and_ends_with_the_session() {
    let data = TempDir::new("recording-live");
    let server = start_server(data.path(), None).await;
    let address = server.http;
    let (status, _) = http(address, "PUT", "/api/v1/sessions/live", Some(b"{}"), None).await;
    assert_eq!(status, 201);
    let reader = tokio::spawn(read_events(address, "/api/v1/sessions/live/live", Vec::new(), 8));
    let mut state = vec![0.0, 0.0, 0.05, 0.0];
    for round in 0..8 {
        drive(address, "live", round * 5 + 1..round * 5 + 6, &mut state).await;
        tokio::time::sleep(Duration::from_millis(120)).await;
    }
    let events = within(15.0, reader).await.expect("events");
    assert_eq!(events.len(), 8);
    let updates: Vec<LiveUpdate> = events
        .iter()
        .map(|(event, data)| {
            assert_eq!(event, "update");
            serde_json::from_str(data).expect("a LiveUpdate")
        })
        .collect();
    let seqs: Vec<u64> = updates
        .iter()
        .flat_map(|update| update.points.iter().map(|p| p.seq))
        .collect();
    assert!(
        seqs.windows(2).all(|pair| pair[0] < pair[1]),
        "each sample once, in order: {seqs:?}"
    );
    assert!(
        updates.last().expect("last").steps > updates[0].steps,
        "the counters advance"
    );
    assert!(seqs.len() >= 20, "the steps reach the view: {seqs:?}");
    for point in updates.iter().flat_map(|update| &update.points) {
        assert_eq!(point.y, [point.x[0]], "y = C·x, the cart's position");
        assert!(point.u[0].abs() <= 10.0 * point.seq as f64);
    }
    for point in updates.iter().flat_map(|update| &update.points) {
        assert_eq!(
            point.measured, None,
            "a session without an estimator has no measured values"
        );
    }
    // A view opened later starts with the whole recording: all 40 samples, though an
    // event after the first carries at most 25.
    let history = read_events(address, "/api/v1/sessions/live/live", Vec::new(), 1).await;
    let first: LiveUpdate = serde_json::from_str(&history[0].1).expect("a LiveUpdate");
    assert_eq!(
        first.points.iter().map(|p| p.seq).collect::<Vec<_>>(),
        (1..=40).collect::<Vec<_>>()
    );
    // Deleting the session ends its view.
    let reader = tokio::spawn(read_events(address, "/api/v1/sessions/live/live", Vec::new(), 100));
    tokio::time::sleep(Duration::from_millis(250)).await;
    let (status, _) = http(address, "DELETE", "/api/v1/sessions/live", None, None).await;
    assert_eq!(status, 204);
    let events = within(15.0, reader).await.expect("events");
    let (last, reason) = events.last().expect("an event");
    assert_eq!(last, "end");
    assert!(reason.contains("no session"), "{reason}");
    let (status, _) = http(address, "GET", "/api/v1/sessions/live/live", None, None).await;
    assert_eq!(status, 404);
    within(20.0, server.server.shutdown()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_login_sets_a_cookie_that_follows_the_token_rules() {
    let data = TempDir::new("recording-auth");
    let token = "dash-s3cret";
    let server = start_server(data.path(), Some(token)).await;
    let address = server.http;
    // The pages send a visitor without the token to the login.
    let page = http_with(address, "GET", "/sessions/a", None, &[]).await;
    assert_eq!(page.status, 303);
    assert_eq!(page.header("location"), Some("/login?next=/sessions/a"));
    // A wrong token is refused and sets nothing.
    let form = ("Content-Type", "application/x-www-form-urlencoded".to_string());
    let refused = http_with(
        address,
        "POST",
        "/login",
        Some(b"token=guess&next=/"),
        std::slice::from_ref(&form),
    )
    .await;
    assert_eq!(refused.status, 401);
    assert!(refused.header("set-cookie").is_none());
    assert!(String::from_utf8_lossy(&refused.body).contains("Wrong token"));
    // The right one sets the cookie and returns to the page, never to another site.
    let body = format!("token={token}&next=//elsewhere.example");
    let login = http_with(address, "POST", "/login", Some(body.as_bytes()), &[form]).await;
    assert_eq!(login.status, 303);
    assert_eq!(login.header("location"), Some("/"));
    let cookie = login.header("set-cookie").expect("a cookie").to_string();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    let cookie = ("Cookie", cookie.split(';').next().expect("pair").to_string());
    assert_eq!(
        http_with(address, "GET", "/", None, std::slice::from_ref(&cookie))
            .await
            .status,
        200
    );
    // Reads by cookie, as GET on the API by header.
    assert_eq!(
        http_with(address, "GET", "/api/v1/sessions", None, std::slice::from_ref(&cookie))
            .await
            .status,
        200
    );
    // A write by cookie needs the dashboard's header too.
    let put = http_with(
        address,
        "PUT",
        "/api/v1/sessions/a",
        Some(b"{}"),
        std::slice::from_ref(&cookie),
    )
    .await;
    assert_eq!(put.status, 401);
    let dashboard = ("X-Zmpc-Dashboard", "1".to_string());
    let put = http_with(
        address,
        "PUT",
        "/api/v1/sessions/a",
        Some(b"{}"),
        &[cookie.clone(), dashboard],
    )
    .await;
    assert_eq!(put.status, 201);
    // The live view and the recording are API reads: no token, no data.
    assert_eq!(http(address, "GET", "/api/v1/sessions/a/live", None, None).await.0, 401);
    assert_eq!(
        http(address, "GET", "/api/v1/sessions/a/recording", None, None).await.0,
        401
    );
    let events = read_events(
        address,
        "/api/v1/sessions/a/live",
        vec![(cookie.0.to_string(), cookie.1.clone())],
        1,
    )
    .await;
    assert_eq!(events[0].0, "update");
    within(20.0, server.server.shutdown()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_view_of_an_estimating_session_carries_its_measured_values() {
    let data = TempDir::new("recording-live-measured");
    let server = start_server(data.path(), None).await;
    let address = server.http;
    let config = br#"{"estimator": {"kind": "kalman", "measured": [0, 2]}}"#;
    let (status, reply) = http(address, "PUT", "/api/v1/sessions/seen", Some(config), None).await;
    assert_eq!(status, 201, "{}", String::from_utf8_lossy(&reply));
    for seq in 1..=5u64 {
        let measured = [0.01 * seq as f64, 0.002];
        let body = format!(
            r#"{{"seq": {seq}, "measured": [{}, {}], "reference": 0}}"#,
            measured[0], measured[1]
        );
        let (status, reply) = http(
            address,
            "POST",
            "/api/v1/sessions/seen/step",
            Some(body.as_bytes()),
            None,
        )
        .await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&reply));
    }
    let events = read_events(address, "/api/v1/sessions/seen/live", Vec::new(), 1).await;
    let update: LiveUpdate = serde_json::from_str(&events[0].1).expect("a LiveUpdate");
    assert_eq!(update.points.len(), 5);
    for point in &update.points {
        assert_eq!(
            point.measured,
            Some(vec![0.01 * point.seq as f64, 0.002]),
            "as measured, in estimator.measured's order"
        );
        assert_eq!(point.x.len(), 4, "the estimate of the whole state");
        if point.seq >= 3 {
            assert!(
                point.x[1] > 0.0,
                "x is the estimate: a velocity from the rising positions, {:?}",
                point.x
            );
        }
    }
    within(20.0, server.server.shutdown()).await;
}
