//! Access control: the server runs on `deploy/zenoh-acl.json5` (user/password and
//! access_control) with the example credentials, and the agents connect with
//! `deploy/agent-cart-1.json5` (cart-1) and the same with cart-2's credentials. Each can
//! drive its own session, and cannot configure, step, read or feed the other's.

use std::time::Duration;

use zenoh::query::ConsolidationMode;
use zmpc_client::{Client, ClientBuilder, ClientError, StreamReply};
use zmpc_proto::{Measurement, ReferenceValue, SessionConfig};
use zmpc_tests::{TempDir, binary, deploy_file, free_port, server_config, within};

/// The zenoh config of an agent: cart-1's deploy file, with `user`'s credentials from
/// the example dictionary when another cart.
fn agent_config(endpoint: &str, user: &str) -> zenoh::Config {
    let mut config = ClientBuilder::default()
        .zenoh_config_file(deploy_file("agent-cart-1.json5"))
        .endpoints([endpoint])
        .zenoh_config()
        .expect("config");
    let users = std::fs::read_to_string(deploy_file("zenoh-users.example.txt")).expect("users");
    let password = users
        .lines()
        .find_map(|line| line.strip_prefix(&format!("{user}:")))
        .expect("user in the example dictionary");
    config
        .insert_json5("transport/auth/usrpwd/user", &format!("\"{user}\""))
        .expect("user");
    config
        .insert_json5("transport/auth/usrpwd/password", &format!("\"{password}\""))
        .expect("password");
    config
}

fn measurement(seq: u64) -> Measurement {
    Measurement {
        seq,
        t: None,
        state: vec![0.01 * seq as f64, 0.0, 0.01, 0.0],
        measured: None,
        reference: ReferenceValue::SetPoint(1.0),
        u_applied: None,
        lead: None,
    }
}

fn refused(result: Result<impl std::fmt::Debug, ClientError>, what: &str) {
    match result {
        Err(ClientError::Timeout(_) | ClientError::NoReply) => {}
        other => panic!("{what}: expected no answer through the ACL, got {other:?}"),
    }
}

struct AclServer {
    server: zmpc_server::RunningServer,
    endpoint: String,
    _data: TempDir,
}

async fn start_acl_server() -> AclServer {
    let data = TempDir::new("acl");
    let port = free_port();
    let acl = deploy_file("zenoh-acl.json5").display().to_string();
    let dictionary = format!(
        "transport/auth/usrpwd/dictionary_file:\"{}\"",
        deploy_file("zenoh-users.example.txt").display()
    );
    let config = server_config(
        port,
        data.path(),
        &["--zenoh-config", &acl, "--zenoh-cfg", &dictionary],
        None,
    );
    let server = within(20.0, zmpc_server::RunningServer::start(&config))
        .await
        .expect("server starts on the ACL config");
    AclServer {
        server,
        endpoint: format!("tcp/127.0.0.1:{port}"),
        _data: data,
    }
}

const SHORT: Duration = Duration::from_millis(800);
const LONG: Duration = Duration::from_secs(5);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_drives_its_own_session_and_no_other() {
    let acl = start_acl_server().await;
    let cart1 = within(
        10.0,
        Client::builder()
            .base_config(agent_config(&acl.endpoint, "cart-1"))
            .connect(),
    )
    .await
    .expect("cart-1 connects");
    let cart2 = within(
        10.0,
        Client::builder()
            .base_config(agent_config(&acl.endpoint, "cart-2"))
            .connect(),
    )
    .await
    .expect("cart-2 connects");

    // Each drives its own session: configure, read back, step by query, stream.
    let own = SessionConfig {
        rw: Some(0.5),
        ..SessionConfig::default()
    };
    for (client, id) in [(&cart1, "cart-1"), (&cart2, "cart-2")] {
        within(10.0, client.with_timeout(LONG).configure(id, &own))
            .await
            .unwrap_or_else(|error| panic!("{id} configures its own session: {error}"));
        let read = within(10.0, client.with_timeout(LONG).get_config(id))
            .await
            .expect("own config");
        assert_eq!(read.rw, Some(0.5));
        let command = within(10.0, client.with_timeout(LONG).step(id, &measurement(1)))
            .await
            .expect("own step");
        assert_eq!(command.seq, 1);
        assert!(command.u[0].is_finite());
    }

    // cart-1 cannot configure, read or step cart-2's session...
    let hostile = SessionConfig {
        rw: Some(99.0),
        ..SessionConfig::default()
    };
    refused(
        within(10.0, cart1.with_timeout(SHORT).configure("cart-2", &hostile)).await,
        "configure",
    );
    refused(
        within(10.0, cart1.with_timeout(SHORT).get_config("cart-2")).await,
        "read config",
    );
    refused(
        within(10.0, cart1.with_timeout(SHORT).step("cart-2", &measurement(2))).await,
        "step",
    );
    // ...nor feed it measurements.
    let steps_before = acl.server.session_status("cart-2").expect("cart-2").stats.steps;
    for seq in 2..12 {
        within(
            5.0,
            cart1.zenoh().put(
                "zmpc/session/cart-2/measurement",
                serde_json::to_vec(&measurement(seq)).expect("json"),
            ),
        )
        .await
        .expect("put (the router drops it)");
    }

    // cart-1 listens everywhere it might read cart-2's commands, and offers a fake
    // step answer for cart-2 (its own queries and puts would reach them in its own
    // session, so they come after those).
    let spy_exact = cart1
        .zenoh()
        .declare_subscriber("zmpc/session/cart-2/command")
        .await
        .expect("declare (the router drops it)");
    let spy_wild = cart1
        .zenoh()
        .declare_subscriber("zmpc/**")
        .await
        .expect("declare (the router drops it)");
    let _impostor = cart1
        .zenoh()
        .declare_queryable("zmpc/session/cart-2/step")
        .callback(|query| {
            let key = query.key_expr().clone();
            let _ = zenoh::Wait::wait(query.reply(key, "{\"seq\": 2, \"u\": 1000}"));
        })
        .await
        .expect("declare (the router drops it)");

    // cart-2 streams on, answered by the server only.
    let stream = within(10.0, cart2.stream("cart-2")).await.expect("stream");
    for seq in 2..22 {
        within(5.0, stream.send(&measurement(seq))).await.expect("send");
        match within(10.0, stream.recv(LONG)).await.expect("a Command") {
            StreamReply::Command(command) => assert_eq!(command.seq, seq),
            StreamReply::Error(error) => panic!("cart-2 refused: {error:?}"),
        }
    }
    let via_query = within(10.0, cart2.with_timeout(LONG).step("cart-2", &measurement(22)))
        .await
        .expect("cart-2 step");
    assert!(
        via_query.u[0].abs() < 1000.0,
        "answered by the server, not by the impostor"
    );
    let status = acl.server.session_status("cart-2").expect("cart-2");
    assert_eq!(
        status.stats.steps,
        steps_before + 21,
        "only cart-2's own measurements reached its session"
    );
    assert_eq!(status.info.config.rw, Some(0.5), "cart-1's configure did not land");

    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(
        spy_exact.try_recv().expect("open").is_none(),
        "cart-1 read cart-2's command"
    );
    assert!(
        spy_wild.try_recv().expect("open").is_none(),
        "cart-1's wildcard saw traffic"
    );

    within(10.0, cart1.close()).await;
    within(10.0, cart2.close()).await;
    within(20.0, acl.server.shutdown()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_without_the_right_credentials_are_refused() {
    let acl = start_acl_server().await;
    let anonymous = ClientBuilder::default()
        .endpoints([acl.endpoint.as_str()])
        .zenoh_config()
        .expect("config");
    let mut wrong = agent_config(&acl.endpoint, "cart-1");
    wrong
        .insert_json5("transport/auth/usrpwd/password", "\"guess\"")
        .expect("password");
    for (label, config) in [("anonymous", anonymous), ("wrong password", wrong)] {
        match within(15.0, zenoh::open(config)).await {
            Err(_) => {}
            Ok(session) => {
                // If the transport opens at all, nothing is allowed through it.
                let replies = within(
                    5.0,
                    session
                        .get("zmpc/session/cart-1/config")
                        .consolidation(ConsolidationMode::None)
                        .timeout(SHORT),
                )
                .await
                .expect("get");
                let reply = within(5.0, replies.recv_async()).await;
                assert!(reply.is_err(), "{label}: got an answer");
                within(10.0, session.close()).await.expect("close");
            }
        }
    }
    within(20.0, acl.server.shutdown()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_agent_process_runs_its_cart_with_its_credentials_and_not_another() {
    let acl = start_acl_server().await;
    let agent = binary("zmpc-agent");
    let config = deploy_file("agent-cart-1.json5");
    let run = |session: &'static str| {
        let mut command = tokio::process::Command::new(&agent);
        command
            .args(["run", "--zenoh-config"])
            .arg(&config)
            .args(["--connect", &acl.endpoint, "--session", session, "--mode", "stream"])
            .kill_on_drop(true);
        command.output()
    };
    let own = within(120.0, run("cart-1")).await.expect("agent runs");
    let own_stdout = String::from_utf8_lossy(&own.stdout);
    assert!(
        own.status.success(),
        "cart-1 on its own session: {own_stdout}\n{}",
        String::from_utf8_lossy(&own.stderr)
    );
    assert!(own_stdout.contains("steps              150"), "{own_stdout}");
    let commands: usize = own_stdout
        .split(" over ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(commands >= 140, "the server answered cart-1: {own_stdout}");

    let other = within(120.0, run("cart-2")).await.expect("agent runs");
    assert!(!other.status.success(), "cart-1's credentials drove cart-2");
    assert!(
        acl.server.session_status("cart-2").is_none(),
        "no session cart-2 was created"
    );
    within(20.0, acl.server.shutdown()).await;
}
