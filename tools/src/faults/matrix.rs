//! The fault matrix: every cell × every policy variant × N seeded runs, in simulated
//! time, and its report (`docs/reliability-matrix.md`).

use std::fmt::Write as _;
use std::sync::atomic::{AtomicUsize, Ordering};

use zmpc_control::{ConfigError, Controller};
use zmpc_proto::{EstimatorConfig, EstimatorKind, SessionConfig};

use super::network::{Conditions, OutageClass};
use super::sim::{self, RunOutcome, Task};
use crate::load::load_config;
use zmpc_client::Policy;

/// Outages per run in the link-outage cells.
pub const LINK_OUTAGES_PER_RUN: usize = 3;
/// The server outage of the crash cells, in seconds.
pub const SERVER_OUTAGE: f64 = 2.0;
/// Jitter width as a fraction of the one-way delay, in every cell.
pub const JITTER_FRACTION: f64 = 0.2;

/// One cell: a sampling period and the network's faults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    /// Sampling period, in seconds.
    pub ts: f64,
    /// The faults.
    pub conditions: Conditions,
}

impl Cell {
    /// The outage column of the report.
    pub fn outage_label(&self) -> String {
        match self.conditions.outage {
            OutageClass::None => "none".into(),
            OutageClass::Link { duration, count } => {
                format!("{count} × {:.0}·ts", duration / self.ts)
            }
            OutageClass::Server { duration } => format!("server {duration:.0} s"),
        }
    }

    /// The report's columns ts, RTT, loss and outages, joined by ` | `.
    fn columns(&self) -> String {
        format!(
            "{} | {:.0} | {:.0} % | {}",
            self.ts,
            self.conditions.round_trip * 1e3,
            self.conditions.loss * 100.0,
            self.outage_label()
        )
    }
}

/// A policy as compared in the report: the edge policy, and the plan length.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Variant {
    /// The edge policy.
    pub policy: Policy,
    /// Configure the session with a longer control horizon (nc ≥ 10), so that `u_plan`
    /// covers more lost Commands.
    pub long_plan: bool,
    /// The edge measures only the cart's position and angle, and the server estimates
    /// the state (a Kalman filter on x and θ, `docs/control.md`).
    pub measured: bool,
}

impl Variant {
    /// The policies of the report.
    pub const ALL: [Variant; 6] = [
        Variant::plain(Policy::HoldLast),
        Variant::plain(Policy::TwoStage),
        Variant::plain(Policy::Compensated),
        Variant::plain(Policy::ServerCompensated),
        Variant {
            long_plan: true,
            ..Variant::plain(Policy::ServerCompensated)
        },
        Variant {
            measured: true,
            ..Variant::plain(Policy::TwoStage)
        },
    ];

    /// The policy with the default plan length, on the full state.
    pub const fn plain(policy: Policy) -> Self {
        Self {
            policy,
            long_plan: false,
            measured: false,
        }
    }

    /// The report's name.
    pub fn label(&self) -> String {
        let mut label = self.policy.as_str().to_string();
        if self.long_plan {
            label.push_str(" + long plan");
        }
        if self.measured {
            label.push_str(" + x, θ only");
        }
        label
    }

    /// The session configuration at period `ts`.
    pub fn config(&self, ts: f64, session: Option<&SessionConfig>) -> SessionConfig {
        let mut config = session.cloned().unwrap_or_else(|| load_config(1.0 / ts));
        if self.long_plan {
            config.nc = (2 * config.nc).max(10).min(config.np);
        }
        if self.measured {
            // The study's noise on x and θ (`Task::noise`) is the measurement noise.
            let noise = Task::default().noise;
            config.estimator = Some(EstimatorConfig {
                kind: EstimatorKind::Kalman,
                measured: vec![0, 2],
                process_noise: None,
                measurement_noise: Some(vec![noise[0] * noise[0], noise[2] * noise[2]]),
                disturbance_noise: None,
            });
        }
        config
    }
}

/// The cells of the issue: ts × round trip × loss without outages, then each outage
/// class at every ts under a moderate and the worst network.
pub fn standard_cells() -> Vec<Cell> {
    let periods = [0.01, 0.025, 0.1];
    let cell = |ts, round_trip, loss, outage| Cell {
        ts,
        conditions: Conditions {
            round_trip,
            jitter_fraction: JITTER_FRACTION,
            loss,
            outage,
        },
    };
    let mut cells = Vec::new();
    for ts in periods {
        for round_trip in [0.001, 0.015, 0.040] {
            for loss in [0.0, 0.05, 0.13] {
                cells.push(cell(ts, round_trip, loss, OutageClass::None));
            }
        }
    }
    for ts in periods {
        for outage in [
            OutageClass::Link {
                duration: 2.0 * ts,
                count: LINK_OUTAGES_PER_RUN,
            },
            OutageClass::Link {
                duration: 10.0 * ts,
                count: LINK_OUTAGES_PER_RUN,
            },
            OutageClass::Server {
                duration: SERVER_OUTAGE,
            },
        ] {
            for (round_trip, loss) in [(0.015, 0.05), (0.040, 0.13)] {
                cells.push(cell(ts, round_trip, loss, outage));
            }
        }
    }
    cells
}

/// The aggregate of N runs of one variant in one cell.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Aggregate {
    /// Runs.
    pub runs: usize,
    /// Runs that fell.
    pub falls: usize,
    /// The largest |θ| of any run, in rad (capped near the fall angle for a fallen run).
    pub max_abs_theta: f64,
    /// Mean tracking RMS of the runs that did not fall, in m (`None` if every run fell).
    pub tracking_rms: Option<f64>,
    /// Samples by source over all runs: controller, plan, gain law, held.
    pub sources: [usize; 4],
}

impl Aggregate {
    /// The aggregate of these runs.
    pub fn of(outcomes: &[RunOutcome]) -> Self {
        let standing: Vec<&RunOutcome> = outcomes.iter().filter(|outcome| !outcome.fallen()).collect();
        let mut sources = [0; 4];
        for outcome in outcomes {
            for (total, count) in sources.iter_mut().zip(outcome.sources) {
                *total += count;
            }
        }
        Self {
            runs: outcomes.len(),
            falls: outcomes.len() - standing.len(),
            max_abs_theta: outcomes.iter().map(|o| o.max_abs_theta).fold(0.0, f64::max),
            tracking_rms: (!standing.is_empty())
                .then(|| standing.iter().map(|o| o.tracking_rms).sum::<f64>() / standing.len() as f64),
            sources,
        }
    }

    /// The share of samples from each source, in %.
    pub fn source_percent(&self) -> [f64; 4] {
        let total = self.sources.iter().sum::<usize>().max(1) as f64;
        self.sources.map(|count| 100.0 * count as f64 / total)
    }
}

/// The result of one cell.
#[derive(Debug, Clone, PartialEq)]
pub struct CellResult {
    /// The cell.
    pub cell: Cell,
    /// One aggregate per variant, in the order given.
    pub variants: Vec<(Variant, Aggregate)>,
}

/// Runs `runs` seeds (1..=runs) of every variant in every cell, on `threads` threads.
/// Every variant of a cell meets the same draws for the same seed.
pub fn run_matrix(
    cells: &[Cell],
    variants: &[Variant],
    runs: u64,
    task: &Task,
    threads: usize,
) -> Result<Vec<CellResult>, ConfigError> {
    let next = AtomicUsize::new(0);
    let mut done: Vec<(usize, Result<CellResult, ConfigError>)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads.max(1))
            .map(|_| {
                scope.spawn(|| {
                    let mut done = Vec::new();
                    loop {
                        let index = next.fetch_add(1, Ordering::Relaxed);
                        let Some(cell) = cells.get(index) else { break };
                        done.push((index, run_cell(cell, variants, runs, task)));
                    }
                    done
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|worker| worker.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
            .collect()
    });
    done.sort_by_key(|(index, _)| *index);
    done.into_iter().map(|(_, result)| result).collect()
}

/// Every variant of one cell.
pub fn run_cell(cell: &Cell, variants: &[Variant], runs: u64, task: &Task) -> Result<CellResult, ConfigError> {
    let mut aggregates = Vec::with_capacity(variants.len());
    for variant in variants {
        let controller = Controller::new(&variant.config(cell.ts, task.session.as_ref()))?;
        let info = controller.info("fault-study");
        let outcomes = (1..=runs)
            .map(|seed| sim::run(&info, &controller, variant.policy, cell.conditions, task, seed))
            .collect::<Result<Vec<_>, _>>()?;
        aggregates.push((*variant, Aggregate::of(&outcomes)));
    }
    Ok(CellResult {
        cell: *cell,
        variants: aggregates,
    })
}

/// The two tables of the report, in Markdown: falls by cell and policy, then every figure.
pub fn markdown_tables(results: &[CellResult]) -> String {
    let mut out = String::new();
    let Some(first) = results.first() else {
        return out;
    };
    let labels: Vec<String> = first.variants.iter().map(|(variant, _)| variant.label()).collect();
    let runs = first.variants.first().map_or(0, |(_, aggregate)| aggregate.runs);
    let _ = writeln!(out, "### Falls out of {runs}\n");
    let _ = writeln!(out, "| ts (s) | RTT (ms) | loss | outages | {} |", labels.join(" | "));
    let _ = writeln!(out, "|---|---|---|---|{}", "---:|".repeat(labels.len()));
    for result in results {
        let cell = &result.cell;
        let falls: Vec<String> = result
            .variants
            .iter()
            .map(|(_, aggregate)| aggregate.falls.to_string())
            .collect();
        let _ = writeln!(out, "| {} | {} |", cell.columns(), falls.join(" | "));
    }
    let _ = writeln!(out, "\n### Every figure\n");
    let _ = writeln!(
        out,
        "max |θ| is the largest of any run (a fallen run stops just past {} rad); RMS is the mean \
         tracking RMS of the runs that stood; the last four columns are the share of samples whose \
         force came from the server's Command, the buffered plan, the local gain law, or was held.\n",
        zmpc_control::FALL_ANGLE
    );
    let _ = writeln!(
        out,
        "| ts (s) | RTT (ms) | loss | outages | policy | falls | max \\|θ\\| (rad) | RMS (m) | MPC % | plan % | law % | held % |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for result in results {
        let cell = &result.cell;
        for (variant, aggregate) in &result.variants {
            let [mpc, plan, law, held] = aggregate.source_percent();
            let _ = writeln!(
                out,
                "| {} | {} | {} | {:.3} | {} | {mpc:.1} | {plan:.1} | {law:.1} | {held:.1} |",
                cell.columns(),
                variant.label(),
                aggregate.falls,
                aggregate.max_abs_theta,
                aggregate
                    .tracking_rms
                    .map_or_else(|| "–".into(), |rms| format!("{rms:.3}")),
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::faults::network::OutageClass;
    use crate::faults::sim::Task;

    /// The study runs a session of any continuous plant: a 2-input, 2-output one with
    /// an unstable mode stays up and tracks over a clean link, and with a tenth of the
    /// messages lost it falls back without falling. A discrete plant is refused.
    #[test]
    fn a_two_input_two_output_session_is_studied_too() {
        let session: SessionConfig = zmpc_proto::decode_json(
            br#"{"plant": {"state_space": {"a": [[0.5, 1.0, 0.0], [0.0, -1.0, 0.5], [1.0, 0.0, -2.0]],
                 "b": [[1.0, 0.2], [0.0, 1.0], [0.3, 1.0]], "c": [[1, 0, 0], [0, 0, 1]]}},
                 "weights": {"outputs": [1, 2], "du": [0.05, 0.1]}, "constraints": {"u": [[-5, 5], [-5, 5]]}}"#,
            usize::MAX,
        )
        .expect("config");
        let task = Task {
            duration: 5.0,
            session: Some(session),
            ..Task::default()
        };
        for (loss, fallbacks_expected) in [(0.0, false), (0.1, true)] {
            let cell = Cell {
                ts: 0.1,
                conditions: Conditions {
                    round_trip: 0.005,
                    jitter_fraction: JITTER_FRACTION,
                    loss,
                    outage: OutageClass::None,
                },
            };
            let result = run_cell(&cell, &[Variant::plain(Policy::TwoStage)], 10, &task).expect("runs");
            let aggregate = result.variants[0].1;
            assert_eq!(aggregate.falls, 0, "loss {loss}");
            assert!(
                aggregate.tracking_rms.is_some_and(|rms| rms < 0.5),
                "loss {loss}: {aggregate:?}"
            );
            let fallbacks = aggregate.sources[1] + aggregate.sources[2];
            assert_eq!(fallbacks > 0, fallbacks_expected, "loss {loss}: {aggregate:?}");
        }
        let mut discrete = task.clone();
        if let Some(zmpc_proto::Plant::StateSpace(model)) = discrete.session.as_mut().map(|session| &mut session.plant)
        {
            model.discrete = true;
        }
        let cell = Cell {
            ts: 0.1,
            conditions: Conditions {
                round_trip: 0.005,
                jitter_fraction: JITTER_FRACTION,
                loss: 0.0,
                outage: OutageClass::None,
            },
        };
        let refused = run_cell(&cell, &[Variant::plain(Policy::TwoStage)], 1, &discrete).expect_err("discrete");
        assert!(refused.to_string().contains("continuous-time"), "{refused}");
    }
}
