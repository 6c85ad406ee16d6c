//! The recording of each session: a ring of its last answered samples (the Measurement
//! as it arrived, the Command as it was sent, both as their wire bytes, and the arrival
//! and send times) and the configuration changes among them.
//!
//! Memory: a ring holds at most `--recording-seconds` worth of samples (60 s by
//! default, ⌈seconds / ts⌉), in an arena of bytes sized for that many samples of the
//! session's dimensions with a set-point reference ([`sample_bytes`]), at most
//! [`MAX_RECORDING_BYTES`]. Larger samples (a preview reference, padded JSON) take more
//! of the arena, so the ring then holds fewer of them. The arena and the index are
//! allocated and written through when the ring is made, so that recording a step
//! neither allocates nor page-faults: it copies the two payloads into the arena,
//! dropping the oldest samples to make room. The arena counts in the session's
//! footprint, so the session memory budget (`--session-memory-mib`) bounds the rings
//! too. A ring outlives a replace (PUT), resized to the new config, and ends with its
//! session. Reading it (the live view, a download) decodes the samples it returns.

use std::collections::VecDeque;
use std::ops::Range;

use zmpc_control::ControlLaw;
use zmpc_proto::{Command, ConfigChange, ConfigEvent, Measurement, SessionConfig, decode_json};
pub use zmpc_recording::unix_ns;
use zmpc_recording::{RecordedStep, Recording, Stamped};

/// The default span of a session's recording, in seconds.
pub const DEFAULT_RECORDING_SECONDS: f64 = 60.0;

/// The longest `--recording-seconds` accepted (an hour).
pub const MAX_RECORDING_SECONDS: f64 = 3600.0;

/// The most bytes one session's ring may hold.
pub const MAX_RECORDING_BYTES: usize = 16 << 20;

/// The most configuration changes a ring keeps; the oldest go first.
const MAX_CONFIG_EVENTS: usize = 256;

/// The most bytes one number takes in the JSON: ryu's longest shortest form of an f64
/// (`-2.2250738585072014e-308`) and its comma.
const NUMBER_BYTES: usize = 25;

/// The most bytes one active-constraint index takes (a u32 and its comma).
const INDEX_BYTES: usize = 11;

/// The keys, brackets and flags of one Measurement and one Command, and the server's
/// id (64 hex digits at most).
const FIXED_SAMPLE_BYTES: usize = 512;

/// The bytes one sample of `controller`'s session takes at most with a set-point
/// reference: every number at its longest, the constraint rows for `active`, and its
/// slot in the index.
fn sample_bytes(controller: &ControlLaw) -> usize {
    let (n, m, p) = (controller.n_states(), controller.n_inputs(), controller.n_outputs());
    let nc = controller.plan_len();
    // seq, t and lead; the state (or the measured states, at most n); the set-points;
    // u_applied.
    let measurement = 3 + n + p + m;
    // seq, cost, iterations, violation, solve_ns and slack; u and du; the plan; the
    // state estimate.
    let command = 6 + 2 * m + nc * m + n;
    let rows = controller.qp_rows();
    FIXED_SAMPLE_BYTES + NUMBER_BYTES * (measurement + command) + INDEX_BYTES * rows + std::mem::size_of::<Slot>()
}

/// Where one sample lies in the arena, and its times.
#[derive(Debug, Clone, Copy)]
struct Slot {
    start: usize,
    measurement_len: u32,
    command_len: u32,
    received_ns: u64,
    sent_ns: u64,
}

impl Slot {
    fn end(&self) -> usize {
        self.start + self.measurement_len as usize + self.command_len as usize
    }

    fn measurement(&self) -> Range<usize> {
        self.start..self.start + self.measurement_len as usize
    }

    fn command(&self) -> Range<usize> {
        self.start + self.measurement_len as usize..self.end()
    }

    /// The sample, decoded from `arena`; `None` (logged) should its bytes not decode,
    /// which they always do, being a payload that decoded and a Command this server
    /// encoded.
    fn decode(&self, arena: &[u8]) -> Option<RecordedStep> {
        let measurement = decode_json::<Measurement>(&arena[self.measurement()], usize::MAX);
        let command = decode_json::<Command>(&arena[self.command()], usize::MAX);
        match (measurement, command) {
            (Ok(measurement), Ok(command)) => Some(RecordedStep {
                measurement,
                received_ns: self.received_ns,
                command: Some(command),
                sent_ns: self.sent_ns,
            }),
            (measurement, command) => {
                tracing::error!(
                    ?measurement,
                    ?command,
                    "a recorded sample did not decode; it is left out"
                );
                None
            }
        }
    }
}

/// A session's ring.
#[derive(Debug)]
pub struct Recorder {
    /// The recording's span, in seconds (0: none).
    seconds: f64,
    /// The most samples the ring holds.
    capacity: usize,
    /// The samples' bytes, each sample's Measurement then its Command, contiguous; the
    /// samples follow each other around the arena, wrapping to its start.
    arena: Vec<u8>,
    /// The samples, oldest first.
    slots: VecDeque<Slot>,
    /// How many samples were ever pushed: the index the next one takes.
    pushed: u64,
    /// The configuration changes, oldest first; the first is in effect at the oldest
    /// sample. Never empty: a ring starts with its session's change, and pruning keeps
    /// at least one.
    configs: VecDeque<Stamped<ConfigEvent>>,
}

impl Recorder {
    /// An empty ring of `seconds` for `controller`'s session, which starts with `change`.
    pub fn new(seconds: f64, controller: &ControlLaw, change: ConfigChange) -> Self {
        let mut recorder = Self {
            seconds,
            capacity: 0,
            arena: Vec::new(),
            slots: VecDeque::new(),
            pushed: 0,
            configs: VecDeque::new(),
        };
        recorder.reconfigure(controller, change);
        recorder
    }

    /// The bytes the ring holds: its arena and its index.
    pub fn footprint_bytes(&self) -> usize {
        self.arena.len() + self.capacity * std::mem::size_of::<Slot>()
    }

    /// The footprint a ring of `seconds` would have for `controller`'s session.
    pub fn footprint_for(seconds: f64, controller: &ControlLaw) -> usize {
        let (capacity, arena_bytes) = Self::size_for(seconds, controller);
        arena_bytes + capacity * std::mem::size_of::<Slot>()
    }

    /// The most samples, and the arena's bytes, of a ring of `seconds` for
    /// `controller`'s session.
    fn size_for(seconds: f64, controller: &ControlLaw) -> (usize, usize) {
        let per_sample = sample_bytes(controller);
        let wanted = (seconds / controller.config().ts).ceil();
        // `as` saturates: a NaN or negative span is no ring.
        let capacity = (wanted as usize).min(MAX_RECORDING_BYTES / per_sample);
        (capacity, capacity * (per_sample - std::mem::size_of::<Slot>()))
    }

    /// Follows the session to `controller` after `change`: sizes the ring for its
    /// dimensions (keeping the newest samples that fit) and logs the change.
    pub fn reconfigure(&mut self, controller: &ControlLaw, change: ConfigChange) {
        let (capacity, arena_bytes) = Self::size_for(self.seconds, controller);
        if (capacity, arena_bytes) != (self.capacity, self.arena.len()) {
            let old_arena = std::mem::replace(&mut self.arena, written_through(arena_bytes));
            let old_slots = std::mem::replace(&mut self.slots, written_through_index(capacity));
            self.capacity = capacity;
            // Pushed again oldest first, so that the newest stay; `pushed` counts on.
            let pushed = self.pushed;
            for slot in old_slots {
                self.push(
                    &old_arena[slot.measurement()],
                    slot.received_ns,
                    &old_arena[slot.command()],
                    slot.sent_ns,
                );
            }
            self.pushed = pushed;
        }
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

    /// Logs an answered sample: the Measurement's payload as it arrived and the Command
    /// as encoded for sending. Copies them into the arena, dropping the oldest samples
    /// to make room; allocates nothing. A sample larger than the whole arena (a padded
    /// payload far over the session's dimensions) is not recorded.
    pub fn push(&mut self, measurement: &[u8], received_ns: u64, command: &[u8], sent_ns: u64) {
        let need = measurement.len() + command.len();
        let (Ok(measurement_len), Ok(command_len)) = (u32::try_from(measurement.len()), u32::try_from(command.len()))
        else {
            return;
        };
        if self.capacity == 0 || need > self.arena.len() {
            return;
        }
        let start = self.make_room(need);
        self.arena[start..start + measurement.len()].copy_from_slice(measurement);
        self.arena[start + measurement.len()..start + need].copy_from_slice(command);
        // A sample that arrived while a change was applied, and was answered after it,
        // is logged at the change's time, so that the log's order is the order of the
        // session's steps and changes.
        let received_ns = match self.configs.back() {
            Some(change) => received_ns.max(change.at_ns),
            None => received_ns,
        };
        self.slots.push_back(Slot {
            start,
            measurement_len,
            command_len,
            received_ns,
            sent_ns,
        });
        self.pushed += 1;
    }

    /// Drops the oldest samples until `need` contiguous bytes are free after the
    /// newest (or, wrapping, at the arena's start) and a slot is free; returns where
    /// they start. `need` is at most the arena's length.
    fn make_room(&mut self, need: usize) -> usize {
        loop {
            let (Some(oldest), Some(newest)) = (self.slots.front(), self.slots.back()) else {
                return 0;
            };
            if self.slots.len() < self.capacity {
                let (head, tail) = (oldest.start, newest.end());
                if newest.start >= oldest.start {
                    // Unwrapped: the samples fill [head, tail).
                    if self.arena.len() - tail >= need {
                        return tail;
                    }
                    if head >= need {
                        return 0;
                    }
                } else if head - tail >= need {
                    // Wrapped: the samples fill [head, end) and [0, tail).
                    return tail;
                }
            }
            self.slots.pop_front();
            self.forget_changes_before_oldest();
        }
    }

    /// Drops the changes older than the oldest sample, but the one in effect at it.
    fn forget_changes_before_oldest(&mut self) {
        let Some(oldest) = self.slots.front().map(|slot| slot.received_ns) else {
            return;
        };
        while self.configs.len() > 1 && self.configs[1].at_ns <= oldest {
            self.configs.pop_front();
        }
    }

    /// The samples from index `from` on (indices count every sample ever pushed), at
    /// most `most` of them, evenly spread, as a [`Snapshot`] of their bytes, cheap to
    /// take under the session's lock ([`Snapshot::steps`] decodes them after); and the
    /// index after the newest.
    pub fn since(&self, from: u64, most: usize) -> (Snapshot, u64) {
        let oldest = self.pushed - self.slots.len() as u64;
        let skip = usize::try_from(from.saturating_sub(oldest)).unwrap_or(usize::MAX);
        let fresh = self.slots.len().saturating_sub(skip);
        let stride = fresh.div_ceil(most.max(1)).max(1);
        // The newest sample is always among them, so that a plot ends where the session is.
        let mut picked: Vec<&Slot> = (0..fresh)
            .rev()
            .step_by(stride)
            .take(most)
            .map(|offset| &self.slots[skip + offset])
            .collect();
        picked.reverse();
        (self.copy_of(picked.into_iter(), Vec::new()), self.pushed)
    }

    /// What the recording holds: the samples' bytes and the changes copied. Cheap
    /// enough to take under the session's lock (one copy of the bytes in use);
    /// [`Snapshot::recording`] decodes them after.
    pub fn snapshot(&self) -> Snapshot {
        self.copy_of(self.slots.iter(), self.configs.iter().cloned().collect())
    }

    /// A snapshot of the bytes of `slots`, with `configs`.
    fn copy_of<'a>(
        &self,
        slots: impl Iterator<Item = &'a Slot> + Clone,
        configs: Vec<Stamped<ConfigEvent>>,
    ) -> Snapshot {
        let mut bytes = Vec::with_capacity(slots.clone().map(|slot| slot.end() - slot.start).sum());
        let slots = slots
            .map(|slot| {
                let start = bytes.len();
                bytes.extend_from_slice(&self.arena[slot.start..slot.end()]);
                Slot { start, ..*slot }
            })
            .collect();
        Snapshot { bytes, slots, configs }
    }
}

/// An arena of `len` bytes, every page written, so that filling it later does not
/// fault pages in on the step's thread.
fn written_through(len: usize) -> Vec<u8> {
    // A non-zero fill: a zeroed allocation may map untouched pages lazily.
    vec![0xA5; len]
}

/// An empty index with room for `capacity` slots, every page of it written.
fn written_through_index(capacity: usize) -> VecDeque<Slot> {
    let blank = Slot {
        start: 0,
        measurement_len: 0,
        command_len: 0,
        received_ns: 0,
        sent_ns: 0,
    };
    let mut slots = VecDeque::with_capacity(capacity);
    slots.extend(std::iter::repeat_n(blank, capacity));
    slots.clear();
    slots
}

/// A ring's contents at one moment.
#[derive(Debug)]
pub struct Snapshot {
    bytes: Vec<u8>,
    slots: Vec<Slot>,
    configs: Vec<Stamped<ConfigEvent>>,
}

impl Snapshot {
    /// The session's recording.
    pub fn recording(self) -> Recording {
        Recording {
            steps: self.steps(),
            configs: self.configs,
            ..Recording::default()
        }
    }

    /// The samples, decoded, oldest first.
    pub fn steps(&self) -> Vec<RecordedStep> {
        self.slots.iter().filter_map(|slot| slot.decode(&self.bytes)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::counting_allocator::allocations;
    use zmpc_control::SessionController;
    use zmpc_proto::encode_json;

    fn controller() -> ControlLaw {
        ControlLaw::new(&SessionConfig::default()).expect("paper's controller")
    }

    fn step(recorder: &mut Recorder, seq: u64) {
        let mut session = SessionController::new(controller()).expect("session");
        let measurement = Measurement::new(seq, vec![0.0, 0.0, 0.01, 0.0], 0.0);
        let command = session.answer(&measurement).expect("answer").command;
        recorder.push(
            &encode_json(&measurement),
            seq * 10,
            &encode_json(&command),
            seq * 10 + 1,
        );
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
        assert_eq!(recording.steps[0].sent_ns, 4001);
        assert_eq!(recording.steps[599].command.as_ref().expect("command").seq, 999);
        assert_eq!(recording.configs.len(), 1, "the configure in effect stays");
        let (live, next) = recorder.since(990, 25);
        let live = live.steps();
        assert_eq!(next, 1000);
        assert_eq!(
            live.iter().map(|s| s.measurement.seq).collect::<Vec<_>>(),
            (990..1000).collect::<Vec<_>>()
        );
        // Decimated: at most 25, evenly, ending at the newest.
        let live = recorder.since(0, 25).0.steps();
        assert_eq!(live.len(), 25);
        assert_eq!(live.last().expect("newest").measurement.seq, 999);
        assert_eq!(live[0].measurement.seq, 999 - 24 * 24);
        assert!(recorder.since(1000, 25).0.steps().is_empty());
    }

    /// Samples of every size, wrapping around the arena many times: the ring always
    /// holds the newest samples, oldest first, each with its own bytes, and as many as
    /// fit. Checked against a model that keeps every sample.
    #[test]
    fn the_arena_wraps_and_keeps_the_newest_samples_whole() {
        let mut recorder = Recorder::new(60.0, &controller(), ConfigChange::Configure);
        let arena = recorder.arena.len();
        let mut sizes = Vec::new();
        for seq in 0..3_000u64 {
            // Sizes from 2 bytes to a tenth of the arena, pseudo-randomly.
            let size = 2 + (seq.wrapping_mul(2_654_435_761) % (arena as u64 / 10)) as usize;
            let byte = (seq % 251) as u8;
            let measurement = vec![byte; size / 2];
            let command = vec![byte.wrapping_add(1); size - size / 2];
            recorder.push(&measurement, seq, &command, seq + 1);
            sizes.push(size);
            let held = recorder.slots.len();
            assert!(held >= 1 && held <= recorder.capacity);
            assert!(recorder.slots.iter().map(|slot| slot.end() - slot.start).sum::<usize>() <= arena);
            // The samples held are the newest, in order, and nothing older would fit too.
            let first = seq + 1 - held as u64;
            for (slot, index) in recorder.slots.iter().zip(first..) {
                assert_eq!(slot.sent_ns, index + 1);
                assert_eq!(slot.end() - slot.start, sizes[index as usize]);
                let b = (index % 251) as u8;
                assert!(recorder.arena[slot.measurement()].iter().all(|v| *v == b));
                assert!(recorder.arena[slot.command()].iter().all(|v| *v == b.wrapping_add(1)));
            }
            // What is left free is less than the next older sample needed: the tail
            // wasted at a wrap and the gap before the oldest are each under the
            // largest sample.
            if first > 0 && held < recorder.capacity {
                let with_one_more: usize = sizes[first as usize - 1..].iter().sum();
                let largest = 2 + arena / 10;
                assert!(
                    with_one_more + 2 * largest > arena,
                    "seq {seq}: {held} samples held in an arena of {arena}"
                );
            }
        }
        assert_eq!(recorder.pushed, 3_000);
    }

    #[test]
    fn a_sample_larger_than_the_arena_is_not_recorded() {
        let mut recorder = Recorder::new(60.0, &controller(), ConfigChange::Configure);
        step(&mut recorder, 1);
        let huge = vec![b' '; recorder.arena.len()];
        recorder.push(&huge, 2, b"{}", 3);
        let recording = recorder.snapshot().recording();
        assert_eq!(recording.steps.len(), 1);
        assert_eq!(recording.steps[0].measurement.seq, 1);
    }

    #[test]
    fn a_resized_ring_keeps_its_newest_samples() {
        let mut recorder = Recorder::new(60.0, &controller(), ConfigChange::Configure);
        for seq in 0..1000 {
            step(&mut recorder, seq);
        }
        let smaller = ControlLaw::new(&SessionConfig {
            ts: 0.2,
            ..SessionConfig::default()
        })
        .expect("controller");
        recorder.reconfigure(&smaller, ConfigChange::Configure);
        assert_eq!(recorder.capacity, 300);
        let recording = recorder.snapshot().recording();
        let seqs: Vec<u64> = recording.steps.iter().map(|s| s.measurement.seq).collect();
        assert_eq!(seqs, (700..1000).collect::<Vec<_>>());
        assert_eq!(recorder.since(0, 1).1, 1000, "indices count on");
    }

    #[test]
    fn the_bounds_of_docs_recording_md() {
        let config = |json: &str| ControlLaw::new(&serde_json::from_str(json).expect("config")).expect("controller");
        let paper = config("{}");
        let lab = config(r#"{"ts": 0.02, "np": 100, "nc": 5}"#);
        let largest = config(
            r#"{"np": 300, "nc": 100, "ts": 0.01, "rw": 1.0,
                "constraints": {"u": [-40, 40], "du": [-10, 10], "states": [{"index": 2, "min": -0.2, "max": 0.2}]}}"#,
        );
        let ring = |controller: &ControlLaw| Recorder::footprint_for(60.0, controller);
        // The paper's: about 1.2 KB a sample, 0.7 MB for 600.
        assert!((1000..1400).contains(&sample_bytes(&paper)), "{}", sample_bytes(&paper));
        assert!((600_000..840_000).contains(&ring(&paper)), "{}", ring(&paper));
        // The 50 Hz lab cart: about 1.3 KB, 3.9 MB for 3000.
        assert!((1100..1500).contains(&sample_bytes(&lab)), "{}", sample_bytes(&lab));
        assert!((3_300_000..4_500_000).contains(&ring(&lab)), "{}", ring(&lab));
        // The largest: capped at 16 MiB.
        assert!(
            (10_000..20_000).contains(&sample_bytes(&largest)),
            "{}",
            sample_bytes(&largest)
        );
        assert!(ring(&largest) <= MAX_RECORDING_BYTES && ring(&largest) > MAX_RECORDING_BYTES - sample_bytes(&largest));
        // A real sample of the paper's fits its share of the arena several times over.
        let mut session = SessionController::new(controller()).expect("session");
        let measurement = Measurement::new(1, vec![0.123_456_789, -1.0e-7, 0.5, 3.0], 1.0);
        let mut command = session.answer(&measurement).expect("answer").command;
        command.server = Some("f".repeat(32));
        let real = encode_json(&measurement).len() + encode_json(&command).len();
        assert!(3 * real < sample_bytes(&paper), "{real} bytes a sample");
    }

    #[test]
    fn no_span_is_no_ring() {
        let mut recorder = Recorder::new(0.0, &controller(), ConfigChange::Configure);
        step(&mut recorder, 1);
        assert_eq!(recorder.footprint_bytes(), 0);
        assert!(recorder.snapshot().recording().steps.is_empty());
    }

    /// This thread's minor page faults so far (field 10 of /proc/thread-self/stat).
    fn minor_faults() -> u64 {
        let stat = std::fs::read_to_string("/proc/thread-self/stat").expect("/proc/thread-self/stat");
        // The command name (field 2) may hold spaces; the fields after it do not.
        let after_name = &stat[stat.rfind(')').expect("stat's command name") + 2..];
        after_name
            .split(' ')
            .nth(7)
            .expect("field 10")
            .parse()
            .expect("a count")
    }

    /// Recording a step allocates nothing and faults no page in, while the ring fills
    /// and once it is full: the arena and the index are allocated and written through
    /// when the ring is made. The counting allocator counts this thread's allocations
    /// only; the page faults are this thread's minor faults from /proc/thread-self/stat.
    #[test]
    fn recording_a_step_neither_allocates_nor_faults_a_page_in() {
        // The paper's cart at 100 Hz: 6000 samples of about 1.2 KB, about 1700 pages.
        let config = SessionConfig {
            ts: 0.01,
            ..SessionConfig::default()
        };
        let controller = ControlLaw::new(&config).expect("valid");
        let mut session = SessionController::new(controller.clone()).expect("session");
        // Real payloads of the session, encoded before counting.
        let samples: Vec<(Vec<u8>, Vec<u8>)> = (1..=500)
            .map(|seq| {
                let measurement = Measurement::new(seq, vec![0.01 * seq as f64, 0.0, 0.02, -0.1], 1.0);
                let mut command = session.answer(&measurement).expect("answer").command;
                command.server = Some("0123456789abcdef0123456789abcdef".to_string());
                (encode_json(&measurement), encode_json(&command))
            })
            .collect();
        let mut recorder = Recorder::new(60.0, &controller, ConfigChange::Configure);
        let footprint = recorder.footprint_bytes();
        assert!(footprint > 6_000_000, "{footprint} bytes");

        // Filling (6000 samples), then full (another 12 000), counted apart.
        for phase in ["filling", "full"] {
            let pushes = if phase == "filling" { 6000 } else { 12_000 };
            // Reading /proc allocates: the faults are read outside the counted span.
            let faults_before = minor_faults();
            let allocations_before = allocations();
            for i in 0..pushes {
                let (measurement, command) = &samples[i % samples.len()];
                recorder.push(measurement, i as u64, command, i as u64 + 1);
            }
            let allocated = allocations() - allocations_before;
            let faulted = minor_faults() - faults_before;
            assert_eq!(allocated, 0, "{phase}: {allocated} allocations in {pushes} pushes");
            // Reading /proc may fault a page or two of its own; an arena faulted in as it
            // fills would take hundreds.
            assert!(faulted < 20, "{phase}: {faulted} page faults in {pushes} pushes");
        }
        let recording = recorder.snapshot().recording();
        assert_eq!(recording.steps.len(), 6000);
        assert_eq!(recording.steps[5999].sent_ns, 12_000);
    }
}
