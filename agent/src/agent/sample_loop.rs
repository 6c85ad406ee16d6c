//! The samples of a run: each measures the plant, sends the Measurement, waits for its
//! Command or its deadline, applies the force the policy decides and logs the sample
//! (the doc of [`super::run`] says how real time changes each of these).

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use hdrhistogram::Histogram;
use tokio::sync::mpsc;
use tokio::time::Instant;
use zmpc_client::{EdgePolicy, SessionLink, Source};
use zmpc_control::{ReferenceSchedule, Sensor};
use zmpc_proto::{Command, Measurement, PlantSample, Scenario, SetPointChange};

use super::{AgentError, EdgeRecorder, round_trip_histogram};
use crate::plant::Plant;
use crate::ros2::Ros2Counts;
use crate::scenario;
use crate::simulate::{OutputMap, Sample};

/// Sent Measurements remembered to time their Commands.
const SENT_WINDOW: usize = 64;

/// What the samples of a run know before the first one and never change.
#[derive(Debug)]
pub(super) struct LoopSetup {
    /// The validated scenario.
    pub(super) scenario: Scenario,
    /// The scenario's reference schedule.
    pub(super) schedule: ReferenceSchedule,
    /// The outputs of a state, for the trajectory.
    pub(super) outputs: OutputMap,
    /// p, the plant's outputs.
    pub(super) n_outputs: usize,
    /// n, the plant's states.
    pub(super) n_states: usize,
    /// m, the plant's inputs.
    pub(super) n_inputs: usize,
    /// The scenario's sensor of a simulated plant whose edge measures some states.
    pub(super) sensor: Option<Sensor>,
    /// The measured state indices, with an estimator.
    pub(super) measured: Option<Vec<usize>>,
    /// The sample period, s.
    pub(super) ts: f64,
    /// How long a sample waits for its Command.
    pub(super) deadline: Duration,
    /// Whether samples are paced by the wall clock.
    pub(super) realtime: bool,
    /// Whether the plant is outside the agent (a bridge or a robot), which reads its
    /// own state and takes no simulated disturbance.
    pub(super) bridged: bool,
    /// Whether the plant is integrated between events, in real time.
    pub(super) partial_periods: bool,
    /// Whether each force is applied as soon as it is decided (a robot).
    pub(super) at_once: bool,
}

impl LoopSetup {
    /// The force `u` as it acts on the plant at `t`: with the scenario's disturbance on
    /// a simulated plant (a bridge's cart has its own).
    fn disturbed(&self, u: &[f64], t: f64) -> Vec<f64> {
        if self.bridged {
            u.to_vec()
        } else {
            scenario::disturbed(&self.scenario, u, t)
        }
    }

    /// The policy's clock at `now`: the wall clock since `started` in real time, the
    /// sample instant `t` otherwise.
    fn clock(&self, started: Instant, now: Instant, t: f64) -> f64 {
        if self.realtime {
            now.duration_since(started).as_secs_f64()
        } else {
            t
        }
    }
}

/// What a run's samples change as they go.
pub(super) struct SampleLoop<'a> {
    setup: &'a LoopSetup,
    plant: Plant,
    policy: EdgePolicy,
    recorder: EdgeRecorder,
    link: Arc<SessionLink>,
    /// Where step queries' Commands are queued (the stream's are fed by its task).
    reply_sender: mpsc::Sender<Command>,
    /// The Commands, as they arrive.
    replies: mpsc::Receiver<Command>,
    /// The seq and send time of the last [`SENT_WINDOW`] Measurements.
    sent_at: VecDeque<(u64, Instant)>,
    /// Round trips of the Commands received, in ns.
    round_trip_ns: Histogram<u64>,
    /// The trajectory so far.
    samples: Vec<Sample>,
    /// The force of the sample before, for Δu.
    previous_u: Vec<f64>,
    /// When the first sample started.
    started: Instant,
}

/// What a finished loop hands back for the report.
pub(super) struct Finished {
    pub(super) samples: Vec<Sample>,
    pub(super) round_trip_ns: Histogram<u64>,
    pub(super) ros2: Option<Ros2Counts>,
}

impl<'a> SampleLoop<'a> {
    /// The loop of `setup`, its first sample starting now.
    pub(super) fn new(
        setup: &'a LoopSetup,
        plant: Plant,
        policy: EdgePolicy,
        recorder: EdgeRecorder,
        link: Arc<SessionLink>,
        reply_sender: mpsc::Sender<Command>,
        replies: mpsc::Receiver<Command>,
    ) -> Self {
        Self {
            setup,
            plant,
            policy,
            recorder,
            link,
            reply_sender,
            replies,
            sent_at: VecDeque::with_capacity(SENT_WINDOW),
            round_trip_ns: round_trip_histogram(),
            samples: Vec::with_capacity(setup.scenario.steps),
            previous_u: vec![0.0; setup.n_inputs],
            started: Instant::now(),
        }
    }

    /// Sample `k`: measures, exchanges the Measurement for a Command (or falls back),
    /// then holds or applies the force and logs the sample.
    pub(super) async fn sample(&mut self, k: usize) -> Result<(), AgentError> {
        let setup = self.setup;
        let sample_end = self.started + Duration::from_secs_f64((k + 1) as f64 * setup.ts);
        let t = k as f64 * setup.ts;
        // The newest set-point of a ROS 2 reference topic replaces the scenario's.
        let live_schedule = match &self.plant {
            Plant::Ros2(cart) => cart.set_point().map(|value| {
                ReferenceSchedule::new(&[SetPointChange { t_from: 0.0, value }], setup.ts, setup.n_outputs)
            }),
            _ => None,
        };
        let schedule = live_schedule.as_ref().unwrap_or(&setup.schedule);
        let mut held_since = Instant::now();
        // The state for the trajectory (NaN where unknown), and the seq of the sample.
        let (state, seq) = match self.plant.measure().await? {
            None => self.lose_sample(k, schedule).await?,
            Some(measured_values) => {
                self.exchange(k, t, measured_values, schedule, sample_end, &mut held_since)
                    .await?
            }
        };
        let u = self.policy.force().to_vec();
        if setup.partial_periods {
            catch_up(
                &mut self.plant,
                &setup.disturbed(&u, t),
                &mut held_since,
                sample_end,
                setup.ts,
            );
        } else if !setup.at_once {
            self.plant.apply(&setup.disturbed(&u, t), setup.ts).await?;
        }
        self.log_sample(k, t, seq, state, u, schedule)?;
        if setup.realtime {
            tokio::time::sleep_until(sample_end).await;
        }
        Ok(())
    }

    /// A sample without a fresh reading of the plant: the policy falls back at once.
    async fn lose_sample(&mut self, k: usize, schedule: &ReferenceSchedule) -> Result<(Vec<f64>, u64), AgentError> {
        let u = self.policy.on_lost_sample(k as u64, schedule).to_vec();
        tracing::warn!(
            k,
            stage = self.policy.source().as_str(),
            ?u,
            "fallback: no fresh reading of the plant"
        );
        if self.setup.at_once {
            self.plant.apply(&u, self.setup.ts).await?;
        }
        Ok((vec![f64::NAN; self.setup.n_states], k as u64 + 1))
    }

    /// Sends sample `k`'s Measurement of `measured_values` and waits for its Command:
    /// until the deadline without real time, until the sample's end with it. Returns
    /// the state for the trajectory and the Measurement's seq.
    async fn exchange(
        &mut self,
        k: usize,
        t: f64,
        measured_values: Vec<f64>,
        schedule: &ReferenceSchedule,
        sample_end: Instant,
        held_since: &mut Instant,
    ) -> Result<(Vec<f64>, u64), AgentError> {
        let setup = self.setup;
        let (reading, state) = match (&setup.sensor, &setup.measured) {
            // A bridge reads the measured states; the others are unknown (NaN in the CSV).
            (_, Some(indices)) if setup.bridged => {
                let mut state = vec![f64::NAN; setup.n_states];
                for (&index, &value) in indices.iter().zip(&measured_values) {
                    state[index] = value;
                }
                (measured_values, state)
            }
            (Some(sensor), _) => (sensor.read(&measured_values, k as u64), measured_values),
            (None, _) => (measured_values.clone(), measured_values),
        };
        let action = self.policy.on_sample(
            k as u64,
            setup.clock(self.started, Instant::now(), t),
            &reading,
            schedule,
        );
        if setup.at_once
            && let Some(u) = &action.force
        {
            self.plant.apply(u, setup.ts).await?;
        }
        let seq = action.measurement.seq;
        *held_since = Instant::now();
        if self.sent_at.len() == SENT_WINDOW {
            self.sent_at.pop_front();
        }
        self.sent_at.push_back((seq, Instant::now()));
        self.recorder
            .log(|writer, at_ns| writer.measurement(at_ns, &action.measurement))?;
        send(&self.link, &self.reply_sender, action.measurement).await;
        let mut pending_deadline = action.deadline.map(|_| Instant::now() + setup.deadline);
        // Without real time, the sample waits at most the deadline for its own Command.
        let wait_until = if setup.realtime {
            sample_end
        } else {
            Instant::now() + setup.deadline
        };
        loop {
            let deadline_sleep = async {
                match pending_deadline {
                    Some(at) => tokio::time::sleep_until(at).await,
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                Some(command) = self.replies.recv() => {
                    self.take_command(t, held_since, &command).await?;
                    if !setup.realtime && command.seq == seq {
                        break;
                    }
                }
                () = deadline_sleep => {
                    pending_deadline = None;
                    self.miss_deadline(k, t, held_since, &state, schedule).await?;
                    if !setup.realtime {
                        break;
                    }
                }
                () = tokio::time::sleep_until(wait_until) => break,
            }
        }
        if pending_deadline.is_some()
            && let Some(u) = self
                .policy
                .on_deadline(setup.clock(self.started, Instant::now(), t), &state, schedule)
            && setup.at_once
        {
            self.plant.apply(&u, setup.ts).await?;
        }
        Ok((state, seq))
    }

    /// A Command that arrived: logged, timed against its Measurement and handed to the
    /// policy, the plant integrated up to now first in real time.
    async fn take_command(&mut self, t: f64, held_since: &mut Instant, command: &Command) -> Result<(), AgentError> {
        let setup = self.setup;
        let now = Instant::now();
        self.recorder.log(|writer, at_ns| writer.command(at_ns, command))?;
        if setup.partial_periods {
            catch_up(
                &mut self.plant,
                &setup.disturbed(self.policy.force(), t),
                held_since,
                now,
                setup.ts,
            );
        }
        if let Some(&(_, sent)) = self.sent_at.iter().find(|(s, _)| *s == command.seq) {
            let _ = self.round_trip_ns.record(now.duration_since(sent).as_nanos() as u64);
        }
        let applied = self.policy.on_command(setup.clock(self.started, now, t), command);
        if setup.at_once
            && let Some(u) = applied
        {
            self.plant.apply(&u, setup.ts).await?;
        }
        Ok(())
    }

    /// The deadline passed without this sample's Command: the policy falls back.
    async fn miss_deadline(
        &mut self,
        k: usize,
        t: f64,
        held_since: &mut Instant,
        state: &[f64],
        schedule: &ReferenceSchedule,
    ) -> Result<(), AgentError> {
        let setup = self.setup;
        let now = Instant::now();
        if setup.partial_periods {
            catch_up(
                &mut self.plant,
                &setup.disturbed(self.policy.force(), t),
                held_since,
                now,
                setup.ts,
            );
        }
        if let Some(u) = self
            .policy
            .on_deadline(setup.clock(self.started, now, t), state, schedule)
        {
            if self.policy.source() == Source::GainLaw && self.policy.zero_past_the_plan(state) {
                tracing::warn!(
                    k,
                    "fallback: no command in time and past the plan, away from the upright: 0 N"
                );
            }
            tracing::warn!(
                k,
                stage = self.policy.source().as_str(),
                ?u,
                "fallback: no command in time"
            );
            if setup.at_once {
                self.plant.apply(&u, setup.ts).await?;
            }
        }
        Ok(())
    }

    /// Logs sample `k` (the plant's true state, for a simulated plant) and adds it to
    /// the trajectory.
    fn log_sample(
        &mut self,
        k: usize,
        t: f64,
        seq: u64,
        state: Vec<f64>,
        u: Vec<f64>,
        schedule: &ReferenceSchedule,
    ) -> Result<(), AgentError> {
        if !self.setup.bridged {
            let sample = PlantSample {
                seq,
                t,
                state: state.clone(),
                u: u.clone(),
                source: self.policy.source().as_str().to_string(),
            };
            self.recorder.log(|writer, at_ns| writer.plant(at_ns, &sample))?;
        }
        let applied = self.policy.applied_command();
        self.samples.push(Sample {
            k,
            t,
            r: schedule.value_at(t).to_vec(),
            y: self.setup.outputs.of(&state),
            state,
            state_estimate: applied.and_then(|command| command.state_estimate.clone()),
            du: u
                .iter()
                .zip(&self.previous_u)
                .map(|(u, previous)| u - previous)
                .collect(),
            u: u.clone(),
            cost: applied.map(|command| command.cost),
            source: self.policy.source(),
            iterations: applied.map_or(0, |command| command.iterations as usize),
            violation: applied.map_or(0.0, |command| command.violation),
        });
        self.previous_u = u;
        Ok(())
    }

    /// Closes the plant and the recording, and hands back what the report needs.
    pub(super) async fn finish(self) -> Result<Finished, AgentError> {
        let ros2 = match &self.plant {
            Plant::Ros2(cart) => Some(cart.counts()),
            _ => None,
        };
        self.plant.close().await;
        self.recorder.finish()?;
        drop(self.replies);
        drop(self.link);
        Ok(Finished {
            samples: self.samples,
            round_trip_ns: self.round_trip_ns,
            ros2,
        })
    }
}

/// Sends one Measurement: published on the stream, or as a step query whose Command is
/// queued for the loop.
async fn send(link: &Arc<SessionLink>, replies: &mpsc::Sender<Command>, measurement: Measurement) {
    match link.as_ref() {
        SessionLink::Stream(stream) => {
            if let Err(error) = stream.send(&measurement).await {
                tracing::warn!(%error, "publishing the measurement failed");
            }
        }
        SessionLink::Query(_) => {
            let link = Arc::clone(link);
            let replies = replies.clone();
            tokio::spawn(async move {
                let SessionLink::Query(stepper) = link.as_ref() else {
                    return;
                };
                match stepper.step(&measurement).await {
                    Ok(command) => {
                        let _ = replies.send(command).await;
                    }
                    Err(error) => tracing::warn!(seq = measurement.seq, %error, "step failed"),
                }
            });
        }
    }
}

/// Integrates a simulated plant in real time: from `since` to `until` under `u`.
fn catch_up(plant: &mut Plant, u: &[f64], since: &mut Instant, until: Instant, ts: f64) {
    plant.hold(u, until.saturating_duration_since(*since).as_secs_f64(), ts);
    *since = (*since).max(until);
}
