//! The prediction model of a nonlinear session: the RK4 map of the cart-pendulum's
//! equations (5)–(6) over one sample, with its exact sensitivities.
//!
//! φ(s, F) takes `substeps` classical RK4 steps of h = Ts / substeps under the constant
//! force F. Its Jacobians A = ∂φ/∂s (4 × 4) and B = ∂φ/∂F (4) are those of the RK4
//! recursion itself, not of the flow: each stage k_i = f(p_i, F) at p_i = s + c_i·h·k_{i−1}
//! has the sensitivity K_i = J_s(p_i)·(P + c_i·h·K_{i−1}) + [0 | J_F(p_i)], with P = ∂s/∂(s₀, F)
//! the sensitivity of the step's start, so that A and B are exact to rounding (forward
//! mode by hand). The Jacobians J_s and J_F of the right-hand side are the plant's
//! ([`CartPendulum::derivative_and_jacobian`], differentiated by hand from the solution
//! of (5)–(6) for ẍ and θ̈: with a = F − f·ẋ + m·l·θ̇²·sin θ, b = m·l·g·sin θ − C·θ̇,
//! c = m·l·cos θ and D = M0·I − c², ẍ = (I·a − c·b) / D and θ̈ = (M0·b − c·a) / D).
//!
//! A test checks A and B against central differences of φ.
#![allow(non_snake_case)]

use crate::plant::CartPendulum;

/// Number of states of the cart-pendulum, [x, ẋ, θ, θ̇].
pub const NX: usize = 4;

/// The sensitivity of a state to (s₀, F): columns 0..4 are ∂/∂s₀, column 4 is ∂/∂F.
type Sensitivity = [[f64; NX + 1]; NX];

/// φ(s, F) and its Jacobians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Linearisation {
    /// φ(s, F), the state one sample later.
    pub next: [f64; NX],
    /// A = ∂φ/∂s, row-major.
    pub A: [[f64; NX]; NX],
    /// B = ∂φ/∂F.
    pub B: [f64; NX],
}

/// The RK4 map of the cart-pendulum over one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartModel {
    plant: CartPendulum,
    /// The RK4 step h = Ts / substeps.
    h: f64,
    substeps: usize,
}

impl CartModel {
    /// The map over `ts` seconds in `substeps` RK4 steps.
    pub fn new(plant: CartPendulum, ts: f64, substeps: usize) -> Self {
        Self {
            plant,
            h: ts / substeps as f64,
            substeps,
        }
    }

    /// φ(s, F) alone.
    pub fn next(&self, state: &[f64; NX], force: f64) -> [f64; NX] {
        let mut s = *state;
        let h = self.h;
        for _ in 0..self.substeps {
            let k1 = self.plant.derivative(&s, force);
            let k2 = self.plant.derivative(&axpy(&s, h / 2.0, &k1), force);
            let k3 = self.plant.derivative(&axpy(&s, h / 2.0, &k2), force);
            let k4 = self.plant.derivative(&axpy(&s, h, &k3), force);
            for i in 0..NX {
                s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
        s
    }

    /// φ(s, F) with A = ∂φ/∂s and B = ∂φ/∂F.
    pub fn linearise(&self, state: &[f64; NX], force: f64) -> Linearisation {
        let mut s = *state;
        let mut P: Sensitivity = [[0.0; NX + 1]; NX];
        for (i, row) in P.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        let h = self.h;
        for _ in 0..self.substeps {
            let (k1, K1) = self.stage(&s, &P, 0.0, None, force);
            let (k2, K2) = self.stage(&s, &P, h / 2.0, Some((&k1, &K1)), force);
            let (k3, K3) = self.stage(&s, &P, h / 2.0, Some((&k2, &K2)), force);
            let (k4, K4) = self.stage(&s, &P, h, Some((&k3, &K3)), force);
            for i in 0..NX {
                s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
                for j in 0..=NX {
                    P[i][j] += h / 6.0 * (K1[i][j] + 2.0 * K2[i][j] + 2.0 * K3[i][j] + K4[i][j]);
                }
            }
        }
        let mut A = [[0.0; NX]; NX];
        let mut B = [0.0; NX];
        for i in 0..NX {
            A[i].copy_from_slice(&P[i][..NX]);
            B[i] = P[i][NX];
        }
        Linearisation { next: s, A, B }
    }

    /// One RK4 stage at p = s + step·k_previous, with its sensitivity
    /// K = J_s(p)·(P + step·K_previous) + [0 | J_F(p)].
    fn stage(
        &self,
        s: &[f64; NX],
        P: &Sensitivity,
        step: f64,
        previous: Option<(&[f64; NX], &Sensitivity)>,
        force: f64,
    ) -> ([f64; NX], Sensitivity) {
        let (point, point_sensitivity) = match previous {
            Some((k, K)) => {
                let mut sensitivity = *P;
                for i in 0..NX {
                    for j in 0..=NX {
                        sensitivity[i][j] += step * K[i][j];
                    }
                }
                (axpy(s, step, k), sensitivity)
            }
            None => (*s, *P),
        };
        let (derivative, J_s, J_F) = self.plant.derivative_and_jacobian(&point, force);
        let mut K = [[0.0; NX + 1]; NX];
        for i in 0..NX {
            for j in 0..=NX {
                K[i][j] = (0..NX).map(|l| J_s[i][l] * point_sensitivity[l][j]).sum();
            }
            K[i][NX] += J_F[i];
        }
        (derivative, K)
    }
}

/// s + t·k.
fn axpy(s: &[f64; NX], t: f64, k: &[f64; NX]) -> [f64; NX] {
    std::array::from_fn(|i| s[i] + t * k[i])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> CartModel {
        CartModel::new(
            CartPendulum::new(zmpc_proto::CartPendulumParams::default()).expect("paper"),
            0.05,
            4,
        )
    }

    #[test]
    fn the_map_is_the_simulated_plants_rk4() {
        let model = model();
        let plant = crate::SimulatedPlant::new(&zmpc_proto::Plant::default()).expect("paper");
        let start = [0.1, -0.3, 2.5, 1.7];
        let mut simulated = start.to_vec();
        plant.advance(&mut simulated, &[12.0], 0.05, 4);
        let next = model.next(&start, 12.0);
        let linearised = model.linearise(&start, 12.0);
        for i in 0..NX {
            assert!((next[i] - simulated[i]).abs() < 1e-14, "{next:?} against {simulated:?}");
            assert_eq!(linearised.next[i], next[i]);
        }
    }

    #[test]
    fn sensitivities_match_central_differences() {
        let model = model();
        // Hanging, upright, and on the way, moving fast.
        for (state, force) in [
            ([0.0, 0.0, std::f64::consts::PI, 0.0], 0.0),
            ([0.2, 0.5, 0.05, -0.3], -15.0),
            ([-0.4, 1.3, 1.9, 6.0], 40.0),
            ([0.7, -2.0, -4.2, -9.0], -40.0),
        ] {
            let Linearisation { A, B, .. } = model.linearise(&state, force);
            let step = 1e-6;
            for j in 0..=NX {
                let shifted = |t: f64| {
                    let mut s = state;
                    let mut u = force;
                    if j < NX {
                        s[j] += t;
                    } else {
                        u += t;
                    }
                    model.next(&s, u)
                };
                let (plus, minus) = (shifted(step), shifted(-step));
                for i in 0..NX {
                    let difference = (plus[i] - minus[i]) / (2.0 * step);
                    let exact = if j < NX { A[i][j] } else { B[i] };
                    assert!(
                        (difference - exact).abs() <= 1e-6 * exact.abs().max(1.0),
                        "∂φ_{i}/∂{j} at {state:?}, {force}: {exact} against {difference}"
                    );
                }
            }
        }
    }
}
