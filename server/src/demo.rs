//! `zmpc-server --demo`: the server with its embedded router, and an edge agent that
//! runs the paper's constrained scenario against it over a real Zenoh TCP connection.
//! It prints a summary, checks the forces against the offline simulation, writes the
//! CSV and the figures, and stops.

use std::path::Path;

use zmpc_agent::{AgentOptions, scenario};

use crate::{RunningServer, ServerConfig, config::DEFAULT_LISTEN};

/// The endpoint an agent on this machine uses to reach a listen endpoint.
fn local_endpoint(listen: &str) -> String {
    listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
}

/// Runs the demo, writing `traj.csv` and `figures/` into `out`.
pub async fn run(config: &ServerConfig, out: &Path) -> anyhow::Result<()> {
    let server = RunningServer::start(config).await?;
    let connect = local_endpoint(config.listen.first().map_or(DEFAULT_LISTEN, String::as_str));
    let scenario =
        scenario::builtin("paper-constrained").ok_or_else(|| anyhow::anyhow!("built-in scenario missing"))?;
    let options = AgentOptions {
        prefix: config.keys.prefix().to_string(),
        ..AgentOptions::new(vec![connect.clone()], "demo", scenario.clone())
    };
    let result = zmpc_agent::run(&options).await;
    server.shutdown().await;
    let report = result?;

    let offline = zmpc_agent::simulate(&scenario)?;
    let largest_difference = report
        .trajectory
        .samples
        .iter()
        .zip(&offline.samples)
        .flat_map(|(networked, local)| networked.u.iter().zip(&local.u).map(|(a, b)| (a - b).abs()))
        .fold(0.0, f64::max);
    println!("demo               paper-constrained over zenoh {connect} (stream mode), session \"demo\"");
    println!("{report}");
    println!("vs offline         largest |u − u_offline| = {largest_difference:.2e} N");
    std::fs::create_dir_all(out)?;
    let written = zmpc_agent::write_outputs(
        &report.trajectory,
        Some(&out.join("traj.csv")),
        Some(&out.join("figures")),
        "demo",
    )?;
    zmpc_agent::cli::print_outputs(&written);
    Ok(())
}
