//! Steps the paper's controller many times, for a profiler and a same-run comparison.
use zmpc_control::{Controller, Reference};
use zmpc_proto::{Constraints, SessionConfig};

fn main() {
    // `paper_step_loop constrained`: the paper's default session, −10 ≤ Δu ≤ 10.
    let config = if std::env::args().any(|arg| arg == "constrained") {
        SessionConfig::default()
    } else {
        SessionConfig {
            constraints: Constraints::default(),
            ..SessionConfig::default()
        }
    };
    let mut controller = Controller::new(&config).expect("valid");
    let started = std::time::Instant::now();
    let mut sum = 0.0;
    for k in 0..std::env::var("STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5_000_000u64)
    {
        let state = [0.001 * (k % 100) as f64, 0.0, 0.01, 0.0];
        sum += controller
            .step(std::hint::black_box(&state), Reference::SetPoint(1.0), None)
            .expect("step")
            .u[0];
    }
    println!(
        "{:.1} ns per step ({sum})",
        started.elapsed().as_nanos() as f64
            / std::env::var("STEPS")
                .ok()
                .and_then(|v| v.parse::<f64>().ok())
                .unwrap_or(5e6)
    );
}
