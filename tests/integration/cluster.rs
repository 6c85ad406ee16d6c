//! A cluster of real processes: two meshed `zmpc-router`s and three `zmpc-server`s in
//! client mode attached to both, on deploy/cluster's configuration files (1 s lease).
//!
//! - Configs written through any server, by HTTP or zenoh, are on every server; after
//!   `kill -9` of two of the three the survivor has all 100 acknowledged ones; a server
//!   that rejoins learns of the writes and deletes it missed.
//! - Concurrent writes of one session through two servers leave the same one on all.
//! - In steady state, with one core busy, 30 carts on 3 servers get exactly one reply
//!   to each step query and one Command per streamed Measurement, from the owner every
//!   server names; each server receives its own sessions' messages and no other.
//! - The failover drill: 30 `zmpc-agent` processes at 50 Hz while a server is killed
//!   with `kill -9`, another stopped with SIGSTOP for 3 s, and a router killed: no cart
//!   falls, no Command is sent twice, and no force jumps beyond the Δu bound; once on
//!   an idle machine and once with one core busy. The figures are printed
//!   (docs/reliability.md, "Cluster").

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zmpc_proto::{ClusterView, Command, SessionStatus};
use zmpc_tests::{
    CpuHog, ServerProcess, TempDir, binary, deploy_file, free_port, http, raw_get, read_agent_csv, within,
};

/// The paper's Δu bound, in N per sample, and the truncated solver's overshoot of it.
const DU_BOUND: f64 = 10.0;
const DU_TOLERANCE: f64 = 0.05;

/// Two routers and three servers on loopback.
struct Mesh {
    routers: Vec<Option<ServerProcess>>,
    router_ports: Vec<u16>,
    servers: Vec<Option<ServerProcess>>,
    http: Vec<SocketAddr>,
    data: Vec<TempDir>,
    extra: Vec<String>,
}

impl Mesh {
    /// Starts the routers, then `servers` servers with `extra` flags, and waits until
    /// every server sees all the others.
    async fn start(servers: usize, extra: &[&str]) -> Self {
        let router_ports = vec![free_port(), free_port()];
        let mut routers = Vec::new();
        for (index, file) in ["router-a.json5", "router-b.json5"].into_iter().enumerate() {
            let args = vec![
                "--config".to_string(),
                deploy_file(&format!("cluster/{file}")).display().to_string(),
                "--listen".to_string(),
                format!("tcp/127.0.0.1:{}", router_ports[index]),
                "--connect".to_string(),
                format!("tcp/127.0.0.1:{}", router_ports[1 - index]),
            ];
            routers.push(Some(ServerProcess::router(&args).await));
        }
        let mut mesh = Self {
            routers,
            router_ports,
            servers: Vec::new(),
            http: Vec::new(),
            data: Vec::new(),
            extra: extra.iter().map(|flag| (*flag).to_string()).collect(),
        };
        for _ in 0..servers {
            mesh.http.push(SocketAddr::from(([127, 0, 0, 1], free_port())));
            mesh.data.push(TempDir::new("cluster"));
            let index = mesh.servers.len();
            let server = ServerProcess::start(&mesh.server_args(index)).await;
            mesh.servers.push(Some(server));
        }
        mesh.await_members(servers).await;
        mesh
    }

    fn endpoints(&self) -> Vec<String> {
        self.router_ports
            .iter()
            .map(|port| format!("tcp/127.0.0.1:{port}"))
            .collect()
    }

    fn server_args(&self, index: usize) -> Vec<String> {
        let mut args = vec![
            "--zenoh-config".to_string(),
            deploy_file("cluster/server.json5").display().to_string(),
        ];
        for endpoint in self.endpoints() {
            args.extend(["--connect".to_string(), endpoint]);
        }
        args.extend([
            "--http".to_string(),
            self.http[index].to_string(),
            "--data-dir".to_string(),
            self.data[index].path().display().to_string(),
        ]);
        args.extend(self.extra.iter().cloned());
        args
    }

    /// (Re)starts server `index` on its data dir.
    async fn restart(&mut self, index: usize) {
        self.servers[index] = Some(ServerProcess::start(&self.server_args(index)).await);
    }

    async fn view(&self, index: usize) -> ClusterView {
        let (status, body) = http(self.http[index], "GET", "/api/v1/cluster", None, None).await;
        assert_eq!(status, 200);
        serde_json::from_slice(&body).expect("ClusterView")
    }

    /// Waits until every running server sees `count` live servers.
    async fn await_members(&self, count: usize) {
        within(20.0, async {
            loop {
                let mut agreed = true;
                for index in self.running() {
                    agreed &= self.view(index).await.servers.len() == count;
                }
                if agreed {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await;
    }

    fn running(&self) -> Vec<usize> {
        (0..self.servers.len())
            .filter(|index| self.servers[*index].is_some())
            .collect()
    }

    async fn kill_server(&mut self, index: usize) {
        self.servers[index].take().expect("running").kill_9().await;
    }

    async fn put(&self, index: usize, id: &str, config: &serde_json::Value) {
        let body = serde_json::to_vec(config).expect("json");
        let (status, reply) = http(
            self.http[index],
            "PUT",
            &format!("/api/v1/sessions/{id}"),
            Some(&body),
            None,
        )
        .await;
        assert!(
            status == 200 || status == 201,
            "PUT {id} on server {index}: {status} {}",
            String::from_utf8_lossy(&reply)
        );
    }

    /// Counter `name` with labels `labels` (as written in the exposition) of server `index`.
    async fn counter(&self, index: usize, name: &str, labels: &str) -> u64 {
        let (status, body) = http(self.http[index], "GET", "/metrics", None, None).await;
        assert_eq!(status, 200);
        let text = String::from_utf8(body).expect("utf-8");
        let series = format!("{name}{labels} ");
        text.lines()
            .find_map(|line| line.strip_prefix(&series))
            .unwrap_or_else(|| panic!("no {series} in /metrics"))
            .parse()
            .expect("a count")
    }

    async fn status(&self, index: usize, id: &str) -> Option<SessionStatus> {
        let (status, body) = http(self.http[index], "GET", &format!("/api/v1/sessions/{id}"), None, None).await;
        match status {
            200 => Some(serde_json::from_slice(&body).expect("SessionStatus")),
            404 => None,
            other => panic!("GET {id}: {other}"),
        }
    }
}

/// A zenoh client of both routers.
async fn client_of(mesh: &Mesh) -> zenoh::Session {
    let config = zmpc_client::ClientBuilder::default()
        .endpoints(mesh.endpoints())
        .zenoh_config()
        .expect("config");
    within(10.0, zenoh::open(config)).await.expect("zenoh opens")
}

/// The config of session i of the replication test: a horizon that tells them apart.
fn numbered_config(i: usize) -> serde_json::Value {
    serde_json::json!({"np": 10 + i % 40, "rw": 0.1 + i as f64 / 1000.0})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_configs_survive_two_of_three_servers_killed() {
    let mut mesh = Mesh::start(3, &[]).await;
    let zenoh = client_of(&mesh).await;
    // 100 configs: by HTTP on each server in turn, every third by a zenoh query (which
    // the session's owner answers); five more are created and deleted, on other servers.
    for i in 0..100 {
        let id = format!("cfg-{i}");
        let config = numbered_config(i);
        if i % 3 == 2 {
            let key = format!("zmpc/session/{id}/config");
            let reply = raw_get(&zenoh, &key, Some(serde_json::to_vec(&config).expect("json"))).await;
            assert!(
                reply.is_ok(),
                "zenoh config {id}: {:?}",
                reply.map_err(|e| String::from_utf8_lossy(&e).into_owned())
            );
        } else {
            mesh.put(i % 3, &id, &config).await;
        }
    }
    for i in 0..5 {
        let id = format!("gone-{i}");
        mesh.put(i % 3, &id, &serde_json::json!({})).await;
        let (status, _) = http(
            mesh.http[(i + 1) % 3],
            "DELETE",
            &format!("/api/v1/sessions/{id}"),
            None,
            None,
        )
        .await;
        assert_eq!(status, 204);
    }
    // A tune through one server is on the others, with the session's owner named alike.
    let tune = br#"{"rw": 0.5}"#;
    let (status, _) = http(mesh.http[2], "PATCH", "/api/v1/sessions/cfg-0", Some(tune), None).await;
    assert_eq!(status, 200);
    let owners: Vec<String> = {
        let mut owners = Vec::new();
        for index in 0..3 {
            let status = mesh.status(index, "cfg-0").await.expect("on every server");
            assert_eq!(status.info.config.rw, Some(0.5));
            owners.push(status.owner);
        }
        owners
    };
    assert!(owners.iter().all(|owner| *owner == owners[0]), "{owners:?}");
    let view = mesh.view(0).await;
    assert_eq!(view.servers.iter().map(|server| server.sessions).sum::<usize>(), 100);

    // Two of three killed: the survivor has every acknowledged config.
    mesh.kill_server(0).await;
    mesh.kill_server(2).await;
    for i in 0..100 {
        let status = mesh.status(1, &format!("cfg-{i}")).await.expect("kept");
        let expected = numbered_config(i);
        assert_eq!(
            status.info.config.np as u64,
            expected["np"].as_u64().expect("np"),
            "cfg-{i}"
        );
        let rw = if i == 0 {
            0.5
        } else {
            expected["rw"].as_f64().expect("rw")
        };
        assert_eq!(status.info.config.rw, Some(rw), "cfg-{i}");
    }
    for i in 0..5 {
        assert!(mesh.status(1, &format!("gone-{i}")).await.is_none(), "gone-{i} deleted");
    }
    mesh.await_members(1).await;
    assert_eq!(mesh.view(1).await.servers[0].sessions, 100);

    // While they are down: three deletes and two new sessions on the survivor.
    for i in 0..3 {
        let (status, _) = http(mesh.http[1], "DELETE", &format!("/api/v1/sessions/cfg-{i}"), None, None).await;
        assert_eq!(status, 204);
    }
    for i in 0..2 {
        mesh.put(1, &format!("new-{i}"), &serde_json::json!({"np": 33})).await;
    }
    // A killed server restarts on its own store and aligns before it serves: the
    // deletes' tombstones win over its older copies, and the new sessions arrive.
    mesh.restart(0).await;
    for i in 0..3 {
        assert!(
            mesh.status(0, &format!("cfg-{i}")).await.is_none(),
            "cfg-{i} deleted while away"
        );
    }
    for i in 0..2 {
        assert_eq!(
            mesh.status(0, &format!("new-{i}"))
                .await
                .expect("aligned")
                .info
                .config
                .np,
            33
        );
    }
    for i in 3..100 {
        assert!(mesh.status(0, &format!("cfg-{i}")).await.is_some(), "cfg-{i}");
    }
    mesh.await_members(2).await;
    within(10.0, zenoh.close()).await.expect("close");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_writes_converge_on_every_server() {
    let mesh = Mesh::start(3, &[]).await;
    // 20 sessions, each written at once through two servers with different horizons.
    let mut writes = Vec::new();
    for i in 0..20 {
        for (server, np) in [(i % 3, 10), ((i + 1) % 3, 11)] {
            let (address, id) = (mesh.http[server], format!("race-{i}"));
            writes.push(tokio::spawn(async move {
                let body = serde_json::to_vec(&serde_json::json!({"np": np})).expect("json");
                http(address, "PUT", &format!("/api/v1/sessions/{id}"), Some(&body), None)
                    .await
                    .0
            }));
        }
    }
    for write in writes {
        let status = within(20.0, write).await.expect("write task");
        assert!(status == 200 || status == 201, "a write was refused: {status}");
    }
    // Whichever write won, every server holds the same one.
    for i in 0..20 {
        let id = format!("race-{i}");
        let mut horizons = Vec::new();
        for index in 0..3 {
            horizons.push(mesh.status(index, &id).await.expect("everywhere").info.config.np);
        }
        assert!(horizons.iter().all(|np| *np == horizons[0]), "{id}: {horizons:?}");
        assert!(horizons[0] == 10 || horizons[0] == 11);
    }
}

/// Counts every Command published on the prefix, by session and seq, with the server
/// that sent it and when.
#[derive(Default)]
struct CommandLog {
    /// (session, seq) → how many times.
    copies: HashMap<(String, u64), u32>,
    /// session → (seq, server, arrival) in arrival order.
    arrivals: HashMap<String, Vec<(u64, String, Instant)>>,
}

async fn log_commands(zenoh: &zenoh::Session) -> (Arc<Mutex<CommandLog>>, zenoh::pubsub::Subscriber<()>) {
    let log = Arc::new(Mutex::new(CommandLog::default()));
    let sink = Arc::clone(&log);
    let subscriber = within(
        10.0,
        zenoh
            .declare_subscriber("zmpc/session/*/command")
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let id = key
                    .strip_prefix("zmpc/session/")
                    .and_then(|rest| rest.strip_suffix("/command"))
                    .unwrap_or_default()
                    .to_string();
                let Ok(command) = serde_json::from_slice::<Command>(&sample.payload().to_bytes()) else {
                    return;
                };
                let mut log = sink.lock().expect("log");
                *log.copies.entry((id.clone(), command.seq)).or_default() += 1;
                log.arrivals.entry(id).or_default().push((
                    command.seq,
                    command.server.unwrap_or_default(),
                    Instant::now(),
                ));
            }),
    )
    .await
    .expect("subscriber");
    (log, subscriber)
}

fn duplicates(log: &CommandLog) -> u32 {
    log.copies.values().map(|copies| copies.saturating_sub(1)).sum()
}

/// The duplicated Commands by the second sender and the whole second of arrival since
/// `start`.
fn duplicates_by_phase(log: &CommandLog, start: Instant) -> BTreeMap<(u64, String), u32> {
    let mut phases = BTreeMap::new();
    for arrivals in log.arrivals.values() {
        let mut seen: HashMap<u64, &str> = HashMap::new();
        for (seq, server, arrival) in arrivals {
            if let Some(first) = seen.get(seq) {
                let second = arrival.saturating_duration_since(start).as_secs();
                let key = (
                    second,
                    format!("{}+{}", &first[..4.min(first.len())], &server[..4.min(server.len())]),
                );
                *phases.entry(key).or_default() += 1;
            } else {
                seen.insert(*seq, server);
            }
        }
    }
    phases
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn thirty_carts_on_three_servers_get_one_answer_each() {
    // One core busy with other work: a server whose events run late must still never
    // answer beside another.
    let _hog = CpuHog::start();
    let mesh = Mesh::start(3, &["--step-rate-factor", "0"]).await;
    for cart in 0..30 {
        mesh.put(cart % 3, &format!("cart-{cart}"), &serde_json::json!({}))
            .await;
    }
    let zenoh = client_of(&mesh).await;
    let (log, subscriber) = log_commands(&zenoh).await;
    // Every server names the same owner for each session; all three own some.
    let mut owners = BTreeMap::new();
    for cart in 0..30 {
        let id = format!("cart-{cart}");
        let mut named = Vec::new();
        for index in 0..3 {
            named.push(mesh.status(index, &id).await.expect("everywhere").owner);
        }
        assert!(named.iter().all(|owner| *owner == named[0]), "{id}: {named:?}");
        owners.insert(id, named[0].clone());
    }
    let view = mesh.view(0).await;
    let mut self_ids = Vec::new();
    for index in 0..3 {
        self_ids.push(mesh.view(index).await.self_id);
    }
    for server in &view.servers {
        let owned = owners.values().filter(|owner| **owner == server.id).count();
        assert_eq!(server.sessions, owned);
        assert!(owned > 0, "{} owns nothing: {view:?}", server.id);
    }

    // 15 carts query, 15 stream; 334 steps each, 10 020 in all.
    let steps = 334_u64;
    let mut carts = Vec::new();
    for cart in 0..30 {
        let (zenoh, id, owner) = (
            zenoh.clone(),
            format!("cart-{cart}"),
            owners[&format!("cart-{cart}")].clone(),
        );
        carts.push(tokio::spawn(async move {
            let mut extra_replies = 0_u32;
            let stream = cart % 2 == 1;
            let publisher = zenoh
                .declare_publisher(format!("zmpc/session/{id}/measurement"))
                .await
                .expect("publisher");
            let commands = zenoh
                .declare_subscriber(format!("zmpc/session/{id}/command"))
                .await
                .expect("subscriber");
            for seq in 1..=steps {
                let measurement = serde_json::to_vec(&serde_json::json!({
                    "seq": seq, "state": [0.0, 0.0, 0.01, 0.0], "reference": 0.0
                }))
                .expect("json");
                let command: Command = if stream {
                    publisher.put(measurement).await.expect("put");
                    loop {
                        let sample = within(5.0, commands.recv_async()).await.expect("a command");
                        let command: Command = serde_json::from_slice(&sample.payload().to_bytes()).expect("Command");
                        if command.seq == seq {
                            break command;
                        }
                    }
                } else {
                    let replies = within(
                        5.0,
                        zenoh
                            .get(format!("zmpc/session/{id}/step"))
                            .payload(measurement)
                            .consolidation(zenoh::query::ConsolidationMode::None)
                            .timeout(Duration::from_secs(5)),
                    )
                    .await
                    .expect("get");
                    let mut answers = Vec::new();
                    while let Ok(reply) = within(6.0, replies.recv_async()).await {
                        answers.push(reply.result().expect("a Command").payload().to_bytes().into_owned());
                    }
                    extra_replies += answers.len().saturating_sub(1) as u32;
                    serde_json::from_slice(answers.first().expect("one reply")).expect("Command")
                };
                assert_eq!(command.server.as_deref(), Some(owner.as_str()), "{id} seq {seq}");
            }
            extra_replies
        }));
    }
    let mut extra_replies = 0;
    for cart in carts {
        extra_replies += within(120.0, cart).await.expect("cart task");
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    within(10.0, subscriber.undeclare()).await.expect("undeclare");
    let log = std::mem::take(&mut *log.lock().expect("log"));
    let streamed: usize = log.copies.len();
    println!(
        "steady state: {} steps, {streamed} streamed Commands, {} duplicate Commands, {extra_replies} duplicate replies",
        30 * steps,
        duplicates(&log)
    );
    assert_eq!(streamed, 15 * steps as usize);
    assert_eq!(duplicates(&log), 0);
    assert_eq!(extra_replies, 0);
    // Each server received the Measurements and step queries of its own sessions, and
    // not one of the others'.
    for server in &view.servers {
        let index = self_ids
            .iter()
            .position(|id| *id == server.id)
            .expect("a server of the mesh");
        let owned_carts: Vec<usize> = (0..30)
            .filter(|cart| owners[&format!("cart-{cart}")] == server.id)
            .collect();
        let streaming = owned_carts.iter().filter(|cart| *cart % 2 == 1).count() as u64;
        let querying = owned_carts.len() as u64 - streaming;
        let stream = mesh
            .counter(index, "zmpc_zenoh_received_total", "{transport=\"stream\"}")
            .await;
        let query = mesh
            .counter(index, "zmpc_zenoh_received_total", "{transport=\"query\"}")
            .await;
        println!(
            "server {}: owns {} carts; received {stream} Measurements and {query} step queries",
            server.id,
            owned_carts.len()
        );
        assert_eq!(stream, streaming * steps, "Measurements received by {}", server.id);
        assert_eq!(query, querying * steps, "step queries received by {}", server.id);
    }
    within(10.0, zenoh.close()).await.expect("close");
}

/// For each streaming session that `lost` owned: the samples between the last Command
/// `lost` sent at or before `at` and the first another server sent after it. Sessions
/// never answered by `lost` before `at` are left out.
fn handover_gaps(log: &CommandLog, lost: &str, at: Instant) -> Vec<(String, u64)> {
    let mut gaps = Vec::new();
    for (id, arrivals) in &log.arrivals {
        let last_old = arrivals
            .iter()
            .filter(|(_, server, arrival)| server == lost && *arrival <= at)
            .map(|(seq, _, _)| *seq)
            .max();
        let Some(last_old) = last_old else { continue };
        if let Some((first_new, _, _)) = arrivals
            .iter()
            .find(|(seq, server, arrival)| server != lost && *arrival > at && *seq > last_old)
        {
            gaps.push((id.clone(), first_new - last_old - 1));
        }
    }
    gaps.sort();
    gaps
}

/// The longest run of samples with no Command, per streaming session, from `from` to
/// `to`.
fn longest_silence(log: &CommandLog, from: Instant, to: Instant) -> u64 {
    log.arrivals
        .values()
        .filter_map(|arrivals| {
            let seqs: Vec<u64> = arrivals
                .iter()
                .filter(|(_, _, arrival)| *arrival >= from && *arrival <= to)
                .map(|(seq, _, _)| *seq)
                .collect();
            seqs.windows(2).map(|pair| pair[1].saturating_sub(pair[0] + 1)).max()
        })
        .max()
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failover_drill_thirty_agents_at_50_hz() {
    failover_drill(Load::Idle).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failover_drill_with_one_core_busy() {
    failover_drill(Load::OneCoreBusy).await;
}

/// What else runs on the machine during a drill.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Load {
    /// Nothing but the drill.
    Idle,
    /// A busy loop pinned to one of the cores ([`CpuHog`]).
    OneCoreBusy,
}

impl Load {
    /// The samples a streaming cart may miss when its server is killed: the router
    /// sees the socket close at once, and the handover is then the token deletions
    /// reaching the new owner, its declarations (about 2 ms for its share of 30
    /// sessions), and the agents' zenoh learning of its subscribers through the routers
    /// before they send again. 1–4 samples were measured on an idle machine; with one
    /// core taken every hop waits for a core, and 4–6 were measured. The bounds are
    /// 100 and 200 ms: with a busy core the drill is about order (no Command twice).
    fn kill_gap_bound(self) -> u64 {
        match self {
            Load::Idle => 5,
            Load::OneCoreBusy => 10,
        }
    }
}

async fn failover_drill(load: Load) {
    let _hog = (load == Load::OneCoreBusy).then(CpuHog::start);
    let mut mesh = Mesh::start(3, &[]).await;
    let zenoh = client_of(&mesh).await;
    let (log, subscriber) = log_commands(&zenoh).await;
    let started_at = Instant::now();
    let scenario = zmpc_tests::scenario_file("lab-cart-50hz.json");
    let out = TempDir::new("drill");
    let mut agents = Vec::new();
    for cart in 0..30 {
        let mut command = tokio::process::Command::new(binary("zmpc-agent"));
        command.args(["run", "--session", &format!("drill-{cart}"), "--scenario"]);
        command.arg(&scenario);
        for endpoint in mesh.endpoints() {
            command.args(["--connect", &endpoint]);
        }
        command
            .args([
                "--realtime",
                "--mode",
                if cart % 2 == 0 { "stream" } else { "query" },
                "--out",
            ])
            .arg(out.path().join(format!("drill-{cart}.csv")))
            .env("RUST_LOG", "error")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .kill_on_drop(true);
        agents.push(command.spawn().expect("agent spawns"));
    }
    // Owners once every agent has configured its session.
    tokio::time::sleep(Duration::from_secs(6)).await;
    let ids: Vec<String> = mesh
        .view(0)
        .await
        .servers
        .iter()
        .map(|server| server.id.clone())
        .collect();
    let self_ids: Vec<String> = {
        let mut self_ids = Vec::new();
        for index in 0..3 {
            self_ids.push(mesh.view(index).await.self_id);
        }
        self_ids
    };
    assert_eq!(ids.len(), 3);

    // kill -9 of the server that owns the most sessions.
    let view = mesh.view(0).await;
    let busiest = view
        .servers
        .iter()
        .max_by_key(|server| server.sessions)
        .expect("servers")
        .id
        .clone();
    let killed = self_ids.iter().position(|id| *id == busiest).expect("known");
    let killed_at = Instant::now();
    mesh.kill_server(killed).await;
    tokio::time::sleep(Duration::from_secs(6)).await;

    // SIGSTOP of another for 3 s, then SIGCONT.
    let stopped = (killed + 1) % 3;
    let stopped_at = Instant::now();
    mesh.servers[stopped].as_ref().expect("running").signal("STOP");
    tokio::time::sleep(Duration::from_secs(3)).await;
    mesh.servers[stopped].as_ref().expect("running").signal("CONT");
    let resumed_at = Instant::now();
    tokio::time::sleep(Duration::from_secs(6)).await;

    // kill -9 of router A (both servers and the agents list both routers).
    let router_lost_at = Instant::now();
    mesh.routers[0].take().expect("router").kill_9().await;

    for mut agent in agents {
        let status = within(90.0, agent.wait()).await.expect("agent exit");
        assert!(status.success(), "an agent failed: {status}");
    }
    let finished_at = Instant::now();
    within(10.0, subscriber.undeclare()).await.expect("undeclare");
    let log = std::mem::take(&mut *log.lock().expect("log"));

    let mut rows = Vec::new();
    for cart in 0..30 {
        let text = std::fs::read_to_string(out.path().join(format!("drill-{cart}.csv"))).expect("csv");
        let cart_rows = read_agent_csv(&text);
        assert_eq!(cart_rows.len(), 1750, "drill-{cart} ran to the end");
        rows.extend(cart_rows);
    }
    let falls = rows
        .iter()
        .filter(|row| row.theta.abs() > zmpc_control::FALL_ANGLE)
        .count();
    let largest_theta = rows.iter().map(|row| row.theta.abs()).fold(0.0, f64::max);
    let missed = rows.iter().filter(|row| row.is_fallback()).count();
    let largest_jump = rows.iter().map(|row| row.du.abs()).fold(0.0, f64::max);
    let kill_gaps = handover_gaps(&log, &self_ids[killed], killed_at);
    let stop_gaps = handover_gaps(&log, &self_ids[stopped], stopped_at);
    let after_resume = log
        .arrivals
        .values()
        .flatten()
        .filter(|(_, server, arrival)| *server == self_ids[stopped] && *arrival > resumed_at)
        .count();
    let router_silence = longest_silence(&log, router_lost_at, finished_at);
    println!(
        "drill ({load:?}): {} samples of 30 carts; falls {falls} (largest |θ| {largest_theta:.3} rad); samples on the \
         fallback {missed}; duplicate Commands {}; largest |Δu| {largest_jump:.3} N",
        rows.len(),
        duplicates(&log)
    );
    println!("kill -9: samples missed per streaming session it owned {kill_gaps:?}");
    println!("SIGSTOP: samples missed per streaming session it owned {stop_gaps:?}");
    println!("after SIGCONT: {after_resume} Commands from the resumed server");
    println!("router kill -9: longest run of samples without a Command {router_silence}");
    println!(
        "events at {:.1} s (kill -9), {:.1} s (SIGSTOP), {:.1} s (SIGCONT), {:.1} s (router); duplicates by second and senders: {:?}",
        (killed_at - started_at).as_secs_f64(),
        (stopped_at - started_at).as_secs_f64(),
        (resumed_at - started_at).as_secs_f64(),
        (router_lost_at - started_at).as_secs_f64(),
        duplicates_by_phase(&log, started_at)
    );

    assert_eq!(falls, 0, "no cart falls");
    assert_eq!(duplicates(&log), 0, "no Command is sent twice");
    assert!(largest_jump <= DU_BOUND + DU_TOLERANCE, "force jump {largest_jump}");
    assert!(!kill_gaps.is_empty(), "the killed server owned streaming sessions");
    let bound = load.kill_gap_bound();
    assert!(
        kill_gaps.iter().all(|(_, gap)| *gap <= bound),
        "new owners answer within {bound} samples of kill -9 ({load:?}): {kill_gaps:?}"
    );
    assert!(
        stop_gaps.iter().all(|(_, gap)| *gap <= 100),
        "the lease (1 s, 50 samples) bounds a hung owner's outage: {stop_gaps:?}"
    );
    within(10.0, zenoh.close()).await.expect("close");
}
