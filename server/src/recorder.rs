//! The recording of each session: a ring of its last answered samples (Measurement,
//! Command, arrival and send times) and the configuration changes among them.
//!
//! Memory: a ring holds at most `--recording-seconds` worth of samples (60 s by
//! default, ⌈seconds / ts⌉), and at most [`MAX_RECORDING_BYTES`] by the worst-case size
//! of one sample for the session's dimensions; it takes that room only as samples
//! arrive. The worst case counts in the session's footprint, so the session memory
//! budget (`--session-memory-mib`) bounds the rings too. A ring outlives a replace
//! (PUT), resized to the new config, and ends with its session.

use std::collections::VecDeque;
use std::sync::Arc;

use zmpc_control::Controller;
use zmpc_proto::{Command, ConfigChange, ConfigEvent, Measurement, SessionConfig};
pub use zmpc_recording::unix_ns;
use zmpc_recording::{RecordedStep, Recording, Stamped};

/// The default span of a session's recording, in seconds.
pub const DEFAULT_RECORDING_SECONDS: f64 = 60.0;

/// The longest `--recording-seconds` accepted (an hour).
pub const MAX_RECORDING_SECONDS: f64 = 3600.0;

/// The most bytes one session's ring may hold, by worst-case sample size.
pub const MAX_RECORDING_BYTES: usize = 16 << 20;

/// The most configuration changes a ring keeps; the oldest go first.
const MAX_CONFIG_EVENTS: usize = 256;

/// The most bytes one recorded sample of `controller`'s session takes: the step and its
/// `Arc`, every vector at twice its largest length (a decoded vector may have grown
/// by doubling), the server id and the ring's slot.
fn worst_step_bytes(controller: &Controller) -> usize {
    let config = controller.config();
    let (n, m, p) = (controller.n_states(), controller.n_inputs(), controller.n_outputs());
    let f64s = |count: usize| 2 * count * std::mem::size_of::<f64>();
    let measurement = f64s(2 * n + config.np * p + m);
    let rows = controller.qp().n_constraints();
    let command = f64s(2 * m + config.nc * m + n) + 2 * rows * std::mem::size_of::<u32>() + 64;
    std::mem::size_of::<Logged>() + 16 + measurement + command + std::mem::size_of::<usize>()
}

/// One answered sample as the ring holds it, shared with the reply that sends its
/// Command, so that recording a step copies nothing.
#[derive(Debug)]
pub struct Logged {
    measurement: Measurement,
    received_ns: u64,
    command: Command,
    sent_ns: u64,
}

impl Logged {
    /// The Measurement answered.
    pub fn measurement(&self) -> &Measurement {
        &self.measurement
    }

    /// When it arrived, in Unix ns.
    pub fn received_ns(&self) -> u64 {
        self.received_ns
    }

    /// The Command sent.
    pub fn command(&self) -> &Command {
        &self.command
    }

    fn to_recorded(&self) -> RecordedStep {
        RecordedStep {
            measurement: self.measurement.clone(),
            received_ns: self.received_ns,
            command: Some(self.command.clone()),
            sent_ns: self.sent_ns,
        }
    }
}

/// The Command a step answers with: shared with the session's recording, or its own
/// when the step is not recorded (a repeated seq, or no recording).
#[derive(Debug, Clone)]
pub enum Answer {
    /// In the ring.
    Logged(Arc<Logged>),
    /// Not recorded.
    Alone(Command),
}

impl Answer {
    /// The Command.
    pub fn command(&self) -> &Command {
        match self {
            Answer::Logged(logged) => &logged.command,
            Answer::Alone(command) => command,
        }
    }
}

impl serde::Serialize for Answer {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.command().serialize(serializer)
    }
}

/// A session's ring.
#[derive(Debug)]
pub struct Recorder {
    /// The recording's span, in seconds (0: none).
    seconds: f64,
    /// The most samples the ring holds.
    capacity: usize,
    /// The worst-case bytes of one sample.
    step_bytes: usize,
    /// The samples, oldest first.
    steps: VecDeque<Arc<Logged>>,
    /// How many samples were ever pushed: the index the next one takes.
    pushed: u64,
    /// The configuration changes, oldest first; the first is in effect at the oldest
    /// sample. Never empty: a ring starts with its session's change, and pruning keeps
    /// at least one.
    configs: VecDeque<Stamped<ConfigEvent>>,
}

impl Recorder {
    /// An empty ring of `seconds` for `controller`'s session, which starts with `change`.
    pub fn new(seconds: f64, controller: &Controller, change: ConfigChange) -> Self {
        let mut recorder = Self {
            seconds,
            capacity: 0,
            step_bytes: 0,
            steps: VecDeque::new(),
            pushed: 0,
            configs: VecDeque::new(),
        };
        recorder.reconfigure(controller, change);
        recorder
    }

    /// The most bytes the ring may hold.
    pub fn footprint_bytes(&self) -> usize {
        self.capacity * self.step_bytes
    }

    /// The footprint a ring of `seconds` would have for `controller`'s session.
    pub fn footprint_for(seconds: f64, controller: &Controller) -> usize {
        let (capacity, step_bytes) = Self::capacity_for(seconds, controller);
        capacity * step_bytes
    }

    fn capacity_for(seconds: f64, controller: &Controller) -> (usize, usize) {
        let step_bytes = worst_step_bytes(controller);
        let wanted = (seconds / controller.config().ts).ceil();
        // `as` saturates: a NaN or negative span is no ring.
        let capacity = (wanted as usize).min(MAX_RECORDING_BYTES / step_bytes);
        (capacity, step_bytes)
    }

    /// Follows the session to `controller` after `change`: resizes the ring to its
    /// dimensions (dropping the oldest samples if it shrinks) and logs the change.
    pub fn reconfigure(&mut self, controller: &Controller, change: ConfigChange) {
        (self.capacity, self.step_bytes) = Self::capacity_for(self.seconds, controller);
        while self.steps.len() > self.capacity {
            self.steps.pop_front();
        }
        self.steps.shrink_to(self.capacity);
        self.log_change(change, controller.config().clone());
    }

    /// Logs a change that keeps the configuration (a reset, a take-over).
    pub fn log_change(&mut self, change: ConfigChange, config: SessionConfig) {
        if self.configs.len() == MAX_CONFIG_EVENTS {
            self.configs.pop_front();
        }
        self.configs.push_back(Stamped {
            at_ns: unix_ns(),
            message: ConfigEvent { change, config },
        });
    }

    /// Logs an answered sample; returns its Command, shared with the ring.
    pub fn push(&mut self, measurement: Measurement, received_ns: u64, command: Command, sent_ns: u64) -> Answer {
        if self.capacity == 0 {
            return Answer::Alone(command);
        }
        if self.steps.len() == self.capacity {
            self.steps.pop_front();
            self.forget_changes_before_oldest();
        }
        // A sample that arrived while a change was applied, and was answered after it,
        // is logged at the change's time, so that the log's order is the order of the
        // session's steps and changes.
        let received_ns = match self.configs.back() {
            Some(change) => received_ns.max(change.at_ns),
            None => received_ns,
        };
        let logged = Arc::new(Logged {
            measurement,
            received_ns,
            command,
            sent_ns,
        });
        self.steps.push_back(Arc::clone(&logged));
        self.pushed += 1;
        Answer::Logged(logged)
    }

    /// Drops the changes older than the oldest sample, but the one in effect at it.
    fn forget_changes_before_oldest(&mut self) {
        let Some(oldest) = self.steps.front().map(|step| step.received_ns) else {
            return;
        };
        while self.configs.len() > 1 && self.configs[1].at_ns <= oldest {
            self.configs.pop_front();
        }
    }

    /// The samples from index `from` on (indices count every sample ever pushed), at
    /// most `most` of them, evenly spread; and the index after the newest.
    pub fn since(&self, from: u64, most: usize) -> (Vec<Arc<Logged>>, u64) {
        let oldest = self.pushed - self.steps.len() as u64;
        let skip = usize::try_from(from.saturating_sub(oldest)).unwrap_or(usize::MAX);
        let fresh = self.steps.len().saturating_sub(skip);
        let stride = fresh.div_ceil(most.max(1)).max(1);
        // The newest sample is always among them, so that a plot ends where the session is.
        let picked = (0..fresh)
            .rev()
            .step_by(stride)
            .take(most)
            .map(|offset| Arc::clone(&self.steps[skip + offset]))
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect();
        (picked, self.pushed)
    }

    /// What the recording holds: the samples shared, the changes copied. Cheap enough
    /// to take under the session's lock; [`Snapshot::recording`] copies the rest.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            steps: self.steps.iter().cloned().collect(),
            configs: self.configs.iter().cloned().collect(),
        }
    }
}

/// A ring's contents at one moment.
#[derive(Debug)]
pub struct Snapshot {
    steps: Vec<Arc<Logged>>,
    configs: Vec<Stamped<ConfigEvent>>,
}

impl Snapshot {
    /// The session's recording.
    pub fn recording(self) -> Recording {
        Recording {
            configs: self.configs,
            steps: self.steps.iter().map(|step| step.to_recorded()).collect(),
            ..Recording::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_control::SessionController;

    fn controller() -> Controller {
        Controller::new(&SessionConfig::default()).expect("paper's controller")
    }

    fn step(recorder: &mut Recorder, seq: u64) {
        let mut session = SessionController::new(controller()).expect("session");
        let measurement = Measurement::new(seq, vec![0.0, 0.0, 0.01, 0.0], 0.0);
        let command = session.answer(&measurement).expect("answer").command;
        recorder.push(measurement, seq * 10, command, seq * 10 + 1);
    }

    #[test]
    fn the_ring_keeps_sixty_seconds_and_the_change_in_effect() {
        let controller = controller();
        let mut recorder = Recorder::new(60.0, &controller, ConfigChange::Configure);
        // 60 s at ts = 0.1 s.
        assert_eq!(recorder.capacity, 600);
        assert!(recorder.footprint_bytes() <= MAX_RECORDING_BYTES);
        for seq in 0..1000 {
            step(&mut recorder, seq);
        }
        let recording = recorder.snapshot().recording();
        assert_eq!(recording.steps.len(), 600);
        assert_eq!(recording.steps[0].measurement.seq, 400);
        assert_eq!(recording.configs.len(), 1, "the configure in effect stays");
        let (live, next) = recorder.since(990, 25);
        assert_eq!(next, 1000);
        assert_eq!(
            live.iter().map(|s| s.measurement.seq).collect::<Vec<_>>(),
            (990..1000).collect::<Vec<_>>()
        );
        // Decimated: at most 25, evenly, ending at the newest.
        let (live, _) = recorder.since(0, 25);
        assert_eq!(live.len(), 25);
        assert_eq!(live.last().expect("newest").measurement.seq, 999);
        assert_eq!(live[0].measurement.seq, 999 - 24 * 24);
        assert!(recorder.since(1000, 25).0.is_empty());
    }

    #[test]
    fn the_bounds_of_docs_recording_md() {
        let config = |json: &str| Controller::new(&serde_json::from_str(json).expect("config")).expect("controller");
        let paper = config("{}");
        let lab = config(r#"{"ts": 0.02, "np": 100, "nc": 5}"#);
        let largest = config(
            r#"{"np": 300, "nc": 100, "ts": 0.01, "rw": 1.0,
                "constraints": {"u": [-40, 40], "du": [-10, 10], "states": [{"index": 2, "min": -0.2, "max": 0.2}]}}"#,
        );
        let per_sample = |controller: &Controller| worst_step_bytes(controller);
        let ring = |controller: &Controller| Recorder::footprint_for(60.0, controller);
        // The paper's: about 1.2 KB a sample, 0.7 MB for 600.
        assert!((1000..1400).contains(&per_sample(&paper)), "{}", per_sample(&paper));
        assert!((600_000..840_000).contains(&ring(&paper)), "{}", ring(&paper));
        // The 50 Hz lab cart: about 2.5 KB, 7.5 MB for 3000.
        assert!((2000..3000).contains(&per_sample(&lab)), "{}", per_sample(&lab));
        assert!((6_000_000..9_000_000).contains(&ring(&lab)), "{}", ring(&lab));
        // The largest: capped at 16 MiB.
        assert!(
            (10_000..20_000).contains(&per_sample(&largest)),
            "{}",
            per_sample(&largest)
        );
        assert!(ring(&largest) <= MAX_RECORDING_BYTES && ring(&largest) > MAX_RECORDING_BYTES - per_sample(&largest));
    }

    #[test]
    fn no_span_is_no_ring() {
        let mut recorder = Recorder::new(0.0, &controller(), ConfigChange::Configure);
        step(&mut recorder, 1);
        assert_eq!(recorder.footprint_bytes(), 0);
        assert!(recorder.snapshot().recording().steps.is_empty());
    }
}
