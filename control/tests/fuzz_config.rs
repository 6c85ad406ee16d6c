//! Fuzzing configuration validation: any decodable configuration either builds a
//! controller whose first step is finite, or is refused with a field error; nothing
//! panics. Horizons are drawn up to the documented limits.
//!
//! For a long run (10⁵ cases): `PROPTEST_CASES=100000 cargo test --release -p zmpc-control --test fuzz_config`

use std::cell::Cell;

use proptest::prelude::*;
use proptest::test_runner::TestRunner;
use zmpc_control::{ConfigError, Controller, Reference};
use zmpc_proto::{Bounds, Constraints, Plant, SessionConfig, SolverKind, StateBound, StateSpace};

fn number() -> impl Strategy<Value = f64> {
    prop_oneof![4 => -5.0..5.0f64, 1 => any::<f64>(), 1 => Just(0.0), 1 => Just(f64::NAN), 1 => Just(1e308)]
}

fn bounds() -> impl Strategy<Value = Option<Bounds>> {
    let ordered = (-20.0..20.0f64, 0.0..20.0f64).prop_map(|(min, width)| Bounds { min, max: min + width });
    let wild = (number(), number()).prop_map(|(min, max)| Bounds { min, max });
    prop::option::of(prop_oneof![3 => ordered, 1 => wild])
}

fn plant() -> impl Strategy<Value = Plant> {
    prop_oneof![
        4 => Just(Plant::default()),
        1 => (1usize..5).prop_flat_map(|n| {
            (
                prop::collection::vec(prop::collection::vec(number(), n..=n), n..=n),
                prop::collection::vec(prop::collection::vec(number(), 1..=2), 0..=n + 1),
                prop::collection::vec(prop::collection::vec(number(), n..=n), 0..3),
                any::<bool>(),
            )
                .prop_map(|(a, b, c, discrete)| Plant::StateSpace(StateSpace { a, b, c, discrete }))
        }),
    ]
}

fn config() -> impl Strategy<Value = SessionConfig> {
    (
        plant(),
        prop_oneof![3 => Just(0.1), 1 => number()],
        prop_oneof![3 => 1usize..60, 1 => 0usize..1100],
        prop_oneof![3 => 1usize..4, 1 => 0usize..120],
        prop_oneof![3 => Just(0.001), 1 => number()],
        (
            bounds(),
            bounds(),
            prop::collection::vec((0usize..5, -2.0..0.0f64, 0.0..2.0f64, any::<bool>()), 0..3),
        ),
        (
            any::<bool>(),
            prop_oneof![3 => Just(38usize), 1 => 0usize..200],
            prop_oneof![3 => Just(1e-7), 1 => number()],
        ),
    )
        .prop_map(
            |(plant, ts, np, nc, rw, (u, du, states), (active_set, max_iterations, tolerance))| {
                let mut config = SessionConfig {
                    plant,
                    ts,
                    np,
                    nc,
                    rw: Some(rw),
                    constraints: Constraints {
                        u: u.map(Into::into),
                        du: du.map(Into::into),
                        states: states
                            .into_iter()
                            .map(|(index, min, max, output)| {
                                if output {
                                    StateBound::output(index, min, max)
                                } else {
                                    StateBound::state(index, min, max)
                                }
                            })
                            .collect(),
                        path: Vec::new(),
                    },
                    ..SessionConfig::default()
                };
                config.solver.kind = if active_set {
                    SolverKind::ActiveSet
                } else {
                    SolverKind::Hildreth
                };
                config.solver.max_iterations = max_iterations;
                config.solver.tolerance = tolerance;
                config
            },
        )
}

/// `PROPTEST_CASES` when set (long runs), else `default` (CI).
fn cases(default: u32) -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|value| value.parse().ok())
        .unwrap_or(default)
}

#[test]
fn validation_never_panics() {
    let mut runner = TestRunner::new(ProptestConfig {
        failure_persistence: None,
        ..ProptestConfig::with_cases(cases(300))
    });
    let (accepted, refused) = (Cell::new(0u32), Cell::new(0u32));
    runner
        .run(&config(), |config| {
            match Controller::new(&config) {
                Ok(mut controller) => {
                    accepted.set(accepted.get() + 1);
                    let state = vec![0.01; controller.n_states()];
                    if let Ok(output) = controller.step(&state, Reference::SetPoint(1.0), None) {
                        prop_assert!(output.u.iter().all(|u| u.is_finite()));
                    }
                }
                Err(ConfigError::Field { field, reason }) => {
                    refused.set(refused.get() + 1);
                    prop_assert!(!field.is_empty() && !reason.is_empty());
                }
            }
            Ok(())
        })
        .expect("no configuration panics or misbehaves");
    // Both outcomes are exercised, so the target explores more than the front door.
    assert!(
        accepted.get() * 10 >= cases(300),
        "accepted {} refused {}",
        accepted.get(),
        refused.get()
    );
    assert!(
        refused.get() * 10 >= cases(300),
        "accepted {} refused {}",
        accepted.get(),
        refused.get()
    );
}
