//! A recording as identification data: runs of consecutive samples, each with the
//! measured values and the inputs applied until the next one.
//!
//! The values are what the edge measured: a Measurement's `state`, or for a session
//! with an estimator its `measured` values (never the estimate). The inputs applied
//! over sample k are the next Measurement's `u_applied` (the edge reports the force it
//! really applied: a fallback's, an excitation's), else the Command that answered
//! sample k. A missing sample, a repeated seq or a sample without a known force ends
//! a run.

use zmpc_proto::{Measurement, SessionConfig};
use zmpc_recording::{RecordedStep, Recording};

use crate::error::IdentifyError;

/// Consecutive samples of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// The seq of the first sample.
    pub first_seq: u64,
    /// The measured values of each sample, in the order of [`Experiment::measured`].
    pub y: Vec<Vec<f64>>,
    /// `u[k]`: the inputs applied from sample k to sample k + 1 (one fewer than `y`).
    pub u: Vec<Vec<f64>>,
}

/// What a recording says about its plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Experiment {
    /// The configuration in effect at the first sample.
    pub config: SessionConfig,
    /// The state indices measured, in the order of each sample's values.
    pub measured: Vec<usize>,
    /// The runs of consecutive samples, in order.
    pub segments: Vec<Segment>,
}

impl Experiment {
    /// The identification data of `recording`.
    pub fn from_recording(recording: &Recording) -> Result<Self, IdentifyError> {
        let first = recording.steps.first().ok_or(IdentifyError::NoMeasurements)?;
        let config = recording
            .config_at(first.received_ns)
            .ok_or(IdentifyError::NoConfig)?
            .clone();
        let n_states = config.plant.n_states();
        let n_inputs = config.plant.n_inputs();
        let measured: Vec<usize> = match &config.estimator {
            Some(estimator) => estimator.measured.clone(),
            None => (0..n_states).collect(),
        };
        let values_of = |step: &RecordedStep| -> Result<Option<Vec<f64>>, IdentifyError> {
            let measurement = &step.measurement;
            if measurement.lead.is_some() {
                return Err(IdentifyError::Lead { seq: measurement.seq });
            }
            let values = measurement.measured.as_ref().unwrap_or(&measurement.state);
            if values.len() != measured.len() {
                return Err(IdentifyError::Shape {
                    seq: measurement.seq,
                    expected: measured.len(),
                    got: values.len(),
                });
            }
            Ok(values.iter().all(|value| value.is_finite()).then(|| values.clone()))
        };
        let applied = |step: &RecordedStep, next: &Measurement| {
            next.u_applied
                .clone()
                .or_else(|| step.command.as_ref().map(|command| command.u.clone()))
                .filter(|u| u.len() == n_inputs && u.iter().all(|u| u.is_finite()))
        };
        let mut segments: Vec<Segment> = Vec::new();
        let mut current: Option<Segment> = None;
        let mut previous: Option<&RecordedStep> = None;
        for step in &recording.steps {
            let Some(values) = values_of(step)? else {
                segments.extend(current.take());
                previous = None;
                continue;
            };
            let force = previous
                .filter(|previous| step.measurement.seq == previous.measurement.seq + 1)
                .and_then(|previous| applied(previous, &step.measurement));
            match (&mut current, force) {
                (Some(segment), Some(force)) => {
                    segment.u.push(force);
                    segment.y.push(values);
                }
                // A repeat of the last seq answers the same sample again.
                (Some(_), None) if previous.is_some_and(|p| p.measurement.seq == step.measurement.seq) => continue,
                _ => {
                    segments.extend(current.take());
                    current = Some(Segment {
                        first_seq: step.measurement.seq,
                        y: vec![values],
                        u: Vec::new(),
                    });
                }
            }
            previous = Some(step);
        }
        segments.extend(current);
        segments.retain(|segment| segment.y.len() > 1);
        Ok(Self {
            config,
            measured,
            segments,
        })
    }

    /// The number of samples in the runs.
    pub fn samples(&self) -> usize {
        self.segments.iter().map(|segment| segment.y.len()).sum()
    }

    /// Whether every state is measured.
    pub fn measures_every_state(&self) -> bool {
        self.measured.len() == self.config.plant.n_states()
    }
}

#[cfg(test)]
mod tests {
    use zmpc_proto::{Command, ConfigChange, ConfigEvent, SolveStatus};
    use zmpc_recording::Stamped;

    use super::*;

    fn step(seq: u64, state: f64, u_applied: Option<f64>, commanded: Option<f64>) -> RecordedStep {
        let mut measurement = Measurement::new(seq, vec![state, 0.0, 0.0, 0.0], 0.0);
        measurement.u_applied = u_applied.map(|u| vec![u]);
        let command = commanded.map(|u| Command {
            seq,
            u: vec![u],
            du: vec![0.0],
            u_plan: vec![u],
            cost: 0.0,
            status: SolveStatus::Optimal,
            iterations: 0,
            active: Vec::new(),
            violation: 0.0,
            solve_ns: 0,
            state_estimate: None,
            slack: None,
            kkt: None,
            server: None,
        });
        RecordedStep {
            measurement,
            received_ns: seq,
            command,
            sent_ns: seq,
        }
    }

    fn recording(steps: Vec<RecordedStep>) -> Recording {
        Recording {
            configs: vec![Stamped {
                at_ns: 0,
                message: ConfigEvent {
                    change: ConfigChange::Configure,
                    config: SessionConfig::default(),
                },
            }],
            steps,
            ..Recording::default()
        }
    }

    #[test]
    fn the_force_is_the_next_u_applied_else_the_command_and_a_gap_ends_a_run() {
        let experiment = Experiment::from_recording(&recording(vec![
            step(1, 0.0, None, Some(1.0)),
            // The edge applied 1.5 (a fallback, an excitation), not the Command's 1.0.
            step(2, 0.1, Some(1.5), Some(2.0)),
            step(3, 0.2, None, Some(3.0)),
            // A repeat of seq 3 answers the same sample.
            step(3, 0.2, None, Some(3.0)),
            step(4, 0.3, None, None),
            // Seq 5 was lost; sample 4 had no Command: the run ends at 4 either way.
            step(6, 0.5, None, Some(6.0)),
            step(7, 0.6, None, Some(7.0)),
        ]))
        .expect("reads");
        assert_eq!(experiment.measured, vec![0, 1, 2, 3]);
        assert_eq!(experiment.segments.len(), 2);
        let first = &experiment.segments[0];
        assert_eq!(first.first_seq, 1);
        assert_eq!(first.y.len(), 4);
        assert_eq!(first.u, vec![vec![1.5], vec![2.0], vec![3.0]]);
        assert_eq!(experiment.segments[1].first_seq, 6);
        assert_eq!(experiment.segments[1].u, vec![vec![6.0]]);
        assert_eq!(experiment.samples(), 6);
    }

    #[test]
    fn a_lead_or_a_misfit_is_refused() {
        let mut led = step(2, 0.0, Some(1.0), Some(1.0));
        led.measurement.lead = Some(2);
        let error =
            Experiment::from_recording(&recording(vec![step(1, 0.0, None, Some(1.0)), led])).expect_err("refused");
        assert_eq!(error, IdentifyError::Lead { seq: 2 });
        let mut short = step(1, 0.0, None, Some(1.0));
        short.measurement.state.pop();
        let error = Experiment::from_recording(&recording(vec![short])).expect_err("refused");
        assert!(
            error
                .to_string()
                .contains("has 3 measured values, the recorded session's plant 4"),
            "{error}"
        );
        assert_eq!(
            Experiment::from_recording(&recording(Vec::new())).expect_err("refused"),
            IdentifyError::NoMeasurements
        );
    }
}
