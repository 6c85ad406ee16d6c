//! The prediction model of a nonlinear session: the RK4 map of the plant's equations
//! ẋ = f(x, u) ([`Dynamics`]) over one sample, with its exact sensitivities.
//!
//! φ(s, u) takes `substeps` classical RK4 steps of h = Ts / substeps under the constant
//! input u. Its Jacobians A = ∂φ/∂s (n × n) and B = ∂φ/∂u (n × m) are those of the RK4
//! recursion itself, not of the flow: each stage k_i = f(p_i, u) at p_i = s + c_i·h·k_{i−1}
//! has the sensitivity K_i = J_s(p_i)·(P + c_i·h·K_{i−1}) + [0 | J_u(p_i)], with
//! P = ∂s/∂(s₀, u) the sensitivity of the step's start, so that A and B are exact to
//! rounding (forward mode). J_s and J_u are the plant's exact Jacobians: by hand for the
//! built-in cart ([`crate::CartPendulum::derivative_and_jacobian`]), from the model's
//! Jacobian tape for a model plant.
//!
//! Every buffer is the map's own: [`Rk4Map::next`] and [`Rk4Map::linearise`] allocate
//! nothing. A test checks A and B against central differences of φ.
#![allow(non_snake_case)]

use crate::dynamics::Dynamics;

/// The RK4 map of a plant over one sample, with its buffers.
#[derive(Debug, Clone)]
pub struct Rk4Map {
    dynamics: Box<dyn Dynamics>,
    n: usize,
    m: usize,
    /// The RK4 step h = Ts / substeps.
    h: f64,
    substeps: usize,
    /// The stages k_1 … k_4 (n each), the current state and a stage's point.
    stages: [Vec<f64>; 4],
    state: Vec<f64>,
    point: Vec<f64>,
    /// The sensitivities (n × (n + m), row-major): of the state, of the stages, of a
    /// stage's point; and a stage's Jacobians J_s (n × n) and J_u (n × m).
    sensitivity: Vec<f64>,
    stage_sensitivities: [Vec<f64>; 4],
    point_sensitivity: Vec<f64>,
    f_x: Vec<f64>,
    f_u: Vec<f64>,
}

impl Rk4Map {
    /// The map of `dynamics` over `ts` seconds in `substeps` RK4 steps.
    pub fn new(dynamics: Box<dyn Dynamics>, ts: f64, substeps: usize) -> Self {
        let (n, m) = (dynamics.n_states(), dynamics.n_inputs());
        let width = n * (n + m);
        Self {
            dynamics,
            n,
            m,
            h: ts / substeps as f64,
            substeps,
            stages: std::array::from_fn(|_| vec![0.0; n]),
            state: vec![0.0; n],
            point: vec![0.0; n],
            sensitivity: vec![0.0; width],
            stage_sensitivities: std::array::from_fn(|_| vec![0.0; width]),
            point_sensitivity: vec![0.0; width],
            f_x: vec![0.0; n * n],
            f_u: vec![0.0; n * m],
        }
    }

    /// The number of states n.
    pub fn n_states(&self) -> usize {
        self.n
    }

    /// The number of inputs m.
    pub fn n_inputs(&self) -> usize {
        self.m
    }

    /// The plant's equations.
    pub fn dynamics(&mut self) -> &mut dyn Dynamics {
        self.dynamics.as_mut()
    }

    /// φ(s, u) into `next` (n).
    pub fn next(&mut self, state: &[f64], input: &[f64], next: &mut [f64]) {
        let h = self.h;
        next.copy_from_slice(state);
        for _ in 0..self.substeps {
            for stage in 0..4 {
                let step = [0.0, h / 2.0, h / 2.0, h][stage];
                let (before, after) = self.stages.split_at_mut(stage);
                if let Some(previous) = before.last() {
                    for ((point, s), k) in self.point.iter_mut().zip(&*next).zip(previous) {
                        *point = s + step * k;
                    }
                } else {
                    self.point.copy_from_slice(next);
                }
                self.dynamics.derivative(&self.point, input, &mut after[0]);
            }
            let [k1, k2, k3, k4] = &self.stages;
            for i in 0..self.n {
                next[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
    }

    /// φ(s, u) into `next` (n), A = ∂φ/∂s into `A` (n × n, row-major) and B = ∂φ/∂u
    /// into `B` (n × m, row-major).
    pub fn linearise(&mut self, state: &[f64], input: &[f64], next: &mut [f64], A: &mut [f64], B: &mut [f64]) {
        let (n, m, h) = (self.n, self.m, self.h);
        let width = n + m;
        self.state.copy_from_slice(state);
        self.sensitivity.fill(0.0);
        for i in 0..n {
            self.sensitivity[i * width + i] = 1.0;
        }
        for _ in 0..self.substeps {
            for stage in 0..4 {
                self.stage(stage, [0.0, h / 2.0, h / 2.0, h][stage], input);
            }
            let [k1, k2, k3, k4] = &self.stages;
            for i in 0..n {
                self.state[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            let [K1, K2, K3, K4] = &self.stage_sensitivities;
            for (j, value) in self.sensitivity.iter_mut().enumerate() {
                *value += h / 6.0 * (K1[j] + 2.0 * K2[j] + 2.0 * K3[j] + K4[j]);
            }
        }
        next.copy_from_slice(&self.state);
        for i in 0..n {
            let row = &self.sensitivity[i * width..(i + 1) * width];
            A[i * n..(i + 1) * n].copy_from_slice(&row[..n]);
            B[i * m..(i + 1) * m].copy_from_slice(&row[n..]);
        }
    }

    /// RK4 stage `stage` at p = s + step·k_previous, with its sensitivity
    /// K = J_s(p)·(P + step·K_previous) + [0 | J_u(p)].
    fn stage(&mut self, stage: usize, step: f64, input: &[f64]) {
        let (n, width) = (self.n, self.n + self.m);
        let (before, after) = self.stages.split_at_mut(stage);
        let (sensitivities_before, sensitivities_after) = self.stage_sensitivities.split_at_mut(stage);
        match (before.last(), sensitivities_before.last()) {
            (Some(k), Some(K)) => {
                for ((point, s), k) in self.point.iter_mut().zip(&self.state).zip(k) {
                    *point = s + step * k;
                }
                for ((point, P), K) in self.point_sensitivity.iter_mut().zip(&self.sensitivity).zip(K) {
                    *point = P + step * K;
                }
            }
            _ => {
                self.point.copy_from_slice(&self.state);
                self.point_sensitivity.copy_from_slice(&self.sensitivity);
            }
        }
        let derivative = &mut after[0];
        self.dynamics
            .derivative_and_jacobian(&self.point, input, derivative, &mut self.f_x, &mut self.f_u);
        let K = &mut sensitivities_after[0];
        let (f_x, f_u, P) = (&self.f_x, &self.f_u, &self.point_sensitivity);
        // Rows of a width known at compile time are unrolled and vectorised: the cart's
        // 5, and every other up to 12.
        match width {
            2 => stage_sensitivity::<2>(n, f_x, f_u, P, K),
            3 => stage_sensitivity::<3>(n, f_x, f_u, P, K),
            4 => stage_sensitivity::<4>(n, f_x, f_u, P, K),
            5 => stage_sensitivity::<5>(n, f_x, f_u, P, K),
            6 => stage_sensitivity::<6>(n, f_x, f_u, P, K),
            7 => stage_sensitivity::<7>(n, f_x, f_u, P, K),
            8 => stage_sensitivity::<8>(n, f_x, f_u, P, K),
            9 => stage_sensitivity::<9>(n, f_x, f_u, P, K),
            10 => stage_sensitivity::<10>(n, f_x, f_u, P, K),
            11 => stage_sensitivity::<11>(n, f_x, f_u, P, K),
            12 => stage_sensitivity::<12>(n, f_x, f_u, P, K),
            _ => stage_sensitivity_rows(n, width, f_x, f_u, P, K),
        }
    }
}

/// K = J_s·P + [0 | J_u] for rows of `W` = n + m entries (row-major, n rows).
fn stage_sensitivity<const W: usize>(n: usize, f_x: &[f64], f_u: &[f64], P: &[f64], K: &mut [f64]) {
    let m = W - n;
    let (P, _) = P.as_chunks::<W>();
    let (K, _) = K.as_chunks_mut::<W>();
    for ((row, J_s), J_u) in K.iter_mut().zip(f_x.chunks_exact(n)).zip(f_u.chunks_exact(m)) {
        let mut sum = [0.0; W];
        for (&coefficient, source) in J_s.iter().zip(P) {
            for (value, entry) in sum.iter_mut().zip(source) {
                *value += coefficient * entry;
            }
        }
        for (value, J_u) in sum[n..].iter_mut().zip(J_u) {
            *value += J_u;
        }
        *row = sum;
    }
}

/// [`stage_sensitivity`] for any width.
fn stage_sensitivity_rows(n: usize, width: usize, f_x: &[f64], f_u: &[f64], P: &[f64], K: &mut [f64]) {
    let m = width - n;
    for ((row, J_s), J_u) in K
        .chunks_exact_mut(width)
        .zip(f_x.chunks_exact(n))
        .zip(f_u.chunks_exact(m))
    {
        row.fill(0.0);
        for (&coefficient, source) in J_s.iter().zip(P.chunks_exact(width)) {
            for (value, entry) in row.iter_mut().zip(source) {
                *value += coefficient * entry;
            }
        }
        for (value, J_u) in row[n..].iter_mut().zip(J_u) {
            *value += J_u;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::CartPendulum;

    fn map() -> Rk4Map {
        let cart = CartPendulum::new(zmpc_proto::CartPendulumParams::default()).expect("paper");
        Rk4Map::new(Box::new(cart), 0.05, 4)
    }

    #[test]
    fn the_map_is_the_simulated_plants_rk4() {
        let mut map = map();
        let plant = crate::SimulatedPlant::new(&zmpc_proto::Plant::default()).expect("paper");
        let start = [0.1, -0.3, 2.5, 1.7];
        let mut simulated = start.to_vec();
        plant.advance(&mut simulated, &[12.0], 0.05, 4);
        let (mut next, mut linearised) = ([0.0; 4], [0.0; 4]);
        map.next(&start, &[12.0], &mut next);
        map.linearise(&start, &[12.0], &mut linearised, &mut [0.0; 16], &mut [0.0; 4]);
        for i in 0..4 {
            assert!((next[i] - simulated[i]).abs() < 1e-14, "{next:?} against {simulated:?}");
            assert_eq!(linearised[i], next[i]);
        }
    }

    #[test]
    fn sensitivities_match_central_differences() {
        let mut map = map();
        // Hanging, upright, and on the way, moving fast.
        for (state, force) in [
            ([0.0, 0.0, std::f64::consts::PI, 0.0], 0.0),
            ([0.2, 0.5, 0.05, -0.3], -15.0),
            ([-0.4, 1.3, 1.9, 6.0], 40.0),
            ([0.7, -2.0, -4.2, -9.0], -40.0),
        ] {
            let (mut A, mut B) = ([0.0; 16], [0.0; 4]);
            map.linearise(&state, &[force], &mut [0.0; 4], &mut A, &mut B);
            let step = 1e-6;
            for j in 0..=4 {
                let mut shifted = |t: f64| {
                    let mut s = state;
                    let mut u = force;
                    if j < 4 {
                        s[j] += t;
                    } else {
                        u += t;
                    }
                    let mut next = [0.0; 4];
                    map.next(&s, &[u], &mut next);
                    next
                };
                let (plus, minus) = (shifted(step), shifted(-step));
                for i in 0..4 {
                    let difference = (plus[i] - minus[i]) / (2.0 * step);
                    let exact = if j < 4 { A[i * 4 + j] } else { B[i] };
                    assert!(
                        (difference - exact).abs() <= 1e-6 * exact.abs().max(1.0),
                        "∂φ_{i}/∂{j} at {state:?}, {force}: {exact} against {difference}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_fixed_width_kernel_is_the_any_width_one_to_the_bit() {
        // n = 3 states and m = 2 inputs; every entry distinct, some of J_s zero.
        let (n, width) = (3, 5);
        let value = |index: usize| ((index * 7919) % 101) as f64 / 13.0 - 3.0;
        let f_x: Vec<f64> = (0..n * n)
            .map(|index| if index % 4 == 1 { 0.0 } else { value(index) })
            .collect();
        let f_u: Vec<f64> = (0..n * 2).map(|index| value(index + 50)).collect();
        let P: Vec<f64> = (0..n * width).map(|index| value(index + 100)).collect();
        let (mut fixed, mut any) = (vec![f64::NAN; n * width], vec![f64::NAN; n * width]);
        stage_sensitivity::<5>(n, &f_x, &f_u, &P, &mut fixed);
        stage_sensitivity_rows(n, width, &f_x, &f_u, &P, &mut any);
        assert_eq!(fixed, any);
        // Row 1, column 3: Σ_l J_s[1, l]·P[l, 3] + J_u[1, 0].
        let expected = (0..n).map(|l| f_x[n + l] * P[l * width + 3]).sum::<f64>() + f_u[2];
        assert!((fixed[width + 3] - expected).abs() <= 1e-12 * expected.abs().max(1.0));
    }
}
