//! Property tests: whatever the input, `Controller::step` either returns a finite force
//! or refuses the input, and a refusal leaves the controller untouched.

mod common;

use proptest::prelude::*;
use zmpc_control::{Controller, Reference};
use zmpc_proto::{Constraints, SessionConfig, SolverKind};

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

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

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
                let before_u = controller.previous_u();
                match controller.step(state, reference, applied[i]) {
                    Ok(output) => {
                        prop_assert!(output.u.is_finite() && output.cost.is_finite());
                        prop_assert!(output.u_plan.iter().all(|u| u.is_finite()));
                        prop_assert!(output.delta_u.is_finite() && output.violation.is_finite());
                    }
                    Err(_) => prop_assert_eq!(controller.previous_u().to_bits(), before_u.to_bits()),
                }
            }
        }
    }
}
