//! Zenoh's TLS transport with the deploy configurations: certificates from
//! deploy/tls/make-certs.sh, the server on deploy/zenoh-router-tls.json5 and
//! deploy/zenoh-router-mtls.json5, clients on deploy/agent-cart-1-mtls.json5.
//!
//! - With mutual TLS, an agent with the lab CA's client certificate runs the paper's
//!   scenario over `tls/`, its forces bit-equal to the offline run; a client without a
//!   certificate, one with a certificate from another CA, and a plain TCP client are
//!   refused at the handshake.
//! - With server-side TLS, a client that trusts the lab CA drives a session, and one
//!   that trusts only another CA is refused.

use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Parser;
use zmpc_agent::{AgentOptions, scenario};
use zmpc_client::Client;
use zmpc_proto::{Measurement, SessionConfig};
use zmpc_server::{RunningServer, ServerArgs, ServerConfig};
use zmpc_tests::{TempDir, deploy_file, free_port, within};

/// Makes a CA with the router's and cart-1's certificates in `dir`.
async fn make_certs(dir: &Path) {
    let status = tokio::process::Command::new("bash")
        .arg(deploy_file("tls/make-certs.sh"))
        .args(["-o", &dir.display().to_string(), "--client", "cart-1"])
        .status();
    let status = within(60.0, status).await.expect("make-certs.sh runs");
    assert!(status.success(), "make-certs.sh failed");
}

/// A JSON5 string literal of a path.
fn quoted(path: PathBuf) -> String {
    serde_json::to_string(&path.display().to_string()).expect("json")
}

/// A server on `router_config` with the certificates of `certs`, listening on `tls/`.
async fn tls_server(port: u16, data: &Path, router_config: &str, certs: &Path) -> RunningServer {
    let file = deploy_file(router_config).display().to_string();
    let listen = format!("tls/127.0.0.1:{port}");
    let values = [
        format!(
            "transport/link/tls/root_ca_certificate:{}",
            quoted(certs.join("ca.pem"))
        ),
        format!(
            "transport/link/tls/listen_certificate:{}",
            quoted(certs.join("router.pem"))
        ),
        format!(
            "transport/link/tls/listen_private_key:{}",
            quoted(certs.join("router.key"))
        ),
    ];
    let data = data.display().to_string();
    // Only the tls/ endpoint: the deploy file's listen list, replaced by --listen.
    let mut argv = vec!["zmpc-server", "--zenoh-config", &file, "--listen", &listen];
    argv.extend(["--http", "127.0.0.1:0", "--data-dir", &data]);
    for value in &values {
        argv.extend(["--zenoh-cfg", value]);
    }
    let config = ServerConfig::from_args(&ServerArgs::parse_from(argv), None).expect("valid flags");
    within(20.0, RunningServer::start(&config))
        .await
        .expect("server starts")
}

/// The client configuration of deploy/agent-cart-1-mtls.json5 pointed at `endpoint`,
/// trusting `ca`, and presenting `client` (certificate, key) if given.
fn client_config(endpoint: &str, ca: &Path, client: Option<(&Path, &str)>) -> zenoh::Config {
    let mut config = zenoh::Config::from_file(deploy_file("agent-cart-1-mtls.json5")).expect("deploy config");
    let set = |config: &mut zenoh::Config, key: &str, value: String| {
        config.insert_json5(key, &value).expect(key);
    };
    set(&mut config, "connect/endpoints", format!("[\"{endpoint}\"]"));
    set(
        &mut config,
        "transport/link/tls/root_ca_certificate",
        quoted(ca.join("ca.pem")),
    );
    match client {
        Some((dir, name)) => {
            let certificate = quoted(dir.join(format!("client-{name}.pem")));
            let key = quoted(dir.join(format!("client-{name}.key")));
            set(&mut config, "transport/link/tls/connect_certificate", certificate);
            set(&mut config, "transport/link/tls/connect_private_key", key);
        }
        None => {
            set(&mut config, "transport/link/tls/enable_mtls", "false".to_string());
            let _ = config.remove("transport/link/tls/connect_certificate");
            let _ = config.remove("transport/link/tls/connect_private_key");
        }
    }
    config
}

/// Whether a zenoh client session on `config` can open: a refused handshake leaves it
/// no router to connect to. One attempt of 2 s.
async fn opens(mut config: zenoh::Config) -> bool {
    config.insert_json5("connect/timeout_ms", "2000").expect("timeout");
    config
        .insert_json5("connect/exit_on_failure", "true")
        .expect("exit on failure");
    match within(20.0, zenoh::open(config)).await {
        Ok(session) => {
            within(10.0, session.close()).await.expect("close");
            true
        }
        Err(_) => false,
    }
}

/// Two CAs (the lab's and another), and a server on `router_config` with the lab's
/// certificates.
struct Setup {
    lab: TempDir,
    other: TempDir,
    data: TempDir,
    port: u16,
    server: RunningServer,
}

impl Setup {
    async fn start(router_config: &str) -> Self {
        let (lab, other, data) = (
            TempDir::new("tls-lab"),
            TempDir::new("tls-other"),
            TempDir::new("tls-data"),
        );
        make_certs(lab.path()).await;
        make_certs(other.path()).await;
        let port = free_port();
        let server = tls_server(port, data.path(), router_config, lab.path()).await;
        Self {
            lab,
            other,
            data,
            port,
            server,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_admits_only_the_lab_ca_s_clients() {
    let Setup {
        lab,
        other,
        data,
        port,
        server,
    } = Setup::start("zenoh-router-mtls.json5").await;
    let endpoint = format!("tls/127.0.0.1:{port}");

    // The lab's cart runs the paper's scenario over mutual TLS, through the agent's own
    // zenoh configuration file.
    let agent_config = data.path().join("agent.json5");
    let mut config = client_config(&endpoint, lab.path(), Some((lab.path(), "cart-1")));
    config.insert_json5("mode", "\"client\"").expect("mode");
    std::fs::write(&agent_config, format!("{config}")).expect("agent config written");
    let scenario = scenario::builtin("paper-constrained").expect("built-in");
    let options = AgentOptions {
        zenoh_config: Some(agent_config),
        deadline: Some(Duration::from_secs(5)),
        ..AgentOptions::new(Vec::new(), "cart-1", scenario.clone())
    };
    let report = within(60.0, zmpc_agent::run(&options))
        .await
        .expect("a run over mutual TLS");
    let offline = zmpc_agent::simulate(&scenario).expect("offline");
    let forces = |trajectory: &zmpc_agent::Trajectory| -> Vec<u64> {
        trajectory.samples.iter().map(|s| s.u[0].to_bits()).collect()
    };
    assert_eq!(forces(&report.trajectory), forces(&offline));
    println!(
        "mutual TLS: {} steps bit-equal to offline, round trip p50 {:.0} µs, p99 {:.0} µs",
        report.trajectory.samples.len(),
        report.round_trip_us(0.5).unwrap_or(f64::NAN),
        report.round_trip_us(0.99).unwrap_or(f64::NAN)
    );

    // Refused at the handshake: no certificate, another CA's certificate, plain TCP.
    assert!(
        !opens(client_config(&endpoint, lab.path(), None)).await,
        "a client without a certificate"
    );
    assert!(
        !opens(client_config(&endpoint, lab.path(), Some((other.path(), "cart-1")))).await,
        "a client with another CA's certificate"
    );
    let plain = client_config(&format!("tcp/127.0.0.1:{port}"), lab.path(), None);
    assert!(!opens(plain).await, "a plain TCP client");
    // And the right one still opens.
    assert!(opens(client_config(&endpoint, lab.path(), Some((lab.path(), "cart-1")))).await);
    within(20.0, server.shutdown()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_side_tls_is_checked_by_the_client() {
    // The data directory lives as long as the server.
    let Setup {
        lab,
        other,
        data: _data,
        port,
        server,
    } = Setup::start("zenoh-router-tls.json5").await;
    let endpoint = format!("tls/127.0.0.1:{port}");

    let client = within(
        20.0,
        Client::builder()
            .base_config(client_config(&endpoint, lab.path(), None))
            .connect(),
    )
    .await
    .expect("a client that trusts the lab CA connects");
    let info = within(10.0, client.configure("cart-2", &SessionConfig::default()))
        .await
        .expect("configured over TLS");
    assert_eq!(info.id, "cart-2");
    let command = within(
        10.0,
        client.step("cart-2", &Measurement::new(1, vec![0.0, 0.0, 0.02, 0.0], 1.0)),
    )
    .await
    .expect("stepped over TLS");
    assert!(command.u[0].is_finite());
    client.close().await;

    assert!(
        !opens(client_config(&endpoint, other.path(), None)).await,
        "a client that trusts only another CA"
    );
    within(20.0, server.shutdown()).await;
}
