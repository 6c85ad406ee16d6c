//! The `zmpc-agent` command line.

use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::{output, scenario, simulate};

/// The zmpc edge agent.
#[derive(Debug, Parser)]
#[command(name = "zmpc-agent", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Runs a scenario closed loop offline: the nonlinear plant (5)–(6) by RK4, the
    /// controller in process.
    Simulate(SimulateArgs),
}

/// Arguments of `zmpc-agent simulate`.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// A built-in scenario (paper-unconstrained, paper-constrained, paper-bounded) or
    /// the path of a scenario JSON file.
    #[arg(long)]
    pub scenario: String,
    /// Where to write the trajectory CSV.
    #[arg(long)]
    pub out: PathBuf,
    /// A directory to write SVG figures into (position, angle, force, cost).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// Parses the process arguments and runs the command.
pub fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Simulate(args) => run_simulate(&args),
    }
}

/// `zmpc-agent simulate`: writes the CSV and figures and prints a summary.
pub fn run_simulate(args: &SimulateArgs) -> anyhow::Result<()> {
    let scenario = scenario::load(&args.scenario)?;
    let trajectory = simulate::simulate(&scenario)?;
    let file = File::create(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    output::write_csv(&trajectory, BufWriter::new(file))
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!("scenario           {}", args.scenario);
    println!("{}", simulate::Summary::of(&trajectory));
    println!("trajectory         {}", args.out.display());
    if let Some(dir) = &args.plot {
        let title = scenario_title(&args.scenario);
        for path in output::write_figures(&trajectory, dir, &title)? {
            println!("figure             {}", path.display());
        }
    }
    Ok(())
}

fn scenario_title(name_or_path: &str) -> String {
    PathBuf::from(name_or_path)
        .file_stem()
        .map_or_else(|| name_or_path.to_string(), |stem| stem.to_string_lossy().into_owned())
}
