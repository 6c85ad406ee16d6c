//! The filter's design: the noises of a config, the filter DARE and its gain, and the
//! detectability check (the formulation is in the module doc of [`super`]).
#![allow(non_snake_case)]

use nalgebra::DMatrix;
use zmpc_proto::{EstimatorConfig, Plant};

use super::extended::ExtendedFilter;
use super::{Estimator, Filter, NIS_WINDOW};
use crate::analysis::spectral_radius;
use crate::controller::validate_state_indices;
use crate::error::ConfigError;
use crate::nonlinear::Rk4Map;

/// Doubling steps of the DARE solver; it converges quadratically, in a few dozen.
const MAX_DOUBLINGS: usize = 200;

/// The default measurement-noise variance of a measured state: a quantisation step's
/// q²/12, with the cart's encoders (20 µm on the position, 4096 counts per revolution
/// on the angle), and 1e-6 in the state's unit squared otherwise.
pub fn default_measurement_noise(plant: &Plant, state: usize) -> f64 {
    let step: f64 = match (plant, state) {
        (Plant::CartPendulum(_), 0) => 2e-5,
        (Plant::CartPendulum(_), 2) => 2.0 * std::f64::consts::PI / 4096.0,
        _ => return 1e-6,
    };
    step * step / 12.0
}

/// The default process-noise variance of state `state` per sample: for the cart,
/// 1e-8 m² on the position, 1e-6 (m/s)² on the velocity, 1e-8 rad² on the angle and
/// 1e-4 (rad/s)² on the angular velocity; 1e-6 in the state's unit squared otherwise.
pub fn default_process_noise(plant: &Plant, state: usize) -> f64 {
    match (plant, state) {
        (Plant::CartPendulum(_), 0 | 2) => 1e-8,
        (Plant::CartPendulum(_), 1) => 1e-6,
        (Plant::CartPendulum(_), _) => 1e-4,
        _ => 1e-6,
    }
}

/// The default variance per sample of the disturbance's random walk, per input.
pub const DEFAULT_DISTURBANCE_NOISE: f64 = 0.01;

/// The diagonals of Q_w (the process noise of ξ, states then disturbances) and of R
/// (the measurement noise, by measured value) a filter is designed for.
struct Noises {
    process: Vec<f64>,
    measurement: Vec<f64>,
}

impl Estimator {
    /// Designs the filter of `config` for the discrete plant (Am, Bm) of `plant`.
    pub fn new(
        am: &DMatrix<f64>,
        bm: &DMatrix<f64>,
        plant: &Plant,
        config: &EstimatorConfig,
    ) -> Result<Self, ConfigError> {
        Self::design(am, bm, plant, config).map(|(estimator, _)| estimator)
    }

    /// The extended filter of `config` on the nonlinear RK4 map `model` of `plant`. Its
    /// P₀, and the check that the measured states tell the others, are those of the
    /// steady-state filter on the map's linearisation at (`states`, `inputs`): the
    /// cart's upright, a model's reference point.
    pub fn extended(
        model: &Rk4Map,
        (states, inputs): (&[f64], &[f64]),
        plant: &Plant,
        config: &EstimatorConfig,
    ) -> Result<Self, ConfigError> {
        let mut model = model.clone();
        let (n, m) = (model.n_states(), model.n_inputs());
        let (mut next, mut A, mut B) = (vec![0.0; n], vec![0.0; n * n], vec![0.0; n * m]);
        model.linearise(states, inputs, &mut next, &mut A, &mut B);
        if !A.iter().chain(&B).all(|value| value.is_finite()) {
            return Err(ConfigError::field(
                "estimator",
                "the plant's linearisation at its reference point is not finite, so no filter can be designed there",
            ));
        }
        let am = DMatrix::from_row_slice(n, n, &A);
        let bm = DMatrix::from_row_slice(n, m, &B);
        let (mut estimator, noises) = Self::design(&am, &bm, plant, config)?;
        estimator.filter = Filter::Extended(Box::new(ExtendedFilter::new(
            model,
            noises.process,
            noises.measurement,
            &estimator.covariance,
        )));
        Ok(estimator)
    }

    /// The steady-state filter, with the noises it was designed for.
    fn design(
        am: &DMatrix<f64>,
        bm: &DMatrix<f64>,
        plant: &Plant,
        config: &EstimatorConfig,
    ) -> Result<(Self, Noises), ConfigError> {
        let (n, m) = (am.nrows(), bm.ncols());
        let measured = config.measured.clone();
        if measured.is_empty() {
            return Err(ConfigError::field("estimator.measured", "must list at least one state"));
        }
        validate_state_indices("estimator.measured", &measured, n)?;
        let variances =
            |field: &str, given: &Option<Vec<f64>>, expected: usize, positive: bool, default: &dyn Fn(usize) -> f64| {
                let values = given.clone().unwrap_or_else(|| (0..expected).map(default).collect());
                if values.len() != expected {
                    return Err(ConfigError::field(
                        field,
                        format!("must have {expected} entries, got {}", values.len()),
                    ));
                }
                match values
                    .iter()
                    .position(|&value| !(value.is_finite() && (value > 0.0 || (!positive && value == 0.0))))
                {
                    Some(index) => Err(ConfigError::field(
                        format!("{field}[{index}]"),
                        format!(
                            "must be a finite variance {}, got {}",
                            if positive { "> 0" } else { "≥ 0" },
                            values[index]
                        ),
                    )),
                    None => Ok(values),
                }
            };
        let process = variances("estimator.process_noise", &config.process_noise, n, false, &|state| {
            default_process_noise(plant, state)
        })?;
        let disturbance = variances(
            "estimator.disturbance_noise",
            &config.disturbance_noise,
            m,
            true,
            &|_| DEFAULT_DISTURBANCE_NOISE,
        )?;
        let measurement = variances(
            "estimator.measurement_noise",
            &config.measurement_noise,
            measured.len(),
            true,
            &|slot| default_measurement_noise(plant, measured[slot]),
        )?;

        let size = n + m;
        let mut A_e = DMatrix::<f64>::identity(size, size);
        A_e.view_mut((0, 0), (n, n)).copy_from(am);
        A_e.view_mut((0, n), (n, m)).copy_from(bm);
        let C_e = DMatrix::from_fn(
            measured.len(),
            size,
            |row, column| {
                if column == measured[row] { 1.0 } else { 0.0 }
            },
        );
        let Q_w = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
            size,
            process.iter().chain(&disturbance).copied(),
        ));
        let R = DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(&measurement));
        let undetectable = || {
            ConfigError::field(
                "estimator.measured",
                "the plant with a disturbance on each input is not detectable from these states; measure more of them",
            )
        };
        let covariance = filter_dare(&A_e, &C_e, &Q_w, &R).ok_or_else(undetectable)?;
        let innovation = &C_e * &covariance * C_e.transpose() + &R;
        let innovation_variance: Vec<f64> = innovation.diagonal().iter().copied().collect();
        let gain = &covariance * C_e.transpose() * innovation.try_inverse().ok_or_else(undetectable)?;
        let error_dynamics = (DMatrix::identity(size, size) - &gain * &C_e) * &A_e;
        match spectral_radius(&error_dynamics) {
            Some(radius) if radius < 1.0 - 1e-9 && gain.iter().all(|value| value.is_finite()) => {}
            _ => return Err(undetectable()),
        }
        let p = measured.len();
        let filter = Filter::Steady {
            am_rows: am.transpose().as_slice().to_vec(),
            bm_rows: bm.transpose().as_slice().to_vec(),
            gain_rows: gain.transpose().as_slice().to_vec(),
            innovation_variance,
        };
        let estimator = Self {
            filter,
            nis_candidate: vec![0.0; p],
            nis_predictions: 0,
            nis_ring: vec![0.0; NIS_WINDOW * p],
            nis_sums: vec![0.0; p],
            nis_count: 0,
            nis_next: 0,
            n,
            m,
            gain,
            covariance,
            estimate: vec![0.0; size],
            has_estimate: false,
            candidate: vec![0.0; size],
            scratch: vec![0.0; size],
            measured,
        };
        let noises = Noises {
            process: process.into_iter().chain(disturbance).collect(),
            measurement,
        };
        Ok((estimator, noises))
    }
}

/// The stabilising solution P of the filter DARE
/// P = A·P·Aᵀ − A·P·Cᵀ·(C·P·Cᵀ + R)⁻¹·C·P·Aᵀ + Q, by the structure-preserving doubling
/// algorithm on its dual control form (Chu, Fan & Lin 2005): with Â = Aᵀ, G = Cᵀ·R⁻¹·C,
/// H = Q, the iteration
/// Â ← Â·W⁻¹·Â, G ← G + Â·W⁻¹·G·Âᵀ, H ← H + Âᵀ·H·W⁻¹·Â, W = I + G·H,
/// converges quadratically to H = P. `None` if it does not converge to a finite P.
fn filter_dare(A: &DMatrix<f64>, C: &DMatrix<f64>, Q: &DMatrix<f64>, R: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let size = A.nrows();
    let identity = DMatrix::<f64>::identity(size, size);
    let mut a = A.transpose();
    let mut g = C.transpose() * R.clone().try_inverse()? * C;
    let mut h = Q.clone();
    for _ in 0..MAX_DOUBLINGS {
        let w_inverse = (&identity + &g * &h).try_inverse()?;
        let w_inverse_a = &w_inverse * &a;
        let h_next = &h + a.transpose() * &h * &w_inverse_a;
        let g_next = &g + &a * &w_inverse * &g * a.transpose();
        a = &a * &w_inverse_a;
        let change = (&h_next - &h).norm();
        h = h_next;
        g = g_next;
        if !h.iter().all(|value| value.is_finite()) {
            return None;
        }
        if change <= 1e-14 * h.norm().max(1e-300) {
            // Symmetrise away the rounding.
            return Some((&h + h.transpose()) * 0.5);
        }
    }
    None
}
