//! The stage-wise QP solved by the Riccati interior-point method (`"solver": {"kind":
//! "riccati"}`) against the condensed QP of the active-set method, and the long
//! horizons that condensing cannot take.
use std::f64::consts::PI;

use zmpc_control::{NonlinearController, Reference, SimulatedPlant};
use zmpc_proto::{Plant, SessionConfig, SolveStatus};

/// The cart's nonlinear session with every default but the horizon and the solver.
fn cart(horizon: usize, solver: &str) -> SessionConfig {
    serde_json::from_str(&format!(
        r#"{{"plant": {{"cart_pendulum": {{}}}}, "nonlinear": {{"horizon": {horizon}}}, "solver": {{"kind": "{solver}"}}}}"#
    ))
    .expect("config")
}

/// Along the condensed controller's swing-up, the Riccati controller set to the same
/// iterate each sample solves the same QP: the same plan, to 1e-8 relative at N = 20
/// and 40. At N = 60 the condensed Hessian's condition number is 5e12 at the upright,
/// so the condensed solution itself is good to about κ·ε ≈ 5e-4 relative at worst (the
/// plans differ by up to 7.9e-6 here), and 1e-4 is asserted; the stage-wise solution
/// is checked there against the full-space KKT system at 1e-8 (`nonlinear::stagewise`'s
/// tests), so the difference is the condensed solution's.
#[test]
fn riccati_and_condensed_qps_agree_along_the_swing_up() {
    for (horizon, agreement) in [(20, 1e-8), (40, 1e-8), (60, 1e-4)] {
        let mut condensed = NonlinearController::new(&cart(horizon, "active_set")).expect("valid");
        let mut riccati = NonlinearController::new(&cart(horizon, "riccati")).expect("valid");
        let plant = SimulatedPlant::new(&Plant::default()).expect("plant");
        let mut state = vec![0.0, 0.0, PI, 0.0];
        let mut applied = vec![0.0];
        let (mut worst, mut active_rows, mut interior_iterations) = (0.0_f64, 0, 0);
        for sample in 0..80 {
            if sample > 0 {
                condensed.prepare();
                let (states, inputs) = condensed.iterate_nodes();
                assert!(riccati.set_iterate(states, inputs));
            }
            let theirs = condensed
                .step(&state, Reference::SetPoint(0.0), Some(&applied))
                .expect("condensed step");
            let (their_plan, their_status) = (theirs.u_plan.to_vec(), theirs.status);
            let ours = riccati
                .step(&state, Reference::SetPoint(0.0), Some(&applied))
                .expect("riccati step");
            // The interior-point method reports a solution with no active row as Optimal.
            let expected = match their_status {
                SolveStatus::Unconstrained => SolveStatus::Optimal,
                status => status,
            };
            assert_eq!(ours.status, expected, "N {horizon} sample {sample}");
            for (k, (a, b)) in ours.u_plan.iter().zip(&their_plan).enumerate() {
                let error = (a - b).abs() / (1.0 + b.abs());
                worst = worst.max(error);
                assert!(
                    error <= agreement,
                    "N {horizon} sample {sample}: u_{k} {a} vs the condensed {b}"
                );
            }
            active_rows += ours.active.len();
            interior_iterations += ours.qp_iterations;
            applied = vec![their_plan[0]];
            plant.advance(&mut state, &applied, 0.05, 10);
        }
        println!(
            "N = {horizon}: worst relative difference of the plans {worst:.1e}; {active_rows} active rows; {:.1} interior-point iterations a sample",
            interior_iterations as f64 / 80.0
        );
    }
}

/// At N = 150 (7.5 s), where the condensed Hessian is past any precision, the
/// real-time iteration on the stage-wise QP swings the cart up with no warning and no
/// refused step.
#[test]
fn a_swing_up_over_a_horizon_of_150_samples() {
    let config = cart(150, "riccati");
    let mut controller = NonlinearController::new(&config).expect("valid");
    assert_eq!(controller.info("t").warnings, Vec::<String>::new());
    let plant = SimulatedPlant::new(&Plant::default()).expect("plant");
    let mut state = vec![0.0, 0.0, PI, 0.0];
    let mut up_since = None;
    let mut largest_force = 0.0_f64;
    for sample in 0..200 {
        let step = controller
            .step(&state, Reference::SetPoint(0.0), None)
            .expect("no refused step");
        assert_eq!(step.status, SolveStatus::Optimal, "sample {sample}");
        assert!(step.u_plan.iter().all(|u| u.abs() <= 40.0 + 1e-9));
        let u = step.u[0];
        largest_force = largest_force.max(u.abs());
        controller.prepare();
        plant.advance(&mut state, &[u], config.ts, 10);
        let upright = (state[2] - 2.0 * PI * (state[2] / (2.0 * PI)).round()).abs() < 0.05 && state[0].abs() < 0.05;
        match (upright, up_since) {
            (true, None) => up_since = Some(sample),
            (false, Some(_)) => up_since = None,
            _ => {}
        }
    }
    let up_at = up_since.map(|sample| (sample + 1) as f64 * config.ts);
    println!(
        "N = 150: within 0.05 rad and 5 cm of the upright for good from {up_at:?} s; largest |F| {largest_force:.3} N"
    );
    assert!(up_at.is_some_and(|t| t <= 6.0), "not up by 6 s: {up_at:?}");
}
