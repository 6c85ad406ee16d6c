//! Recording a step allocates nothing and faults no page in, while the ring fills and
//! once it is full: the arena and the index are allocated and written through when the
//! ring is made.
//!
//! A counting global allocator counts the allocations made by this thread only; the
//! page faults are this thread's minor faults from /proc/thread-self/stat.

#[path = "../../control/tests/common/counting_allocator.rs"]
mod counting_allocator;

use counting_allocator::allocations;
use zmpc_control::{Controller, SessionController};
use zmpc_proto::{ConfigChange, Measurement, SessionConfig, encode_json};
use zmpc_server::recorder::Recorder;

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

#[test]
fn recording_a_step_neither_allocates_nor_faults_a_page_in() {
    // The paper's cart at 100 Hz: 6000 samples of about 1.2 KB, about 1700 pages.
    let config = SessionConfig {
        ts: 0.01,
        ..SessionConfig::default()
    };
    let controller = Controller::new(&config).expect("valid");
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
