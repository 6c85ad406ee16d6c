//! One closed-loop run in simulated time: the nonlinear cart (5)–(6) (or the session's
//! own plant, with any number of inputs and outputs), the edge policy,
//! the modelled network and the server's controller with the server's seq rules, as
//! discrete events. Forces change exactly when the policy says (a Command's arrival, a
//! deadline or a sample instant) and the plant is integrated by RK4 in between.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use zmpc_client::{EdgePolicy, Policy, Source};
use zmpc_control::{ConfigError, Controller, FALL_ANGLE, ReferenceSchedule, SessionController, SimulatedPlant};
use zmpc_proto::{Command, Measurement, Plant, SessionInfo, SetPointChange};

use super::network::{Conditions, NetworkModel};
use super::rng::{Draws, Stream};

/// A run is fallen when the cart leaves ±this, in m.
pub const TRACK_HALF_LENGTH: f64 = 1.5;

/// The task of every run: rest, a step of `step` metres at `step_at`, then hold.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    /// Length of a run, in seconds.
    pub duration: f64,
    /// When the set-point steps, in seconds.
    pub step_at: f64,
    /// The step, in metres.
    pub step: f64,
    /// Standard deviation of the measurement noise on each of the first four states
    /// (the cart's); any further states are measured without noise.
    pub noise: [f64; 4],
    /// RK4 steps per sample.
    pub substeps: usize,
    /// The session studied instead of the paper's cart at the cell's rate: any plant,
    /// with several inputs and outputs too; its own `ts` then sets the rate.
    pub session: Option<zmpc_proto::SessionConfig>,
}

impl Default for Task {
    /// 10 s with a 1 m step at 1 s; noise σ = 1 mm, 5 mm/s, 1 mrad, 5 mrad/s.
    fn default() -> Self {
        Self {
            duration: 10.0,
            step_at: 1.0,
            step: 1.0,
            noise: [0.001, 0.005, 0.001, 0.005],
            substeps: 10,
            session: None,
        }
    }
}

/// The figures of one run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RunOutcome {
    /// When the pendulum fell or the cart left the track (another plant: diverged), if
    /// it did.
    pub fell_at: Option<f64>,
    /// Largest |θ| seen, in rad (0 for a plant other than the cart).
    pub max_abs_theta: f64,
    /// RMS of r − y over the samples, y the first output, in its unit.
    pub tracking_rms: f64,
    /// Samples whose force came from: the controller, the plan, the gain law, held.
    pub sources: [usize; 4],
}

impl RunOutcome {
    /// Whether the run fell.
    pub fn fallen(&self) -> bool {
        self.fell_at.is_some()
    }
}

/// What happens, in time order.
#[derive(Debug)]
enum Event {
    Sample(u64),
    /// A Measurement reaches the server; `k` is the sample it was sent at.
    AtServer(u64, Measurement),
    /// A Command reaches the agent.
    AtAgent(Command),
    /// The two-stage deadline.
    Deadline,
}

#[derive(Debug)]
struct Scheduled {
    at_ns: u64,
    order: u64,
    event: Event,
}

impl PartialEq for Scheduled {
    fn eq(&self, other: &Self) -> bool {
        (self.at_ns, self.order) == (other.at_ns, other.order)
    }
}
impl Eq for Scheduled {}
impl PartialOrd for Scheduled {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Scheduled {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (self.at_ns, self.order).cmp(&(other.at_ns, other.order))
    }
}

#[derive(Debug, Default)]
struct Agenda {
    queue: BinaryHeap<Reverse<Scheduled>>,
    order: u64,
}

impl Agenda {
    fn push(&mut self, at: f64, event: Event) {
        self.order += 1;
        self.queue.push(Reverse(Scheduled {
            at_ns: (at * 1e9).round() as u64,
            order: self.order,
            event,
        }));
    }

    fn pop(&mut self) -> Option<(f64, Event)> {
        self.queue
            .pop()
            .map(|Reverse(scheduled)| (scheduled.at_ns as f64 * 1e-9, scheduled.event))
    }
}

/// Runs `policy` on the session of `info`, whose fresh controller is `controller`, under
/// `conditions`, with the draws of `seed`. The server side is the server's own
/// [`SessionController`].
pub fn run(
    info: &SessionInfo,
    controller: &Controller,
    policy: Policy,
    conditions: Conditions,
    task: &Task,
    seed: u64,
) -> Result<RunOutcome, ConfigError> {
    let ts = info.config.ts;
    let plant = SimulatedPlant::new(&info.config.plant)?;
    if plant.is_discrete() {
        // Forces change between samples here; a discrete model cannot be integrated there.
        return Err(ConfigError::field(
            "plant.state_space.discrete",
            "the fault study integrates the plant between events; give the continuous-time model",
        ));
    }
    let cart = matches!(info.config.plant, Plant::CartPendulum(_));
    // y_0 = c_0·x, the output the step is on.
    let output_row: Vec<f64> = zmpc_control::linear_model(&info.config.plant)?
        .c
        .row(0)
        .iter()
        .copied()
        .collect();
    let mut edge = EdgePolicy::new(policy, info, None, false, task.substeps)?;
    let draws = Draws::new(seed);
    let network = NetworkModel::new(conditions, draws, task.step_at, task.duration);
    let outputs = info.config.plant.n_outputs();
    // The step on the first output; any others are held at 0.
    let mut step = vec![0.0; outputs];
    step[0] = task.step;
    let schedule = ReferenceSchedule::new(
        &[SetPointChange {
            t_from: task.step_at,
            value: step,
        }],
        ts,
        outputs,
    );
    let mut server = SessionController::new(controller.clone())?;
    let mut crash_pending = network.outages().iter().find(|outage| outage.server).copied();

    let steps = (task.duration / ts).round() as u64;
    let mut agenda = Agenda::default();
    agenda.push(0.0, Event::Sample(0));
    let mut state = vec![0.0; plant.n_states()];
    let read: Vec<usize> = match &info.config.estimator {
        Some(estimator) => estimator.measured.clone(),
        None => (0..plant.n_states()).collect(),
    };
    let mut measured = Vec::with_capacity(read.len());
    let mut t_plant = 0.0;
    let h = ts / task.substeps.max(1) as f64;
    let mut outcome = RunOutcome::default();
    let mut squared_error = 0.0;

    while let Some((now, event)) = agenda.pop() {
        // The plant up to now, under the force in effect.
        if now > t_plant {
            let substeps = ((now - t_plant) / h).ceil().max(1.0) as usize;
            plant.advance(&mut state, edge.force(), now - t_plant, substeps);
            t_plant = now;
            if cart {
                outcome.max_abs_theta = outcome.max_abs_theta.max(state[2].abs());
            }
            if has_fallen(&info.config.plant, &state) {
                outcome.fell_at = Some(now);
                break;
            }
        }
        match event {
            Event::Sample(k) => {
                if k > 0 {
                    count(&mut outcome.sources, edge.source());
                }
                if k == steps {
                    break;
                }
                let r = schedule.value_at(k as f64 * ts)[0];
                let y: f64 = output_row.iter().zip(&state).map(|(c, x)| c * x).sum();
                squared_error += (r - y).powi(2);
                // The full state, or the estimator's measured states, each with its noise.
                measured.clear();
                for (slot, &i) in read.iter().enumerate() {
                    let sigma = task.noise.get(i).copied().unwrap_or(0.0);
                    measured.push(state[i] + sigma * draws.normal(Stream::Noise, 4 * k + slot as u64));
                }
                let action = edge.on_sample(k, now, &measured, &schedule);
                if let Some(deadline) = action.deadline {
                    agenda.push(deadline, Event::Deadline);
                }
                if let Some(arrival) = network.uplink(k, now) {
                    agenda.push(arrival, Event::AtServer(k, action.measurement));
                }
                agenda.push((k + 1) as f64 * ts, Event::Sample(k + 1));
            }
            Event::AtServer(k, measurement) => {
                if network.server_down(now).is_some() {
                    continue;
                }
                // A restart from the database: the config survives, the memory does not.
                if crash_pending.is_some_and(|crash| now >= crash.end) {
                    server.reset();
                    crash_pending = None;
                }
                if let Ok(answer) = server.answer(&measurement)
                    && let Some(arrival) = network.downlink(k, now)
                {
                    agenda.push(arrival, Event::AtAgent(answer.command));
                }
            }
            Event::AtAgent(command) => {
                edge.on_command(now, &command);
            }
            Event::Deadline => {
                edge.on_deadline(now, &measured, &schedule);
            }
        }
    }
    let samples = outcome.sources.iter().sum::<usize>().max(1);
    outcome.tracking_rms = (squared_error / samples as f64).sqrt();
    Ok(outcome)
}

fn count(sources: &mut [usize; 4], source: Source) {
    sources[source.slot()] += 1;
}

/// Whether the cart-pendulum in `state` (x, ẋ, θ, θ̇) has fallen or left the track;
/// for another plant, whether a state diverged past [`DIVERGED`] or is not finite.
pub fn has_fallen(plant: &Plant, state: &[f64]) -> bool {
    match plant {
        Plant::CartPendulum(_) => {
            state[2].abs() > FALL_ANGLE || state[0].abs() > TRACK_HALF_LENGTH || !state[2].is_finite()
        }
        Plant::StateSpace(_) | Plant::Model(_) => {
            state.iter().any(|value| !value.is_finite() || value.abs() > DIVERGED)
        }
    }
}

/// A state of a plant other than the cart beyond which a run counts as fallen.
pub const DIVERGED: f64 = 1e3;
