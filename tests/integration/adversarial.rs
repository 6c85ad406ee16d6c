//! Hostile input against a live server process: 10⁴ seeded random or malformed payloads
//! go to every key of a live session (step, config, measurement) and of a neighbouring
//! id that has no session, while a clean session runs the paper's scenario closed loop
//! by query and by stream, again and again.
//!
//! - Every payload is answered with a coded Error (never `internal`), on the query's
//!   reply or on the session's command key, except the Measurements streamed to the
//!   neighbour: no server subscribes to a session that does not exist, and none of
//!   them is answered.
//! - The attacked session keeps its config and its step count, the neighbour id gets no
//!   session, and the server keeps running.
//! - Every clean run's forces are bit for bit those of the same run before the attack.
//! - The server's resident memory is reported before and after, and stays bounded.
//!
//! Then tenants that flood: one steps its session by query back to back, one streams
//! measurements as fast as zenoh takes them, one puts configs of the largest session
//! and one configs without end, while a clean cart runs within its rate.
//!
//! - The step floods are answered `rate_limited` beyond 10/ts steps per second after a
//!   burst; the configs beyond the memory budget and the session quota get
//!   `quota_exceeded`.
//! - The clean cart's forces are the offline run's, bit for bit, and the server's memory
//!   stays within its budget.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde_json::{Value, json};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::LinkMode as Mode;
use zmpc_proto::SessionConfig;
use zmpc_proto::limits::{MAX_CONSTRAINT_ROWS, MAX_LEAD, MAX_NC, MAX_NP, MAX_PAYLOAD_BYTES};
use zmpc_tests::{
    ServerProcess, TempDir, error_code, free_port, http, raw_get, server_process_args, within, zenoh_client,
};

/// Payloads in the attack.
const PAYLOADS: usize = 10_000;
/// Queries in flight at once.
const IN_FLIGHT: usize = 16;
/// Streamed measurements sent ahead of their error replies (the server's stream queue
/// holds 8 and drops the oldest: a flood is answered only in part, by design).
const STREAM_WINDOW: usize = 4;

const CLEAN: &str = "cart-7";
const VICTIM: &str = "cart-8";
const NEIGHBOUR: &str = "cart-9";

/// SplitMix64: a seeded, fixed generator, so a failing payload can be replayed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    fn bytes(&mut self, len: usize) -> Vec<u8> {
        (0..len).map(|_| self.next() as u8).collect()
    }

    fn printable(&mut self, len: usize) -> Vec<u8> {
        (0..len).map(|_| b' ' + (self.next() % 95) as u8).collect()
    }
}

/// A valid measurement of the victim, as JSON, to be broken.
fn measurement_value(seq: u64) -> Value {
    json!({"seq": seq, "state": [0.01, 0.0, 0.02, 0.0], "reference": 1.0, "u_applied": 0.5})
}

/// A payload that no endpoint may accept: random or structurally broken bytes.
fn broken_bytes(rng: &mut Rng, template: &Value) -> Vec<u8> {
    let text = template.to_string().into_bytes();
    match rng.below(7) {
        0 => {
            let len = 1 + rng.below(512);
            rng.bytes(len)
        }
        1 => {
            let len = 1 + rng.below(512);
            rng.printable(len)
        }
        2 => text[..1 + rng.below(text.len() - 1)].to_vec(),
        3 => {
            let depth = 1 + rng.below(20_000);
            let mut nested = "[".repeat(depth);
            nested.push_str(&"]".repeat(depth));
            nested.into_bytes()
        }
        4 => {
            let mut padded = text.clone();
            padded.resize(MAX_PAYLOAD_BYTES + 1 + rng.below(4096), b' ');
            padded
        }
        5 => {
            let mut invalid_utf8 = text.clone();
            let at = rng.below(invalid_utf8.len());
            invalid_utf8.insert(at, 0xff);
            invalid_utf8
        }
        _ => {
            let mut extra = template.clone();
            extra["unexpected"] = json!(rng.next());
            extra.to_string().into_bytes()
        }
    }
}

/// A Measurement for the victim that is refused: broken bytes, or one bad field.
fn bad_measurement(rng: &mut Rng, seq: u64) -> Vec<u8> {
    let mut value = measurement_value(seq);
    let field = rng.below(12);
    match field {
        0 => return broken_bytes(rng, &value),
        1 => {
            let len = [0, 1, 3, 5, 33, 30_000][rng.below(6)];
            value["state"] = json!(vec![0.0; len]);
        }
        2 => return value.to_string().replace("0.02", "1e999").into_bytes(),
        3 => value["state"][rng.below(4)] = json!(["NaN", null, "inf", {}])[rng.below(4)].clone(),
        4 => value["seq"] = json!([-1, -9_000_000_000i64][rng.below(2)]),
        5 => return value.to_string().replace(&seq.to_string(), "1e30").into_bytes(),
        6 => value["reference"] = json!([[1.0, 2.0], [], "up", {"r": 1}])[rng.below(4)].clone(),
        7 => value["lead"] = json!(MAX_LEAD as u64 + 1 + rng.below(1_000_000) as u64),
        8 => return value.to_string().replace("0.5", "-1e400").into_bytes(),
        9 => value["u_applied"] = json!("half"),
        10 => value["seq"] = json!(1 + rng.below(10)), // stale: the victim is far ahead
        _ => {
            value.as_object_mut().expect("object").remove("state");
        }
    }
    value.to_string().into_bytes()
}

/// A SessionConfig that is refused: broken bytes, or one bad field.
fn bad_config(rng: &mut Rng) -> Vec<u8> {
    let mut value = serde_json::to_value(SessionConfig::default()).expect("config JSON");
    match rng.below(14) {
        0 => return broken_bytes(rng, &value),
        1 => value["np"] = json!([0, MAX_NP + 1, 1_000_000_000_000usize][rng.below(3)]),
        2 => value["nc"] = json!([0, 21, MAX_NC + 1][rng.below(3)]),
        3 => value["ts"] = json!([0.0, -0.1, 1e40, 1e300][rng.below(4)]),
        4 => return value.to_string().replace("0.1", "1e999").into_bytes(),
        5 => value["rw"] = json!(-1.0),
        6 => value["plant"]["cart_pendulum"]["cart_mass"] = json!([-4.0, 0.0][rng.below(2)]),
        7 => value["constraints"]["du"] = json!([10.0, -10.0]),
        8 => value["constraints"]["states"] = json!([{"index": 99, "min": -1.0, "max": 1.0}]),
        9 => value["solver"]["max_iterations"] = json!(10_000_000_000u64),
        10 => value["solver"]["tolerance"] = json!(-1.0),
        11 => value["solver"]["kind"] = json!("guess"),
        12 => {
            value["plant"] = json!({"state_space": {"a": [[1.0]], "b": [[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]], "c": [[1.0]]}})
        }
        _ => value["np"] = json!("twenty"),
    }
    value.to_string().into_bytes()
}

/// Where one payload goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Target {
    Step(&'static str),
    Config(&'static str),
    Measurement(&'static str),
}

impl Target {
    const ALL: [Target; 6] = [
        Target::Step(VICTIM),
        Target::Config(VICTIM),
        Target::Measurement(VICTIM),
        Target::Step(NEIGHBOUR),
        Target::Config(NEIGHBOUR),
        Target::Measurement(NEIGHBOUR),
    ];

    fn key(self) -> String {
        match self {
            Target::Step(id) => format!("zmpc/session/{id}/step"),
            Target::Config(id) => format!("zmpc/session/{id}/config"),
            Target::Measurement(id) => format!("zmpc/session/{id}/measurement"),
        }
    }
}

/// The codes a hostile payload may get; `internal` would be a server bug.
const EXPECTED_CODES: [&str; 6] = [
    "bad_request",
    "bad_measurement",
    "bad_config",
    "unknown_session",
    "stale_measurement",
    "payload_too_large",
];

fn options(endpoint: &str, mode: Mode) -> AgentOptions {
    AgentOptions {
        mode,
        // Far beyond any round trip here: a fallback would change the forces for a reason
        // that is not the attack.
        deadline: Some(Duration::from_secs(5)),
        ..AgentOptions::new(
            vec![endpoint.to_string()],
            CLEAN,
            scenario::builtin("paper-constrained").expect("built-in"),
        )
    }
}

/// The forces of one clean closed-loop run (configuring the clean session afresh).
async fn clean_forces(endpoint: &str, mode: Mode) -> Vec<u64> {
    let report = within(120.0, zmpc_agent::run(&options(endpoint, mode)))
        .await
        .expect("clean run");
    report.trajectory.samples.iter().map(|s| s.u[0].to_bits()).collect()
}

fn resident_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc status");
    status
        .lines()
        .find_map(|line| line.strip_prefix("VmRSS:"))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|kib| kib.parse().ok())
        .expect("VmRSS")
}

/// The streamed payloads to one session id, and the Errors its command key answered.
struct StreamedTo {
    commands: Subscriber<FifoChannelHandler<Sample>>,
    sent: usize,
    answered: usize,
}

impl StreamedTo {
    /// Counts one more payload sent; waits for the answers once STREAM_WINDOW are out.
    async fn sent_one(&mut self, codes: &mut BTreeMap<String, usize>) {
        self.sent += 1;
        if self.sent - self.answered >= STREAM_WINDOW {
            self.collect(codes).await;
        }
    }

    /// Waits until every payload sent has its Error, recording their codes.
    async fn collect(&mut self, codes: &mut BTreeMap<String, usize>) {
        while self.answered < self.sent {
            let sample = within(10.0, self.commands.recv_async())
                .await
                .expect("an Error for every streamed payload");
            *codes.entry(error_code(&sample.payload().to_bytes())).or_default() += 1;
            self.answered += 1;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_thousand_hostile_payloads_leave_a_clean_session_untouched() {
    let data = TempDir::new("adversarial");
    let zenoh_port = free_port();
    // The clean session runs back to back, far faster than real time, again and again:
    // the step-rate limit is lifted here (the next test measures it).
    let mut args = server_process_args(zenoh_port, free_port(), data.path());
    args.extend(["--step-rate-factor".to_string(), "0".to_string()]);
    let server = ServerProcess::start(&args).await;
    let pid = server.child.id().expect("pid");
    let endpoint = format!("tcp/127.0.0.1:{zenoh_port}");
    let zenoh = zenoh_client(&endpoint).await;

    // The unattacked runs, and the victim, live and far ahead in seq.
    let reference_query = clean_forces(&endpoint, Mode::Query).await;
    let reference_stream = clean_forces(&endpoint, Mode::Stream).await;
    let victim_config = SessionConfig {
        rw: Some(0.02),
        ..SessionConfig::default()
    };
    raw_get(
        &zenoh,
        &Target::Config(VICTIM).key(),
        Some(serde_json::to_vec(&victim_config).expect("json")),
    )
    .await
    .expect("victim configured");
    raw_get(
        &zenoh,
        &Target::Step(VICTIM).key(),
        Some(measurement_value(1_000_000).to_string().into_bytes()),
    )
    .await
    .expect("victim stepped");
    let rss_before = resident_kib(pid);

    // The clean session runs closed loop, by query then by stream, until the attack ends.
    let attack_done = Arc::new(AtomicBool::new(false));
    let clean = {
        let endpoint = endpoint.clone();
        let attack_done = Arc::clone(&attack_done);
        tokio::spawn(async move {
            let mut runs = Vec::new();
            while !attack_done.load(Ordering::Acquire) || runs.len() < 2 {
                let mode = if runs.len() % 2 == 0 { Mode::Query } else { Mode::Stream };
                runs.push((mode, clean_forces(&endpoint, mode).await));
            }
            runs
        })
    };

    // The attack: queries IN_FLIGHT at a time, streamed payloads in small windows.
    let mut streamed = BTreeMap::new();
    for id in [VICTIM, NEIGHBOUR] {
        let commands = within(10.0, zenoh.declare_subscriber(format!("zmpc/session/{id}/command")))
            .await
            .expect("subscriber");
        streamed.insert(
            id,
            StreamedTo {
                commands,
                sent: 0,
                answered: 0,
            },
        );
    }
    let mut rng = Rng(0x5eed_0005);
    let mut codes: BTreeMap<(Target, String), usize> = BTreeMap::new();
    let mut stream_codes: BTreeMap<String, usize> = BTreeMap::new();
    let mut queries = tokio::task::JoinSet::new();
    for index in 0..PAYLOADS {
        let target = Target::ALL[rng.below(Target::ALL.len())];
        let payload = match target {
            Target::Config(_) => bad_config(&mut rng),
            Target::Step(_) | Target::Measurement(_) => bad_measurement(&mut rng, 2_000_000 + index as u64),
        };
        match target {
            Target::Measurement(id) => {
                // Block, not drop, when zenoh's queue is full: every payload must arrive.
                let put = zenoh
                    .put(target.key(), payload)
                    .congestion_control(CongestionControl::Block);
                within(5.0, put).await.expect("put");
                let stream = streamed.get_mut(id).expect("a streamed id");
                if id == NEIGHBOUR {
                    stream.sent += 1;
                } else {
                    stream.sent_one(&mut stream_codes).await;
                }
            }
            Target::Step(_) | Target::Config(_) => {
                if queries.len() >= IN_FLIGHT {
                    let (target, code) = within(30.0, queries.join_next())
                        .await
                        .expect("a query")
                        .expect("joins");
                    *codes.entry((target, code)).or_default() += 1;
                }
                let zenoh = zenoh.clone();
                queries.spawn(async move {
                    match raw_get(&zenoh, &target.key(), Some(payload.clone())).await {
                        Ok(reply) => panic!(
                            "{target:?} accepted a hostile payload {:?}: {:?}",
                            String::from_utf8_lossy(&payload[..payload.len().min(200)]),
                            String::from_utf8_lossy(&reply)
                        ),
                        Err(error) => (target, error_code(&error)),
                    }
                });
            }
        }
    }
    while let Some(joined) = within(30.0, queries.join_next()).await {
        let (target, code) = joined.expect("joins");
        *codes.entry((target, code)).or_default() += 1;
    }
    let unanswerable = streamed.remove(NEIGHBOUR).expect("the neighbour's stream");
    for target in streamed.values_mut() {
        target.collect(&mut stream_codes).await;
    }
    attack_done.store(true, Ordering::Release);
    let runs = within(300.0, clean).await.expect("clean runs");
    let rss_after = resident_kib(pid);

    // Every payload got a coded, expected Error, but those streamed to no session, which
    // reached no server (the clean runs took long enough for any stray answer to come).
    let answered: usize = codes.values().sum::<usize>() + stream_codes.values().sum::<usize>();
    assert_eq!(answered + unanswerable.sent, PAYLOADS);
    assert!(unanswerable.sent > 0);
    let stray = unanswerable.commands.try_recv().expect("subscriber open");
    assert!(
        stray.is_none(),
        "a Measurement to a session that does not exist was answered"
    );
    for ((target, code), count) in &codes {
        println!("{target:?}: {count} × {code}");
        assert!(EXPECTED_CODES.contains(&code.as_str()), "{target:?} got {code}");
    }
    for (code, count) in &stream_codes {
        println!("streamed: {count} × {code}");
        assert!(EXPECTED_CODES.contains(&code.as_str()), "stream got {code}");
    }
    // The clean session's forces are those of the unattacked runs, bit for bit.
    for (run, (mode, forces)) in runs.iter().enumerate() {
        let reference = if *mode == Mode::Query {
            &reference_query
        } else {
            &reference_stream
        };
        assert_eq!(forces, reference, "clean run {run} ({mode:?}) moved under attack");
    }
    println!(
        "{} clean runs under attack; server RSS {rss_before} KiB before, {rss_after} KiB after",
        runs.len()
    );
    // The attacked session kept its config and its steps; the neighbour got no session.
    let config: SessionConfig = serde_json::from_slice(
        &raw_get(&zenoh, &Target::Config(VICTIM).key(), None)
            .await
            .expect("victim config"),
    )
    .expect("config");
    assert_eq!(config, victim_config, "the victim's config changed");
    assert_eq!(
        error_code(
            &raw_get(&zenoh, &Target::Config(NEIGHBOUR).key(), None)
                .await
                .expect_err("none")
        ),
        "unknown_session"
    );
    let next: zmpc_proto::Command = serde_json::from_slice(
        &raw_get(
            &zenoh,
            &Target::Step(VICTIM).key(),
            Some(measurement_value(1_000_001).to_string().into_bytes()),
        )
        .await
        .expect("the victim still steps"),
    )
    .expect("Command");
    assert!(next.u[0].is_finite());
    // Bounded memory: 10⁴ payloads of up to 68 KiB went through; the server keeps none.
    assert!(
        rss_after < rss_before + 64 * 1024,
        "RSS grew from {rss_before} KiB to {rss_after} KiB"
    );
    within(10.0, zenoh.close()).await.expect("close");
    server.kill_9().await;
}

/// The largest session the limits accept: 4·nc input rows and 2·np angle rows fill
/// every constraint row (about 10 MiB, mostly Hildreth's dual matrix).
fn largest_config() -> Value {
    let nc = MAX_NC;
    let np = (MAX_CONSTRAINT_ROWS - 4 * nc) / 2;
    json!({
        "np": np, "nc": nc, "ts": 0.01, "rw": 1.0,
        "constraints": {"u": [-40, 40], "du": [-10, 10], "states": [{"index": 2, "min": -0.2, "max": 0.2}]},
    })
}

/// What one flooding task got back: codes and counts.
type Codes = BTreeMap<String, usize>;

/// Counts one reply under "ok", or under its error code.
fn count_reply(codes: &mut Codes, reply: Result<(), Vec<u8>>) {
    let code = reply.map_or_else(|error| error_code(&error), |()| "ok".to_string());
    *codes.entry(code).or_default() += 1;
}

/// Steps session `id` by query, back to back with increasing seq, until `done`.
async fn flood_by_query(endpoint: String, id: &'static str, done: Arc<AtomicBool>) -> Codes {
    let zenoh = zenoh_client(&endpoint).await;
    let key = format!("zmpc/session/{id}/step");
    let mut codes = Codes::new();
    let mut seq = 1;
    while !done.load(Ordering::Acquire) {
        let payload = measurement_value(seq).to_string().into_bytes();
        count_reply(&mut codes, raw_get(&zenoh, &key, Some(payload)).await.map(drop));
        seq += 1;
    }
    within(10.0, zenoh.close()).await.expect("close");
    codes
}

/// Publishes measurements of session `id` as fast as zenoh takes them until `done`,
/// and counts the replies on its command key.
async fn flood_by_stream(endpoint: String, id: &'static str, done: Arc<AtomicBool>) -> (usize, Codes) {
    let zenoh = zenoh_client(&endpoint).await;
    let commands = within(10.0, zenoh.declare_subscriber(format!("zmpc/session/{id}/command")))
        .await
        .expect("subscriber");
    let publisher = within(10.0, zenoh.declare_publisher(format!("zmpc/session/{id}/measurement")))
        .await
        .expect("publisher");
    let mut sent = 0;
    let mut codes = Codes::new();
    while !done.load(Ordering::Acquire) {
        sent += 1;
        let payload = measurement_value(sent as u64).to_string().into_bytes();
        within(5.0, publisher.put(payload)).await.expect("put");
        while let Ok(Some(sample)) = commands.try_recv() {
            let bytes = sample.payload().to_bytes();
            let command = serde_json::from_slice::<zmpc_proto::Command>(&bytes);
            count_reply(&mut codes, command.map(drop).map_err(|_| bytes.into_owned()));
        }
        if sent % 64 == 0 {
            tokio::task::yield_now().await;
        }
    }
    // A flooder's session may still hold a backlog of its own puts, so zenoh's close can
    // hit its own timeout: that is the flooder's cost, not what this test checks.
    if let Err(error) = within(30.0, zenoh.close()).await {
        eprintln!("the stream flooder's session closed with: {error}");
    }
    (sent, codes)
}

/// Config puts of `count` sessions `{prefix}-{i}`, in order; the codes they got.
async fn config_flood(zenoh: &zenoh::Session, prefix: &str, count: usize, config: &Value) -> Codes {
    let mut codes = Codes::new();
    for i in 0..count {
        let key = format!("zmpc/session/{prefix}-{i}/config");
        count_reply(
            &mut codes,
            raw_get(zenoh, &key, Some(config.to_string().into_bytes()))
                .await
                .map(drop),
        );
    }
    codes
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flooding_tenants_are_refused_and_a_clean_cart_keeps_its_forces() {
    const MAX_SESSIONS: usize = 40;
    const MEMORY_MIB: usize = 128;
    let data = TempDir::new("adversarial-tenants");
    let zenoh_port = free_port();
    let http_port = free_port();
    let mut args = server_process_args(zenoh_port, http_port, data.path());
    args.extend(
        [
            "--max-sessions",
            &MAX_SESSIONS.to_string(),
            "--session-memory-mib",
            &MEMORY_MIB.to_string(),
            // The controllers' footprints alone: a recording's bound counts in the
            // budget too (the registry's own test), and would change the counts below.
            "--recording-seconds",
            "0",
        ]
        .map(String::from),
    );
    let server = ServerProcess::start(&args).await;
    let pid = server.child.id().expect("pid");
    let endpoint = format!("tcp/127.0.0.1:{zenoh_port}");
    let zenoh = zenoh_client(&endpoint).await;
    let paper = serde_json::to_value(SessionConfig::default()).expect("json");
    for id in ["flood-query", "flood-stream"] {
        raw_get(
            &zenoh,
            &format!("zmpc/session/{id}/config"),
            Some(paper.to_string().into_bytes()),
        )
        .await
        .expect("flooder configured");
    }
    let rss_before = resident_kib(pid);
    // Before the attack: the clean cart's round trip alone, for the comparison.
    let alone = within(60.0, zmpc_agent::run(&options(&endpoint, Mode::Stream)))
        .await
        .expect("clean run alone");

    // The clean cart: three runs of the paper's constrained scenario, a second apart,
    // while the others attack: with the run alone, 4 × 150 steps, within its burst of
    // 1000 and its rate.
    let clean = {
        let endpoint = endpoint.clone();
        tokio::spawn(async move {
            let mut reports = Vec::new();
            for _ in 0..3 {
                let options = options(&endpoint, Mode::Stream);
                reports.push(within(60.0, zmpc_agent::run(&options)).await.expect("clean run"));
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            reports
        })
    };

    let done = Arc::new(AtomicBool::new(false));
    let started = std::time::Instant::now();
    let by_query = tokio::spawn(flood_by_query(endpoint.clone(), "flood-query", Arc::clone(&done)));
    let by_stream = tokio::spawn(flood_by_stream(endpoint.clone(), "flood-stream", Arc::clone(&done)));
    let hogs = config_flood(&zenoh, "hog", 30, &largest_config()).await;
    let many = config_flood(&zenoh, "many", 2 * MAX_SESSIONS, &paper).await;

    let reports = within(200.0, clean).await.expect("joins");
    done.store(true, Ordering::Release);
    let query_codes = within(20.0, by_query).await.expect("joins");
    let (stream_sent, stream_codes) = within(45.0, by_stream).await.expect("joins");
    let flood_seconds = started.elapsed().as_secs_f64();
    let rss_after = resident_kib(pid);

    // The clean cart got every Command in time: its forces are the offline run's, bit
    // for bit, in every run.
    let offline = zmpc_agent::simulate(&scenario::builtin("paper-constrained").expect("built-in")).expect("offline");
    let forces = |trajectory: &zmpc_agent::Trajectory| -> Vec<u64> {
        trajectory.samples.iter().map(|s| s.u[0].to_bits()).collect()
    };
    for (run, report) in reports.iter().enumerate() {
        assert_eq!(
            forces(&report.trajectory),
            forces(&offline),
            "clean run {run}: the forces moved under attack"
        );
    }

    // The step floods were limited to 10/ts = 100 steps/s after a burst of 1000.
    let admitted_at_most = 1001.0 + 100.0 * flood_seconds;
    let query_ok = query_codes.get("ok").copied().unwrap_or(0);
    let stream_ok = stream_codes.get("ok").copied().unwrap_or(0);
    println!(
        "over {flood_seconds:.1} s: query flood {query_codes:?}; stream flood sent {stream_sent}, answered {stream_codes:?}"
    );
    for (name, ok, codes) in [("query", query_ok, &query_codes), ("stream", stream_ok, &stream_codes)] {
        assert!(ok as f64 <= admitted_at_most, "{name} flood: {ok} steps admitted");
        assert!(
            codes.keys().all(|code| code == "ok" || code == "rate_limited"),
            "{name}: {codes:?}"
        );
    }
    assert!(
        query_codes.get("rate_limited").copied().unwrap_or(0) > 0,
        "the query flood was not limited"
    );
    assert!(
        stream_codes.get("rate_limited").copied().unwrap_or(0) > 0,
        "the stream flood was not limited"
    );

    // The memory budget took about 12 of the 10 MiB sessions; the count quota held at 40.
    println!("largest-session configs: {hogs:?}; paper-size configs: {many:?}");
    let hogs_ok = hogs.get("ok").copied().unwrap_or(0);
    assert!((8..=12).contains(&hogs_ok), "{hogs:?}");
    assert_eq!(hogs.get("quota_exceeded"), Some(&(30 - hogs_ok)), "{hogs:?}");
    let hosted = 3 + hogs_ok + many.get("ok").copied().unwrap_or(0);
    assert_eq!(hosted, MAX_SESSIONS, "{many:?}");
    assert_eq!(many.len(), 2, "{many:?}");
    let (status, body) = http(
        format!("127.0.0.1:{http_port}").parse().expect("address"),
        "PUT",
        "/api/v1/sessions/one-more",
        Some(paper.to_string().as_bytes()),
        None,
    )
    .await;
    assert_eq!((status, error_code(&body).as_str()), (403, "quota_exceeded"));

    for report in &reports {
        println!(
            "clean cart: {} steps bit-equal to offline, round trip p50 {:.0} µs, p99 {:.0} µs",
            report.trajectory.samples.len(),
            report.round_trip_us(0.5).unwrap_or(f64::NAN),
            report.round_trip_us(0.99).unwrap_or(f64::NAN),
        );
    }
    println!(
        "clean cart alone: round trip p50 {:.0} µs, p99 {:.0} µs",
        alone.round_trip_us(0.5).unwrap_or(f64::NAN),
        alone.round_trip_us(0.99).unwrap_or(f64::NAN),
    );
    println!("server RSS {rss_before} KiB before, {rss_after} KiB after");
    let budget_kib = (MEMORY_MIB * 1024) as u64;
    // Beyond the sessions' budget: zenoh's buffers, and the allocator's fragmentation
    // from 30 concurrent builds of ~10 MiB sessions, 18 of them refused and freed. That
    // part moves with the order of allocations and the machine's load (RSS grew by
    // 156–163 MiB in all, standalone and under the whole suite), while the bytes the
    // sessions hold are checked to 1 % by control/tests/footprint.rs. An unbounded
    // growth still fails.
    assert!(
        rss_after < rss_before + budget_kib + 48 * 1024,
        "RSS grew from {rss_before} KiB to {rss_after} KiB, past the {MEMORY_MIB} MiB budget"
    );
    within(10.0, zenoh.close()).await.expect("close");
    server.kill_9().await;
}
