//! The `zmpc-load` command line: `run` drives many carts against a server, `echo` is
//! the trivial zenoh peer of its baseline.

use clap::{Parser, Subcommand};
use zmpc_client::LinkMode;

/// Load generation for zmpc: many carts from one process, and the echo baseline.
#[derive(Debug, Parser)]
#[command(name = "zmpc-load", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: LoadCommand,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum LoadCommand {
    /// Runs many simulated carts from one process against a server, and reports the
    /// round-trip statistics (with --baseline, also against a trivial zenoh echo peer).
    Run(LoadArgs),
    /// A trivial zenoh peer that answers step queries and measurements with a Command of
    /// the usual size, without a controller: the baseline of `run`.
    Echo(EchoArgs),
}

/// Parses the process arguments and runs the command.
pub fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        LoadCommand::Run(args) => run_load(&args),
        LoadCommand::Echo(args) => {
            let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            let ctrl_c = async {
                let _ = tokio::signal::ctrl_c().await;
            };
            let options = super::EchoOptions {
                listen: args.listen.clone(),
                prefix: args.prefix.clone(),
                rate_hz: args.rate,
                low_latency: args.low_latency,
            };
            let ready = || println!("echo ready on {:?}", options.listen);
            Ok(runtime.block_on(super::echo(&options, ready, ctrl_c))?)
        }
    }
}

/// Arguments of `zmpc-load run`.
#[derive(Debug, clap::Args)]
pub struct LoadArgs {
    /// Zenoh endpoint of the server.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// Number of carts, each on its own session `load-{i}`.
    #[arg(long, default_value_t = 1)]
    pub sessions: usize,
    /// Control rate in Hz.
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Duration of the run in seconds.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// How measurements reach the server: `stream` or `query`.
    #[arg(long, default_value = "stream")]
    pub mode: LinkMode,
    /// Also run the identical traffic against a `zmpc-load echo` peer started for it.
    #[arg(long)]
    pub baseline: bool,
    /// The server's pid, to report its CPU and memory from /proc.
    #[arg(long = "server-pid")]
    pub server_pid: Option<u32>,
    /// Opt-in low-latency mode for the carts and the echo peer (zenoh's low-latency
    /// transport with QoS off); against the server, in effect with `zmpc-server
    /// --low-latency`.
    #[arg(long = "low-latency")]
    pub low_latency: bool,
    /// Key prefix of the service.
    #[arg(long, default_value = "zmpc")]
    pub prefix: String,
    /// Also print the reports as one JSON line (prefixed `json `), for scripts.
    #[arg(long)]
    pub json: bool,
    /// A session config JSON file for every cart instead of the paper's cart at --rate
    /// (any plant, several inputs and outputs too); its `ts` sets the rate.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// How long a cart waits for each Command, in seconds, before it counts a deadline
    /// miss and falls back [default: half the sample time].
    #[arg(long)]
    pub deadline: Option<f64>,
}

/// Arguments of `zmpc-load echo`.
#[derive(Debug, clap::Args)]
pub struct EchoArgs {
    /// Zenoh endpoint to listen on (an embedded router, like the server's).
    #[arg(long, default_value = "tcp/127.0.0.1:7448")]
    pub listen: Vec<String>,
    /// Key prefix to answer under.
    #[arg(long, default_value = "zmpc")]
    pub prefix: String,
    /// The control rate the replies are sized for (nc of the load configuration).
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Zenoh's low-latency transport with QoS off (see `run --low-latency`).
    #[arg(long = "low-latency")]
    pub low_latency: bool,
}

impl LoadArgs {
    fn options(&self, connect: Vec<String>, echo: bool, pid: Option<u32>) -> anyhow::Result<super::LoadOptions> {
        anyhow::ensure!(
            self.sessions >= 1 && self.sessions <= 100_000,
            "--sessions must be between 1 and 100000"
        );
        anyhow::ensure!(
            self.rate.is_finite() && self.rate > 0.0 && self.rate <= 10_000.0,
            "--rate must be in (0, 10000] Hz"
        );
        anyhow::ensure!(
            self.duration.is_finite() && self.duration > 0.0,
            "--duration must be positive"
        );
        if let Some(deadline) = self.deadline {
            anyhow::ensure!(
                deadline.is_finite() && deadline > 0.0 && deadline <= 10.0,
                "--deadline must be in (0, 10] s"
            );
        }
        let config = match &self.config {
            Some(path) => {
                let text = std::fs::read(path).map_err(|error| anyhow::anyhow!("{}: {error}", path.display()))?;
                Some(
                    zmpc_proto::decode_json(&text, usize::MAX)
                        .map_err(|error| anyhow::anyhow!("{}: {error}", path.display()))?,
                )
            }
            None => None,
        };
        Ok(super::LoadOptions {
            config,
            connect,
            prefix: self.prefix.clone(),
            sessions: self.sessions,
            rate_hz: self.rate,
            duration: std::time::Duration::from_secs_f64(self.duration),
            mode: self.mode,
            echo,
            server_pid: pid,
            low_latency: self.low_latency,
            deadline: self.deadline.map(std::time::Duration::from_secs_f64),
        })
    }
}

/// `zmpc-load run`: the run against the server, then, with --baseline, against an
/// echo peer started for it, and the ratios.
fn run_load(args: &LoadArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let server = runtime.block_on(super::run(&args.options(
        args.connect.clone(),
        false,
        args.server_pid,
    )?))?;
    println!(
        "load               {} sessions at {} Hz for {} s, {} mode, against the server",
        args.sessions, args.rate, args.duration, args.mode
    );
    println!("{server}");
    if !args.baseline {
        if args.json {
            println!("json {}", serde_json::json!({"server": server.to_json()}));
        }
        return Ok(());
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut echo = std::process::Command::new(std::env::current_exe()?)
        .args([
            "echo",
            "--listen",
            &endpoint,
            "--prefix",
            &args.prefix,
            "--rate",
            &args.rate.to_string(),
        ])
        .args(args.low_latency.then_some("--low-latency"))
        .stdout(std::process::Stdio::piped())
        .spawn()?;
    let mut ready = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(
            echo.stdout
                .take()
                .ok_or_else(|| anyhow::anyhow!("echo has no stdout"))?,
        ),
        &mut ready,
    )?;
    anyhow::ensure!(ready.contains("echo ready"), "the echo peer did not start: {ready:?}");
    let baseline = runtime.block_on(super::run(&args.options(vec![endpoint], true, Some(echo.id()))?));
    let _ = echo.kill();
    let _ = echo.wait();
    let baseline = baseline?;
    println!("baseline           the same traffic against a zenoh echo peer (no controller)");
    println!("{baseline}");
    for (label, p) in [("p50", 0.5), ("p99", 0.99)] {
        if let (Some(ours), Some(raw)) = (server.round_trip_us(p), baseline.round_trip_us(p)) {
            println!("ratio {label}          {:.2}× the raw zenoh round trip", ours / raw);
        }
    }
    if args.json {
        println!(
            "json {}",
            serde_json::json!({"server": server.to_json(), "baseline": baseline.to_json()})
        );
    }
    Ok(())
}
