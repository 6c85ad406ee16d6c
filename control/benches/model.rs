//! What a model written as equations costs against the same plant written by hand: the
//! paper's cart as a model (`agent/scenarios/models/cart-pendulum.json`), its f alone
//! and f with both Jacobians from the tapes, beside `CartPendulum::derivative` and
//! `derivative_and_jacobian`, each timed over the same 10 000 points in rounds of 1000
//! evaluations (p50 and p99 of the rounds, per evaluation), and the model's sizes.
//!
//! Run: `cargo bench -p zmpc-control --bench model`

use std::hint::black_box;
use std::time::Instant;

use hdrhistogram::Histogram;
use zmpc_control::{CartPendulum, compile_model};
use zmpc_proto::{CartPendulumParams, Plant, decode_json, limits::MAX_PAYLOAD_BYTES};

const ROUNDS: usize = 200;
const PER_ROUND: usize = 1000;

/// p50 and p99 of `evaluate` in ns per evaluation, over rounds of `PER_ROUND` points
/// (recorded in picoseconds, for the histogram's integer resolution).
fn time(points: &[([f64; 4], f64)], mut evaluate: impl FnMut(&[f64; 4], f64)) -> (f64, f64) {
    let mut histogram = Histogram::<u64>::new(3).expect("3 significant digits are within range");
    for round in 0..ROUNDS {
        let start = Instant::now();
        for (state, force) in points
            .iter()
            .cycle()
            .skip(round * PER_ROUND % points.len())
            .take(PER_ROUND)
        {
            evaluate(state, *force);
        }
        let picoseconds = start.elapsed().as_nanos() as u64 * 1000 / PER_ROUND as u64;
        let _ = histogram.record(picoseconds);
    }
    (
        histogram.value_at_quantile(0.5) as f64 / 1e3,
        histogram.value_at_quantile(0.99) as f64 / 1e3,
    )
}

fn main() {
    let plant: Plant = decode_json(
        include_str!("../../agent/scenarios/models/cart-pendulum.json").as_bytes(),
        MAX_PAYLOAD_BYTES,
    )
    .expect("the model file decodes");
    let Plant::Model(plant) = plant else {
        panic!("a model plant");
    };
    let compiled = Instant::now();
    let model = compile_model(&plant).expect("compiles");
    let compile_us = compiled.elapsed().as_secs_f64() * 1e6;
    let cart = CartPendulum::new(CartPendulumParams::default()).expect("paper");
    // A seeded spread of states and forces (a linear congruential generator).
    let mut seed = 20261222_u64;
    let mut uniform = |range: f64| {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * range
    };
    let points: Vec<([f64; 4], f64)> = (0..10_000)
        .map(|_| ([uniform(1.0), uniform(3.0), uniform(3.2), uniform(8.0)], uniform(40.0)))
        .collect();
    let mut workspace = model.workspace();
    let (mut f, mut f_x, mut f_u) = ([0.0; 4], [0.0; 16], [0.0; 4]);
    let rows = [
        (
            "f, by hand",
            time(&points, |s, u| {
                black_box(cart.derivative(black_box(s), u));
            }),
        ),
        (
            "f, model tape",
            time(&points, |s, u| {
                model.derivative(&mut workspace, black_box(s), &[u], &mut f);
                black_box(&f);
            }),
        ),
        (
            "f and Jacobians, by hand",
            time(&points, |s, u| {
                black_box(cart.derivative_and_jacobian(black_box(s), u));
            }),
        ),
        (
            "f and Jacobians, model tape",
            time(&points, |s, u| {
                model.derivative_and_jacobian(&mut workspace, black_box(s), &[u], &mut f, &mut f_x, &mut f_u);
                black_box((&f, &f_x, &f_u));
            }),
        ),
    ];
    let sizes = model.sizes();
    println!(
        "cart-pendulum as a model: {} expression nodes, {} graph nodes with derivatives, {} instructions for f, {} for f and its Jacobians; compiled in {compile_us:.0} µs",
        sizes.expression_nodes, sizes.graph_nodes, sizes.dynamics_instructions, sizes.jacobian_instructions
    );
    println!();
    println!("| evaluation | p50 ns | p99 ns | p50 / by hand |");
    println!("|---|---|---|---|");
    for (index, (name, (p50, p99))) in rows.iter().enumerate() {
        let by_hand = rows[index - index % 2].1.0;
        println!("| {name} | {p50:.1} | {p99:.1} | {:.2} |", p50 / by_hand);
    }
}
