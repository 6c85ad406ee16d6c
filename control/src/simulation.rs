//! The plant integrated in time, for offline closed-loop runs and the edge agent's
//! simulator.
//!
//! The cart-pendulum is the nonlinear model (5)–(6), integrated by the classic
//! fourth-order Runge–Kutta method with `substeps` equal steps per sample. The force is
//! held constant over each sample (zero-order hold). A continuous state-space plant is
//! integrated the same way, and so is a model written as equations (its tape's f); a
//! discrete one is iterated once per sample.
//!
//! A run's reference is a [`ReferenceSchedule`]: piecewise constant in time, from a
//! scenario's set-point changes. An edge that reads only some states, quantised and
//! noisy, is a [`Sensor`], whose noise comes from the seeded, counter-based [`Noise`].

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};
use zmpc_model::Model;
use zmpc_proto::{MeasurementModel, Plant, ReferenceValue, SetPointChange};

use crate::equations;
use crate::error::ConfigError;
use crate::plant::{CartPendulum, linear_model};

/// A plant that can be advanced by one sample.
#[derive(Debug, Clone)]
pub enum SimulatedPlant {
    /// The nonlinear cart-pendulum of eq. (5)–(6).
    CartPendulum(CartPendulum),
    /// x' = A x + B u.
    Continuous {
        /// A (n × n).
        a: DMatrix<f64>,
        /// B (n × m).
        b: DMatrix<f64>,
    },
    /// x(k+1) = A x(k) + B u(k).
    Discrete {
        /// A (n × n).
        a: DMatrix<f64>,
        /// B (n × m).
        b: DMatrix<f64>,
    },
    /// ẋ = f(x, u) of a model written as equations.
    Model(Arc<Model>),
}

impl SimulatedPlant {
    /// The true plant of a configuration: the nonlinear cart-pendulum, or the linear plant.
    pub fn new(plant: &Plant) -> Result<Self, ConfigError> {
        Ok(match plant {
            Plant::CartPendulum(params) => SimulatedPlant::CartPendulum(CartPendulum::new(*params)?),
            Plant::Model(model) => SimulatedPlant::Model(equations::compile_model(model)?),
            Plant::StateSpace(_) => {
                let model = linear_model(plant)?;
                if model.discrete {
                    SimulatedPlant::Discrete { a: model.a, b: model.b }
                } else {
                    SimulatedPlant::Continuous { a: model.a, b: model.b }
                }
            }
        })
    }

    /// Number of states.
    pub fn n_states(&self) -> usize {
        match self {
            SimulatedPlant::CartPendulum(_) => 4,
            SimulatedPlant::Continuous { a, .. } | SimulatedPlant::Discrete { a, .. } => a.nrows(),
            SimulatedPlant::Model(model) => model.n_states(),
        }
    }

    /// Whether the plant is discrete: it advances by whole samples only, so that a
    /// caller changing the inputs within a sample cannot integrate it in between.
    pub fn is_discrete(&self) -> bool {
        matches!(self, SimulatedPlant::Discrete { .. })
    }

    /// Number of inputs m.
    pub fn n_inputs(&self) -> usize {
        match self {
            SimulatedPlant::CartPendulum(_) => 1,
            SimulatedPlant::Continuous { b, .. } | SimulatedPlant::Discrete { b, .. } => b.ncols(),
            SimulatedPlant::Model(model) => model.n_inputs(),
        }
    }

    /// Advances `state` by one sample of `ts` seconds with the inputs `inputs` held (the
    /// force on the cart), using `substeps` RK4 steps for continuous plants.
    ///
    /// # Panics
    /// If `state` does not have [`Self::n_states`] entries or `inputs`
    /// [`Self::n_inputs`].
    pub fn advance(&self, state: &mut [f64], inputs: &[f64], ts: f64, substeps: usize) {
        assert_eq!(state.len(), self.n_states(), "state dimension");
        assert_eq!(inputs.len(), self.n_inputs(), "input dimension");
        let dt = ts / substeps as f64;
        match self {
            SimulatedPlant::CartPendulum(plant) => {
                let force = inputs[0];
                let mut x = [state[0], state[1], state[2], state[3]];
                for _ in 0..substeps {
                    x = rk4(&x, dt, |s| plant.derivative(s, force));
                }
                state.copy_from_slice(&x);
            }
            SimulatedPlant::Continuous { a, b } => {
                let mut x = DVector::from_column_slice(state);
                let forced = b * DVector::from_column_slice(inputs);
                let derivative = |s: &DVector<f64>| a * s + &forced;
                for _ in 0..substeps {
                    let k1 = derivative(&x);
                    let k2 = derivative(&(&x + &k1 * (dt / 2.0)));
                    let k3 = derivative(&(&x + &k2 * (dt / 2.0)));
                    let k4 = derivative(&(&x + &k3 * dt));
                    x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (dt / 6.0);
                }
                state.copy_from_slice(x.as_slice());
            }
            SimulatedPlant::Discrete { a, b } => {
                let x = a * DVector::from_column_slice(state) + b * DVector::from_column_slice(inputs);
                state.copy_from_slice(x.as_slice());
            }
            SimulatedPlant::Model(model) => equations::advance(model, state, inputs, ts, substeps),
        }
    }
}

/// The angle past which a simulated pendulum counts as fallen, in rad (about 20°): the
/// fault study, the load carts and the tests judge a fall by it.
pub const FALL_ANGLE: f64 = 0.35;

/// The piecewise-constant reference of a scenario, of one value per output.
#[derive(Debug, Clone)]
pub struct ReferenceSchedule {
    /// The changes, in increasing `t_from`.
    changes: Vec<SetPointChange>,
    /// The reference before the first change: zeros.
    before: Vec<f64>,
    /// Tolerance on comparing a sample time k·ts with a `t_from`, so that a change at
    /// t = 1.0 takes effect at k = 10 with ts = 0.1 despite rounding of k·ts.
    time_tolerance: f64,
}

impl ReferenceSchedule {
    /// The schedule of `changes` sampled with period `ts`, for `outputs` outputs (every
    /// change must hold that many values; see `scenario` validation).
    pub fn new(changes: &[SetPointChange], ts: f64, outputs: usize) -> Self {
        Self {
            changes: changes.to_vec(),
            before: vec![0.0; outputs],
            time_tolerance: 1e-9 * ts,
        }
    }

    /// r(t): the values of the last change with t_from ≤ t, or zeros before the first.
    pub fn value_at(&self, t: f64) -> &[f64] {
        self.changes
            .iter()
            .take_while(|change| change.t_from <= t + self.time_tolerance)
            .last()
            .map_or(&self.before, |change| &change.value)
    }

    /// The Measurement `reference` of sample `sample` with period `ts`: r(k) held over
    /// the window, or with `preview` = Some(np) the np values r(k+1..k+np); a number or
    /// np numbers for one output, p numbers or np lists of p for several.
    pub fn wire_reference(&self, sample: u64, ts: f64, preview: Option<usize>) -> ReferenceValue {
        let at = |sample: u64| self.value_at(sample as f64 * ts);
        match (preview, self.before.len()) {
            (Some(np), 1) => ReferenceValue::List((1..=np as u64).map(|i| at(sample + i)[0]).collect()),
            (Some(np), _) => ReferenceValue::Rows((1..=np as u64).map(|i| at(sample + i).to_vec()).collect()),
            (None, 1) => ReferenceValue::SetPoint(at(sample)[0]),
            (None, _) => ReferenceValue::List(at(sample).to_vec()),
        }
    }
}

/// One classic RK4 step of length `dt` for a 4-state system.
fn rk4(x: &[f64; 4], dt: f64, derivative: impl Fn(&[f64; 4]) -> [f64; 4]) -> [f64; 4] {
    let shifted = |base: &[f64; 4], slope: &[f64; 4], scale: f64| std::array::from_fn(|i| base[i] + slope[i] * scale);
    let k1 = derivative(x);
    let k2 = derivative(&shifted(x, &k1, dt / 2.0));
    let k3 = derivative(&shifted(x, &k2, dt / 2.0));
    let k4 = derivative(&shifted(x, &k3, dt));
    std::array::from_fn(|i| x[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_proto::{CartPendulumParams, StateSpace};

    #[test]
    fn schedule_switches_exactly_at_the_sample() {
        let schedule = ReferenceSchedule::new(
            &[SetPointChange::scalar(1.0, 1.0), SetPointChange::scalar(8.0, 0.0)],
            0.1,
            1,
        );
        assert_eq!(schedule.value_at(0.0), [0.0]);
        assert_eq!(schedule.value_at(9.0 * 0.1), [0.0]);
        assert_eq!(schedule.value_at(10.0 * 0.1), [1.0]);
        assert_eq!(schedule.value_at(80.0 * 0.1), [0.0]);
    }

    #[test]
    fn rk4_is_fourth_order_on_the_nonlinear_pendulum() {
        // Halving the step divides the error by about 2⁴ = 16.
        let plant = SimulatedPlant::new(&Plant::CartPendulum(CartPendulumParams::default())).expect("valid");
        let run = |substeps| {
            let mut state = [0.0, 0.0, 0.3, 0.0];
            plant.advance(&mut state, &[2.0], 0.4, substeps);
            state
        };
        let reference = run(2048);
        let coarse = (run(8)[2] - reference[2]).abs();
        let fine = (run(16)[2] - reference[2]).abs();
        let ratio = coarse / fine;
        assert!((12.0..20.0).contains(&ratio), "ratio {ratio}");
    }

    #[test]
    fn continuous_linear_plant_matches_the_exponential() {
        let plant = SimulatedPlant::new(&Plant::StateSpace(StateSpace {
            a: vec![vec![-1.0]],
            b: vec![vec![0.0]],
            c: vec![vec![1.0]],
            discrete: false,
        }))
        .expect("valid");
        let mut state = [1.0];
        plant.advance(&mut state, &[0.0], 0.5, 50);
        assert!((state[0] - (-0.5f64).exp()).abs() < 1e-10);
    }
}

/// SplitMix64 (Steele, Lea & Flood, 2014), the mixing function of [`Noise`].
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Seeded, counter-based random numbers: draw `index` of stream `stream` depends on
/// nothing else, so that runs compared with one seed meet the identical noise and a run
/// replays bit for bit. SplitMix64 as a hash of (seed, stream, index): a fixed,
/// documented function, so that results do not move with a library's version.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Noise {
    seed: u64,
}

impl Noise {
    /// The draws of run `seed`.
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }

    /// A uniform number in [0, 1): draw `index` of `stream`.
    pub fn uniform(&self, stream: u64, index: u64) -> f64 {
        let key = splitmix64(self.seed ^ splitmix64(stream << 56 ^ index));
        (splitmix64(key) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A standard normal number (Box–Muller over two uniforms): draw `index` of `stream`.
    pub fn normal(&self, stream: u64, index: u64) -> f64 {
        let u1 = 1.0 - self.uniform(stream, 2 * index);
        let u2 = self.uniform(stream, 2 * index + 1);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// What an edge reads of a simulated plant: some states, each with Gaussian noise of a
/// given standard deviation, then rounded to a multiple of its quantisation step (a
/// scenario's `measurement`).
#[derive(Debug, Clone, PartialEq)]
pub struct Sensor {
    measured: Vec<usize>,
    quantise: Vec<f64>,
    noise: Vec<f64>,
    draws: Noise,
}

impl Sensor {
    /// The noise stream of a sensor's draws.
    const STREAM: u64 = 0x5e;

    /// The sensor of `model` on a plant with `n_states` states.
    pub fn new(model: &MeasurementModel, n_states: usize) -> Result<Self, ConfigError> {
        let count = model.measured.len();
        if count == 0 {
            return Err(ConfigError::field(
                "measurement.measured",
                "must list at least one state",
            ));
        }
        if let Some(slot) = model.measured.iter().position(|&index| index >= n_states) {
            return Err(ConfigError::field(
                format!("measurement.measured[{slot}]"),
                format!("must be below the number of plant states {n_states}"),
            ));
        }
        let per_state = |field: &str, values: &Option<Vec<f64>>| match values {
            None => Ok(vec![0.0; count]),
            Some(values) if values.len() != count => Err(ConfigError::field(
                field,
                format!("must have one entry per measured state ({count}), got {}", values.len()),
            )),
            Some(values) => match values.iter().position(|value| !(value.is_finite() && *value >= 0.0)) {
                Some(index) => Err(ConfigError::field(
                    format!("{field}[{index}]"),
                    "must be a finite number ≥ 0",
                )),
                None => Ok(values.clone()),
            },
        };
        Ok(Self {
            measured: model.measured.clone(),
            quantise: per_state("measurement.quantise", &model.quantise)?,
            noise: per_state("measurement.noise", &model.noise)?,
            draws: Noise::new(model.seed),
        })
    }

    /// The state indices read, in order.
    pub fn measured(&self) -> &[usize] {
        &self.measured
    }

    /// The reading of `state` at sample `sample`: x_i + σ_i·n, rounded to a multiple of
    /// q_i (when q_i > 0), for each measured state i.
    pub fn read(&self, state: &[f64], sample: u64) -> Vec<f64> {
        let count = self.measured.len() as u64;
        self.measured
            .iter()
            .zip(self.quantise.iter().zip(&self.noise))
            .enumerate()
            .map(|(slot, (&index, (&step, &sigma)))| {
                let noisy = state[index] + sigma * self.draws.normal(Self::STREAM, sample * count + slot as u64);
                if step > 0.0 {
                    (noisy / step).round() * step
                } else {
                    noisy
                }
            })
            .collect()
    }
}
