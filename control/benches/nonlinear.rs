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
//!   casadi is found (`ZMPC_REFERENCE_PYTHON`, else `.venv/bin/python`);
//! - the same swing-up on the cart written as a model (its tape), and the CSTR model's
//!   set-point run;
//! - the condensed QP beside the stage-wise one (`riccati`) against the horizon N, with
//!   the slope of the Riccati iteration's cost in N.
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
use nalgebra::DMatrix;
use zmpc_control::{NonlinearController, Reference, SimulatedPlant};
use zmpc_proto::{SessionConfig, limits::MAX_NONLINEAR_HORIZON};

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

/// The feedback, preparation and whole iteration of `config` over `states`, `replays`
/// times, and the condensed QPs of the first replay (none for the stage-wise QP); None
/// when a step is refused.
#[allow(clippy::type_complexity)]
fn replay(
    config: &SessionConfig,
    states: &[Vec<f64>],
    reference: Reference<'_>,
    replays: usize,
) -> Option<(
    [Histogram<u64>; 3],
    Vec<(DMatrix<f64>, DMatrix<f64>, Vec<f64>, Vec<f64>)>,
)> {
    let (mut feedback, mut preparation, mut whole) = (histogram(), histogram(), histogram());
    let mut qps = Vec::new();
    for replay in 0..replays {
        let mut controller = NonlinearController::new(config).expect("valid");
        for state in states {
            let start = Instant::now();
            controller.prepare();
            let prepared = start.elapsed();
            let start = Instant::now();
            let output = controller.step(black_box(state), reference, None).ok()?;
            let fed_back = start.elapsed();
            black_box(output.u[0]);
            record(&mut feedback, fed_back);
            record(&mut preparation, prepared);
            record(&mut whole, prepared + fed_back);
            if replay == 0
                && let Some((E, M, g, b)) = controller.last_qp()
            {
                qps.push((E.clone(), M.clone(), g.to_vec(), b.to_vec()));
            }
        }
    }
    Some(([feedback, preparation, whole], qps))
}

/// The swing-up's session at horizon N with `solver` (`active_set` or `riccati`).
fn horizon_config(horizon: usize, solver: &str) -> SessionConfig {
    serde_json::from_str(&format!(
        r#"{{"plant": {{"cart_pendulum": {{}}}}, "nonlinear": {{"horizon": {horizon}}}, "solver": {{"kind": "{solver}"}}}}"#
    ))
    .expect("config")
}

/// The condensed and the stage-wise QP against the horizon N over the same measured
/// states, and the least-squares slope of the Riccati whole iteration's p50 in N.
fn horizon_table(states: &[Vec<f64>], replays: usize) {
    const HORIZONS: [usize; 6] = [20, 40, 60, 100, 150, 200];
    println!(
        "the swing-up's states against the horizon N, {} samples × {replays} replays (µs):",
        states.len()
    );
    println!(
        "| N | condensed feedback p50 / p99 | condensed whole p50 / p99 | Riccati feedback p50 / p99 | Riccati whole p50 / p99 |"
    );
    println!("|---|---|---|---|---|");
    let cells = |config: &SessionConfig| match replay(config, states, Reference::SetPoint(0.0), replays) {
        Some(([feedback, _, whole], _)) => (
            format!("{:.1} / {:.1}", micros(&feedback, 0.5), micros(&feedback, 0.99)),
            format!("{:.1} / {:.1}", micros(&whole, 0.5), micros(&whole, 0.99)),
            micros(&whole, 0.5),
        ),
        None => ("refused steps".to_string(), "–".to_string(), f64::NAN),
    };
    let mut riccati_whole = Vec::new();
    for horizon in HORIZONS {
        let (condensed_feedback, condensed_whole) = if horizon <= MAX_NONLINEAR_HORIZON {
            let (feedback, whole, _) = cells(&horizon_config(horizon, "active_set"));
            (feedback, whole)
        } else {
            ("above the limit".to_string(), "–".to_string())
        };
        let (feedback, whole, p50) = cells(&horizon_config(horizon, "riccati"));
        riccati_whole.push((horizon as f64, p50));
        println!("| {horizon} | {condensed_feedback} | {condensed_whole} | {feedback} | {whole} |");
    }
    let count = riccati_whole.len() as f64;
    let (mean_n, mean_t) = riccati_whole.iter().fold((0.0, 0.0), |(n, t), (horizon, p50)| {
        (n + horizon / count, t + p50 / count)
    });
    let (covariance, variance) = riccati_whole.iter().fold((0.0, 0.0), |(c, v), (horizon, p50)| {
        (c + (horizon - mean_n) * (p50 - mean_t), v + (horizon - mean_n).powi(2))
    });
    let slope = covariance / variance;
    let intercept = mean_t - slope * mean_n;
    let worst_residual = riccati_whole
        .iter()
        .map(|(horizon, p50)| ((p50 - intercept - slope * horizon) / p50).abs())
        .fold(0.0, f64::max);
    println!(
        "Riccati whole iteration p50 ≈ {intercept:.1} µs + {slope:.2} µs·N (least squares; largest deviation from the line {:.0} %)",
        100.0 * worst_residual
    );
}

/// The cart written as a model, with the swing-up's defaults.
fn model_config() -> SessionConfig {
    let plant = include_str!("../../agent/scenarios/models/cart-pendulum.json");
    serde_json::from_str(&format!(r#"{{"plant": {plant}, "nonlinear": {{}}}}"#)).expect("config")
}

/// The CSTR's set-point scenario's session, and the states of its closed loop.
fn cstr() -> (SessionConfig, Vec<Vec<f64>>) {
    let scenario: serde_json::Value =
        serde_json::from_str(include_str!("../../agent/scenarios/models/cstr-setpoint.json")).expect("scenario");
    let config: SessionConfig = serde_json::from_value(scenario["session"].clone()).expect("config");
    let mut controller = NonlinearController::new(&config).expect("valid");
    let plant = SimulatedPlant::new(&config.plant).expect("plant");
    let mut state = vec![0.8, 0.5, 134.14, 130.0];
    let mut states = Vec::new();
    for _ in 0..100 {
        states.push(state.clone());
        let u = controller
            .step(&state, Reference::SetPoints(&[0.0, 0.6, 0.0, 0.0]), None)
            .expect("step")
            .u
            .to_vec();
        controller.prepare();
        plant.advance(&mut state, &u, config.ts, 4);
    }
    (config, states)
}

fn main() {
    // `cargo test --benches` passes --test or --list: one short replay, no report.
    let smoke = std::env::args().any(|arg| arg == "--test" || arg == "--list");
    let replays = if smoke { 1 } else { REPLAYS };
    let config = config();
    let states = recorded_states(&config);
    let ([feedback, preparation, whole], qps) =
        replay(&config, &states, Reference::SetPoint(0.0), replays).expect("no refused step");
    let ([model_feedback, model_preparation, model_whole], _) =
        replay(&model_config(), &states, Reference::SetPoints(&[0.0; 4]), replays).expect("no refused step");
    let (cstr_config, cstr_states) = cstr();
    let ([cstr_feedback, _, cstr_whole], _) = replay(
        &cstr_config,
        &cstr_states,
        Reference::SetPoints(&[0.0, 0.6, 0.0, 0.0]),
        replays,
    )
    .expect("no refused step");
    if smoke {
        let riccati = replay(&horizon_config(60, "riccati"), &states, Reference::SetPoint(0.0), 1);
        assert!(riccati.is_some(), "no refused step on the stage-wise QP");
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
    row("the cart as a model: feedback", &model_feedback);
    row("the cart as a model: preparation", &model_preparation);
    row("the cart as a model: whole iteration", &model_whole);
    row("Clarabel, set up and solve the same condensed QP", &clarabel);
    match ipopt {
        Some((p50, p99)) => println!("| CasADi + IPOPT, converged NLP per sample | {p50:.0} | {p99:.0} | 1× |"),
        None => println!("(IPOPT not timed: no Python with casadi; set ZMPC_REFERENCE_PYTHON)"),
    }
    println!(
        "CSTR (agent/scenarios/models/cstr-setpoint.json), N = 20, 100 samples × {REPLAYS} replays: feedback p50 {:.1} µs (p99 {:.1}), whole iteration p50 {:.1} µs (p99 {:.1})",
        micros(&cstr_feedback, 0.5),
        micros(&cstr_feedback, 0.99),
        micros(&cstr_whole, 0.5),
        micros(&cstr_whole, 0.99)
    );
    horizon_table(&states, replays);
}
