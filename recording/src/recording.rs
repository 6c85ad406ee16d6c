//! A session's recording in memory.

use std::time::{SystemTime, UNIX_EPOCH};

use zmpc_proto::{Command, ConfigEvent, Measurement, PlantSample, SessionConfig};

/// Now, in nanoseconds since the Unix epoch: the clock of every log time.
pub fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |since| u64::try_from(since.as_nanos()).unwrap_or(u64::MAX))
}

/// A message with the time it was logged, in Unix nanoseconds.
#[derive(Debug, Clone, PartialEq)]
pub struct Stamped<T> {
    /// When it was logged, in ns since the Unix epoch.
    pub at_ns: u64,
    /// The message.
    pub message: T,
}

/// One answered sample: the Measurement and the Command that answered it.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedStep {
    /// The Measurement, as decoded.
    pub measurement: Measurement,
    /// When the server received it (at the edge: sent it), in Unix ns.
    pub received_ns: u64,
    /// The Command, if one was recorded (at the edge, a lost Command is absent).
    pub command: Option<Command>,
    /// When the server sent it (at the edge: received it), in Unix ns; 0 without one.
    pub sent_ns: u64,
}

/// What a session did over a stretch of time, in the order it happened.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recording {
    /// The configuration changes; the first is the configuration in effect when the
    /// recording starts.
    pub configs: Vec<Stamped<ConfigEvent>>,
    /// The answered samples, ordered by `received_ns`.
    pub steps: Vec<RecordedStep>,
    /// At the edge with a simulated plant, its true state each sample.
    pub plant: Vec<Stamped<PlantSample>>,
    /// Commands read from a file for a seq that already had one (not written back).
    pub duplicate_commands: usize,
}

impl Recording {
    /// The configuration in effect at `at_ns`: the last change at or before it, or the
    /// first one when the recording starts before any.
    pub fn config_at(&self, at_ns: u64) -> Option<&SessionConfig> {
        self.configs
            .iter()
            .take_while(|change| change.at_ns <= at_ns)
            .last()
            .or_else(|| self.configs.first())
            .map(|change| &change.message.config)
    }
}
