//! Property tests: whatever the input, `Controller::step` either returns a finite force
//! or refuses the input, and a refusal leaves the controller untouched; the same holds
//! for `SessionController::answer`, the whole path from a Measurement to the Command the
//! server sends (seq rules, delay compensation by `lead`, the step after a gap).
//!
//! CI runs the default case counts; for a long run (10⁵ cases per property):
//! `PROPTEST_CASES=100000 cargo test --release -p zmpc-control --test properties`

mod common;

use proptest::prelude::*;
use zmpc_control::{Controller, Reference, SessionController};
use zmpc_proto::{Command, Constraints, Measurement, ReferenceValue, SessionConfig, SolverKind};

fn any_number() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -10.0..10.0f64,
        1 => any::<f64>(),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(-1e300),
    ]
}

fn controllers() -> Vec<Controller> {
    let bounded = Constraints::paper_bounded();
    [Constraints::default(), Constraints::paper(), bounded]
        .into_iter()
        .flat_map(|constraints| [SolverKind::Hildreth, SolverKind::ActiveSet].map(|kind| (constraints.clone(), kind)))
        .map(|(constraints, kind)| {
            let mut config = SessionConfig {
                constraints,
                ..SessionConfig::default()
            };
            config.solver.kind = kind;
            Controller::new(&config).expect("valid")
        })
        .collect()
}

/// `PROPTEST_CASES` when set (long runs), else `default` (CI).
fn cases(default: u32) -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|value| value.parse().ok())
        .unwrap_or(default)
}

fn all_finite(command: &Command) -> bool {
    [command.cost, command.violation]
        .iter()
        .chain(&command.u)
        .chain(&command.du)
        .chain(&command.u_plan)
        .chain(command.state_estimate.iter().flatten())
        .chain(&command.slack)
        .all(|value| value.is_finite())
}

/// A Measurement with any state, reference, applied force and lead, and a seq that
/// repeats, goes back, follows or jumps.
fn measurements() -> impl Strategy<Value = Vec<Measurement>> {
    let one = (
        prop_oneof![3 => Just(1u64), 1 => Just(0u64), 1 => 2u64..6, 1 => Just(u64::MAX / 2)],
        prop::collection::vec(any_number(), 3..=5),
        prop_oneof![
            any_number().prop_map(ReferenceValue::SetPoint),
            prop::collection::vec(any_number(), 19..=21).prop_map(ReferenceValue::List),
        ],
        prop::option::of(prop::collection::vec(any_number(), 1..=2)),
        prop::option::of(prop_oneof![4 => 0u32..=4, 1 => 5u32..=60]),
    );
    prop::collection::vec(one, 1..12).prop_map(|steps| {
        let mut seq = 0u64;
        steps
            .into_iter()
            .map(|(advance, state, reference, u_applied, lead)| {
                seq = match advance {
                    0 => seq.saturating_sub(1),
                    _ => seq.saturating_add(advance),
                };
                Measurement {
                    seq,
                    t: None,
                    state,
                    measured: None,
                    reference,
                    u_applied,
                    lead,
                }
            })
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases(512)))]

    #[test]
    fn no_command_leaving_a_session_holds_a_non_finite_number(measurements in measurements()) {
        for controller in controllers() {
            let mut session = SessionController::new(controller).expect("session");
            for measurement in &measurements {
                let before = session.clone();
                match session.answer(measurement) {
                    Ok(answer) => prop_assert!(all_finite(&answer.command), "{:?}", answer.command),
                    Err(_) => {
                        // Untouched: the next good Measurement gets the same force either way.
                        prop_assert_eq!(session.last_command(), before.last_command());
                        let probe = Measurement {
                            seq: measurement.seq.max(before.last_command().map_or(0, |c| c.seq)).saturating_add(1),
                            t: None,
                            state: vec![0.01, 0.0, 0.02, 0.0],
                            measured: None,
                            reference: ReferenceValue::SetPoint(1.0),
                            u_applied: None,
                            lead: Some(1),
                        };
                        let (mut refused, mut untouched) = (session.clone(), before);
                        let a = refused.answer(&probe).map(|answer| answer.command.u[0].to_bits());
                        let b = untouched.answer(&probe).map(|answer| answer.command.u[0].to_bits());
                        prop_assert_eq!(a, b);
                    }
                }
            }
        }
    }

    #[test]
    fn step_never_returns_a_non_finite_force(
        states in prop::collection::vec(prop::collection::vec(any_number(), 3..=5), 1..6),
        references in prop::collection::vec(any_number(), 6),
        applied in prop::collection::vec(prop::option::of(any_number()), 6),
        preview_len in 19usize..=21,
    ) {
        for mut controller in controllers() {
            for (i, state) in states.iter().enumerate() {
                let preview = vec![references[i]; preview_len];
                let reference = if i % 2 == 0 { Reference::SetPoint(references[i]) } else { Reference::Preview(&preview) };
                let before_u = controller.previous_u()[0];
                let applied_input = applied[i].map(|u| [u]);
                match controller.step(state, reference, applied_input.as_ref().map(|u| &u[..])) {
                    Ok(output) => {
                        prop_assert!(output.u.iter().all(|u| u.is_finite()) && output.cost.is_finite());
                        prop_assert!(output.u_plan.iter().all(|u| u.is_finite()));
                        prop_assert!(output.delta_u.iter().all(|du| du.is_finite()) && output.violation.is_finite());
                    }
                    Err(_) => prop_assert_eq!(controller.previous_u()[0].to_bits(), before_u.to_bits()),
                }
            }
        }
    }
}

/// Found by CI's property run: a finite state of −1e300 with a set-point near 1e305
/// overflows g and the solver's ΔU to ±∞. Clamped to the bounds that ΔU once left as a
/// force of −10 N with a violation of ∞; the step refuses it, and the controller keeps its
/// memory.
#[test]
fn an_overflowing_solve_is_refused_not_clamped_to_a_bound() {
    for mut controller in controllers() {
        let solver = format!("{:?}", controller.config().solver.kind);
        let result = controller
            .step(
                &[0.0, 0.0, -1e300, -1e300],
                Reference::SetPoint(8.769284613924752e304),
                None,
            )
            .map(|output| (output.u.to_vec(), output.violation));
        assert_eq!(result, Err(zmpc_control::StepError::NonFiniteResult), "{solver}");
        assert_eq!(controller.previous_u(), &[0.0], "{solver}");
    }
}
