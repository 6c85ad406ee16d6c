//! `zmpc-agent replay`: a recording's Measurements run again through an offline
//! controller, with the recorded configuration or a new one, and the forces compared
//! with the recorded Commands.
//!
//! The controller follows the recording's changes in their order: a `configure` builds
//! a new one, a `tune` retunes it (its memory kept), a `reset` and a `take_over` do
//! what they did on the server. With a new configuration, every `configure` builds it
//! instead and the recorded tunes are skipped. The first sample of a recording that
//! starts mid-run is answered without the memory the server had, so it may differ
//! even with the recorded configuration; from the second on, a full-state session's
//! forces are the server's to the last bit.

use std::io::{self, Write};

use zmpc_control::{ConfigError, Controller, SessionController};
use zmpc_proto::{ConfigChange, SessionConfig};
use zmpc_recording::Recording;

/// Why a recording could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recording has no configuration and none was given.
    #[error("the recording has no configuration; give one with --config")]
    NoConfig,
    /// A configuration does not build a controller.
    #[error("the {which} configuration: {source}")]
    Config {
        /// The recorded or the given one.
        which: &'static str,
        /// Why.
        source: ConfigError,
    },
}

/// One replayed sample.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayedSample {
    /// The Measurement's seq.
    pub seq: u64,
    /// The recorded inputs, when the recording has the Command.
    pub recorded: Option<Vec<f64>>,
    /// The replayed inputs; `None` when the offline controller refused the Measurement.
    pub replayed: Option<Vec<f64>>,
}

impl ReplayedSample {
    /// The largest |replayed − recorded| over the inputs, when both exist.
    pub fn difference(&self) -> Option<f64> {
        let (recorded, replayed) = (self.recorded.as_ref()?, self.replayed.as_ref()?);
        Some(
            recorded
                .iter()
                .zip(replayed)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max),
        )
    }
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayReport {
    /// Every sample, in the recording's order.
    pub samples: Vec<ReplayedSample>,
    /// The tolerance a difference must exceed to count.
    pub tolerance: f64,
    /// Recorded tunes skipped because a new configuration was given.
    pub skipped_tunes: usize,
}

impl ReplayReport {
    /// Samples with both a recorded and a replayed force.
    pub fn compared(&self) -> usize {
        self.samples
            .iter()
            .filter(|sample| sample.difference().is_some())
            .count()
    }

    /// The samples whose forces differ by more than the tolerance.
    pub fn differing(&self) -> impl Iterator<Item = &ReplayedSample> {
        self.samples.iter().filter(|sample| {
            sample
                .difference()
                .is_some_and(|difference| difference > self.tolerance)
        })
    }

    /// The largest difference and its sample.
    pub fn largest(&self) -> Option<(&ReplayedSample, f64)> {
        self.samples
            .iter()
            .filter_map(|sample| Some((sample, sample.difference()?)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// Writes `seq,u_recorded…,u_replayed…,difference`, a row per sample.
    pub fn write_csv(&self, mut out: impl Write) -> io::Result<()> {
        let inputs = self
            .samples
            .iter()
            .find_map(|sample| sample.recorded.as_ref().or(sample.replayed.as_ref()))
            .map_or(1, Vec::len);
        let names = |prefix: &str| {
            if inputs == 1 {
                prefix.to_string()
            } else {
                (0..inputs)
                    .map(|j| format!("{prefix}{j}"))
                    .collect::<Vec<_>>()
                    .join(",")
            }
        };
        writeln!(out, "seq,{},{},difference", names("u_recorded"), names("u_replayed"))?;
        for sample in &self.samples {
            write!(out, "{}", sample.seq)?;
            for values in [&sample.recorded, &sample.replayed] {
                match values {
                    Some(values) => values.iter().try_for_each(|value| write!(out, ",{value}"))?,
                    None => (0..inputs).try_for_each(|_| write!(out, ","))?,
                }
            }
            match sample.difference() {
                Some(difference) => writeln!(out, ",{difference}")?,
                None => writeln!(out, ",")?,
            }
        }
        out.flush()
    }
}

impl std::fmt::Display for ReplayReport {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let refused = self.samples.iter().filter(|sample| sample.replayed.is_none()).count();
        let unrecorded = self.samples.iter().filter(|sample| sample.recorded.is_none()).count();
        writeln!(formatter, "samples            {}", self.samples.len())?;
        writeln!(formatter, "compared           {}", self.compared())?;
        writeln!(
            formatter,
            "differing          {} (|Δu| > {:e})",
            self.differing().count(),
            self.tolerance
        )?;
        match self.largest() {
            Some((sample, difference)) => {
                writeln!(formatter, "largest difference {difference:e} at seq {}", sample.seq)?
            }
            None => writeln!(formatter, "largest difference –")?,
        }
        if let Some(first) = self.differing().next() {
            writeln!(formatter, "first differing    seq {}", first.seq)?;
        }
        writeln!(formatter, "refused offline    {refused}")?;
        writeln!(formatter, "without a Command  {unrecorded}")?;
        write!(formatter, "tunes skipped      {}", self.skipped_tunes)
    }
}

fn build(config: &SessionConfig, which: &'static str) -> Result<Controller, ReplayError> {
    Controller::new(config).map_err(|source| ReplayError::Config { which, source })
}

fn session(config: &SessionConfig, which: &'static str) -> Result<SessionController, ReplayError> {
    SessionController::new(build(config, which)?).map_err(|source| ReplayError::Config { which, source })
}

/// Replays `recording`, with `config` in place of the recorded configuration if given.
pub fn replay(
    recording: &Recording,
    config: Option<&SessionConfig>,
    tolerance: f64,
) -> Result<ReplayReport, ReplayError> {
    let first_at = recording.steps.first().map_or(u64::MAX, |step| step.received_ns);
    let (start, which) = match config {
        Some(config) => (config, "given"),
        None => (recording.config_at(first_at).ok_or(ReplayError::NoConfig)?, "recorded"),
    };
    // The changes up to the first sample are history the fresh controller stands for.
    let mut controller = session(start, which)?;
    let mut changes = recording
        .configs
        .iter()
        .skip_while(|change| change.at_ns <= first_at)
        .peekable();
    let mut skipped_tunes = 0;
    let mut samples = Vec::with_capacity(recording.steps.len());
    for step in &recording.steps {
        while let Some(change) = changes.next_if(|change| change.at_ns <= step.received_ns) {
            let event = &change.message;
            match event.change {
                ConfigChange::Configure => controller = session(config.unwrap_or(&event.config), which)?,
                ConfigChange::Tune if config.is_some() => skipped_tunes += 1,
                ConfigChange::Tune => {
                    let tuned = build(&event.config, "recorded")?;
                    if controller.retune(tuned).is_err() {
                        controller = session(&event.config, "recorded")?;
                    }
                }
                ConfigChange::Reset => controller.reset(),
                ConfigChange::TakeOver => controller.take_over(),
            }
        }
        let replayed = controller.answer(&step.measurement).ok().map(|answer| answer.command.u);
        samples.push(ReplayedSample {
            seq: step.measurement.seq,
            recorded: step.command.as_ref().map(|command| command.u.clone()),
            replayed,
        });
    }
    Ok(ReplayReport {
        samples,
        tolerance,
        skipped_tunes,
    })
}
