//! A controller behind the protocol's rules: what every transport, and the fault
//! study's server model, answers a Measurement with.
//!
//! - seq: a repeat of the last seq gets the same Command again; an older seq is
//!   refused; a gap means the edge ran on a fallback, so the step estimates the
//!   increment from the model ([`Controller::step_after_gap`]).
//! - `lead`: the state is predicted forward first ([`crate::lead`]).

use std::time::Instant;

use zmpc_proto::{Command, Measurement, SeqOrder};

use crate::controller::{Controller, Reference};
use crate::error::{ConfigError, StepError};
use crate::lead::LeadPredictor;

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

/// A retune with a controller of other dimensions, period or horizons: its memory
/// would not fit. Replace the config instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the tuned controller has other dimensions, period or horizons; replace the config instead")]
pub struct OtherDimensions;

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
    controller: Controller,
    lead: LeadPredictor,
    last_command: Option<Command>,
}

impl SessionController {
    /// Wraps a fresh controller.
    pub fn new(controller: Controller) -> Result<Self, ConfigError> {
        let config = controller.config();
        let lead = LeadPredictor::new(&config.plant, config.ts, config.nc)?;
        Ok(Self {
            controller,
            lead,
            last_command: None,
        })
    }

    /// The controller.
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// An estimate of the heap bytes this session controller holds: the controller's
    /// (see [`Controller::footprint_bytes`]), the history of plans kept for `lead` and
    /// the plan of the last Command.
    pub fn footprint_bytes(&self) -> usize {
        let last_plan = self.controller.config().nc * self.controller.n_inputs() * std::mem::size_of::<f64>();
        self.controller.footprint_bytes() + self.lead.footprint_bytes() + last_plan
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
    /// memory. Changes nothing if `tuned` has other dimensions.
    pub fn retune(&mut self, mut tuned: Controller) -> Result<(), OtherDimensions> {
        if !tuned.carry_over(&self.controller) {
            return Err(OtherDimensions);
        }
        self.controller = tuned;
        Ok(())
    }

    /// Forgets everything but the configuration: as after creation, or after a restart.
    pub fn reset(&mut self) {
        self.controller.reset();
        self.lead.clear();
        self.last_command = None;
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
        let (state, u_applied) = match measurement.lead {
            Some(lead) => {
                let u_known = measurement.u_applied.as_deref().unwrap_or(self.controller.previous_u());
                let (state, u_before) = self.lead.predict(&measurement.state, u_known, measurement.seq, lead)?;
                (state, Some(u_before))
            }
            None => (measurement.state.as_slice(), measurement.u_applied.as_deref()),
        };
        let reference = Reference::from_wire(&measurement.reference, self.controller.n_outputs());
        let output = self
            .controller
            .step_after_gap(state, reference, u_applied, order == SeqOrder::AfterGap)?;
        let command = output.command(measurement.seq, started.elapsed().as_nanos() as u64);
        self.lead.record(command.seq, &command.u_plan);
        self.last_command = Some(command.clone());
        Ok(Answer {
            command,
            replayed: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_proto::{ReferenceValue, SessionConfig};

    fn measurement(seq: u64) -> Measurement {
        Measurement {
            seq,
            t: None,
            state: vec![0.0, 0.0, 0.05, 0.0],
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
