//! `SessionController::footprint_bytes`, the estimate a host budgets memory with, is
//! checked against the heap bytes that building the session controller leaves
//! allocated, from the paper's session to the largest one the limits accept.
//!
//! A counting global allocator keeps the net bytes allocated by this thread only, so
//! tests running on other threads do not disturb the count.
#![allow(unsafe_code)]

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use zmpc_control::{ControlLaw, SessionController, SimulatedPlant};
use zmpc_proto::limits::{MAX_CONSTRAINT_ROWS, MAX_LEAD, MAX_NC};
use zmpc_proto::{Bounds, Constraints, Measurement, SessionConfig, SolverKind, StateBound};

struct CountingAllocator;

thread_local! {
    static LIVE_BYTES: Cell<isize> = const { Cell::new(0) };
}

fn count(delta: isize) {
    LIVE_BYTES.with(|live| live.set(live.get() + delta));
}

// SAFETY: every call is forwarded unchanged to the system allocator; the counter is a
// const-initialised thread-local without a destructor, so touching it never allocates.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size() as isize);
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        count(-(layout.size() as isize));
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size as isize - layout.size() as isize);
        // SAFETY: forwarded with the caller's arguments.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn live_bytes() -> isize {
    LIVE_BYTES.with(Cell::get)
}

/// The heap bytes a session controller holds once built and once its history of plans
/// is full, and its estimate. The session drives its plant (simulated, from near the
/// upright) towards a 1 m set point: a real-time iteration steps towards a plant that
/// follows its forces, and one that stays put would make it diverge.
fn measured_and_estimated(config: &SessionConfig) -> (usize, usize) {
    let plant = SimulatedPlant::new(&config.plant).expect("valid");
    let mut state = vec![0.01, 0.0, 0.01, 0.0];
    let before = live_bytes();
    let mut session = SessionController::new(ControlLaw::new(config).expect("valid")).expect("valid");
    let mut last = None;
    for seq in 1..=u64::from(MAX_LEAD) + 10 {
        let measurement = match config.estimator {
            Some(_) => Measurement::of_measured(seq, vec![state[0], state[2]], 1.0),
            None => Measurement::new(seq, state.clone(), 1.0),
        };
        let command = session.answer(&measurement).expect("answered").command;
        plant.advance(&mut state, &command.u, config.ts, 10);
        last = Some(command);
        session.prepare();
    }
    // The last Command is kept by the session; the one returned here is a copy.
    drop(last);
    let held = live_bytes() - before;
    let estimate = session.footprint_bytes();
    drop(session);
    (usize::try_from(held).expect("positive"), estimate)
}

fn config(np: usize, nc: usize, angle_bound: bool, kind: SolverKind) -> SessionConfig {
    let mut config = SessionConfig {
        np,
        nc,
        // Over a long horizon the pendulum's unstable mode grows too large to predict at
        // the paper's ts: a shorter sample keeps ΦᵀΦ + rw·I finite and well-conditioned.
        ts: if np > 20 { 0.01 } else { SessionConfig::default().ts },
        rw: Some(if nc > 3 { 1.0 } else { SessionConfig::DEFAULT_RW }),
        constraints: Constraints {
            u: Some(Bounds { min: -40.0, max: 40.0 }.into()),
            du: Some(Bounds { min: -10.0, max: 10.0 }.into()),
            states: if angle_bound {
                vec![StateBound::state(2, -0.2, 0.2)]
            } else {
                Vec::new()
            },
            path: Vec::new(),
        },
        ..SessionConfig::default()
    };
    config.solver.kind = kind;
    config
}

/// paper-bounded with a soft angle bound and a Kalman filter on x and θ.
fn soft_and_estimated() -> SessionConfig {
    let mut config = config(20, 3, true, SolverKind::ActiveSet);
    config.constraints.states[0].soft = Some(zmpc_proto::SoftPenalty::default());
    config.estimator = Some(common::kalman_on_x_and_theta());
    config
}

#[test]
fn the_estimate_is_within_a_tenth_of_the_bytes_held() {
    // The largest accepted QP: 4·nc input rows and 2·np angle rows fill every row.
    let largest_np = (MAX_CONSTRAINT_ROWS - 4 * MAX_NC) / 2;
    let cases = [
        (SessionConfig::default(), "the paper's session"),
        (config(20, 3, true, SolverKind::Hildreth), "paper-bounded, Hildreth"),
        (config(20, 3, true, SolverKind::ActiveSet), "paper-bounded, active set"),
        (config(200, 20, true, SolverKind::ActiveSet), "np 200, nc 20"),
        (soft_and_estimated(), "soft angle bound, estimator"),
        (
            config(largest_np, MAX_NC, true, SolverKind::Hildreth),
            "the largest accepted",
        ),
        (
            config(largest_np, MAX_NC, true, SolverKind::ActiveSet),
            "the largest accepted, active set",
        ),
        (
            serde_json::from_str(r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}}"#).expect("config"),
            "nonlinear, the swing-up's defaults",
        ),
        (
            serde_json::from_str(
                r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}, "estimator": {"kind": "kalman", "measured": [0, 2]}}"#,
            )
            .expect("config"),
            "nonlinear, extended Kalman filter",
        ),
        (
            serde_json::from_str(
                r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {"horizon": 50},
                    "constraints": {"u": [-40, 40], "states": [{"index": 0, "min": -0.8, "max": 0.8, "soft": {}},
                                                          {"index": 2, "min": -7, "max": 7}]}}"#,
            )
            .expect("config"),
            "nonlinear, horizon 50, two bounds",
        ),
    ];
    for (config, name) in cases {
        let (held, estimate) = measured_and_estimated(&config);
        let ratio = estimate as f64 / held as f64;
        println!("{name:34} held {held:>10} B, estimated {estimate:>10} B, ratio {ratio:.3}");
        assert!(
            (0.9..=1.1).contains(&ratio),
            "{name}: held {held} B, estimated {estimate} B"
        );
    }
}

#[test]
fn the_largest_session_costs_about_ten_megabytes() {
    let largest_np = (MAX_CONSTRAINT_ROWS - 4 * MAX_NC) / 2;
    let (held, estimate) = measured_and_estimated(&config(largest_np, MAX_NC, true, SolverKind::Hildreth));
    assert!((8_000_000..16_000_000).contains(&held), "held {held} B");
    assert!((8_000_000..16_000_000).contains(&estimate), "estimated {estimate} B");
}
