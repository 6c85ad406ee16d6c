//! The cart-pendulum's physical parameters: the multiple-shooting fit of
//! [`crate::shooting`] on the nonlinear model (5)–(6), integrated by RK4.
//!
//! Any parameter can be held at the recorded configuration's value. The equations see
//! cart_mass M, pendulum_mass m and length l only as M + m and m·l, so at least one
//! of those three must be fixed. A free parameter is fitted as a multiple of its
//! recorded value (of one unit where that is 0, a friction), and starts there.

use zmpc_control::CartPendulum;
use zmpc_control::SimulatedPlant;
use zmpc_proto::{CartPendulumParams, Plant};

use crate::error::IdentifyError;
use crate::experiment::Experiment;
use crate::shooting::{self, Model};
use crate::{Identification, ParameterEstimate};

/// The parameters of eq. (5)–(6), by their config names.
pub const PARAMETER_NAMES: [&str; 7] = [
    "cart_mass",
    "pendulum_mass",
    "length",
    "inertia",
    "cart_friction",
    "pendulum_friction",
    "gravity",
];

/// How to fit the cart-pendulum.
#[derive(Debug, Clone, PartialEq)]
pub struct CartOptions {
    /// The parameters held at the recorded configuration's values, by config name.
    pub fixed: Vec<String>,
    /// Samples per shooting window; `None`: one second's worth.
    pub window: Option<usize>,
    /// RK4 steps per sample.
    pub substeps: usize,
}

impl Default for CartOptions {
    /// Gravity and the length fixed, one-second windows, 10 RK4 steps per sample.
    fn default() -> Self {
        Self {
            fixed: vec!["gravity".to_string(), "length".to_string()],
            window: None,
            substeps: 10,
        }
    }
}

fn values(params: &CartPendulumParams) -> [f64; 7] {
    [
        params.cart_mass,
        params.pendulum_mass,
        params.length,
        params.inertia,
        params.cart_friction,
        params.pendulum_friction,
        params.gravity,
    ]
}

fn params_of(values: &[f64; 7], outputs: &CartPendulumParams) -> CartPendulumParams {
    CartPendulumParams {
        cart_mass: values[0],
        pendulum_mass: values[1],
        length: values[2],
        inertia: values[3],
        cart_friction: values[4],
        pendulum_friction: values[5],
        gravity: values[6],
        outputs: outputs.outputs,
    }
}

/// The cart with some parameters fixed.
struct Cart {
    recorded: CartPendulumParams,
    free: Vec<usize>,
}

impl Cart {
    fn with(&self, free: &[f64]) -> [f64; 7] {
        let mut all = values(&self.recorded);
        for (&index, value) in self.free.iter().zip(free) {
            all[index] = *value;
        }
        all
    }
}

impl Model for Cart {
    fn n_states(&self) -> usize {
        4
    }

    fn names(&self) -> Vec<String> {
        self.free
            .iter()
            .map(|&index| PARAMETER_NAMES[index].to_string())
            .collect()
    }

    fn plant(&self, free: &[f64]) -> Option<SimulatedPlant> {
        let all = self.with(free);
        let [cart, pendulum, length, inertia, _, _, gravity] = all;
        let ml = pendulum * length;
        // The mass matrix [M + m, m·l·cos θ; m·l·cos θ, I] stays invertible.
        let positive = cart > 0.0 && pendulum > 0.0 && length > 0.0 && inertia > 0.0 && gravity > 0.0;
        (positive && (cart + pendulum) * inertia > ml * ml).then(|| {
            SimulatedPlant::CartPendulum(CartPendulum {
                params: params_of(&all, &self.recorded),
            })
        })
    }

    /// A velocity (states 1 and 3) from the difference of its measured position.
    fn guess_state(&self, index: usize, measured: &dyn Fn(usize, usize) -> Option<f64>, ts: f64) -> f64 {
        let velocity = || {
            let position = index.checked_sub(1).filter(|_| index % 2 == 1)?;
            Some((measured(1, position)? - measured(0, position)?) / ts)
        };
        velocity().unwrap_or(0.0)
    }
}

/// The free parameters' indices, after checking the names and the structure.
fn free_parameters(fixed: &[String]) -> Result<Vec<usize>, IdentifyError> {
    let mut is_fixed = [false; 7];
    for name in fixed {
        let name = name.trim();
        let index = PARAMETER_NAMES
            .iter()
            .position(|candidate| *candidate == name)
            .ok_or_else(|| IdentifyError::UnknownParameter(name.to_string()))?;
        is_fixed[index] = true;
    }
    if !(is_fixed[0] || is_fixed[1] || is_fixed[2]) {
        return Err(IdentifyError::Structural(
            "the equations (5)–(6) see cart_mass M, pendulum_mass m and length l only as M + m and m·l: \
             with all three free, only M + m, m·l, the inertia, the frictions and gravity are identifiable; \
             fix one of the three (e.g. --fix gravity,length)"
                .to_string(),
        ));
    }
    let free: Vec<usize> = (0..7).filter(|&index| !is_fixed[index]).collect();
    if free.is_empty() {
        return Err(IdentifyError::Structural(
            "every parameter is fixed: nothing to identify".to_string(),
        ));
    }
    Ok(free)
}

/// Identifies the cart-pendulum of `experiment`, starting from its recorded parameters.
pub fn identify(experiment: &Experiment, options: &CartOptions) -> Result<Identification, IdentifyError> {
    let Plant::CartPendulum(recorded) = &experiment.config.plant else {
        return Err(IdentifyError::WrongPlant {
            recorded: format!("a state_space model of {} states", experiment.config.plant.n_states()),
            asked: "cart_pendulum",
        });
    };
    let cart = Cart {
        recorded: *recorded,
        free: free_parameters(&options.fixed)?,
    };
    let recorded_values = values(recorded);
    let start: Vec<f64> = cart.free.iter().map(|&index| recorded_values[index]).collect();
    let scale: Vec<f64> = start
        .iter()
        .map(|&value| if value > 0.0 { value } else { 1.0 })
        .collect();
    let window = options.window.unwrap_or((1.0 / experiment.config.ts).round() as usize);
    let fitted = shooting::fit(experiment, &cart, &start, &scale, window, options.substeps)?;
    let all = cart.with(&fitted.values);
    let params = params_of(&all, recorded);
    CartPendulum::new(params).map_err(|error| {
        IdentifyError::Fit(format!(
            "the identified parameters are not physical ({error}); fix those the recording cannot tell"
        ))
    })?;
    let plant = SimulatedPlant::CartPendulum(CartPendulum { params });
    let one_step = crate::one_step_rms(experiment, &plant, options.substeps);
    let estimates = PARAMETER_NAMES
        .iter()
        .enumerate()
        .map(|(index, name)| ParameterEstimate {
            name: name.to_string(),
            value: all[index],
            standard_error: cart
                .free
                .iter()
                .position(|&free| free == index)
                .map(|slot| fitted.standard_errors[slot]),
        })
        .collect();
    Ok(Identification::new(
        Plant::CartPendulum(params),
        estimates,
        fitted,
        one_step,
        experiment,
    ))
}
