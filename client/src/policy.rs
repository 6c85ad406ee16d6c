//! What the edge applies, and when, as Commands arrive late, out of order or not at all.
//!
//! An [`EdgePolicy`] is a state machine without IO or clocks: the caller reports three
//! kinds of event with their time (a sample instant, a Command arriving, a deadline
//! passing) and applies the force it returns at once. The agent drives it with the wall
//! clock and a Zenoh link, the fault study (`crate::faults`) with simulated time and a
//! modelled network, so both run the same decisions. The policies:
//!
//! - [`Policy::HoldLast`]: apply each Command's `u` when it arrives, hold it otherwise
//!   (the actuator of CLEAVE's baseline).
//! - [`Policy::TwoStage`]: wait for the Command of this sample until the deadline
//!   (0.5·ts); without it, apply the next element of the last `u_plan`, then the local
//!   gain law. A late Command is never applied. Once on a fallback, the next sample
//!   applies its fallback at once (not half a period late), replaced by its Command if
//!   that arrives in time.
//! - [`Policy::Compensated`]: the two stages, plus delay compensation at the edge. The
//!   edge measures the round-trip time from its own send and receive timestamps (no clock
//!   sync), picks a lead of L = ⌈(max recent round trip + guard)/ts⌉ samples, and sends at
//!   sample k not x(k) but x̂(k+L): the state predicted by the plant model from x(k)
//!   through the forces it will apply meanwhile (the Commands already received for those
//!   samples, else the newest plan, else the force held). Its Command targets sample k+L
//!   and is applied exactly at that instant, so the server's MPC sees no delay. The
//!   prediction runs at the edge because only the edge knows the forces it really applies.
//!
//! Seq numbers: a Measurement for sample j carries seq j+1, so that a Command's seq names
//! the sample it is for.

use std::collections::VecDeque;

use zmpc_control::{ControlLaw, Estimator, Prbs, ReferenceSchedule, SimulatedPlant};
use zmpc_proto::{Command, Excitation, Measurement, SessionInfo, SolveStatus};

use crate::fallback::{FallbackLaw, PlanBuffer};

/// How many recent round trips the lead of [`Policy::Compensated`] looks at.
const ROUND_TRIP_WINDOW: usize = 32;
/// How many sent Measurements are remembered to time their Commands.
const SENT_WINDOW: usize = 64;
/// The largest lead, in samples: beyond it a Command is treated as lost.
pub const MAX_LEAD: u64 = 50;
/// Added to the round-trip estimate before rounding up to whole samples, in seconds.
const LEAD_GUARD: f64 = 0.001;

/// The edge's policy for Commands that are late or lost. Parsed from and shown as its
/// command-line name (`hold-last`, `two-stage`, `compensated`, `server-compensated`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Policy {
    /// Apply each Command on arrival and hold it (no fallback).
    HoldLast,
    /// Deadline 0.5·ts, then the buffered plan, then the local gain law.
    TwoStage,
    /// Two stages plus delay compensation: predict over the measured round trip.
    Compensated,
    /// As `compensated`, but the server predicts (Measurement `lead`), with the forces
    /// it commanded itself for the samples in flight.
    ServerCompensated,
}

impl Policy {
    /// Every policy, in the order of the reports.
    pub const ALL: [Policy; 4] = [
        Policy::HoldLast,
        Policy::TwoStage,
        Policy::Compensated,
        Policy::ServerCompensated,
    ];

    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Policy::HoldLast => "hold-last",
            Policy::TwoStage => "two-stage",
            Policy::Compensated => "compensated",
            Policy::ServerCompensated => "server-compensated",
        }
    }
}

/// A name that is not one of [`Policy::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown policy {0:?}: expected hold-last, two-stage, compensated or server-compensated")]
pub struct UnknownPolicy(String);

impl std::str::FromStr for Policy {
    type Err = UnknownPolicy;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Policy::ALL
            .into_iter()
            .find(|policy| policy.as_str() == name)
            .ok_or_else(|| UnknownPolicy(name.to_string()))
    }
}

impl std::fmt::Display for Policy {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str(self.as_str())
    }
}

/// Where the force of one sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The MPC controller, with the status of its QP solve.
    Controller(SolveStatus),
    /// Fallback stage 1: the next element of the last command's `u_plan`.
    PlanBuffer,
    /// Fallback stage 2: the local unconstrained gain law.
    GainLaw,
    /// No new force this sample: the last one is held (the hold-last policy).
    Held,
}

impl Source {
    /// The CSV `status` column: the solve status, `fallback_plan` or `fallback_law`.
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Controller(status) => status.as_str(),
            Source::PlanBuffer => "fallback_plan",
            Source::GainLaw => "fallback_law",
            Source::Held => "fallback_hold",
        }
    }
}

impl Source {
    /// The sources in the order of the reports' columns: controller, plan, gain law, held.
    pub fn slot(self) -> usize {
        match self {
            Source::Controller(_) => 0,
            Source::PlanBuffer => 1,
            Source::GainLaw => 2,
            Source::Held => 3,
        }
    }

    /// Whether the force came from a fallback stage (plan or gain law).
    pub fn is_fallback(self) -> bool {
        matches!(self, Source::PlanBuffer | Source::GainLaw)
    }
}

impl std::fmt::Display for Source {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str(self.as_str())
    }
}

/// What to do at a sample instant.
#[derive(Debug, Clone)]
pub struct SampleAction {
    /// The Measurement to send now.
    pub measurement: Measurement,
    /// The inputs to apply now (the force on the cart), if they change at this instant.
    pub force: Option<Vec<f64>>,
    /// When to report [`EdgePolicy::on_deadline`], in seconds, if at all.
    pub deadline: Option<f64>,
}

/// The edge's state between events. See the module docs.
#[derive(Debug, Clone)]
pub struct EdgePolicy {
    policy: Policy,
    ts: f64,
    /// Two-stage deadline after a sample instant, in seconds.
    deadline: f64,
    law: FallbackLaw,
    /// The model that predicts over the lead (compensated).
    model: SimulatedPlant,
    substeps: usize,
    /// Send r(k+1..k+np) instead of r(k).
    preview: Option<usize>,
    /// The session's number of inputs m.
    inputs: usize,
    /// The inputs in effect: those decided plus the excitation.
    u: Vec<f64>,
    /// The inputs decided (a Command's, a fallback's), without the excitation.
    decided: Vec<f64>,
    /// The excitation added to the inputs decided, and its value over this sample.
    excitation: Option<Prbs>,
    offset: Vec<f64>,
    /// x(k−1) as measured, for the gain law.
    previous_state: Option<Vec<f64>>,
    /// The newest Command's plan.
    plan: PlanBuffer,
    /// The sample whose Command the two-stage policy awaits, with its deadline time.
    awaiting: Option<(u64, f64)>,
    /// Commands received ahead of their sample (compensated), oldest first.
    ahead: VecDeque<Command>,
    /// (seq, time sent) of recent Measurements.
    sent: VecDeque<(u64, f64)>,
    /// Recent round-trip times, in seconds.
    round_trips: VecDeque<f64>,
    /// The sample the last Measurement was for.
    last_target: Option<u64>,
    /// The highest seq applied on arrival (hold-last).
    last_applied_seq: u64,
    /// The current sample and the source of its force.
    sample: u64,
    source: Source,
    /// The Command whose force is in effect, if the force came from one.
    applied: Option<Command>,
    /// Scratch for the prediction.
    predicted: Vec<f64>,
    /// For a session with an estimator: the edge's own copy of the server's filter,
    /// run on the forces actually applied, whose x̂ feeds the gain law.
    estimator: Option<Estimator>,
}

impl EdgePolicy {
    /// A policy for a configured session. `deadline` is the two-stage wait (0.5·ts by
    /// default); `preview` sends r(k+1..k+np); `substeps` are the model's RK4 steps per
    /// sample.
    pub fn new(
        policy: Policy,
        info: &SessionInfo,
        deadline: Option<f64>,
        preview: bool,
        substeps: usize,
    ) -> Result<Self, zmpc_control::ConfigError> {
        let model = SimulatedPlant::new(&info.config.plant)?;
        let inputs = model.n_inputs();
        let ts = info.config.ts;
        let estimator = match &info.config.estimator {
            Some(_) if policy == Policy::Compensated => {
                return Err(zmpc_control::ConfigError::field(
                    "estimator",
                    "the compensated policy predicts and sends a full state; with an estimator use server-compensated",
                ));
            }
            Some(estimator) => Some(ControlLaw::new(&info.config)?.estimator(estimator)?),
            None => None,
        };
        Ok(Self {
            estimator,
            policy,
            ts,
            deadline: deadline.unwrap_or(0.5 * ts),
            law: FallbackLaw::from_session_info(info),
            predicted: vec![0.0; model.n_states()],
            model,
            substeps: substeps.max(1),
            preview: preview.then_some(info.config.preview_len()),
            inputs,
            u: vec![0.0; inputs],
            decided: vec![0.0; inputs],
            excitation: None,
            offset: vec![0.0; inputs],
            previous_state: None,
            plan: PlanBuffer::default(),
            awaiting: None,
            ahead: VecDeque::new(),
            sent: VecDeque::with_capacity(SENT_WINDOW),
            round_trips: VecDeque::with_capacity(ROUND_TRIP_WINDOW),
            last_target: None,
            last_applied_seq: 0,
            sample: 0,
            source: Source::Held,
            applied: None,
        })
    }

    /// Adds `excitation` to every force from now on (an identification experiment):
    /// the force in effect is the one decided plus the excitation of the sample, and
    /// each Measurement reports that sum in `u_applied`.
    pub fn with_excitation(mut self, excitation: Option<Excitation>) -> Self {
        self.excitation = excitation.map(|excitation| Prbs::new(excitation, self.inputs));
        self
    }

    /// The policy.
    pub fn policy(&self) -> Policy {
        self.policy
    }

    /// The inputs in effect (the force on the cart), the excitation included.
    pub fn force(&self) -> &[f64] {
        &self.u
    }

    /// Where the force of the current sample came from (final once the next sample starts).
    pub fn source(&self) -> Source {
        self.source
    }

    /// The Command whose force is in effect, when the force came from the server.
    pub fn applied_command(&self) -> Option<&Command> {
        self.applied
            .as_ref()
            .filter(|_| matches!(self.source, Source::Controller(_)))
    }

    /// The compensation lead in samples, from the recent round trips (1 without any).
    pub fn lead(&self) -> u64 {
        let worst = self.round_trips.iter().copied().fold(0.0, f64::max);
        (((worst + LEAD_GUARD) / self.ts).ceil() as u64).clamp(1, MAX_LEAD)
    }

    /// Sample `k` at time `now`: `reading` is the measured x(k), or for a session with
    /// an estimator the measured states in the order of its `estimator.measured`.
    pub fn on_sample(&mut self, k: u64, now: f64, reading: &[f64], schedule: &ReferenceSchedule) -> SampleAction {
        self.sample = k;
        // The inputs held over the last period, before any fallback replaces them now.
        let held = self.u.clone();
        let excited = self.excite(k);
        let estimate;
        let state = match &mut self.estimator {
            Some(estimator) => {
                if estimator.resume() {
                    estimator.predict(&held);
                } else {
                    estimator.initialise(reading);
                }
                estimator.correct(reading);
                estimator.commit();
                estimate = estimator.state().to_vec();
                estimate.as_slice()
            }
            None => reading,
        };
        let r = schedule.value_at(k as f64 * self.ts);
        let mut force = None;
        let target = match self.policy {
            Policy::HoldLast => {
                self.source = Source::Held;
                k
            }
            Policy::TwoStage => {
                self.awaiting = Some((k, now + self.deadline));
                if self.source.is_fallback() {
                    // Already on a fallback: apply it now rather than half a period late;
                    // a Command in time still replaces it.
                    let (u, source) = self.fallback(k, state, r);
                    self.apply(&u, source);
                    force = Some(u);
                } else {
                    self.source = Source::Held;
                }
                k
            }
            Policy::Compensated | Policy::ServerCompensated => {
                while self.ahead.front().is_some_and(|command| command.seq < k + 1) {
                    self.ahead.pop_front();
                }
                let due = self.ahead.front().is_some_and(|command| command.seq == k + 1);
                let command = if due { self.ahead.pop_front() } else { None };
                let u = match command {
                    Some(command) => self.apply_command(k, command),
                    None => {
                        let (u, source) = self.fallback(k, state, r);
                        self.apply(&u, source);
                        u
                    }
                };
                force = Some(u);
                let lead_target = k + self.lead();
                self.last_target.map_or(lead_target, |last| lead_target.max(last + 1))
            }
        };
        if excited && force.is_none() {
            force = Some(self.u.clone());
        }
        let (state_sent, u_applied, lead) = match self.policy {
            Policy::Compensated => {
                let (predicted, u_before) = self.predict(k, target, state);
                (predicted, Some(u_before), None)
            }
            // The server predicts: x(k), the force applied from k on, and the lead.
            Policy::ServerCompensated => (state.to_vec(), Some(self.u.clone()), u32::try_from(target - k).ok()),
            // The force held over the last period (none before the first sample): the
            // server's u(k−1), also when a fallback takes over at this instant.
            Policy::HoldLast | Policy::TwoStage => {
                (state.to_vec(), self.previous_state.is_some().then_some(held), None)
            }
        };
        self.previous_state = Some(state.to_vec());
        self.last_target = Some(target);
        let seq = target + 1;
        if self.sent.len() == SENT_WINDOW {
            self.sent.pop_front();
        }
        self.sent.push_back((seq, now));
        let reference = schedule.wire_reference(target, self.ts, self.preview);
        let (state_sent, measured) = match self.estimator {
            Some(_) => (Vec::new(), Some(reading.to_vec())),
            None => (state_sent, None),
        };
        SampleAction {
            measurement: Measurement {
                seq,
                t: Some(target as f64 * self.ts),
                state: state_sent,
                measured,
                reference,
                u_applied,
                lead,
            },
            force,
            deadline: self.awaiting.map(|(_, at)| at),
        }
    }

    /// Sample `k` passed without a reading (the plant's measurement was lost or stale):
    /// nothing is sent, and the fallback applies at once, as after a missed deadline:
    /// a Command already received for this sample (compensated), else the plan, else
    /// the gain law on x̂(k), the model's prediction from the last reading through the
    /// inputs held since (with an estimator, its prediction without a correction).
    /// Before any reading there is nothing to predict from, and the inputs are held;
    /// the hold-last policy, which has no fallback, holds them too. Returns the inputs
    /// in effect.
    pub fn on_lost_sample(&mut self, k: u64, schedule: &ReferenceSchedule) -> &[f64] {
        self.sample = k;
        self.awaiting = None;
        self.excite(k);
        if self.policy == Policy::HoldLast {
            self.source = Source::Held;
            return &self.u;
        }
        let held = self.u.clone();
        let due = match self.policy {
            Policy::Compensated | Policy::ServerCompensated => {
                while self.ahead.front().is_some_and(|command| command.seq < k + 1) {
                    self.ahead.pop_front();
                }
                let due = self.ahead.front().is_some_and(|command| command.seq == k + 1);
                if due { self.ahead.pop_front() } else { None }
            }
            Policy::HoldLast | Policy::TwoStage => None,
        };
        let predicted = match &mut self.estimator {
            Some(estimator) => estimator.resume().then(|| {
                estimator.predict(&held);
                estimator.commit();
                estimator.state().to_vec()
            }),
            None => self.previous_state.as_ref().map(|previous| {
                let mut state = previous.clone();
                self.model.advance(&mut state, &held, self.ts, self.substeps);
                state
            }),
        };
        if let Some(command) = due {
            self.apply_command(k, command);
        } else if let Some(state) = predicted.as_deref().filter(|state| state.iter().all(|x| x.is_finite())) {
            let r = schedule.value_at(k as f64 * self.ts);
            let (u, source) = self.fallback(k, state, r);
            self.apply(&u, source);
        } else if let Some(u) = self.plan.at(k) {
            let u = u.to_vec();
            self.apply(&u, Source::PlanBuffer);
        } else {
            self.source = Source::Held;
        }
        if let Some(state) = predicted {
            self.previous_state = Some(state);
        }
        &self.u
    }

    /// A Command arrived at `now`. Returns the inputs to apply now, if any. A Command
    /// with a non-finite value, or not one per input, is ignored.
    pub fn on_command(&mut self, now: f64, command: &Command) -> Option<Vec<f64>> {
        let finite = command.u.iter().chain(&command.u_plan).all(|u| u.is_finite());
        if !finite || command.u.len() != self.inputs {
            return None;
        }
        if let Some(&(_, sent)) = self.sent.iter().find(|(seq, _)| *seq == command.seq) {
            if self.round_trips.len() == ROUND_TRIP_WINDOW {
                self.round_trips.pop_front();
            }
            self.round_trips.push_back(now - sent);
        }
        let for_sample = command.seq.checked_sub(1)?;
        match self.policy {
            Policy::HoldLast => {
                if command.seq <= self.last_applied_seq {
                    return None;
                }
                self.last_applied_seq = command.seq;
                Some(self.apply_command(for_sample, command.clone()))
            }
            Policy::TwoStage => {
                let (awaited, deadline) = self.awaiting?;
                if for_sample != awaited || now > deadline {
                    return None;
                }
                self.awaiting = None;
                Some(self.apply_command(for_sample, command.clone()))
            }
            Policy::Compensated | Policy::ServerCompensated => {
                if for_sample > self.sample {
                    if self.ahead.len() < MAX_LEAD as usize && !self.ahead.iter().any(|c| c.seq == command.seq) {
                        let at = self.ahead.partition_point(|c| c.seq < command.seq);
                        self.ahead.insert(at, command.clone());
                    }
                } else if self.plan.first().is_none_or(|first| first < for_sample) {
                    // Too late for its sample, but the newest plan there is.
                    self.plan.refill(for_sample, &command.u_plan, self.inputs);
                }
                None
            }
        }
    }

    /// The two-stage deadline passed at `now` without the Command: the fallback inputs.
    /// `state` is the sample's x(k); with an estimator the edge's own x̂(k) replaces it.
    pub fn on_deadline(&mut self, _now: f64, state: &[f64], schedule: &ReferenceSchedule) -> Option<Vec<f64>> {
        let (sample, _) = self.awaiting.take()?;
        if self.source.is_fallback() {
            return None;
        }
        let r = schedule.value_at(sample as f64 * self.ts);
        let state = self.estimator.as_ref().map_or(state, Estimator::state);
        let (u, source) = self.fallback(sample, state, r);
        self.apply(&u, source);
        Some(self.u.clone())
    }

    /// Whether a fallback at `state` past the plan applies 0 N (a nonlinear session away
    /// from the upright, [`FallbackLaw::holds_at`]).
    pub fn zero_past_the_plan(&self, state: &[f64]) -> bool {
        !self.law.holds_at(state)
    }

    /// Stage 1, the plan; stage 2, the gain law on x(k), x(k−1).
    fn fallback(&self, sample: u64, state: &[f64], r: &[f64]) -> (Vec<f64>, Source) {
        match self.plan.at(sample) {
            Some(u) => (u.to_vec(), Source::PlanBuffer),
            None => (
                self.law.control(state, self.previous_state.as_deref(), &self.u, r),
                Source::GainLaw,
            ),
        }
    }

    /// Applies the Command for `sample`: its inputs, and its plan for the samples after.
    fn apply_command(&mut self, sample: u64, command: Command) -> Vec<f64> {
        self.plan.refill(sample, &command.u_plan, self.inputs);
        self.apply(&command.u, Source::Controller(command.status));
        self.applied = Some(command);
        self.u.clone()
    }

    /// Decides the inputs `u`; the excitation of the sample is added to them.
    fn apply(&mut self, u: &[f64], source: Source) {
        self.decided.clear();
        self.decided.extend_from_slice(u);
        self.u.clear();
        self.u.extend(
            self.decided
                .iter()
                .zip(&self.offset)
                .map(|(decided, offset)| decided + offset),
        );
        self.source = source;
    }

    /// Sample `k` starts: the inputs in effect take its excitation. Whether there is one.
    fn excite(&mut self, k: u64) -> bool {
        let Some(excitation) = &mut self.excitation else {
            return false;
        };
        self.offset.copy_from_slice(excitation.at(k));
        for ((u, decided), offset) in self.u.iter_mut().zip(&self.decided).zip(&self.offset) {
            *u = decided + offset;
        }
        true
    }

    /// x̂(target) from x(k) through the inputs expected over samples k..target−1, and
    /// the last of those inputs (the u_applied of the Measurement).
    fn predict(&mut self, k: u64, target: u64, state: &[f64]) -> (Vec<f64>, Vec<f64>) {
        self.predicted.copy_from_slice(state);
        let mut u = self.u.clone();
        let mut decided = self.decided.clone();
        let mut excitation = self.excitation.clone();
        for sample in k..target {
            if sample > k {
                let expected = self
                    .ahead
                    .iter()
                    .find(|command| command.seq == sample + 1)
                    .map(|command| command.u.as_slice())
                    .or_else(|| self.plan.at(sample));
                if let Some(expected) = expected {
                    decided = expected.to_vec();
                }
                u = match &mut excitation {
                    Some(excitation) => excitation.excite(sample, &decided),
                    None => decided.clone(),
                };
            }
            self.model.advance(&mut self.predicted, &u, self.ts, self.substeps);
        }
        let finite = self.predicted.iter().all(|x| x.is_finite());
        (if finite { self.predicted.clone() } else { state.to_vec() }, u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_control::Controller;
    use zmpc_proto::SessionConfig;

    /// The paper's session: ts = 0.1 s, so the two-stage deadline is at 0.05 s.
    fn info() -> SessionInfo {
        Controller::new(&SessionConfig::default()).expect("valid").info("t")
    }

    fn policy(kind: Policy) -> EdgePolicy {
        EdgePolicy::new(kind, &info(), None, false, 4).expect("valid plant")
    }

    fn command(seq: u64, u: f64, u_plan: &[f64]) -> Command {
        Command {
            seq,
            u: vec![u],
            du: vec![0.0],
            u_plan: u_plan.to_vec(),
            cost: 0.0,
            status: SolveStatus::Unconstrained,
            iterations: 0,
            active: Vec::new(),
            violation: 0.0,
            solve_ns: 0,
            state_estimate: None,
            slack: None,
            kkt: None,
            server: None,
        }
    }

    fn at_rest() -> (Vec<f64>, ReferenceSchedule) {
        (vec![0.0, 0.0, 0.01, 0.0], ReferenceSchedule::new(&[], 0.1, 1))
    }

    #[test]
    fn a_late_command_is_never_applied() {
        let (state, schedule) = at_rest();
        let mut edge = policy(Policy::TwoStage);
        let action = edge.on_sample(0, 0.0, &state, &schedule);
        assert_eq!(action.measurement.seq, 1);
        assert_eq!(action.deadline, Some(0.05));
        assert_eq!(edge.on_command(0.06, &command(1, 7.0, &[7.0, 8.0, 9.0])), None);
        let fallback = edge.on_deadline(0.06, &state, &schedule).expect("a fallback force");
        assert_eq!(edge.source(), Source::GainLaw);
        assert_ne!(fallback, [7.0]);
        assert_eq!(edge.force(), fallback);
        // Nor is it applied as the next sample's: its seq names sample 0.
        edge.on_sample(1, 0.1, &state, &schedule);
        assert_eq!(edge.on_command(0.11, &command(1, 7.0, &[7.0, 8.0, 9.0])), None);
        assert!(edge.applied_command().is_none());
    }

    #[test]
    fn a_command_in_time_is_applied_at_once() {
        let (state, schedule) = at_rest();
        let mut edge = policy(Policy::TwoStage);
        edge.on_sample(0, 0.0, &state, &schedule);
        assert_eq!(
            edge.on_command(0.01, &command(1, 3.0, &[3.0, 4.0, 5.0])),
            Some(vec![3.0])
        );
        assert_eq!(edge.source(), Source::Controller(SolveStatus::Unconstrained));
        assert_eq!(edge.applied_command().map(|applied| applied.seq), Some(1));
        // The deadline then passes without effect.
        assert_eq!(edge.on_deadline(0.05, &state, &schedule), None);
        assert_eq!(edge.force(), [3.0]);
    }

    #[test]
    fn a_lost_reading_falls_back_to_the_plan_then_to_the_gain_law_on_the_predicted_state() {
        let (state, schedule) = at_rest();
        let mut edge = policy(Policy::TwoStage);
        // Before any reading: nothing to predict from, the force is held.
        assert_eq!(edge.on_lost_sample(0, &schedule), [0.0]);
        assert_eq!(edge.source(), Source::Held);
        edge.on_sample(1, 0.1, &state, &schedule);
        edge.on_command(0.11, &command(2, 3.0, &[3.0, 4.0, 5.0]));
        assert_eq!(edge.on_lost_sample(2, &schedule), [4.0]);
        assert_eq!(edge.source(), Source::PlanBuffer);
        assert_eq!(edge.on_lost_sample(3, &schedule), [5.0]);
        // Past the plan: the gain law, on x̂(4) predicted from x(1) through 3, 4 and 5 N.
        let mut predicted = state.clone();
        for u in [3.0, 4.0, 5.0] {
            edge.model.advance(&mut predicted, &[u], 0.1, 4);
        }
        let expected = edge
            .law
            .control(&predicted, edge.previous_state.as_deref(), &[5.0], &[0.0]);
        assert_eq!(edge.on_lost_sample(4, &schedule), expected.as_slice());
        assert_eq!(edge.source(), Source::GainLaw);
        // No deadline is pending, and the next reading's Measurement reports the force held.
        assert_eq!(edge.on_deadline(0.45, &state, &schedule), None);
        let action = edge.on_sample(5, 0.5, &state, &schedule);
        assert_eq!(action.measurement.seq, 6);
        assert_eq!(action.measurement.u_applied, Some(expected));
    }

    #[test]
    fn an_excitation_rides_on_every_force_and_is_reported_as_applied() {
        let (state, schedule) = at_rest();
        let excitation = Excitation::Prbs { amplitude: 2.0 };
        let mut prbs = Prbs::new(excitation, 1);
        let mut edge = policy(Policy::TwoStage).with_excitation(Some(excitation));
        // The excitation of sample 0 acts at once, on the 0 N held.
        let action = edge.on_sample(0, 0.0, &state, &schedule);
        let e0 = prbs.at(0)[0];
        assert_eq!(action.force, Some(vec![e0]));
        assert_eq!(
            edge.on_command(0.01, &command(1, 3.0, &[3.0, 4.0])),
            Some(vec![3.0 + e0])
        );
        assert_eq!(edge.force(), [3.0 + e0]);
        // Sample 1: the Command's force is held, with sample 1's excitation on it, and the
        // Measurement reports what acted over sample 0.
        let action = edge.on_sample(1, 0.1, &state, &schedule);
        let e1 = prbs.at(1)[0];
        assert_eq!(action.measurement.u_applied, Some(vec![3.0 + e0]));
        assert_eq!(action.force, Some(vec![3.0 + e1]));
        // A fallback is excited too.
        let fallback = edge.on_deadline(0.16, &state, &schedule).expect("a fallback");
        assert_eq!(fallback, [4.0 + e1]);
        let e2 = prbs.at(2)[0];
        let lost = edge.on_lost_sample(2, &schedule)[0];
        assert_eq!(lost, edge.decided[0] + e2);
    }

    #[test]
    fn hold_last_holds_through_a_lost_reading() {
        let (state, schedule) = at_rest();
        let mut edge = policy(Policy::HoldLast);
        edge.on_sample(0, 0.0, &state, &schedule);
        edge.on_command(0.01, &command(1, 3.0, &[3.0, 4.0, 5.0]));
        assert_eq!(edge.on_lost_sample(1, &schedule), [3.0]);
        assert_eq!(edge.source(), Source::Held);
    }

    #[test]
    fn the_plan_is_used_before_the_gain_law() {
        let (state, schedule) = at_rest();
        let mut edge = policy(Policy::TwoStage);
        edge.on_sample(0, 0.0, &state, &schedule);
        edge.on_command(0.01, &command(1, 3.0, &[3.0, 4.0, 5.0]));
        // Samples 1 and 2 get no Command: the rest of the plan, each at the deadline.
        edge.on_sample(1, 0.1, &state, &schedule);
        assert_eq!(edge.on_deadline(0.15, &state, &schedule), Some(vec![4.0]));
        assert_eq!(edge.source(), Source::PlanBuffer);
        // Already on a fallback: the next one is applied at the sample instant.
        let action = edge.on_sample(2, 0.2, &state, &schedule);
        assert_eq!(action.force, Some(vec![5.0]));
        assert_eq!(edge.source(), Source::PlanBuffer);
        assert_eq!(edge.on_deadline(0.25, &state, &schedule), None);
        // The plan is used up: the gain law.
        let action = edge.on_sample(3, 0.3, &state, &schedule);
        assert_eq!(edge.source(), Source::GainLaw);
        assert!(action.force.is_some_and(|u| u.iter().all(|u| u.is_finite())));
        // Every Measurement reports the force really applied over the last period.
        assert_eq!(action.measurement.u_applied, Some(vec![5.0]));
    }

    #[test]
    fn a_duplicate_or_older_seq_is_ignored() {
        let (state, schedule) = at_rest();
        let mut hold = policy(Policy::HoldLast);
        hold.on_sample(0, 0.0, &state, &schedule);
        hold.on_sample(1, 0.1, &state, &schedule);
        assert_eq!(hold.on_command(0.11, &command(2, 2.0, &[2.0])), Some(vec![2.0]));
        assert_eq!(hold.on_command(0.12, &command(2, 9.0, &[9.0])), None, "duplicate");
        assert_eq!(hold.on_command(0.13, &command(1, 8.0, &[8.0])), None, "older");
        assert_eq!(hold.force(), [2.0]);

        let mut two_stage = policy(Policy::TwoStage);
        two_stage.on_sample(0, 0.0, &state, &schedule);
        assert_eq!(
            two_stage.on_command(0.01, &command(1, 1.0, &[1.0, 1.5])),
            Some(vec![1.0])
        );
        assert_eq!(two_stage.on_command(0.02, &command(1, 6.0, &[6.0])), None, "duplicate");
        two_stage.on_sample(1, 0.1, &state, &schedule);
        assert_eq!(two_stage.on_command(0.11, &command(1, 6.0, &[6.0])), None, "older");
        assert_eq!(two_stage.force(), [1.0]);
    }

    #[test]
    fn a_non_finite_command_is_ignored() {
        let (state, schedule) = at_rest();
        let mut edge = policy(Policy::TwoStage);
        edge.on_sample(0, 0.0, &state, &schedule);
        assert_eq!(edge.on_command(0.01, &command(1, f64::NAN, &[0.0])), None);
        assert_eq!(edge.on_command(0.01, &command(1, 1.0, &[f64::INFINITY])), None);
        assert!(
            edge.on_deadline(0.05, &state, &schedule)
                .is_some_and(|u| u.iter().all(|u| u.is_finite()))
        );
    }

    #[test]
    fn the_lead_follows_the_round_trip() {
        let (state, schedule) = at_rest();
        let mut edge = policy(Policy::ServerCompensated);
        let first = edge.on_sample(0, 0.0, &state, &schedule);
        // Without a measured round trip, a lead of one sample.
        assert_eq!((first.measurement.seq, first.measurement.lead), (2, Some(1)));
        assert_eq!(edge.lead(), 1);
        // Its Command comes back after 0.15 s: the lead becomes ⌈(0.15 + 0.001)/0.1⌉ = 2.
        assert_eq!(edge.on_command(0.15, &command(2, 4.0, &[4.0, 5.0])), None);
        assert_eq!(edge.lead(), 2);
        // Sample 1 applies that Command, held for it, and asks for sample 3.
        let second = edge.on_sample(1, 0.1, &state, &schedule);
        assert_eq!(second.force, Some(vec![4.0]));
        assert_eq!(edge.source(), Source::Controller(SolveStatus::Unconstrained));
        assert_eq!((second.measurement.seq, second.measurement.lead), (4, Some(2)));
        assert_eq!(second.measurement.u_applied, Some(vec![4.0]));
        // A Command for a sample already past is not applied; its plan is kept.
        edge.on_sample(2, 0.2, &state, &schedule);
        assert_eq!(edge.on_command(0.35, &command(3, 9.0, &[9.0, 6.0])), None);
        let third = edge.on_sample(3, 0.3, &state, &schedule);
        assert_eq!(third.force, Some(vec![6.0]));
        assert_eq!(edge.source(), Source::PlanBuffer);
    }

    #[test]
    fn policies_parse_from_their_names() {
        for policy in Policy::ALL {
            assert_eq!(policy.as_str().parse::<Policy>(), Ok(policy));
        }
        assert!("two_stage".parse::<Policy>().is_err());
    }
}
