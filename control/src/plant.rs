//! Plant models.
//!
//! The cart-pendulum of the paper, with state [x, ẋ, θ, θ̇] (θ from upright) and the
//! force F on the cart as input. With M0 = M + m and I the inertia about the pivot,
//! the nonlinear equations (5)–(6) are
//!
//! ```text
//! M0·ẍ + f·ẋ + m·l·(θ̈·cos θ − θ̇²·sin θ) = F                      (5)
//! I·θ̈ + C·θ̇ − m·l·g·sin θ + m·l·ẍ·cos θ = 0                        (6)
//! ```
//!
//! and their linearisation about the upright equilibrium is eq. (7):
//!
//! ```text
//!     ┌ 0   1    0    0  ┐       ┌ 0  ┐     R   = M0·I − m²l²
//! A = │ 0  a22  a23  a24 │,  B = │ b2 │     a22 = −I·f/R,   a23 = −m²l²g/R, a24 = m·l·C/R
//!     │ 0   0    0    1  │       │ 0  │     a42 = m·l·f/R,  a43 = M0·m·l·g/R, a44 = −M0·C/R
//!     └ 0  a42  a43  a44 ┘       └ b4 ┘     b2  = I/R,      b4  = −m·l/R
//! ```
//!
//! The outputs are the states listed in `outputs`: by default the cart position,
//! C = [1 0 0 0], as in the paper; `[0, 2]` gives C = [e_0ᵀ; e_2ᵀ].
#![allow(non_snake_case)]

use nalgebra::DMatrix;
use zmpc_proto::{
    CartPendulumParams, Plant, StateSpace,
    limits::{MAX_INPUTS, MAX_OUTPUTS, MAX_STATES},
};

use crate::error::ConfigError;

/// A validated cart-pendulum (eq. 5–7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartPendulum {
    /// The physical parameters, all finite and positive, with I ≥ m·l².
    pub params: CartPendulumParams,
}

impl CartPendulum {
    /// Validates the physical parameters.
    pub fn new(params: CartPendulumParams) -> Result<Self, ConfigError> {
        let named = [
            ("cart_mass", params.cart_mass),
            ("pendulum_mass", params.pendulum_mass),
            ("length", params.length),
            ("inertia", params.inertia),
            ("cart_friction", params.cart_friction),
            ("pendulum_friction", params.pendulum_friction),
            ("gravity", params.gravity),
        ];
        for (name, value) in named {
            let field = format!("plant.cart_pendulum.{name}");
            if !value.is_finite() {
                return Err(ConfigError::field(field, "must be finite"));
            }
            // Friction may be zero (an ideal plant); masses, length, inertia and gravity may not.
            let may_be_zero = matches!(name, "cart_friction" | "pendulum_friction");
            if value < 0.0 || (value == 0.0 && !may_be_zero) {
                return Err(ConfigError::field(
                    field,
                    format!(
                        "must be {}, got {value}",
                        if may_be_zero { "non-negative" } else { "positive" }
                    ),
                ));
            }
        }
        let ml2 = params.pendulum_mass * params.length * params.length;
        if params.inertia < ml2 {
            return Err(ConfigError::field(
                "plant.cart_pendulum.inertia",
                format!(
                    "is about the pivot (I = Is + m·l²) and must be at least m·l² = {ml2}, got {}",
                    params.inertia
                ),
            ));
        }
        Ok(Self { params })
    }

    /// The linearisation (7) about the upright equilibrium, continuous time.
    pub fn linearised(&self) -> LinearModel {
        let CartPendulumParams {
            cart_mass: M,
            pendulum_mass: m,
            length: l,
            inertia: I,
            cart_friction: f,
            pendulum_friction: C,
            gravity: g,
            outputs,
        } = self.params;
        let M0 = M + m;
        let ml = m * l;
        let R = M0 * I - ml * ml;
        #[rustfmt::skip]
        let a = DMatrix::from_row_slice(4, 4, &[
            0.0, 1.0,             0.0,              0.0,
            0.0, -I * f / R,      -ml * ml * g / R, ml * C / R,
            0.0, 0.0,             0.0,              1.0,
            0.0, ml * f / R,      M0 * ml * g / R,  -M0 * C / R,
        ]);
        let b = DMatrix::from_column_slice(4, 1, &[0.0, I / R, 0.0, -ml / R]);
        let mut c = DMatrix::zeros(outputs.len(), 4);
        for (row, state) in outputs.indices().enumerate() {
            c[(row, state)] = 1.0;
        }
        LinearModel {
            a,
            b,
            c,
            discrete: false,
        }
    }

    /// The right-hand side of the nonlinear equations (5)–(6), solved for ẍ and θ̈:
    /// d/dt [x, ẋ, θ, θ̇] for the force `force` (N).
    pub fn derivative(&self, state: &[f64; 4], force: f64) -> [f64; 4] {
        let terms = self.terms(state, force);
        [state[1], terms.x_ddot, state[3], terms.theta_ddot]
    }

    /// The right-hand side f(s, F) of (5)–(6) with its Jacobians J_s = ∂f/∂s (row-major)
    /// and J_F = ∂f/∂F, differentiated by hand: with a, b, c and D of
    /// [`CartPendulum::derivative`]'s solution, for v ∈ (ẋ, θ, θ̇, F),
    ///
    /// ```text
    /// ∂ẍ/∂v = (I·a_v − c_v·b − c·b_v − ẍ·D_v) / D,   ∂θ̈/∂v = (M0·b_v − c_v·a − c·a_v − θ̈·D_v) / D
    /// ```
    ///
    /// (`nonlinear::model`'s test checks them against central differences).
    #[allow(clippy::type_complexity)]
    pub fn derivative_and_jacobian(&self, state: &[f64; 4], force: f64) -> ([f64; 4], [[f64; 4]; 4], [f64; 4]) {
        let Terms {
            inertia: I,
            total_mass: M0,
            ml,
            sin,
            cos,
            cart: a,
            pendulum: b,
            coupling: c,
            determinant: D,
            x_ddot,
            theta_ddot,
        } = self.terms(state, force);
        let CartPendulumParams {
            cart_friction: f,
            pendulum_friction: C,
            gravity: g,
            ..
        } = self.params;
        let theta_dot = state[3];
        // c and D depend on θ only, b neither on ẋ nor on F.
        let a_v = [-f, ml * theta_dot * theta_dot * cos, 2.0 * ml * theta_dot * sin, 1.0];
        let b_v = [0.0, ml * g * cos, -C, 0.0];
        let c_v = [0.0, -ml * sin, 0.0, 0.0];
        let D_v = [0.0, -2.0 * c * c_v[1], 0.0, 0.0];
        let x_ddot_v: [f64; 4] = std::array::from_fn(|v| (I * a_v[v] - c_v[v] * b - c * b_v[v] - x_ddot * D_v[v]) / D);
        let theta_ddot_v: [f64; 4] =
            std::array::from_fn(|v| (M0 * b_v[v] - c_v[v] * a - c * a_v[v] - theta_ddot * D_v[v]) / D);
        // f depends on x nowhere.
        let J_s = [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, x_ddot_v[0], x_ddot_v[1], x_ddot_v[2]],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, theta_ddot_v[0], theta_ddot_v[1], theta_ddot_v[2]],
        ];
        let J_F = [0.0, x_ddot_v[3], 0.0, theta_ddot_v[3]];
        ([state[1], x_ddot, state[3], theta_ddot], J_s, J_F)
    }

    /// The terms of (5)–(6) solved for ẍ and θ̈:
    /// [M0, m·l·cos θ; m·l·cos θ, I] · [ẍ; θ̈] = [a; b].
    fn terms(&self, state: &[f64; 4], force: f64) -> Terms {
        let CartPendulumParams {
            cart_mass: M,
            pendulum_mass: m,
            length: l,
            inertia: I,
            cart_friction: f,
            pendulum_friction: C,
            gravity: g,
            ..
        } = self.params;
        let [_, x_dot, theta, theta_dot] = *state;
        let M0 = M + m;
        let ml = m * l;
        let (sin, cos) = theta.sin_cos();
        let rhs_cart = force - f * x_dot + ml * theta_dot * theta_dot * sin;
        let rhs_pendulum = ml * g * sin - C * theta_dot;
        let coupling = ml * cos;
        let determinant = M0 * I - coupling * coupling;
        Terms {
            inertia: I,
            total_mass: M0,
            ml,
            sin,
            cos,
            cart: rhs_cart,
            pendulum: rhs_pendulum,
            coupling,
            determinant,
            x_ddot: (I * rhs_cart - coupling * rhs_pendulum) / determinant,
            theta_ddot: (M0 * rhs_pendulum - coupling * rhs_cart) / determinant,
        }
    }
}

/// The terms of the cart-pendulum's accelerations at one state and force.
struct Terms {
    inertia: f64,
    total_mass: f64,
    ml: f64,
    sin: f64,
    cos: f64,
    /// a = F − f·ẋ + m·l·θ̇²·sin θ.
    cart: f64,
    /// b = m·l·g·sin θ − C·θ̇.
    pendulum: f64,
    /// c = m·l·cos θ.
    coupling: f64,
    /// D = M0·I − c².
    determinant: f64,
    x_ddot: f64,
    theta_ddot: f64,
}

/// A linear model x' = A x + B u (or its discrete counterpart), y = C x, with m inputs
/// and p outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearModel {
    /// State matrix, n × n.
    pub a: DMatrix<f64>,
    /// Input matrix, n × m.
    pub b: DMatrix<f64>,
    /// Output matrix, p × n.
    pub c: DMatrix<f64>,
    /// Whether `a` and `b` are already discrete.
    pub discrete: bool,
}

impl LinearModel {
    /// Number of states n.
    pub fn n_states(&self) -> usize {
        self.a.nrows()
    }

    /// Number of inputs m.
    pub fn n_inputs(&self) -> usize {
        self.b.ncols()
    }

    /// Number of outputs p.
    pub fn n_outputs(&self) -> usize {
        self.c.nrows()
    }
}

/// The linear model of a configured plant: eq. (7) for the cart-pendulum, the given
/// state-space matrices after validation of their shapes and values, or a model's
/// Jacobians at its `linearise_at`.
pub fn linear_model(plant: &Plant) -> Result<LinearModel, ConfigError> {
    match plant {
        Plant::CartPendulum(params) => Ok(CartPendulum::new(*params)?.linearised()),
        Plant::StateSpace(model) => state_space_model(model),
        Plant::Model(model) => crate::equations::linearised(model),
    }
}

fn state_space_model(model: &StateSpace) -> Result<LinearModel, ConfigError> {
    let n = model.a.len();
    if n == 0 || n > MAX_STATES {
        return Err(ConfigError::field(
            "plant.state_space.a",
            format!("must have between 1 and {MAX_STATES} rows, got {n}"),
        ));
    }
    let a = matrix("plant.state_space.a", &model.a, n)?;
    if model.b.len() != n {
        return Err(ConfigError::field(
            "plant.state_space.b",
            format!("must have {n} rows (one per state), got {}", model.b.len()),
        ));
    }
    let m = model.b[0].len();
    if m == 0 || m > MAX_INPUTS {
        return Err(ConfigError::field(
            "plant.state_space.b[0]",
            format!("must have between 1 and {MAX_INPUTS} columns (one per input), got {m}"),
        ));
    }
    let b = matrix("plant.state_space.b", &model.b, m)?;
    if model.c.is_empty() || model.c.len() > MAX_OUTPUTS {
        return Err(ConfigError::field(
            "plant.state_space.c",
            format!(
                "must have between 1 and {MAX_OUTPUTS} rows (one per output), got {}",
                model.c.len()
            ),
        ));
    }
    let c = matrix("plant.state_space.c", &model.c, n)?;
    Ok(LinearModel {
        a,
        b,
        c,
        discrete: model.discrete,
    })
}

/// Checks that `values`, the list `field`, has `n` finite entries.
pub(crate) fn finite_values(field: &str, values: &[f64], n: usize) -> Result<(), ConfigError> {
    if values.len() != n {
        return Err(ConfigError::field(
            field,
            format!("must have {n} entries, got {}", values.len()),
        ));
    }
    if let Some(index) = values.iter().position(|value| !value.is_finite()) {
        return Err(ConfigError::field(format!("{field}[{index}]"), "must be finite"));
    }
    Ok(())
}

/// Builds a matrix from rows, each of which must have `columns` finite entries.
fn matrix(field: &str, rows: &[Vec<f64>], columns: usize) -> Result<DMatrix<f64>, ConfigError> {
    for (row_idx, row) in rows.iter().enumerate() {
        finite_values(&format!("{field}[{row_idx}]"), row, columns)?;
    }
    Ok(DMatrix::from_fn(rows.len(), columns, |i, j| rows[i][j]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linearisation_matches_the_jacobian_of_the_nonlinear_model() {
        // Central differences of eq. (5)–(6) at the upright equilibrium reproduce eq. (7).
        let plant = CartPendulum::new(CartPendulumParams::default()).expect("valid");
        let model = plant.linearised();
        let h = 1e-6;
        for j in 0..4 {
            let mut plus = [0.0; 4];
            let mut minus = [0.0; 4];
            plus[j] = h;
            minus[j] = -h;
            let dp = plant.derivative(&plus, 0.0);
            let dm = plant.derivative(&minus, 0.0);
            for i in 0..4 {
                let jacobian = (dp[i] - dm[i]) / (2.0 * h);
                assert!((jacobian - model.a[(i, j)]).abs() < 1e-6, "A[{i},{j}]");
            }
        }
        let dp = plant.derivative(&[0.0; 4], h);
        let dm = plant.derivative(&[0.0; 4], -h);
        for i in 0..4 {
            assert!(((dp[i] - dm[i]) / (2.0 * h) - model.b[(i, 0)]).abs() < 1e-6, "B[{i}]");
        }
    }

    #[test]
    fn upright_is_an_equilibrium_and_unstable() {
        let plant = CartPendulum::new(CartPendulumParams::default()).expect("valid");
        assert_eq!(plant.derivative(&[0.3, 0.0, 0.0, 0.0], 0.0), [0.0; 4]);
        // A small tilt accelerates the tilt further.
        assert!(plant.derivative(&[0.0, 0.0, 0.01, 0.0], 0.0)[3] > 0.0);
    }

    #[test]
    fn the_outputs_select_rows_of_c() {
        let params = CartPendulumParams {
            outputs: vec![0, 2].try_into().expect("valid"),
            ..CartPendulumParams::default()
        };
        let model = CartPendulum::new(params).expect("valid").linearised();
        assert_eq!(
            model.c,
            DMatrix::from_row_slice(2, 4, &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        );
    }

    #[test]
    fn unphysical_inertia_is_rejected() {
        let params = CartPendulumParams {
            inertia: 0.01,
            ..CartPendulumParams::default()
        };
        let error = CartPendulum::new(params).expect_err("inertia below m·l²");
        assert!(error.to_string().starts_with("plant.cart_pendulum.inertia"));
    }
}
