//! The CSV form of a run, with the agent's columns, and what it needs of the plant.

use std::io::{self, Write};

use zmpc_control::ConfigError;
use zmpc_proto::Plant;

use crate::recording::Recording;

/// The CSV names of the state columns of a plant.
pub fn state_names(plant: &Plant) -> Vec<String> {
    match plant {
        Plant::CartPendulum(_) => ["x", "xdot", "theta", "thetadot"].map(String::from).to_vec(),
        Plant::StateSpace(_) => (0..plant.n_states()).map(|i| format!("x{i}")).collect(),
        Plant::Model(model) => model.model.states.clone(),
    }
}

/// y = C·x of a session's outputs.
#[derive(Debug, Clone)]
pub struct OutputMap {
    rows: Vec<Vec<f64>>,
}

impl OutputMap {
    /// The outputs of a plant: a model's select its states, with or without the point
    /// to linearise it at.
    pub fn new(plant: &Plant) -> Result<Self, ConfigError> {
        if let Plant::Model(model) = plant {
            let n = model.model.states.len();
            let rows = model
                .output_indices()
                .into_iter()
                .map(|state| (0..n).map(|column| if column == state { 1.0 } else { 0.0 }).collect())
                .collect();
            return Ok(Self { rows });
        }
        let model = zmpc_control::linear_model(plant)?;
        Ok(Self {
            rows: model.c.row_iter().map(|row| row.iter().copied().collect()).collect(),
        })
    }

    /// Number of outputs p.
    pub fn n_outputs(&self) -> usize {
        self.rows.len()
    }

    /// y = C·x.
    pub fn of(&self, state: &[f64]) -> Vec<f64> {
        self.rows
            .iter()
            .map(|row| row.iter().zip(state).map(|(c, x)| c * x).sum())
            .collect()
    }
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct TableRow<'a> {
    /// Sample index k (a recording's: the seq).
    pub k: u64,
    /// Time in seconds.
    pub t: f64,
    /// The reference, one per output.
    pub r: &'a [f64],
    /// The outputs, one per output (written only with several inputs or outputs).
    pub y: &'a [f64],
    /// The state: the true one at the edge, the measured one in a server's recording
    /// (NaN where unmeasured).
    pub state: &'a [f64],
    /// The estimate x̂(k) the controller used, for a session with an estimator.
    pub state_estimate: Option<&'a [f64]>,
    /// The inputs applied.
    pub u: &'a [f64],
    /// Their moves.
    pub du: &'a [f64],
    /// The cost, when the inputs came from a solve.
    pub cost: Option<f64>,
    /// The solve status, or the fallback that gave the inputs.
    pub status: &'a str,
    /// Solver iterations.
    pub iterations: usize,
    /// In a server's recording: when the Measurement arrived and the Command left, in
    /// Unix ns.
    pub times: Option<(u64, u64)>,
}

/// Writes the table with the header `k,t,r,<state names>,u,du,cost,status,iterations`
/// (for the cart-pendulum: `k,t,r,x,xdot,theta,thetadot,u,du,cost,status,iterations`);
/// with several inputs or outputs, `k,t,r0…,y0…,<state names>,u0…,du0…,cost,status,
/// iterations`, one column per reference, output, state, input and input move. When a
/// row has an estimate, columns `xhat0…` follow the state columns (empty where a row
/// has none); when rows have times, `received_ns,sent_ns` end the row. Numbers are
/// written in the shortest form that reads back to the identical f64.
pub fn write_table<'a>(rows: &[TableRow<'a>], state_names: &[String], mut out: impl Write) -> io::Result<()> {
    let first = rows.first();
    let (inputs, references, outputs) = first.map_or((1, 1, 1), |row| (row.u.len(), row.r.len(), row.y.len()));
    let siso = inputs == 1 && references == 1;
    let numbered = |name: &str, count: usize| (0..count).map(|i| format!("{name}{i}")).collect::<Vec<_>>().join(",");
    let n_states = state_names.len();
    let estimated = rows.iter().any(|row| row.state_estimate.is_some());
    let timed = first.is_some_and(|row| row.times.is_some());
    let mut states = state_names.join(",");
    if estimated {
        states = format!("{states},{}", numbered("xhat", n_states));
    }
    let times = if timed { ",received_ns,sent_ns" } else { "" };
    if siso {
        writeln!(out, "k,t,r,{states},u,du,cost,status,iterations{times}")?;
    } else {
        writeln!(
            out,
            "k,t,{},{},{states},{},{},cost,status,iterations{times}",
            numbered("r", references),
            numbered("y", outputs),
            numbered("u", inputs),
            numbered("du", inputs)
        )?;
    }
    for row in rows {
        write!(out, "{},{}", row.k, row.t)?;
        let columns: [&[f64]; 2] = [row.r, if siso { &[] } else { row.y }];
        for value in columns.into_iter().flatten().chain(row.state) {
            write!(out, ",{value}")?;
        }
        if estimated {
            match row.state_estimate {
                Some(estimate) => estimate.iter().try_for_each(|value| write!(out, ",{value}"))?,
                None => (0..n_states).try_for_each(|_| write!(out, ","))?,
            }
        }
        for value in row.u.iter().chain(row.du) {
            write!(out, ",{value}")?;
        }
        write!(out, ",")?;
        if let Some(cost) = row.cost {
            write!(out, "{cost}")?;
        }
        write!(out, ",{},{}", row.status, row.iterations)?;
        if let (true, Some((received, sent))) = (timed, row.times) {
            write!(out, ",{received},{sent}")?;
        }
        writeln!(out)?;
    }
    out.flush()
}

/// The numbers of one table row of a recording, owned.
struct OwnedRow {
    r: Vec<f64>,
    y: Vec<f64>,
    state: Vec<f64>,
}

impl Recording {
    /// Writes the recording's answered samples as the table of [`write_table`], with
    /// the times: k is the seq, t the Measurement's `t` (seq·ts without one), and the
    /// states of a session with an estimator are the measured ones, NaN elsewhere.
    /// Samples without a Command are left out.
    pub fn write_csv(&self, out: impl Write) -> io::Result<()> {
        let Some(config) = self.configs.first().map(|change| &change.message.config) else {
            return write_table(&[], &[], out);
        };
        let names = state_names(&config.plant);
        let outputs = OutputMap::new(&config.plant).map_err(|error| io::Error::other(error.to_string()))?;
        let answered: Vec<_> = self
            .steps
            .iter()
            .filter_map(|step| Some((step, step.command.as_ref()?)))
            .collect();
        let owned: Vec<OwnedRow> = answered
            .iter()
            .map(|(step, command)| {
                let measurement = &step.measurement;
                let config = self.config_at(step.received_ns).unwrap_or(config);
                let state = match (&measurement.measured, &config.estimator) {
                    (Some(measured), Some(estimator)) => {
                        let mut state = vec![f64::NAN; names.len()];
                        for (&index, &value) in estimator.measured.iter().zip(measured) {
                            if let Some(slot) = state.get_mut(index) {
                                *slot = value;
                            }
                        }
                        state
                    }
                    _ => measurement.state.clone(),
                };
                let used = command.state_estimate.as_deref().unwrap_or(&state);
                OwnedRow {
                    r: measurement.reference.leading(config.reference_width()).to_vec(),
                    y: outputs.of(used),
                    state,
                }
            })
            .collect();
        let rows: Vec<TableRow<'_>> = answered
            .iter()
            .zip(&owned)
            .map(|((step, command), numbers)| TableRow {
                k: step.measurement.seq,
                t: step.measurement.t.unwrap_or(step.measurement.seq as f64 * config.ts),
                r: &numbers.r,
                y: &numbers.y,
                state: &numbers.state,
                state_estimate: command.state_estimate.as_deref(),
                u: &command.u,
                du: &command.du,
                cost: Some(command.cost),
                status: command.status.as_str(),
                iterations: command.iterations as usize,
                times: Some((step.received_ns, step.sent_ns)),
            })
            .collect();
        write_table(&rows, &names, out)
    }
}
