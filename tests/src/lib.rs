//! Shared helpers of the integration tests: a real server on fresh loopback ports with
//! its own data dir, an HTTP client (ureq), and a timeout for every await.

use std::future::IntoFuture;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use clap::Parser;
use zmpc_agent::{AgentOptions, AgentReport, simulate};
use zmpc_client::Source;
use zmpc_server::{RunningServer, ServerArgs, ServerConfig};

/// Runs the agent closed loop with `options` and asserts that every sample was a
/// Command whose force and source equal those of the in-process controller on the same
/// scenario and controller config (`zmpc-agent simulate`), to 1e-9. Returns the agent's
/// report.
pub async fn assert_matches_offline(options: &AgentOptions) -> AgentReport {
    let mut scenario = options.scenario.clone();
    if let Some(config) = &options.config {
        scenario.session = config.clone();
    }
    let offline = simulate(&scenario).expect("the offline run runs");
    let id = &options.session_id;
    let report = within(60.0, zmpc_agent::run(options)).await.expect("agent runs");
    assert_eq!(report.trajectory.samples.len(), offline.samples.len());
    for (networked, local) in report.trajectory.samples.iter().zip(&offline.samples) {
        assert!(
            matches!(networked.source, Source::Controller(_)),
            "{id} k={} fell back",
            networked.k
        );
        let largest = networked
            .u
            .iter()
            .zip(&local.u)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            networked.u.len() == local.u.len() && largest <= 1e-9,
            "{id} k={}: {:?} vs {:?}",
            networked.k,
            networked.u,
            local.u
        );
        assert_eq!(networked.source, local.source, "{id} k={}", networked.k);
    }
    report
}

/// Awaits `future`, failing the test if it takes longer than `seconds`.
pub async fn within<T>(seconds: f64, future: impl IntoFuture<Output = T>) -> T {
    match tokio::time::timeout(Duration::from_secs_f64(seconds), future.into_future()).await {
        Ok(value) => value,
        Err(_) => panic!("timed out after {seconds} s"),
    }
}

/// The arguments of a `zmpc-server` process whose zenoh listens on loopback UDP port
/// `udp_port` (for the fault proxy to stand in front of), with HTTP on a free port and
/// its store in `data_dir`.
pub fn udp_server_args(udp_port: u16, data_dir: &Path) -> Vec<String> {
    vec![
        "--listen".to_string(),
        format!("udp/127.0.0.1:{udp_port}"),
        "--http".to_string(),
        format!("127.0.0.1:{}", free_port()),
        "--data-dir".to_string(),
        data_dir.display().to_string(),
    ]
}

/// A loopback TCP port that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|listener| listener.local_addr())
        .map(|a| a.port())
        .expect("port")
}

/// A fresh, empty directory under the system temp dir, removed on drop.
#[derive(Debug)]
pub struct TempDir(PathBuf);

impl TempDir {
    /// Creates `zmpc-<label>-<pid>-<n>`.
    pub fn new(label: &str) -> Self {
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let path = std::env::temp_dir().join(format!(
            "zmpc-{label}-{}-{}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).expect("temp dir");
        Self(path)
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A server running in this process on its own ports.
#[derive(Debug)]
pub struct TestServer {
    /// The server.
    pub server: RunningServer,
    /// The zenoh endpoint clients connect to.
    pub endpoint: String,
    /// The HTTP address.
    pub http: SocketAddr,
}

/// The validated configuration for a server listening on `zenoh_port`, HTTP on a free
/// port, data in `data_dir`, plus `extra` flags.
pub fn server_config(zenoh_port: u16, data_dir: &Path, extra: &[&str], token: Option<&str>) -> ServerConfig {
    let listen = format!("tcp/127.0.0.1:{zenoh_port}");
    let data = data_dir.display().to_string();
    let mut argv = vec![
        "zmpc-server",
        "--listen",
        &listen,
        "--http",
        "127.0.0.1:0",
        "--data-dir",
        &data,
    ];
    argv.extend_from_slice(extra);
    ServerConfig::from_args(&ServerArgs::parse_from(argv), token.map(str::to_string)).expect("valid config")
}

/// Starts a server in process.
pub async fn start_server(data_dir: &Path, token: Option<&str>) -> TestServer {
    let port = free_port();
    TestServer::start(port, &server_config(port, data_dir, &[], token)).await
}

impl TestServer {
    /// Starts a server in process with `config`, whose zenoh listens on `zenoh_port`.
    pub async fn start(zenoh_port: u16, config: &ServerConfig) -> Self {
        let server = within(20.0, RunningServer::start(config)).await.expect("server starts");
        TestServer {
            endpoint: format!("tcp/127.0.0.1:{zenoh_port}"),
            http: server.http_addr(),
            server,
        }
    }

    /// A Rust client connected to this server, with a 5 s timeout per request.
    pub async fn client(&self) -> zmpc_client::Client {
        within(
            10.0,
            zmpc_client::Client::builder()
                .endpoints([self.endpoint.as_str()])
                .timeout(Duration::from_secs(5))
                .connect(),
        )
        .await
        .expect("the client connects")
    }
}

/// The coupled two-input, two-output plant of the multivariable tests: a discrete
/// 3-state plant with one unstable mode (eigenvalue above 1), whose outputs are x0 and
/// x2, as a session config's `plant`.
pub fn coupled_plant() -> serde_json::Value {
    serde_json::json!({"state_space": {
        "a": [[1.1, 0.2, 0.0], [0.0, 0.8, 0.1], [0.3, 0.0, 0.7]],
        "b": [[0.5, 0.1], [0.0, 0.4], [0.2, 0.6]],
        "c": [[1, 0, 0], [0, 0, 1]],
        "discrete": true
    }})
}

/// A session config on [`coupled_plant`] with output weights [1, 2] and move weights
/// [0.05, 0.1], and the fields of `more` (constraints, solver) beside them.
pub fn coupled_session(more: serde_json::Value) -> serde_json::Value {
    let mut session = serde_json::json!({
        "plant": coupled_plant(),
        "weights": {"outputs": [1, 2], "du": [0.05, 0.1]}
    });
    if let (Some(session), serde_json::Value::Object(more)) = (session.as_object_mut(), more) {
        session.extend(more);
    }
    session
}

/// `value` decoded as the wire type `T`, as a server would decode it.
pub fn wire<T: serde::de::DeserializeOwned>(value: &serde_json::Value) -> T {
    zmpc_proto::decode_json(value.to_string().as_bytes(), usize::MAX).expect("a valid wire value")
}

/// A file of `deploy/`, which the tests run on as users would.
pub fn deploy_file(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy").join(file)
}

/// One sample of a `zmpc-agent run --out` CSV: what the reliability tests read.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentRow {
    /// The sample.
    pub k: usize,
    /// The angle θ, in rad.
    pub theta: f64,
    /// The force's change over the sample, in N.
    pub du: f64,
    /// Where the force came from: a solve status, or `fallback-…`.
    pub status: String,
}

impl AgentRow {
    /// Whether the force came from the edge's fallback rather than a Command.
    pub fn is_fallback(&self) -> bool {
        self.status.starts_with("fallback")
    }
}

/// The rows of an agent's CSV, found by their column names.
pub fn read_agent_csv(text: &str) -> Vec<AgentRow> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (k, theta, du, status) = (column("k"), column("theta"), column("du"), column("status"));
    lines
        .map(|line| {
            let fields: Vec<&str> = line.split(',').collect();
            AgentRow {
                k: fields[k].parse().expect("k"),
                theta: fields[theta].parse().expect("theta"),
                du: fields[du].parse().expect("du"),
                status: fields[status].to_string(),
            }
        })
        .collect()
}

/// A scenario file of `agent/scenarios/`.
pub fn scenario_file(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../agent/scenarios")
        .join(file)
}

/// The path of a binary built next to the test executable (`target/<profile>/NAME`).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    let dir = exe.parent().and_then(Path::parent).expect("target dir");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} not built: run `cargo build --release --workspace` first",
        path.display()
    );
    path
}

/// One HTTP request (ureq, on the blocking pool, within 10 s); returns the status and
/// the body.
pub async fn http(
    address: SocketAddr,
    method: &str,
    path: &str,
    body: Option<&[u8]>,
    token: Option<&str>,
) -> (u16, Vec<u8>) {
    let authorization = token.map(|token| ("Authorization", format!("Bearer {token}")));
    let reply = http_with(address, method, path, body, authorization.as_slice()).await;
    (reply.status, reply.body)
}

/// What [`http_with`] got back.
#[derive(Debug, Clone)]
pub struct HttpReply {
    /// The status code.
    pub status: u16,
    /// The headers, names lowercase.
    pub headers: Vec<(String, String)>,
    /// The body.
    pub body: Vec<u8>,
}

impl HttpReply {
    /// The first value of header `name` (lowercase).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(key, _)| key == name)
            .map(|(_, value)| value.as_str())
    }
}

/// One HTTP request with the given headers, redirects not followed (ureq, on the
/// blocking pool, within 10 s).
pub async fn http_with(
    address: SocketAddr,
    method: &str,
    path: &str,
    body: Option<&[u8]>,
    headers: &[(&str, String)],
) -> HttpReply {
    let mut request = ureq::http::Request::builder()
        .method(method)
        .uri(format!("http://{address}{path}"));
    if !headers
        .iter()
        .any(|(name, _)| name.eq_ignore_ascii_case("content-type"))
    {
        request = request.header("Content-Type", "application/json");
    }
    for (name, value) in headers {
        request = request.header(*name, value);
    }
    let request = request.body(body.unwrap_or_default().to_vec()).expect("request");
    let exchange = tokio::task::spawn_blocking(move || {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .max_redirects(0)
            .timeout_global(Some(Duration::from_secs(10)))
            .build()
            .into();
        let mut response = agent.run(request)?;
        let status = response.status().as_u16();
        let headers = response
            .headers()
            .iter()
            .map(|(name, value)| {
                (
                    name.as_str().to_string(),
                    value.to_str().unwrap_or_default().to_string(),
                )
            })
            .collect();
        let body = response.body_mut().with_config().limit(64 << 20).read_to_vec()?;
        Ok::<_, ureq::Error>(HttpReply { status, headers, body })
    });
    within(12.0, exchange).await.expect("http task").expect("http exchange")
}

/// A raw zenoh query: `Ok(bytes)` for a reply, `Err(bytes)` for an error reply.
pub async fn raw_get(session: &zenoh::Session, key: &str, payload: Option<Vec<u8>>) -> Result<Vec<u8>, Vec<u8>> {
    let mut get = session
        .get(key)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_secs(5));
    if let Some(payload) = payload {
        get = get.payload(payload);
    }
    let replies = within(5.0, get).await.expect("get");
    let reply = within(6.0, replies.recv_async()).await.expect("a reply");
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(error) => Err(error.payload().to_bytes().into_owned()),
    }
}

/// Opens a zenoh client session to `endpoint`.
pub async fn zenoh_client(endpoint: &str) -> zenoh::Session {
    let config = zmpc_client::ClientBuilder::default()
        .endpoints([endpoint])
        .zenoh_config()
        .expect("config");
    within(10.0, zenoh::open(config)).await.expect("zenoh opens")
}

/// The error code of an ErrorReply payload.
pub fn error_code(bytes: &[u8]) -> String {
    let value: serde_json::Value = serde_json::from_slice(bytes).expect("error JSON");
    value["error"]["code"].as_str().expect("code").to_string()
}

/// The flags of a `zmpc-server` process on loopback: zenoh on `zenoh_port`, HTTP on
/// `http_port`, data in `data_dir`.
pub fn server_process_args(zenoh_port: u16, http_port: u16, data_dir: &Path) -> Vec<String> {
    vec![
        "--listen".into(),
        format!("tcp/127.0.0.1:{zenoh_port}"),
        "--http".into(),
        format!("127.0.0.1:{http_port}"),
        "--data-dir".into(),
        data_dir.display().to_string(),
    ]
}

/// A `zmpc-server` process, started with `args`, ready once it logs that HTTP is up.
#[derive(Debug)]
pub struct ServerProcess {
    /// The process.
    pub child: tokio::process::Child,
}

impl ServerProcess {
    /// Starts the binary and waits (bounded) for its readiness line on stderr; the rest
    /// of stderr is drained in the background.
    pub async fn start(args: &[String]) -> Self {
        Self::spawn("zmpc-server", args, "HTTP admin API ready").await
    }

    /// Starts a `zmpc-router` with `args`, ready once it logs so.
    pub async fn router(args: &[String]) -> Self {
        Self::spawn("zmpc-router", args, "router ready").await
    }

    /// Starts binary `name` with `args` and waits (bounded) for `ready` on its stderr.
    async fn spawn(name: &str, args: &[String], ready: &str) -> Self {
        use tokio::io::AsyncBufReadExt;
        let mut child = tokio::process::Command::new(binary(name))
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .env("NO_COLOR", "1")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .expect("server spawns");
        let stderr = child.stderr.take().expect("stderr");
        let mut lines = tokio::io::BufReader::new(stderr).lines();
        within(30.0, async {
            while let Some(line) = lines.next_line().await.expect("stderr line") {
                if line.contains(ready) {
                    return;
                }
            }
            panic!("{name} exited before it was ready");
        })
        .await;
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        Self { child }
    }

    /// Sends `signal` (`STOP`, `CONT`, …) to the process with kill(1).
    pub fn signal(&self, signal: &str) {
        let pid = self.child.id().expect("a running process").to_string();
        let status = std::process::Command::new("kill")
            .args([format!("-{signal}"), pid])
            .status()
            .expect("kill runs");
        assert!(status.success(), "kill -{signal} failed");
    }

    /// SIGKILL, and wait for the process to be gone.
    pub async fn kill_9(mut self) {
        self.child.start_kill().expect("kill");
        within(10.0, self.child.wait()).await.expect("exit status");
    }
}

/// A process that keeps one core busy, pinned to CPU 0 (`taskset`), for as long as it
/// is held: the other work that shares a CI machine with the tests.
#[derive(Debug)]
pub struct CpuHog(std::process::Child);

impl CpuHog {
    /// Starts the busy loop.
    pub fn start() -> Self {
        let child = std::process::Command::new("taskset")
            .args(["-c", "0", "sh", "-c", "while :; do :; done"])
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("taskset runs a busy loop");
        Self(child)
    }
}

impl Drop for CpuHog {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
