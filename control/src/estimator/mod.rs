//! State estimation at the server: a steady-state Kalman filter on the plant model with
//! an input-disturbance integrator (`docs/control.md`, "Estimation").
//!
//! With ξ = [x; d], d a constant disturbance on the inputs, and z the measured states:
//!
//! ```text
//! ξ(k+1) = A_e·ξ(k) + B_e·u(k) + w(k),   A_e = [Am Bm; 0 I_m],  B_e = [Bm; 0]
//! z(k)   = C_e·ξ(k) + v(k),              C_e = [S 0]  (S: the rows of I_n of `measured`)
//! w ~ N(0, diag(process_noise, disturbance_noise)),  v ~ N(0, diag(measurement_noise))
//! ```
//!
//! P, the prior covariance, solves the filter DARE
//! P = A_e·P·A_eᵀ − A_e·P·C_eᵀ·(C_e·P·C_eᵀ + R)⁻¹·C_e·P·A_eᵀ + Q_w, and the filter gain is
//! L = P·C_eᵀ·(C_e·P·C_eᵀ + R)⁻¹. Each sample:
//!
//! ```text
//! ξ⁻(k) = A_e·ξ̂(k−1) + B_e·u(k−1)        (once per sample since the last measurement)
//! ξ̂(k) = ξ⁻(k) + L·(z(k) − C_e·ξ⁻(k))
//! ```
//!
//! The estimate error evolves as (I − L·C_e)·A_e, whose spectral radius is below 1
//! exactly when (A_e, C_e) is detectable; a configuration that is not is refused.
//!
//! The innovation ν = z − C_e·ξ⁻ of a correct model with the right noises is white
//! with covariance S = C_e·P·C_eᵀ + R, so each measured value's normalised innovation
//! squared ν_i²/S_ii averages 1. [`Estimator::nis`] is that average over the last
//! [`NIS_WINDOW`] corrected samples: far above 1, the model or `measurement_noise` is
//! wrong (the noise larger than said); far below, the noise smaller than said
//! ([`NisVerdict`]). A noise said too small shows only as far as it dominates the
//! innovation: NIS ≈ 1 + R_true/(C·P·Cᵀ) as R → 0.
//!
//! A nonlinear session's filter is the extended Kalman filter of the same ξ on the RK4
//! map of the cart's nonlinear equations (`extended.rs`, [`Estimator::extended`]): it
//! predicts through φ and carries its covariance, starting from this P of the upright
//! linearisation.
//!
//! Allocates nothing per sample: [`Estimator::resume`] (or [`Estimator::initialise`]),
//! [`Estimator::predict`] and [`Estimator::correct`] work on a candidate that
//! [`Estimator::commit`] makes the estimate, so that a refused step changes nothing.
#![allow(non_snake_case)]

use nalgebra::DMatrix;

use crate::error::StepError;
use extended::ExtendedFilter;

mod design;
mod extended;

/// Samples over which [`Estimator::nis`] averages.
pub const NIS_WINDOW: usize = 100;

/// Where a window's mean NIS says the filter is wrong: beyond a factor 3 of its
/// expected 1. A right filter's mean over [`NIS_WINDOW`] white samples is 1 ± 0.14
/// (one standard deviation of χ²₁/100), so it stays inside.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NisVerdict {
    /// Above 3: the innovations are larger than the filter expects (the measurement
    /// noise larger than `measurement_noise` says, or the model wrong).
    High,
    /// Below 1/3: the measurement noise smaller than `measurement_noise` says.
    Low,
}

impl NisVerdict {
    /// The factor from 1 beyond which a mean NIS is flagged.
    pub const FACTOR: f64 = 3.0;

    /// The verdict on a window's mean NIS; `None` inside the band.
    pub fn of(mean: f64) -> Option<Self> {
        if mean > Self::FACTOR {
            Some(NisVerdict::High)
        } else if mean < 1.0 / Self::FACTOR {
            Some(NisVerdict::Low)
        } else {
            None
        }
    }
}

/// How the filter predicts and corrects.
#[derive(Debug, Clone)]
enum Filter {
    /// The steady-state filter of a linear model.
    Steady {
        /// Am by rows (n·n).
        am_rows: Vec<f64>,
        /// Bm by rows (n·m).
        bm_rows: Vec<f64>,
        /// L by rows ((n+m) · measured).
        gain_rows: Vec<f64>,
        /// S_ii, the innovation variance of each measured value.
        innovation_variance: Vec<f64>,
    },
    /// The extended filter on the nonlinear model.
    Extended(Box<ExtendedFilter>),
}

/// A session's Kalman filter: steady-state on a linear model, extended on the
/// cart's nonlinear one.
#[derive(Debug, Clone)]
pub struct Estimator {
    /// n, the plant's states.
    n: usize,
    /// m, the plant's inputs (and disturbances).
    m: usize,
    /// The measured state indices, in Measurement order.
    measured: Vec<usize>,
    filter: Filter,
    /// L ((n+m) × measured) of the steady-state filter (the extended filter's at the
    /// upright).
    gain: DMatrix<f64>,
    /// P, the steady-state filter's prior covariance ((n+m) × (n+m)); the extended
    /// filter's P₀.
    covariance: DMatrix<f64>,
    /// ξ̂ = [x̂; d̂] after the last committed measurement.
    estimate: Vec<f64>,
    /// Whether `estimate` holds anything (false until the first measurement).
    has_estimate: bool,
    /// The candidate of [`Estimator::propose`].
    candidate: Vec<f64>,
    /// A buffer for one prediction.
    scratch: Vec<f64>,
    /// The candidate's ν_i²/S_ii, and the predictions it was corrected from: S holds
    /// for one.
    nis_candidate: Vec<f64>,
    nis_predictions: usize,
    /// The last [`NIS_WINDOW`] samples' ν_i²/S_ii (a ring, by sample), their sums,
    /// how many it holds and where the next goes.
    nis_ring: Vec<f64>,
    nis_sums: Vec<f64>,
    nis_count: usize,
    nis_next: usize,
}

impl Estimator {
    /// The steady-state filter gain L ((n+m) × measured); the extended filter's at the
    /// upright, where it settles when held there.
    pub fn gain(&self) -> &DMatrix<f64> {
        &self.gain
    }

    /// The prior covariance P of the filter DARE ((n+m) × (n+m)); for the extended
    /// filter that of its upright linearisation, its P₀.
    pub fn covariance(&self) -> &DMatrix<f64> {
        &self.covariance
    }

    /// The number of measured states.
    pub fn n_measured(&self) -> usize {
        self.measured.len()
    }

    /// x̂ after the last committed measurement (n).
    pub fn state(&self) -> &[f64] {
        &self.estimate[..self.n]
    }

    /// d̂, the estimated disturbance on each input (m).
    pub fn disturbance(&self) -> &[f64] {
        &self.estimate[self.n..]
    }

    /// Whether a measurement has been committed since creation or [`Estimator::reset`].
    pub fn has_estimate(&self) -> bool {
        self.has_estimate
    }

    /// Takes over `from`'s estimate, its covariance (the extended filter's) and its NIS
    /// window: an estimator of the same dimensions on a model with other parameters.
    /// Returns false, changing nothing, unless both have the same dimensions, measured
    /// states and kind.
    pub(crate) fn carry_over(&mut self, from: &Estimator) -> bool {
        let same = (self.n, self.m, &self.measured) == (from.n, from.m, &from.measured);
        match (&mut self.filter, &from.filter) {
            (Filter::Extended(ours), Filter::Extended(theirs)) if same => ours.carry_over(theirs),
            (Filter::Steady { .. }, Filter::Steady { .. }) if same => {}
            _ => return false,
        }
        self.estimate.copy_from_slice(&from.estimate);
        self.candidate.copy_from_slice(&from.candidate);
        self.has_estimate = from.has_estimate;
        self.nis_candidate.copy_from_slice(&from.nis_candidate);
        self.nis_predictions = from.nis_predictions;
        self.nis_ring.copy_from_slice(&from.nis_ring);
        self.nis_sums.copy_from_slice(&from.nis_sums);
        (self.nis_count, self.nis_next) = (from.nis_count, from.nis_next);
        true
    }

    /// Forgets the estimate: the next measurement initialises it.
    pub fn reset(&mut self) {
        self.has_estimate = false;
    }

    /// An estimate of the heap bytes the estimator holds.
    pub fn footprint_bytes(&self) -> usize {
        let size = self.n + self.m;
        let p = self.measured.len();
        let filter = match &self.filter {
            Filter::Steady { .. } => (self.n * self.n + self.n * self.m + size * p + p) * std::mem::size_of::<f64>(),
            Filter::Extended(_) => {
                std::mem::size_of::<ExtendedFilter>() + (5 * size * size + 3 * size + p) * std::mem::size_of::<f64>()
            }
        };
        let words = size * p + size * size + 3 * size + (NIS_WINDOW + 2) * p;
        filter + words * std::mem::size_of::<f64>() + p * std::mem::size_of::<usize>()
    }

    /// Checks that `measured` holds one finite value per measured state.
    pub fn check(&self, measured: &[f64]) -> Result<(), StepError> {
        let expected = self.measured.len();
        if measured.len() != expected {
            return Err(StepError::BadMeasured {
                expected,
                got: measured.len().to_string(),
            });
        }
        match measured.iter().position(|value| !value.is_finite()) {
            Some(index) => Err(StepError::BadMeasured {
                expected,
                got: format!("a non-finite value at index {index}"),
            }),
            None => Ok(()),
        }
    }

    /// Starts a candidate at the measured states `measured`, the others and the
    /// disturbance 0 (the extended filter's covariance at P₀): the first measurement,
    /// or one after too long a gap.
    pub fn initialise(&mut self, measured: &[f64]) {
        self.nis_predictions = 0;
        self.candidate.fill(0.0);
        for (&index, &value) in self.measured.iter().zip(measured) {
            self.candidate[index] = value;
        }
        if let Filter::Extended(filter) = &mut self.filter {
            filter.initialise();
        }
    }

    /// Starts a candidate at the committed estimate; `false`, starting nothing, if
    /// there is none.
    pub fn resume(&mut self) -> bool {
        self.nis_predictions = 0;
        self.candidate.copy_from_slice(&self.estimate);
        if let Filter::Extended(filter) = &mut self.filter {
            filter.resume();
        }
        self.has_estimate
    }

    /// Predicts the candidate one sample on with the inputs `u` applied over it:
    /// x⁻ = Am·x̂ + Bm·(u + d̂), d⁻ = d̂; the extended filter x⁻ = φ(x̂, u + d̂).
    pub fn predict(&mut self, u: &[f64]) {
        let (n, m) = (self.n, self.m);
        match &mut self.filter {
            Filter::Steady { am_rows, bm_rows, .. } => {
                for i in 0..n {
                    let am_row = &am_rows[i * n..(i + 1) * n];
                    let bm_row = &bm_rows[i * m..(i + 1) * m];
                    let free: f64 = am_row.iter().zip(&self.candidate[..n]).map(|(a, x)| a * x).sum();
                    let forced: f64 = bm_row
                        .iter()
                        .zip(u.iter().zip(&self.candidate[n..]))
                        .map(|(b, (u, d))| b * (u + d))
                        .sum();
                    self.scratch[i] = free + forced;
                }
                self.candidate[..n].copy_from_slice(&self.scratch[..n]);
            }
            Filter::Extended(filter) => filter.predict(&mut self.candidate, u),
        }
        self.nis_predictions += 1;
    }

    /// Corrects the candidate with the measured values z:
    /// ξ̂ = ξ⁻ + L·(z − C_e·ξ⁻), L the steady-state gain or the extended filter's of
    /// this sample. Returns x̂.
    pub fn correct(&mut self, measured: &[f64]) -> &[f64] {
        let p = self.measured.len();
        match &mut self.filter {
            Filter::Steady {
                gain_rows,
                innovation_variance,
                ..
            } => {
                for (slot, (&index, &value)) in self.measured.iter().zip(measured).enumerate() {
                    let innovation = value - self.candidate[index];
                    self.scratch[slot] = innovation;
                    self.nis_candidate[slot] = innovation * innovation / innovation_variance[slot];
                }
                for (row, estimate) in self.candidate.iter_mut().enumerate() {
                    let gain_row = &gain_rows[row * p..(row + 1) * p];
                    *estimate += gain_row.iter().zip(&self.scratch[..p]).map(|(l, e)| l * e).sum::<f64>();
                }
            }
            Filter::Extended(filter) => {
                filter.correct(&mut self.candidate, &self.measured, measured, &mut self.nis_candidate)
            }
        }
        &self.candidate[..self.n]
    }

    /// The covariance of the candidate ξ̂, for the extended filter ((n+m) × (n+m));
    /// `None` for the steady-state filter, whose covariance is [`Estimator::covariance`].
    pub fn extended_covariance(&self) -> Option<DMatrix<f64>> {
        match &self.filter {
            Filter::Steady { .. } => None,
            Filter::Extended(filter) => Some(filter.covariance()),
        }
    }

    /// The candidate x̂.
    pub fn candidate(&self) -> &[f64] {
        &self.candidate[..self.n]
    }

    /// Makes the candidate the estimate.
    pub fn commit(&mut self) {
        self.estimate.copy_from_slice(&self.candidate);
        self.has_estimate = true;
        if let Filter::Extended(filter) = &mut self.filter {
            filter.commit();
        }
        if std::mem::take(&mut self.nis_predictions) == 1 {
            self.record_nis();
        }
    }

    /// Adds the committed sample's ν_i²/S_ii to the window.
    fn record_nis(&mut self) {
        let p = self.measured.len();
        let slot = &mut self.nis_ring[self.nis_next * p..(self.nis_next + 1) * p];
        for ((old, sum), new) in slot.iter_mut().zip(&mut self.nis_sums).zip(&self.nis_candidate) {
            *sum += new - *old;
            *old = *new;
        }
        self.nis_count = (self.nis_count + 1).min(NIS_WINDOW);
        self.nis_next = (self.nis_next + 1) % NIS_WINDOW;
        // Each lap, the sums again from the ring, so that rounding cannot build up.
        if self.nis_next == 0 {
            for (i, sum) in self.nis_sums.iter_mut().enumerate() {
                *sum = self.nis_ring.iter().skip(i).step_by(p).sum();
            }
        }
    }

    /// Each measured value's mean ν_i²/S_ii over the last samples corrected from one
    /// prediction (at most [`NIS_WINDOW`]), and how many they are; expected 1.
    pub fn nis(&self) -> (Vec<f64>, usize) {
        let count = self.nis_count.max(1) as f64;
        (self.nis_sums.iter().map(|sum| sum / count).collect(), self.nis_count)
    }
}

#[cfg(test)]
mod tests {
    use super::design::{DEFAULT_DISTURBANCE_NOISE, default_measurement_noise, default_process_noise};
    use super::*;
    use crate::error::ConfigError;
    use zmpc_proto::{EstimatorConfig, EstimatorKind, SessionConfig};

    fn cart_estimator(measured: Vec<usize>) -> Result<Estimator, ConfigError> {
        let controller = crate::Controller::new(&SessionConfig::default()).expect("valid");
        let (am, bm) = controller.discrete_model();
        let config = EstimatorConfig {
            kind: EstimatorKind::Kalman,
            measured,
            process_noise: None,
            measurement_noise: None,
            disturbance_noise: None,
        };
        Estimator::new(am, bm, &SessionConfig::default().plant, &config)
    }

    /// The mean NIS of each measured value over a run of the filter's own model (a
    /// stable one, whose states stay where rounding cannot hide the innovation), its
    /// noises as the filter assumes them, the sensors' above the process's: ≈ 1; with
    /// the measurement noise said 100× too small or too large, outside the band on
    /// every state.
    #[test]
    fn the_nis_is_one_with_the_right_noises_and_far_off_with_wrong_ones() {
        let session: SessionConfig = zmpc_proto::decode_json(
            br#"{"plant": {"state_space": {"a": [[0, 1], [-2, -0.5]], "b": [[0], [1]], "c": [[1, 0]]}}}"#,
            usize::MAX,
        )
        .expect("config");
        let controller = crate::Controller::new(&session).expect("valid");
        let (am, bm) = controller.discrete_model();
        let sigma = [1e-2, 2e-2];
        let run = |said: f64| {
            let config = EstimatorConfig {
                kind: EstimatorKind::Kalman,
                measured: vec![0, 1],
                process_noise: None,
                measurement_noise: Some(sigma.iter().map(|s| said * s * s).collect()),
                disturbance_noise: Some(vec![1e-12]),
            };
            let mut estimator = Estimator::new(am, bm, &session.plant, &config).expect("detectable");
            let noise = crate::Noise::new(3);
            let process = default_process_noise(&session.plant, 0).sqrt();
            let mut x = [0.0; 2];
            for k in 0..(3 * NIS_WINDOW as u64) {
                let z = [
                    x[0] + sigma[0] * noise.normal(0, k),
                    x[1] + sigma[1] * noise.normal(1, k),
                ];
                if k == 0 {
                    estimator.initialise(&z);
                } else {
                    assert!(estimator.resume());
                    estimator.predict(&[0.0]);
                }
                estimator.correct(&z);
                estimator.commit();
                x = [0, 1].map(|i| am[(i, 0)] * x[0] + am[(i, 1)] * x[1] + process * noise.normal(2 + i as u64, k));
            }
            estimator.nis()
        };
        let (right, samples) = run(1.0);
        assert_eq!(samples, NIS_WINDOW);
        assert!(right.iter().all(|nis| (0.7..1.3).contains(nis)), "{right:?}");
        assert!(right.iter().all(|nis| NisVerdict::of(*nis).is_none()), "{right:?}");
        let (too_small, _) = run(0.01);
        assert!(
            too_small
                .iter()
                .all(|nis| NisVerdict::of(*nis) == Some(NisVerdict::High)),
            "{too_small:?}"
        );
        let (too_large, _) = run(100.0);
        assert!(
            too_large
                .iter()
                .all(|nis| NisVerdict::of(*nis) == Some(NisVerdict::Low)),
            "{too_large:?}"
        );
    }

    /// P solves the DARE it is the solution of.
    #[test]
    fn the_covariance_solves_the_riccati_equation() {
        let estimator = cart_estimator(vec![0, 2]).expect("detectable");
        let controller = crate::Controller::new(&SessionConfig::default()).expect("valid");
        let (am, bm) = controller.discrete_model();
        let mut A = DMatrix::<f64>::identity(5, 5);
        A.view_mut((0, 0), (4, 4)).copy_from(am);
        A.view_mut((0, 4), (4, 1)).copy_from(bm);
        let C = DMatrix::from_fn(2, 5, |row, column| if column == [0, 2][row] { 1.0 } else { 0.0 });
        let plant = SessionConfig::default().plant;
        let Q = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
            5,
            (0..4)
                .map(|state| default_process_noise(&plant, state))
                .chain([DEFAULT_DISTURBANCE_NOISE]),
        ));
        let R = DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(&[
            default_measurement_noise(&plant, 0),
            default_measurement_noise(&plant, 2),
        ]));
        let P = estimator.covariance();
        let S = &C * P * C.transpose() + &R;
        let residual = &A * P * A.transpose()
            - &A * P * C.transpose() * S.try_inverse().expect("invertible") * &C * P * A.transpose()
            + &Q
            - P;
        assert!(residual.norm() <= 1e-9 * P.norm(), "residual {}", residual.norm());
    }

    /// The angle alone cannot tell the cart's position: refused.
    #[test]
    fn an_undetectable_choice_is_refused() {
        assert!(matches!(
            cart_estimator(vec![2]),
            Err(ConfigError::Field { field, .. }) if field == "estimator.measured"
        ));
        assert!(cart_estimator(vec![0]).is_ok(), "the position alone observes the cart");
        assert!(
            matches!(cart_estimator(vec![0, 4]), Err(ConfigError::Field { field, .. }) if field == "estimator.measured[1]")
        );
    }

    /// The first measurement initialises the estimate at the measured values; a refused
    /// proposal leaves the estimate as it was.
    #[test]
    fn the_first_measurement_initialises_and_only_commit_keeps() {
        let mut estimator = cart_estimator(vec![0, 2]).expect("detectable");
        assert!(!estimator.resume());
        estimator.initialise(&[0.1, 0.02]);
        assert_eq!(estimator.candidate(), [0.1, 0.0, 0.02, 0.0]);
        assert!(!estimator.has_estimate());
        estimator.commit();
        assert!(estimator.resume());
        estimator.predict(&[1.0]);
        let proposed = estimator.correct(&[0.1, 0.02]).to_vec();
        assert_eq!(estimator.state(), [0.1, 0.0, 0.02, 0.0]);
        assert_ne!(proposed, estimator.state());
        assert!(
            proposed[1] > 0.0,
            "a push to the right moves the cart right: {proposed:?}"
        );
    }
}
