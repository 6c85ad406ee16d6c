//! The `zmpc-faults` command line: the fault matrix and the fault-injecting proxy.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};

use super::matrix::{self, Cell, Variant};
use super::network::{Conditions, OutageClass};
use super::proxy::{self, FaultSpec};
use super::sim::Task;
use super::validate;
use zmpc_client::Policy;

/// Fault injection for zmpc: the simulated fault matrix and a real proxy.
#[derive(Debug, Parser)]
#[command(name = "zmpc-faults", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: FaultsCommand,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum FaultsCommand {
    /// Runs the fault matrix in simulated time and writes its report.
    Matrix(MatrixArgs),
    /// Runs one cell of the matrix and prints its figures.
    Cell(CellArgs),
    /// A userspace proxy that injects delay, jitter, loss, outages and resets.
    Proxy(ProxyArgs),
    /// Runs cells of the matrix for real (a real-time agent over zenoh udp/ through the
    /// proxy, to a running server) and compares them with the model's runs.
    Validate(ValidateArgs),
}

/// Arguments of `zmpc-faults validate`.
#[derive(Debug, clap::Args)]
pub struct ValidateArgs {
    /// The UDP address of the server's zenoh endpoint (`zmpc-server --listen udp/ADDR`).
    #[arg(long)]
    pub server: SocketAddr,
    /// Real runs per cell and policy (each lasts the task's 10 s).
    #[arg(long, default_value_t = 3)]
    pub runs: u64,
    /// Seeded model runs per cell and policy.
    #[arg(long = "model-runs", default_value_t = 100)]
    pub model_runs: u64,
    /// Write the Markdown report here; otherwise print the table.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Arguments of `zmpc-faults matrix`.
#[derive(Debug, clap::Args)]
pub struct MatrixArgs {
    /// Seeded runs per cell and policy.
    #[arg(long, default_value_t = 100)]
    pub runs: u64,
    /// Worker threads (default: the available cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Write the Markdown report here (`docs/reliability-matrix.md`); otherwise print the
    /// tables.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Arguments of `zmpc-faults cell`.
#[derive(Debug, clap::Args)]
pub struct CellArgs {
    /// Sampling period, in seconds.
    #[arg(long, default_value_t = 0.025)]
    pub ts: f64,
    /// Added round-trip time, in ms.
    #[arg(long = "rtt-ms", default_value_t = 40.0)]
    pub rtt_ms: f64,
    /// Loss in each direction, in %.
    #[arg(long, default_value_t = 13.0)]
    pub loss: f64,
    /// Link outages: their length in samples (three per run).
    #[arg(long = "outage-samples")]
    pub outage_samples: Option<f64>,
    /// A server crash of this many seconds (instead of link outages).
    #[arg(long = "server-outage")]
    pub server_outage: Option<f64>,
    /// Seeded runs per policy.
    #[arg(long, default_value_t = 100)]
    pub runs: u64,
    /// A session config JSON file to study instead of the paper's cart at --ts: any
    /// plant, several inputs and outputs too (its ts replaces --ts; the step is on its
    /// first output, and a plant other than the cart "falls" when a state passes 1e3).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// The transport a proxy forwards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Protocol {
    /// Datagrams: loss, delay, jitter, outages.
    Udp,
    /// A byte stream: delay, jitter, stalls, resets.
    Tcp,
}

/// Arguments of `zmpc-faults proxy`.
#[derive(Debug, clap::Args)]
pub struct ProxyArgs {
    /// udp or tcp.
    #[arg(long, value_enum)]
    pub protocol: Protocol,
    /// Address to listen on, e.g. 127.0.0.1:7550.
    #[arg(long)]
    pub listen: SocketAddr,
    /// Address to forward to, e.g. 127.0.0.1:7447.
    #[arg(long)]
    pub upstream: SocketAddr,
    /// One-way delay in each direction, in ms.
    #[arg(long = "delay-ms", default_value_t = 0.0)]
    pub delay_ms: f64,
    /// Jitter width in each direction, in ms.
    #[arg(long = "jitter-ms", default_value_t = 0.0)]
    pub jitter_ms: f64,
    /// Datagram loss in each direction, in % (UDP).
    #[arg(long, default_value_t = 0.0)]
    pub loss: f64,
    /// An outage START+LENGTH in seconds after the proxy starts, e.g. 3+0.25. Repeatable.
    #[arg(long = "outage", value_parser = parse_outage)]
    pub outages: Vec<(Duration, Duration)>,
    /// Reset every TCP connection at this many seconds after the start. Repeatable.
    #[arg(long = "reset")]
    pub resets: Vec<f64>,
    /// Seed of the loss and jitter draws.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn parse_outage(text: &str) -> Result<(Duration, Duration), String> {
    let (start, length) = text
        .split_once('+')
        .ok_or_else(|| format!("expected START+LENGTH in seconds, got {text:?}"))?;
    let seconds = |value: &str| {
        value
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v >= 0.0 && *v < 1e6)
            .map(Duration::from_secs_f64)
            .ok_or_else(|| format!("not a duration in seconds: {value:?}"))
    };
    Ok((seconds(start)?, seconds(length)?))
}

fn milliseconds(value: f64, name: &str) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        value.is_finite() && (0.0..=60_000.0).contains(&value),
        "{name} must be in [0, 60000] ms"
    );
    Ok(Duration::from_secs_f64(value / 1e3))
}

impl ProxyArgs {
    fn spec(&self) -> anyhow::Result<FaultSpec> {
        anyhow::ensure!((0.0..=100.0).contains(&self.loss), "--loss must be in [0, 100] %");
        anyhow::ensure!(
            self.resets.iter().all(|at| at.is_finite() && *at >= 0.0 && *at < 1e6),
            "--reset takes seconds after the start"
        );
        Ok(FaultSpec {
            delay: milliseconds(self.delay_ms, "--delay-ms")?,
            jitter: milliseconds(self.jitter_ms, "--jitter-ms")?,
            loss: self.loss / 100.0,
            outages: self.outages.clone(),
            resets: self.resets.iter().map(|at| Duration::from_secs_f64(*at)).collect(),
            seed: self.seed,
        })
    }
}

/// Parses the arguments and runs the command.
pub fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        FaultsCommand::Matrix(args) => run_matrix(&args),
        FaultsCommand::Cell(args) => run_cell(&args),
        FaultsCommand::Proxy(args) => run_proxy(&args),
        FaultsCommand::Validate(args) => run_validate(&args),
    }
}

fn threads(requested: Option<usize>) -> usize {
    requested.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

fn run_matrix(args: &MatrixArgs) -> anyhow::Result<()> {
    anyhow::ensure!((1..=100_000).contains(&args.runs), "--runs must be in [1, 100000]");
    let started = std::time::Instant::now();
    let cells = matrix::standard_cells();
    let results = matrix::run_matrix(
        &cells,
        &Variant::ALL,
        args.runs,
        &Task::default(),
        threads(args.threads),
    )?;
    let tables = matrix::markdown_tables(&results);
    let elapsed = started.elapsed().as_secs_f64();
    match &args.out {
        None => println!("{tables}"),
        Some(path) => {
            let report = format!(
                "# Reliability: falls under network faults\n\n\
                 Generated by `cargo run --release -p zmpc-tools --bin zmpc-faults -- matrix --runs {runs} --out {out}` \
                 {provenance}. The reading of these tables is in [`reliability.md`](reliability.md), \
                 \"The fault matrix\".\n\n\
                 {runs} seeded runs per cell and policy, in simulated time ([`tools/src/faults`](../tools/src/faults)): \
                 the paper's cart (nonlinear, RK4), measurement noise σ = (1 mm, 5 mm/s, 1 mrad, 5 mrad/s), \
                 a 1 m step at t = 1 s, then hold, 10 s per run. Fallen: |θ| > {fall_angle} rad or |x| > {track} m. \
                 Loss is per message in each direction; jitter is uniform over ±10 % of the one-way delay; \
                 link outages are {outages} per run at seeded times; the server outage is one {server:.0} s crash, \
                 after which the server restores the session with a fresh controller memory.\n\n\
                 {tables}",
                runs = args.runs,
                out = path.display(),
                provenance = provenance(elapsed),
                outages = matrix::LINK_OUTAGES_PER_RUN,
                server = matrix::SERVER_OUTAGE,
                fall_angle = zmpc_control::FALL_ANGLE,
                track = super::sim::TRACK_HALF_LENGTH,
            );
            write_report(path, &report, elapsed)?;
        }
    }
    Ok(())
}

fn run_cell(args: &CellArgs) -> anyhow::Result<()> {
    anyhow::ensure!((1..=100_000).contains(&args.runs), "--runs must be in [1, 100000]");
    anyhow::ensure!(
        args.ts.is_finite() && args.ts > 0.0 && args.ts <= 10.0,
        "--ts must be in (0, 10] s"
    );
    anyhow::ensure!((0.0..=100.0).contains(&args.loss), "--loss must be in [0, 100] %");
    let session = match &args.config {
        Some(path) => Some(
            zmpc_proto::decode_json(&std::fs::read(path)?, usize::MAX)
                .map_err(|error| anyhow::anyhow!("{}: {error}", path.display()))?,
        ),
        None => None,
    };
    // A session's own period replaces --ts.
    let ts = session
        .as_ref()
        .map_or(args.ts, |session: &zmpc_proto::SessionConfig| session.ts);
    let outage = match (args.outage_samples, args.server_outage) {
        (Some(_), Some(_)) => anyhow::bail!("give --outage-samples or --server-outage, not both"),
        (Some(samples), None) => OutageClass::Link {
            duration: samples * ts,
            count: matrix::LINK_OUTAGES_PER_RUN,
        },
        (None, Some(duration)) => OutageClass::Server { duration },
        (None, None) => OutageClass::None,
    };
    let cell = Cell {
        ts,
        conditions: Conditions {
            round_trip: milliseconds(args.rtt_ms, "--rtt-ms")?.as_secs_f64(),
            jitter_fraction: matrix::JITTER_FRACTION,
            loss: args.loss / 100.0,
            outage,
        },
    };
    let task = Task {
        session,
        ..Task::default()
    };
    let result = matrix::run_cell(&cell, &Variant::ALL, args.runs, &task)?;
    println!("{}", matrix::markdown_tables(&[result]));
    Ok(())
}

fn run_proxy(args: &ProxyArgs) -> anyhow::Result<()> {
    let spec = args.spec()?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        let (stop, stopped) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            let _ = tokio::signal::ctrl_c().await;
            let _ = stop.send(true);
        });
        let counts = match args.protocol {
            Protocol::Udp => {
                let socket = tokio::net::UdpSocket::bind(args.listen).await?;
                println!("proxy udp {} -> {}", args.listen, args.upstream);
                proxy::udp(
                    Arc::new(socket),
                    args.upstream,
                    &spec,
                    proxy::FaultClock::armed_now(),
                    stopped,
                )
                .await?
            }
            Protocol::Tcp => {
                let listener = tokio::net::TcpListener::bind(args.listen).await?;
                println!("proxy tcp {} -> {}", args.listen, args.upstream);
                proxy::tcp(listener, args.upstream, &spec, stopped).await?
            }
        };
        println!(
            "forwarded {}, dropped {}, resets {}",
            counts.forwarded, counts.dropped, counts.resets
        );
        anyhow::Ok(())
    })
}

/// The cells that `validate` runs for real: the target cell, and a moderate network
/// without and with link outages, at ts = 0.025 s.
pub fn validation_cells() -> Vec<Cell> {
    let cell = |round_trip: f64, loss: f64, outage| Cell {
        ts: 0.025,
        conditions: Conditions {
            round_trip,
            jitter_fraction: matrix::JITTER_FRACTION,
            loss,
            outage,
        },
    };
    vec![
        cell(0.040, 0.13, OutageClass::None),
        cell(0.015, 0.05, OutageClass::None),
        cell(
            0.015,
            0.05,
            OutageClass::Link {
                duration: 10.0 * 0.025,
                count: matrix::LINK_OUTAGES_PER_RUN,
            },
        ),
    ]
}

fn run_validate(args: &ValidateArgs) -> anyhow::Result<()> {
    anyhow::ensure!((1..=100).contains(&args.runs), "--runs must be in [1, 100]");
    anyhow::ensure!(
        (1..=100_000).contains(&args.model_runs),
        "--model-runs must be in [1, 100000]"
    );
    let started = std::time::Instant::now();
    let task = Task::default();
    let variants = [
        Variant::plain(Policy::HoldLast),
        Variant::plain(Policy::ServerCompensated),
    ];
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let mut comparisons = Vec::new();
    for cell in validation_cells() {
        let model = matrix::run_cell(&cell, &variants, args.model_runs, &task)?;
        for (variant, aggregate) in model.variants {
            let mut real = Vec::new();
            for seed in 1..=args.runs {
                let session = format!("validate-{}", comparisons.len() * 100 + seed as usize);
                let run = runtime.block_on(validate::real_run(args.server, &cell, variant, &task, seed, &session))?;
                eprintln!(
                    "{} | {} | seed {seed}: sources {:?}, max |θ| {:.3}, dropped {} of {}",
                    cell.outage_label(),
                    variant.label(),
                    run.outcome.sources,
                    run.outcome.max_abs_theta,
                    run.proxy.dropped,
                    run.proxy.dropped + run.proxy.forwarded
                );
                real.push(run);
            }
            comparisons.push(validate::Comparison {
                cell,
                variant,
                model: aggregate,
                real,
            });
        }
    }
    let table = validate::markdown_table(&comparisons);
    let elapsed = started.elapsed().as_secs_f64();
    match &args.out {
        None => println!("{table}"),
        Some(path) => {
            let report = format!(
                "# Reliability: the network model against the real proxy\n\n\
                 Generated {provenance}, by\n\n\
                 ```sh\n\
                 cargo run --release -p zmpc-server -- --listen udp/{server} --data-dir /tmp/zmpc-validate &\n\
                 cargo run --release -p zmpc-tools --bin zmpc-faults -- validate --server {server} --runs {runs} --out {out}\n\
                 ```\n\n\
                 Each cell is run {runs} times for real, per policy: the agent of `zmpc-agent run --realtime` (in process) over \
                 zenoh `udp/` through the proxy of `zmpc-faults proxy`, with the model's delay, jitter, loss and outage times \
                 for the run's seed, to a real server; next to it the model's {model_runs} seeded runs of the same cell \
                 (as in [`reliability-matrix.md`](reliability-matrix.md)). Task: a 1 m step at 1 s, then hold, 10 s. \
                 The proxy's faults begin {warm_up} ms into the run. The reading of this table is in \
                 [`reliability.md`](reliability.md), \"The model against real sockets\".\n\n\
                 {table}",
                provenance = provenance(elapsed),
                server = args.server,
                runs = args.runs,
                model_runs = args.model_runs,
                warm_up = validate::WARM_UP.as_millis(),
                out = path.display(),
            );
            write_report(path, &report, elapsed)?;
        }
    }
    Ok(())
}

/// "in N s on MACHINE, DATE, commit HASH": where and when a report was generated.
fn provenance(elapsed: f64) -> String {
    format!(
        "in {elapsed:.0} s on {}, {}, commit {}",
        machine(),
        command_output("date", &["-u", "+%Y-%m-%d %H:%M UTC"]),
        command_output("git", &["rev-parse", "--short", "HEAD"])
    )
}

/// Writes `report` to `path`.
fn write_report(path: &std::path::Path, report: &str, elapsed: f64) -> anyhow::Result<()> {
    std::fs::write(path, report).with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {} in {elapsed:.0} s", path.display());
    Ok(())
}

fn command_output(program: &str, args: &[&str]) -> String {
    std::process::Command::new(program)
        .args(args)
        .output()
        .ok()
        .filter(|output| output.status.success())
        .and_then(|output| String::from_utf8(output.stdout).ok())
        .map_or_else(|| "unknown".into(), |text| text.trim().to_string())
}

fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|line| line.starts_with("model name"))
                .and_then(|line| line.split_once(':'))
                .map(|(_, name)| name.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!("{model}, {cores} cores")
}
