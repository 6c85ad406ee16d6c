//! Replays the 4-input, 4-output benchmark's closed loop many times, for a profiler.
use zmpc_control::{Controller, Reference, SimulatedPlant};
use zmpc_proto::{SessionConfig, decode_json};

fn main() {
    let text = include_bytes!("../benches/four_by_four.json");
    let config: SessionConfig = decode_json(text, usize::MAX).expect("config");
    let mut controller = Controller::new(&config).expect("valid");
    let plant = SimulatedPlant::new(&config.plant).expect("valid");
    let mut inputs = Vec::new();
    let mut state = vec![0.0; 4];
    for k in 0..150 {
        let r: Vec<f64> = [1.0, -0.5, 0.8, 0.3]
            .iter()
            .map(|r| if k >= 10 { *r } else { 0.0 })
            .collect();
        let u = controller
            .step(&state, Reference::SetPoints(&r), None)
            .expect("step")
            .u
            .to_vec();
        inputs.push((state.clone(), r));
        plant.advance(&mut state, &u, config.ts, 1);
    }
    let started = std::time::Instant::now();
    let (mut iterations, mut steps) = (0, 0);
    for _ in 0..400 {
        controller.reset();
        for (state, r) in &inputs {
            let output = controller.step(state, Reference::SetPoints(r), None).expect("step");
            iterations += output.iterations;
            steps += 1;
        }
    }
    println!(
        "{:.2} µs per step, {:.2} working-set changes per step",
        started.elapsed().as_secs_f64() * 1e6 / steps as f64,
        iterations as f64 / steps as f64
    );
}
