//! `zmpc-router`: a zenoh router and nothing else, built from the same zenoh as the
//! servers, for the router mesh of a cluster (deploy/cluster). It takes zenohd's
//! configuration files; `zenohd -c FILE` of zenoh 1.10.2 serves the same role.

use std::path::PathBuf;

use clap::Parser;

/// Command-line arguments of `zmpc-router`.
#[derive(Debug, Parser)]
#[command(name = "zmpc-router", version, about = "A zenoh router for a zmpc cluster's mesh")]
struct Args {
    /// A zenoh configuration file (JSON5), as zenohd's -c.
    #[arg(long = "config", value_name = "FILE")]
    config: Option<PathBuf>,
    /// One zenoh configuration value, `KEY:VALUE` with VALUE in JSON5 (repeatable),
    /// over the file.
    #[arg(long = "zenoh-cfg", value_name = "KEY:VALUE")]
    zenoh_cfg: Vec<String>,
    /// Endpoint to listen on (repeatable); replaces the file's.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Another router to connect to (repeatable); replaces the file's.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    connect: Vec<String>,
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    zmpc_server::init_tracing();
    let args = Args::parse();
    let mut config = match &args.config {
        Some(path) => zenoh::Config::from_file(path).map_err(|error| anyhow::anyhow!("{}: {error}", path.display()))?,
        None => {
            let mut config = zenoh::Config::default();
            config
                .insert_json5("scouting/multicast/enabled", "false")
                .map_err(|error| anyhow::anyhow!("{error}"))?;
            config
        }
    };
    let mut values = zmpc_server::parse_zenoh_cfg(&args.zenoh_cfg)?;
    values.push(("mode".to_string(), "\"router\"".to_string()));
    for (key, endpoints) in [("listen/endpoints", &args.listen), ("connect/endpoints", &args.connect)] {
        if !endpoints.is_empty() {
            values.push((key.to_string(), serde_json::to_string(endpoints)?));
        }
    }
    for (key, value) in &values {
        config
            .insert_json5(key, value)
            .map_err(|error| anyhow::anyhow!("{key}: {error}"))?;
    }
    let session = zenoh::open(config)
        .await
        .map_err(|error| anyhow::anyhow!("zenoh: {error}"))?;
    tracing::info!(zenoh_id = %session.zid(), "router ready");
    zmpc_server::shutdown_signal().await;
    if let Err(error) = session.close().await {
        tracing::error!(%error, "closing the router failed");
    }
    Ok(())
}
