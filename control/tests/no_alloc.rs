//! `Controller::step` performs no heap allocation, for each kind of constraint set, soft
//! bounds included, and neither does the estimators' update.
//!
//! A counting global allocator counts the allocations made by this thread only, so
//! tests running on other threads do not disturb the count.
mod common;
#[path = "common/counting_allocator.rs"]
mod counting_allocator;

use counting_allocator::allocations;
use zmpc_control::{Controller, Estimator, Reference, SimulatedPlant};
use zmpc_proto::{Constraints, SessionConfig, SoftPenalty, SolverKind};

#[test]
fn step_does_not_allocate() {
    let bounded = Constraints::paper_bounded();
    let mut soft = Constraints::paper_bounded();
    for bound in &mut soft.states {
        bound.soft = Some(SoftPenalty::default());
    }
    let cases = [Constraints::default(), Constraints::paper(), bounded, soft]
        .into_iter()
        .flat_map(|constraints| [SolverKind::Hildreth, SolverKind::ActiveSet].map(|kind| (constraints.clone(), kind)));
    for (constraints, kind) in cases {
        let mut config = SessionConfig {
            constraints,
            ..SessionConfig::default()
        };
        config.solver.kind = kind;
        let mut controller = Controller::new(&config).expect("valid");
        let plant = SimulatedPlant::new(&config.plant).expect("valid");
        let mut state = vec![0.0; 4];
        let preview = vec![1.0; config.np];
        let mut statuses = std::collections::HashSet::new();
        for k in 0..120 {
            let before = allocations();
            let output = if k % 2 == 0 {
                controller.step(&state, Reference::SetPoint(if k >= 10 { 1.0 } else { 0.0 }), None)
            } else {
                controller.step(
                    &state,
                    Reference::Preview(&preview),
                    Some(&[0.0][..]).filter(|_| k % 3 == 0),
                )
            }
            .expect("step");
            let (u, status) = (output.u[0], output.status);
            assert_eq!(allocations() - before, 0, "step {k} allocated ({status})");
            statuses.insert(status);
            plant.advance(&mut state, &[u], config.ts, 10);
        }
        assert!(!statuses.is_empty());
    }
}

#[test]
fn the_estimator_update_does_not_allocate() {
    let controller = Controller::new(&SessionConfig::default()).expect("valid");
    let (am, bm) = controller.discrete_model();
    let config = common::kalman_on_x_and_theta();
    let mut estimator = Estimator::new(am, bm, &SessionConfig::default().plant, &config).expect("valid");
    let before = allocations();
    estimator.initialise(&[0.0, 0.01]);
    estimator.commit();
    for k in 0..100 {
        assert!(estimator.resume());
        estimator.predict(&[0.5]);
        let x = estimator.correct(&[0.001 * k as f64, 0.01]);
        assert!(x.iter().all(|x| x.is_finite()));
        estimator.commit();
    }
    assert_eq!(allocations() - before, 0, "the estimator allocated");
}

/// Nor does the extended filter of a nonlinear session, predicting through the RK4 map.
#[test]
fn the_extended_filter_update_does_not_allocate() {
    let config: SessionConfig =
        serde_json::from_str(r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}}"#).expect("config");
    let law = zmpc_control::ControlLaw::new(&config).expect("valid");
    let mut estimator = law.estimator(&common::kalman_on_x_and_theta()).expect("valid");
    let before = allocations();
    estimator.initialise(&[0.0, std::f64::consts::PI]);
    estimator.commit();
    for k in 0..100 {
        assert!(estimator.resume());
        estimator.predict(&[10.0]);
        let x = estimator.correct(&[0.001 * k as f64, std::f64::consts::PI - 0.01 * k as f64]);
        assert!(x.iter().all(|x| x.is_finite()));
        estimator.commit();
    }
    assert_eq!(allocations() - before, 0, "the extended filter allocated");
}

/// A nonlinear session's feedback phase allocates nothing over a whole swing-up (active
/// force and track bounds included), on the condensed QP and on the stage-wise one.
/// The condensed preparation, which runs after the Command has left, allocates only the
/// packing buffers of the three matrix products it hands to nalgebra (matrixmultiply's),
/// the same number every sample; the stage-wise preparation allocates nothing.
#[test]
fn the_nonlinear_feedback_phase_does_not_allocate() {
    for (solver, preparation_limit) in [("active_set", 3), ("riccati", 0)] {
        let config: SessionConfig = serde_json::from_str(&format!(
            r#"{{"plant": {{"cart_pendulum": {{}}}}, "nonlinear": {{}}, "solver": {{"kind": "{solver}"}}}}"#
        ))
        .expect("config");
        let mut controller = zmpc_control::NonlinearController::new(&config).expect("valid");
        let plant = SimulatedPlant::new(&config.plant).expect("valid");
        let mut state = vec![0.0, 0.0, std::f64::consts::PI, 0.0];
        controller
            .step(&state, Reference::SetPoint(0.0), None)
            .expect("first step");
        let mut active_rows = 0;
        let mut preparation_allocations = std::collections::BTreeSet::new();
        for k in 1..100 {
            let before = allocations();
            controller.prepare();
            preparation_allocations.insert(allocations() - before);
            let before = allocations();
            let output = controller.step(&state, Reference::SetPoint(0.0), None).expect("step");
            let u = output.u[0];
            active_rows = active_rows.max(output.active.len());
            assert_eq!(
                allocations() - before,
                0,
                "{solver}: the feedback phase of sample {k} allocated"
            );
            plant.advance(&mut state, &[u], config.ts, 10);
        }
        assert!(active_rows > 0, "{solver}: the swing-up never met a bound");
        assert_eq!(
            preparation_allocations.len(),
            1,
            "{solver}: {preparation_allocations:?}"
        );
        assert!(
            preparation_allocations.iter().all(|&count| count <= preparation_limit),
            "{solver}: {preparation_allocations:?}"
        );
    }
}
