//! Per-sample cost of a nonlinear session's real-time iteration on the swing-up (N = 60,
//! 4 RK4 substeps, |F| ≤ 40 N, soft |x| ≤ 0.8 m), beside two other ways of solving
//! the same problems, timed in the same run:
//! - the feedback phase (`step`: Δs_0 into g and b, one QP solve, the full step) and the
//!   preparation (`prepare`: shift, RK4 with sensitivities, condensing, the dual
//!   matrices), each sample timed on its own, p50 and p99 over 20 replays;
//! - Clarabel (interior point) on every sample's condensed QP, set up for that QP and
//!   solved, as a host would that builds a new QP each sample;
//! - CasADi with IPOPT solving the same NLP to convergence at every sample of its own
//!   swing-up (`tests/reference/derive_nonlinear.py --timing`), when a Python with
//!   casadi is found (`ZMPC_REFERENCE_PYTHON`, else `.venv/bin/python`).
//!
//! Run: `cargo bench -p zmpc-control --bench nonlinear`
#![allow(non_snake_case)]

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::ClarabelQp;
use hdrhistogram::Histogram;
use zmpc_control::{NonlinearController, Reference, SimulatedPlant};
use zmpc_proto::SessionConfig;

const SAMPLES: usize = 160;
const REPLAYS: usize = 20;

fn histogram() -> Histogram<u64> {
    Histogram::new(3).expect("3 significant digits are within hdrhistogram's range")
}

fn record(histogram: &mut Histogram<u64>, elapsed: Duration) {
    let _ = histogram.record(u64::try_from(elapsed.as_nanos()).unwrap_or(u64::MAX));
}

fn micros(histogram: &Histogram<u64>, q: f64) -> f64 {
    histogram.value_at_quantile(q) as f64 / 1e3
}

fn config() -> SessionConfig {
    serde_json::from_str(r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}}"#).expect("config")
}

/// The measured states of one closed-loop swing-up on the nonlinear plant.
fn recorded_states(config: &SessionConfig) -> Vec<Vec<f64>> {
    let mut controller = NonlinearController::new(config).expect("valid");
    let plant = SimulatedPlant::new(&config.plant).expect("plant");
    let mut state = vec![0.0, 0.0, std::f64::consts::PI, 0.0];
    let mut states = Vec::with_capacity(SAMPLES);
    for _ in 0..SAMPLES {
        states.push(state.clone());
        let u = controller.step(&state, Reference::SetPoint(0.0), None).expect("step").u[0];
        controller.prepare();
        plant.advance(&mut state, &[u], config.ts, 10);
    }
    states
}

/// IPOPT's p50 and p99 per sample in µs, from the reference derivation.
fn ipopt_timing() -> Option<(f64, f64)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = std::env::var("ZMPC_REFERENCE_PYTHON")
        .map(Into::into)
        .unwrap_or_else(|_| root.join(".venv/bin/python"));
    let output = Command::new(&python)
        .arg(root.join("tests/reference/derive_nonlinear.py"))
        .arg("--timing")
        .output()
        .ok()
        .filter(|output| output.status.success())?;
    let timing: serde_json::Value = serde_json::from_slice(&output.stdout).ok()?;
    Some((timing["p50_us"].as_f64()?, timing["p99_us"].as_f64()?))
}

fn main() {
    // `cargo test --benches` passes --test or --list: one short replay, no report.
    let smoke = std::env::args().any(|arg| arg == "--test" || arg == "--list");
    let config = config();
    let states = recorded_states(&config);
    let (mut feedback, mut preparation, mut whole) = (histogram(), histogram(), histogram());
    let mut qps = Vec::new();
    for replay in 0..if smoke { 1 } else { REPLAYS } {
        let mut controller = NonlinearController::new(&config).expect("valid");
        for state in &states {
            let start = Instant::now();
            controller.prepare();
            let prepared = start.elapsed();
            let start = Instant::now();
            let output = controller
                .step(black_box(state), Reference::SetPoint(0.0), None)
                .expect("step");
            let fed_back = start.elapsed();
            black_box(output.u[0]);
            record(&mut feedback, fed_back);
            record(&mut preparation, prepared);
            record(&mut whole, prepared + fed_back);
            if replay == 0 {
                let (E, M, g, b) = controller.last_qp();
                qps.push((E.clone(), M.clone(), g.to_vec(), b.to_vec()));
            }
        }
    }
    if smoke {
        return;
    }
    let mut clarabel = histogram();
    for (E, M, g, b) in (0..5).flat_map(|_| qps.iter()) {
        let start = Instant::now();
        let mut solver = ClarabelQp::new(E, M, g, b, false);
        black_box(solver.solve(g, b));
        record(&mut clarabel, start.elapsed());
    }
    let ipopt = ipopt_timing();
    println!(
        "nonlinear swing-up, N = 60, {SAMPLES} samples × {REPLAYS} replays, {} QP rows:",
        qps[0].1.nrows()
    );
    println!("| phase | p50 µs | p99 µs | IPOPT p50 / this p50 |");
    println!("|---|---|---|---|");
    let row = |name: &str, times: &Histogram<u64>| {
        let ratio = ipopt.map_or("–".to_string(), |(p50, _)| {
            format!("{:.0}×", p50 / micros(times, 0.5))
        });
        println!(
            "| {name} | {:.1} | {:.1} | {ratio} |",
            micros(times, 0.5),
            micros(times, 0.99)
        );
    };
    row("feedback (Δs_0 → QP → step)", &feedback);
    row(
        "preparation (shift, RK4 + sensitivities, condensing, dual)",
        &preparation,
    );
    row("whole iteration", &whole);
    row("Clarabel, set up and solve the same condensed QP", &clarabel);
    match ipopt {
        Some((p50, p99)) => println!("| CasADi + IPOPT, converged NLP per sample | {p50:.0} | {p99:.0} | 1× |"),
        None => println!("(IPOPT not timed: no Python with casadi; set ZMPC_REFERENCE_PYTHON)"),
    }
}
