//! Delay compensation at the server: predicting a measured state forward over the
//! network's delay with the forces the server itself commanded.
//!
//! An edge whose round trip exceeds its deadline measures x(k) and asks for the Command
//! of sample k + L (`lead` L). Over samples k … k+L−1 it will apply, in order: its
//! known u(k) (`u_applied`), then the Commands for those samples, which the server has
//! already computed from earlier Measurements. A sample whose Command the server never
//! computed (its Measurement was lost) gets what the edge falls back on: the newest
//! earlier plan, u_plan[j − seq], else the force before it. So
//!
//!   x̂(k+L) = f(… f(f(x(k), u(k)), u(k+1)) …, u(k+L−1)),
//!
//! with f one sample of the plant model (the nonlinear cart by RK4). The prediction errs
//! only where a Command was lost on the way back, which the server cannot know.
//!
//! Allocates nothing per call: the history is a ring of preallocated plans.

use zmpc_proto::limits::MAX_LEAD;

use crate::error::{ConfigError, StepError};
use crate::simulation::SimulatedPlant;

/// RK4 steps per sample of the prediction.
const SUBSTEPS: usize = 10;

/// The server's recent Commands and the model to predict with.
#[derive(Debug, Clone)]
pub struct LeadPredictor {
    model: SimulatedPlant,
    ts: f64,
    /// Ring of (seq, u_plan): slot seq % capacity; `None` when empty.
    seqs: Vec<Option<u64>>,
    plans: Vec<Vec<f64>>,
    /// The length of a plan, nc·m.
    plan_len: usize,
    /// The number of inputs m.
    inputs: usize,
    /// The predicted state.
    predicted: Vec<f64>,
    /// The inputs applied over the sample being predicted.
    force: Vec<f64>,
}

impl LeadPredictor {
    /// The predictor of a controller with period `ts` and control horizon `nc`.
    pub fn new(plant: &zmpc_proto::Plant, ts: f64, nc: usize) -> Result<Self, ConfigError> {
        let model = SimulatedPlant::new(plant)?;
        let capacity = MAX_LEAD as usize + 1;
        let inputs = model.n_inputs();
        Ok(Self {
            predicted: vec![0.0; model.n_states()],
            force: vec![0.0; inputs],
            model,
            ts,
            seqs: vec![None; capacity],
            plans: vec![Vec::with_capacity(nc * inputs); capacity],
            plan_len: nc * inputs,
            inputs,
        })
    }

    /// Predicts with `model` from now on (a model plant with new parameters, of the same
    /// dimensions), keeping the plans.
    pub(crate) fn replant(&mut self, model: SimulatedPlant) {
        self.model = model;
    }

    /// An estimate of the heap bytes the predictor holds once its history is full: a
    /// slot per remembered plan (its seq and a plan of nc forces) and the model's state.
    pub fn footprint_bytes(&self) -> usize {
        let word = std::mem::size_of::<f64>();
        let slot = std::mem::size_of::<(Option<u64>, Vec<f64>)>() + self.plan_len * word;
        self.plans.len() * slot + (2 * self.predicted.len() + self.inputs) * word
    }

    /// Remembers the plan of the Command answering `seq`.
    pub fn record(&mut self, seq: u64, u_plan: &[f64]) {
        let slot = (seq % self.seqs.len() as u64) as usize;
        self.seqs[slot] = Some(seq);
        self.plans[slot].clear();
        self.plans[slot].extend_from_slice(u_plan);
    }

    /// Forgets every Command (a reset or a restart).
    pub fn clear(&mut self) {
        self.seqs.fill(None);
    }

    /// Where the inputs the edge applies at the sample of `seq` are planned: that
    /// Command's u, else the newest earlier plan's element for it, as (slot, offset).
    /// `None`: no remembered plan reaches it, and the edge holds its inputs.
    fn planned(&self, seq: u64) -> Option<(usize, usize)> {
        let m = self.inputs;
        for back in 0..self.seqs.len() as u64 {
            let earlier = seq.checked_sub(back)?;
            let slot = (earlier % self.seqs.len() as u64) as usize;
            let offset = back as usize;
            if self.seqs[slot] == Some(earlier) && self.plans[slot].len() >= (offset + 1) * m {
                return Some((slot, offset));
            }
        }
        None
    }

    /// The inputs the edge applies at the sample of `seq`, or `held` if no plan reaches it.
    pub(crate) fn force_for<'a>(&'a self, seq: u64, held: &'a [f64]) -> &'a [f64] {
        let m = self.inputs;
        self.planned(seq)
            .map_or(held, |(slot, offset)| &self.plans[slot][offset * m..(offset + 1) * m])
    }

    /// x̂ for Measurement `seq` with `lead`: from `state` = x(k), k = seq − 1 − lead,
    /// through `u_applied` = u(k) and the inputs of samples k+1 … seq − 2. Returns the
    /// predicted state and u(seq − 2), the inputs before the predicted sample.
    pub fn predict(
        &mut self,
        state: &[f64],
        u_applied: &[f64],
        seq: u64,
        lead: u32,
    ) -> Result<(&[f64], &[f64]), StepError> {
        if lead > MAX_LEAD {
            return Err(StepError::BadLead {
                max: MAX_LEAD,
                got: lead,
            });
        }
        if state.len() != self.predicted.len() {
            return Err(StepError::BadState {
                expected: self.predicted.len(),
                got: state.len().to_string(),
            });
        }
        if let Some(index) = state.iter().position(|value| !value.is_finite()) {
            return Err(StepError::BadState {
                expected: self.predicted.len(),
                got: format!("a non-finite value at index {index}"),
            });
        }
        crate::controller::check_applied_input(u_applied, self.inputs)?;
        self.predicted.copy_from_slice(state);
        // Seq of the measured sample k is seq − lead; the inputs are those of seqs
        // seq − lead … seq − 1, the first one known.
        let first = seq.saturating_sub(u64::from(lead));
        self.force.copy_from_slice(u_applied);
        let m = self.inputs;
        for sample_seq in first..seq {
            if sample_seq > first
                && let Some((slot, offset)) = self.planned(sample_seq)
            {
                self.force
                    .copy_from_slice(&self.plans[slot][offset * m..(offset + 1) * m]);
            }
            self.model.advance(&mut self.predicted, &self.force, self.ts, SUBSTEPS);
        }
        if self.predicted.iter().any(|x| !x.is_finite()) {
            return Err(StepError::NonFiniteResult);
        }
        Ok((&self.predicted, &self.force))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_proto::SessionConfig;

    fn predictor() -> LeadPredictor {
        let config = SessionConfig::default();
        LeadPredictor::new(&config.plant, config.ts, config.nc).expect("valid")
    }

    /// With every Command known, the prediction is the plant run through those forces.
    #[test]
    fn prediction_follows_the_commanded_forces() {
        let mut lead = predictor();
        lead.record(11, &[2.0, 2.5, 3.0]);
        lead.record(12, &[-1.0, 0.0, 0.0]);
        let x = [0.1, 0.0, 0.05, 0.0];
        let (predicted, u_last) = lead.predict(&x, &[1.5], 13, 3).expect("predict");
        let model = SimulatedPlant::new(&SessionConfig::default().plant).expect("valid");
        let mut expected = x;
        for u in [1.5, 2.0, -1.0] {
            model.advance(&mut expected, &[u], 0.1, SUBSTEPS);
        }
        assert_eq!(predicted, expected);
        assert_eq!(u_last, [-1.0]);
    }

    /// A sample without its Command takes the newest earlier plan's element for it.
    #[test]
    fn a_missing_command_is_replaced_by_the_plan() {
        let mut lead = predictor();
        lead.record(11, &[2.0, 2.5, 3.0]);
        assert_eq!(lead.force_for(13, &[9.0]), [3.0]);
        assert_eq!(lead.force_for(14, &[9.0]), [9.0]);
        lead.clear();
        assert_eq!(lead.force_for(12, &[9.0]), [9.0]);
    }

    #[test]
    fn lead_zero_is_the_identity_and_a_huge_lead_is_refused() {
        let mut lead = predictor();
        let x = [0.1, 0.2, 0.03, 0.4];
        assert_eq!(lead.predict(&x, &[1.0], 5, 0).expect("predict").0, x);
        assert!(matches!(
            lead.predict(&x, &[1.0], 500, 51),
            Err(StepError::BadLead { .. })
        ));
        assert!(matches!(
            lead.predict(&x[..2], &[1.0], 5, 1),
            Err(StepError::BadState { .. })
        ));
        assert!(matches!(
            lead.predict(&x, &[1.0, 2.0], 5, 1),
            Err(StepError::BadAppliedInput { .. })
        ));
    }
}
