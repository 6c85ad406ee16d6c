//! A controller behind the protocol's rules: what every transport, and the fault
//! study's server model, answers a Measurement with.
//!
//! - seq: a repeat of the last seq gets the same Command again; an older seq is
//!   refused; a gap means the edge ran on a fallback, so the step estimates the
//!   increment from the model ([`Increment::AcrossGap`]).
//! - `lead`: the state is predicted forward first ([`crate::lead`]).
//! - an estimator: a Measurement carries `measured` instead of `state`, and the step
//!   uses the Kalman filter's x̂ ([`crate::estimator`]). The filter predicts through
//!   every sample since its last measurement with the inputs the edge applied: the
//!   Measurement's `u_applied` for the last one, the server's Commands (or the plan the
//!   edge falls back on) for the others. After a gap longer than the Commands kept
//!   for `lead` (`limits::MAX_LEAD` + 1 samples) it starts afresh from the measured
//!   values.

use std::time::Instant;

use zmpc_proto::{Command, Measurement, SeqOrder, limits::MAX_LEAD};

use crate::controller::{Increment, Reference};
use crate::error::{ConfigError, StepError};
use crate::estimator::Estimator;
use crate::law::ControlLaw;
use crate::lead::LeadPredictor;
use crate::simulation::SimulatedPlant;

/// Why a Measurement was refused. The session is left untouched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// Its seq is older than the last answered one.
    #[error("seq {seq} is older than the last answered seq {last}")]
    Stale {
        /// The Measurement's seq.
        seq: u64,
        /// The last answered seq.
        last: u64,
    },
    /// Its contents are invalid for this controller.
    #[error(transparent)]
    Step(#[from] StepError),
}

/// Why a retune was refused; the session is left as it was.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RetuneError {
    /// The tuned controller has other dimensions, period or horizons: its memory would
    /// not fit. Replace the config instead.
    #[error("the tuned controller has other dimensions, period or horizons; replace the config instead")]
    OtherDimensions,
    /// The tuned plant (a model's new parameters) makes no valid estimator.
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// A Command, and whether it is the replay of the last one (a repeated seq: nothing
/// was solved).
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// The Command to send.
    pub command: Command,
    /// True for a repeat of the last seq.
    pub replayed: bool,
}

/// A session's controller with its seq memory and delay-compensation history.
#[derive(Debug, Clone)]
pub struct SessionController {
    controller: ControlLaw,
    lead: LeadPredictor,
    /// The session's estimator, if its config has one.
    estimator: Option<Estimator>,
    /// The sample (seq − lead) of the estimator's last measurement.
    estimated_sample: u64,
    last_command: Option<Command>,
    /// Whether this controller takes over a running session from another server: its
    /// first Measurement then comes mid-run, and x(k−1) is estimated as after a gap.
    taking_over: bool,
}

impl SessionController {
    /// Wraps a fresh controller, with the estimator its config asks for.
    pub fn new(controller: impl Into<ControlLaw>) -> Result<Self, ConfigError> {
        let controller = controller.into();
        let config = controller.config();
        let lead = LeadPredictor::new(&config.plant, config.ts, controller.plan_len())?;
        let estimator = config
            .estimator
            .as_ref()
            .map(|estimator| controller.estimator(estimator))
            .transpose()?;
        Ok(Self {
            controller,
            lead,
            estimator,
            estimated_sample: 0,
            last_command: None,
            taking_over: false,
        })
    }

    /// The session's estimator, if it has one.
    pub fn estimator(&self) -> Option<&Estimator> {
        self.estimator.as_ref()
    }

    /// The controller.
    pub fn controller(&self) -> &ControlLaw {
        &self.controller
    }

    /// The preparation phase for the next sample, to run once a Command has left (the
    /// nonlinear law's real-time iteration; nothing for a linear law).
    pub fn prepare(&mut self) {
        self.controller.prepare();
    }

    /// An estimate of the heap bytes this session controller holds: the controller's
    /// (see [`crate::Controller::footprint_bytes`]), the history of plans kept for `lead` and
    /// the plan of the last Command.
    pub fn footprint_bytes(&self) -> usize {
        let last_plan = self.controller.plan_len() * self.controller.n_inputs() * std::mem::size_of::<f64>();
        let estimator = self.estimator.as_ref().map_or(0, Estimator::footprint_bytes);
        self.controller.footprint_bytes() + self.lead.footprint_bytes() + last_plan + estimator
    }

    /// The last Command answered, if any.
    pub fn last_command(&self) -> Option<&Command> {
        self.last_command.as_ref()
    }

    /// Replaces the controller by `tuned`, a controller of the same plant, period and
    /// horizons with other weights, bounds or solver settings, keeping everything the
    /// session remembers: x(k−1), u(k−1), the seq and last Command, the active-set warm
    /// start (when the QPs have the same rows) and the plans kept for `lead`. Between
    /// two steps, the next step answers as the tuned controller would have with that
    /// memory. The estimator, which a tune cannot change, keeps its estimate; when the
    /// tune gives a model new parameters, the estimator and the lead's prediction take
    /// the new model, the estimate and its covariance kept. Changes nothing if `tuned`
    /// has other dimensions or its plant makes no valid estimator.
    pub fn retune(&mut self, tuned: impl Into<ControlLaw>) -> Result<(), RetuneError> {
        let mut tuned = tuned.into();
        let config = tuned.config();
        let replanted = if config.plant == self.controller.config().plant {
            None
        } else {
            let estimator = match (&config.estimator, &self.estimator) {
                (Some(estimator), Some(running)) => {
                    let mut replanted = tuned.estimator(estimator)?;
                    if !replanted.carry_over(running) {
                        return Err(RetuneError::OtherDimensions);
                    }
                    Some(replanted)
                }
                _ => None,
            };
            Some((SimulatedPlant::new(&config.plant)?, estimator))
        };
        if !tuned.carry_over(&self.controller) {
            return Err(RetuneError::OtherDimensions);
        }
        if let Some((plant, estimator)) = replanted {
            self.lead.replant(plant);
            if estimator.is_some() {
                self.estimator = estimator;
            }
        }
        self.controller = tuned;
        Ok(())
    }

    /// Forgets everything but the configuration: as after creation, or after a restart.
    pub fn reset(&mut self) {
        self.controller.reset();
        self.lead.clear();
        if let Some(estimator) = &mut self.estimator {
            estimator.reset();
        }
        self.last_command = None;
        self.taking_over = false;
    }

    /// Marks the session as taken over from another server (a cluster's failover): if
    /// this controller has answered nothing yet, its first Measurement that reports
    /// `u_applied` is treated as coming after a gap, so that Δx(k) is the model's
    /// estimate from x(k) and u(k−1) rather than 0, and Δu is measured from the force
    /// the edge applied. A controller that answered before sees the gap in seq anyway.
    pub fn take_over(&mut self) {
        self.taking_over = true;
    }

    /// Answers one Measurement, or refuses it leaving the session untouched.
    pub fn answer(&mut self, measurement: &Measurement) -> Result<Answer, Refusal> {
        let last = self.last_command.as_ref().map(|command| command.seq);
        let order = SeqOrder::of(measurement.seq, last);
        match (order, &self.last_command) {
            (SeqOrder::Repeat, Some(command)) => {
                return Ok(Answer {
                    command: command.clone(),
                    replayed: true,
                });
            }
            (SeqOrder::Stale, _) => {
                return Err(Refusal::Stale {
                    seq: measurement.seq,
                    last: last.unwrap_or_default(),
                });
            }
            _ => {}
        }
        let started = Instant::now();
        if let (ControlLaw::Nonlinear(_), Some(lead)) = (&self.controller, measurement.lead) {
            // The server's prediction over `lead` runs on a linear model; a nonlinear
            // session's edge compensates its delay itself.
            return Err(StepError::BadLead { max: 0, got: lead }.into());
        }
        let estimates = self.estimator.is_some();
        let measured_state = measured_state(
            &mut self.estimator,
            self.estimated_sample,
            &self.lead,
            self.controller.previous_u(),
            measurement,
        )?;
        let (state, u_applied) = match measurement.lead {
            Some(lead) => {
                let u_known = measurement.u_applied.as_deref().unwrap_or(self.controller.previous_u());
                let (state, u_before) = self.lead.predict(measured_state, u_known, measurement.seq, lead)?;
                (state, Some(u_before))
            }
            None => (measured_state, measurement.u_applied.as_deref()),
        };
        let state_estimate = estimates.then(|| state.to_vec());
        let reference = Reference::from_wire(&measurement.reference, self.controller.n_outputs());
        let resumed_mid_run = self.taking_over && order == SeqOrder::First && u_applied.is_some();
        let increment = if order == SeqOrder::AfterGap || resumed_mid_run {
            Increment::AcrossGap
        } else {
            Increment::FromPreviousSample
        };
        let skipped = match (order, last) {
            (SeqOrder::AfterGap, Some(last)) => measurement.seq - last - 1,
            _ => 0,
        };
        let mut command = self
            .controller
            .step(state, reference, u_applied, increment, skipped, measurement.seq)?;
        command.solve_ns = started.elapsed().as_nanos() as u64;
        command.state_estimate = state_estimate;
        if let Some(estimator) = &mut self.estimator {
            estimator.commit();
            self.estimated_sample = measurement.seq.saturating_sub(u64::from(measurement.lead.unwrap_or(0)));
        }
        self.lead.record(command.seq, &command.u_plan);
        match &mut self.last_command {
            Some(last) => last.clone_from(&command),
            None => self.last_command = Some(command.clone()),
        }
        self.taking_over = false;
        Ok(Answer {
            command,
            replayed: false,
        })
    }
}

/// The state x(k) of the measured sample: the Measurement's `state`, or with an
/// estimator the filter's candidate x̂(k) from `measured` (committed only once the step
/// succeeds), predicted from `estimated_sample` with the inputs the edge applied.
fn measured_state<'a>(
    estimator: &'a mut Option<Estimator>,
    estimated_sample: u64,
    lead: &LeadPredictor,
    previous_u: &[f64],
    measurement: &'a Measurement,
) -> Result<&'a [f64], StepError> {
    let Some(estimator) = estimator else {
        if measurement.measured.is_some() {
            return Err(StepError::BadMeasured {
                expected: 0,
                got: "measured values, but this session has no estimator: send the full state".to_string(),
            });
        }
        return Ok(&measurement.state);
    };
    let expected = estimator.n_measured();
    let Some(measured) = measurement.measured.as_deref() else {
        return Err(StepError::BadMeasured {
            expected,
            got: "none (this session estimates its state: send measured, not state)".to_string(),
        });
    };
    if !measurement.state.is_empty() {
        return Err(StepError::BadMeasured {
            expected,
            got: "a state as well (this session estimates its state: send measured only)".to_string(),
        });
    }
    estimator.check(measured)?;
    if measurement.lead.is_some_and(|lead| lead > MAX_LEAD) {
        // Refused by the lead prediction with its own error; predict nothing.
        return Ok(&measurement.state);
    }
    let sample = measurement.seq.saturating_sub(u64::from(measurement.lead.unwrap_or(0)));
    let from = estimated_sample;
    let within_history = sample.saturating_sub(from) <= u64::from(MAX_LEAD) + 1;
    if within_history && estimator.resume() {
        // The inputs of samples from … sample − 1: the Commands (or the plan the edge
        // falls back on) for each, and `u_applied` for the last when it is u(k−1).
        let mut held = previous_u;
        for i in from..sample {
            let u = match measurement.u_applied.as_deref() {
                Some(u_applied) if measurement.lead.is_none() && i + 1 == sample => u_applied,
                _ => lead.force_for(i, held),
            };
            estimator.predict(u);
            held = u;
        }
    } else {
        estimator.initialise(measured);
    }
    Ok(estimator.correct(measured))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::Controller;
    use zmpc_proto::{ReferenceValue, SessionConfig};

    fn measurement(seq: u64) -> Measurement {
        Measurement {
            seq,
            t: None,
            state: vec![0.0, 0.0, 0.05, 0.0],
            measured: None,
            reference: ReferenceValue::SetPoint(1.0),
            u_applied: None,
            lead: None,
        }
    }

    #[test]
    fn a_repeat_is_a_replay_and_an_older_seq_is_refused() {
        let controller = Controller::new(&SessionConfig::default()).expect("valid");
        let mut session = SessionController::new(controller).expect("valid");
        let first = session.answer(&measurement(5)).expect("answer");
        assert!(!first.replayed);
        let again = session.answer(&measurement(5)).expect("answer");
        assert!(again.replayed);
        assert_eq!(again.command, first.command);
        assert_eq!(session.answer(&measurement(4)), Err(Refusal::Stale { seq: 4, last: 5 }));
        assert!(!session.answer(&measurement(6)).expect("answer").replayed);
    }
}
