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
        K.fill(0.0);
        for i in 0..n {
            let row = &mut K[i * width..(i + 1) * width];
            for (l, &coefficient) in self.f_x[i * n..(i + 1) * n].iter().enumerate() {
                if coefficient != 0.0 {
                    let source = &self.point_sensitivity[l * width..(l + 1) * width];
                    for (value, entry) in row.iter_mut().zip(source) {
                        *value += coefficient * entry;
                    }
                }
            }
            for (value, J_u) in row[n..].iter_mut().zip(&self.f_u[i * self.m..(i + 1) * self.m]) {
                *value += J_u;
            }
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
}
