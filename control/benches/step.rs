//! Per-step cost of `Controller::step` on the paper's scenarios, with Hildreth (the
//! default) and the exact active-set solver, with a soft angle bound, on a 4-input,
//! 4-output plant (Np = 30, Nc = 5: 20 unknowns, with u, Δu and output bounds), and of
//! Clarabel on the identical QPs; and what the Kalman filter's update adds to the
//! paper's step, both timed in the same run.
//!
//! Run: `cargo bench -p zmpc-control --bench step`
//!
//! Each scenario is first run closed loop (nonlinear plant by RK4) to record its
//! measurements; the benchmark then replays them into a fresh controller, so every pass
//! solves exactly the QPs of the real run. Criterion measures whole replays; a second
//! pass times every step on its own and reports the median and the 99th percentile,
//! and times Clarabel (set up once, then `update_q`/`update_b` + `solve`) on the same
//! (g, b) of every step that has constraints.
#![allow(non_snake_case)]

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;
use std::time::{Duration, Instant};

use common::ClarabelQp;
use criterion::{Criterion, Throughput};
use hdrhistogram::Histogram;
use nalgebra::DMatrix;
use zmpc_control::{Controller, Estimator, Reference, SimulatedPlant};
use zmpc_proto::{Constraints, SessionConfig, SoftPenalty, SolverKind, StateBound, decode_json};

struct Case {
    name: &'static str,
    config: SessionConfig,
    /// (state, set-points) of every sample of the closed-loop run.
    inputs: Vec<(Vec<f64>, Vec<f64>)>,
}

/// A discrete 4-state plant with 4 coupled inputs and 4 outputs, one mode unstable,
/// with every kind of bound: per-input u, Δu, and bounds on two outputs
/// (`four_by_four.json`, which the example `mimo_step_loop` profiles too).
fn four_by_four() -> SessionConfig {
    let text = include_bytes!("four_by_four.json");
    decode_json(text, usize::MAX).expect("the 4×4 benchmark config")
}

fn cases() -> Vec<Case> {
    let track_and_angle = Constraints {
        u: None,
        ..Constraints::paper_bounded()
    };
    let angle_only = Constraints {
        states: vec![StateBound::state(2, -0.1, 0.1)],
        ..Constraints::paper()
    };
    let soft_angle = Constraints {
        states: vec![StateBound::state(2, -0.1, 0.1).softened(SoftPenalty::default())],
        ..Constraints::paper()
    };
    let hildreth = SolverKind::Hildreth;
    let active_set = SolverKind::ActiveSet;
    [
        ("paper-unconstrained", Constraints::default(), hildreth),
        ("paper-constrained", Constraints::paper(), hildreth),
        ("paper-constrained, active set", Constraints::paper(), active_set),
        ("du+angle (46 rows)", angle_only.clone(), hildreth),
        ("du+angle (46 rows), active set", angle_only, active_set),
        ("du+soft angle (46 rows + slack)", soft_angle.clone(), hildreth),
        ("du+soft angle (46 rows + slack), active set", soft_angle, active_set),
        ("du+track+angle (86 rows)", track_and_angle.clone(), hildreth),
        ("du+track+angle (86 rows), active set", track_and_angle, active_set),
    ]
    .into_iter()
    .map(|(name, constraints, kind)| {
        let mut config = SessionConfig {
            constraints,
            ..SessionConfig::default()
        };
        config.solver.kind = kind;
        Case {
            name,
            inputs: record(&config, &[1.0]),
            config,
        }
    })
    .chain(std::iter::once({
        let config = four_by_four();
        Case {
            name: "4 inputs, 4 outputs, np 30, nc 5 (200 rows), active set",
            inputs: record(&config, &[1.0, -0.5, 0.8, 0.3]),
            config,
        }
    }))
    .collect()
}

/// The measurements of a 150-sample closed loop with a step to `set_points` at
/// t = 1 s.
fn record(config: &SessionConfig, set_points: &[f64]) -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut controller = Controller::new(config).expect("valid");
    let plant = SimulatedPlant::new(&config.plant).expect("valid");
    let mut state = vec![0.0; plant.n_states()];
    (0..150)
        .map(|k| {
            let r: Vec<f64> = set_points.iter().map(|r| if k >= 10 { *r } else { 0.0 }).collect();
            let u = controller
                .step(&state, Reference::SetPoints(&r), None)
                .expect("step")
                .u
                .to_vec();
            let sample = (state.clone(), r);
            plant.advance(&mut state, &u, config.ts, 10);
            sample
        })
        .collect()
}

fn replay(controller: &mut Controller, inputs: &[(Vec<f64>, Vec<f64>)]) {
    controller.reset();
    for (state, r) in inputs {
        black_box(
            controller
                .step(black_box(state), Reference::SetPoints(r), None)
                .expect("step")
                .u[0],
        );
    }
}

fn criterion_benches(criterion: &mut Criterion, cases: &[Case]) {
    let mut group = criterion.benchmark_group("step");
    for case in cases {
        let mut controller = Controller::new(&case.config).expect("valid");
        group.throughput(Throughput::Elements(case.inputs.len() as u64));
        group.bench_function(case.name, |bencher| {
            bencher.iter(|| replay(&mut controller, &case.inputs))
        });
    }
    group.finish();
}

/// An empty histogram of durations in ns (three significant digits, growing to the
/// largest value recorded, so `record` cannot fail).
fn histogram() -> Histogram<u64> {
    Histogram::new(3).expect("3 significant digits are within hdrhistogram's range")
}

fn record_time(histogram: &mut Histogram<u64>, elapsed: Duration) {
    let _ = histogram.record(u64::try_from(elapsed.as_nanos()).unwrap_or(u64::MAX));
}

/// The quantile q of a histogram, in µs.
fn micros(histogram: &Histogram<u64>, q: f64) -> f64 {
    histogram.value_at_quantile(q) as f64 / 1e3
}

fn percentile_report(cases: &[Case]) {
    let timer = {
        let mut samples = histogram();
        for _ in 0..100_000 {
            let start = Instant::now();
            black_box(());
            record_time(&mut samples, start.elapsed());
        }
        micros(&samples, 0.5)
    };
    println!("\nPer-step times (timer overhead {timer:.3} µs per sample, included):");
    println!(
        "| scenario | QP rows | steps with active constraints | zmpc step p50 µs | p99 µs | Clarabel p50 µs | p99 µs | Clarabel p50 / zmpc p50, all steps | same, constrained steps only |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for case in cases {
        let mut controller = Controller::new(&case.config).expect("valid");
        let rows = controller.qp().n_constraints();
        let mut all = histogram();
        let mut constrained = histogram();
        let mut qps = Vec::new();
        for pass in 0..400 {
            controller.reset();
            for (state, r) in &case.inputs {
                let start = Instant::now();
                let output = controller
                    .step(black_box(state), Reference::SetPoints(r), None)
                    .expect("step");
                let elapsed = start.elapsed();
                let active = output.status != zmpc_control::SolveStatus::Unconstrained;
                record_time(&mut all, elapsed);
                if active {
                    record_time(&mut constrained, elapsed);
                }
                if pass == 0 && rows > 0 {
                    let (g, b) = controller.last_qp_data();
                    qps.push((g.to_vec(), b.to_vec()));
                }
            }
        }
        let clarabel = (rows > 0).then(|| {
            // E = 2(ΦᵀQ̄Φ + R̄), from the precomputed E⁻¹.
            let E: DMatrix<f64> = controller
                .qp()
                .hessian_inverse()
                .clone()
                .try_inverse()
                .expect("E is invertible");
            let M = controller.qp().constraint_matrix().clone();
            let mut solver = ClarabelQp::new(&E, &M, &qps[0].0, &qps[0].1, false);
            let mut times = histogram();
            for (g, b) in (0..20).flat_map(|_| qps.iter()) {
                let start = Instant::now();
                black_box(solver.solve(g, b));
                record_time(&mut times, start.elapsed());
            }
            times
        });
        let ratio = |clarabel: f64, zmpc: &Histogram<u64>| {
            if zmpc.is_empty() {
                "–".to_string()
            } else {
                format!("{:.0}×", clarabel / micros(zmpc, 0.5))
            }
        };
        let (clarabel_p50, clarabel_p99, ratio_all, ratio_constrained) = match &clarabel {
            Some(times) => {
                let p50 = micros(times, 0.5);
                (
                    format!("{p50:.2}"),
                    format!("{:.2}", micros(times, 0.99)),
                    ratio(p50, &all),
                    ratio(p50, &constrained),
                )
            }
            None => ("–".into(), "–".into(), "–".into(), "–".into()),
        };
        println!(
            "| {} | {} | {} of {} | {:.3} | {:.3} | {} | {} | {} | {} |",
            case.name,
            rows,
            constrained.len() / 400,
            case.inputs.len(),
            micros(&all, 0.5),
            micros(&all, 0.99),
            clarabel_p50,
            clarabel_p99,
            ratio_all,
            ratio_constrained
        );
        if !constrained.is_empty() {
            println!(
                "|   constrained steps only | | | {:.3} | {:.3} | | | | |",
                micros(&constrained, 0.5),
                micros(&constrained, 0.99)
            );
        }
    }
}

/// The paper-constrained step on the full state against the same step on the estimate
/// of a Kalman filter fed x and θ: the filter's update (predict, correct, commit)
/// timed inside the step's measurement, in the same run, from the same recorded states.
fn estimation_report(cases: &[Case]) {
    let case = cases
        .iter()
        .find(|case| case.name == "paper-constrained")
        .expect("the paper's case");
    let mut controller = Controller::new(&case.config).expect("valid");
    let (am, bm) = controller.discrete_model();
    let config = common::kalman_on_x_and_theta();
    let mut estimator = Estimator::new(am, bm, &case.config.plant, &config).expect("detectable");
    let (mut plain, mut estimated, mut update) = (histogram(), histogram(), histogram());
    for _ in 0..400 {
        controller.reset();
        for (state, r) in &case.inputs {
            let start = Instant::now();
            black_box(
                controller
                    .step(black_box(state), Reference::SetPoints(r), None)
                    .expect("step")
                    .u[0],
            );
            record_time(&mut plain, start.elapsed());
        }
        controller.reset();
        estimator.reset();
        for (state, r) in &case.inputs {
            let reading = [state[0], state[2]];
            let start = Instant::now();
            if estimator.resume() {
                estimator.predict(controller.previous_u());
            } else {
                estimator.initialise(black_box(&reading));
            }
            estimator.correct(black_box(&reading));
            estimator.commit();
            let updated = start.elapsed();
            black_box(
                controller
                    .step(black_box(estimator.state()), Reference::SetPoints(r), None)
                    .expect("step")
                    .u[0],
            );
            record_time(&mut estimated, start.elapsed());
            record_time(&mut update, updated);
        }
    }
    println!("\nThe Kalman filter on x and θ (n = 4, one disturbance), paper-constrained, same run:");
    println!("| step | p50 µs | p99 µs |");
    println!("|---|---|---|");
    for (name, times) in [
        ("full state", &plain),
        ("estimator update alone", &update),
        ("estimator update + step", &estimated),
    ] {
        println!("| {name} | {:.3} | {:.3} |", micros(times, 0.5), micros(times, 0.99));
    }
    println!(
        "| added by the estimator, p50 | {:.3} | |",
        micros(&estimated, 0.5) - micros(&plain, 0.5)
    );
}

fn main() {
    let cases = cases();
    let mut criterion = Criterion::default().configure_from_args();
    criterion_benches(&mut criterion, &cases);
    criterion.final_summary();
    // `cargo test --benches` passes --test or --list: run the benches once, skip the report.
    if !std::env::args().any(|arg| arg == "--test" || arg == "--list") {
        percentile_report(&cases);
        estimation_report(&cases);
    }
}
