//! The edge agent's fallbacks when a command does not arrive in time.
//!
//! 1. [`PlanBuffer`]: the next element of the last command's `u_plan` (packetized
//!    predictive control).
//! 2. [`FallbackLaw`]: the unconstrained receding-horizon law computed locally from the
//!    SessionInfo gains, u(k) = u(k−1) + K_y·r(k) − K_mpc·x_aug(k), clamped to the
//!    session's input bounds.

use zmpc_proto::{Bounds, Plant, SessionInfo};

/// The last command's plan, by sample: u_plan[i] is the force for sample `first + i`.
#[derive(Debug, Clone, Default)]
pub struct PlanBuffer {
    /// The sample of u_plan[0].
    first: u64,
    /// u(first..first+nc−1) of the last command.
    plan: Vec<f64>,
}

impl PlanBuffer {
    /// Replaces the plan with that of a fresh command for sample `first`.
    pub fn refill(&mut self, first: u64, plan: &[f64]) {
        self.first = first;
        self.plan.clear();
        self.plan.extend_from_slice(plan);
    }

    /// The sample the plan starts at, if there is one.
    pub fn first(&self) -> Option<u64> {
        (!self.plan.is_empty()).then_some(self.first)
    }

    /// The planned force for `sample`, if the plan covers it.
    pub fn at(&self, sample: u64) -> Option<f64> {
        let offset = usize::try_from(sample.checked_sub(self.first)?).ok()?;
        self.plan.get(offset).copied()
    }
}

/// The local unconstrained law from a session's gains.
#[derive(Debug, Clone, PartialEq)]
pub struct FallbackLaw {
    /// K_y.
    ky: f64,
    /// K_mpc on x_aug = [Δx(k); y(k)].
    kmpc: Vec<f64>,
    /// The tracked output row, y = c·x.
    output_row: Vec<f64>,
    /// The session's input amplitude bounds, if any.
    u_bounds: Option<Bounds>,
    /// The session's input move bounds, if any.
    du_bounds: Option<Bounds>,
}

impl FallbackLaw {
    /// The law of a configured session.
    pub fn from_session_info(info: &SessionInfo) -> Self {
        let output_row = match &info.config.plant {
            Plant::CartPendulum(_) => vec![1.0, 0.0, 0.0, 0.0],
            Plant::StateSpace(model) => model.c.first().cloned().unwrap_or_default(),
        };
        Self {
            ky: info.gains.ky,
            kmpc: info.gains.kmpc.clone(),
            output_row,
            u_bounds: info.config.constraints.u,
            du_bounds: info.config.constraints.du,
        }
    }

    /// u(k) from x(k), x(k−1) (None: take Δx = 0), u(k−1) and r(k). Always finite for
    /// finite inputs; the move is clamped to the Δu bounds, then u to the input bounds,
    /// as the constrained controller would keep them.
    pub fn control(&self, state: &[f64], previous_state: Option<&[f64]>, previous_u: f64, reference: f64) -> f64 {
        let n = self.output_row.len();
        let mut feedback = 0.0;
        for i in 0..n.min(state.len()) {
            let delta = previous_state.map_or(0.0, |previous| state[i] - previous[i]);
            feedback += self.kmpc[i] * delta;
        }
        let output: f64 = self.output_row.iter().zip(state).map(|(c, x)| c * x).sum();
        feedback += self.kmpc[n] * output;
        let du = self.ky * reference - feedback;
        let du = match self.du_bounds {
            Some(bounds) => du.clamp(bounds.min, bounds.max),
            None => du,
        };
        let u = previous_u + du;
        let u = match self.u_bounds {
            Some(bounds) => u.clamp(bounds.min, bounds.max),
            None => u,
        };
        if u.is_finite() { u } else { previous_u }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_control::{Controller, Reference};
    use zmpc_proto::{Constraints, SessionConfig};

    fn info(config: &SessionConfig) -> SessionInfo {
        Controller::new(config).expect("valid").info("t")
    }

    /// Without constraints, the law equals the controller's first move.
    #[test]
    fn law_equals_the_unconstrained_controller() {
        let config = SessionConfig {
            constraints: Constraints::default(),
            ..SessionConfig::default()
        };
        let law = FallbackLaw::from_session_info(&info(&config));
        let mut controller = Controller::new(&config).expect("valid");
        let previous = [0.1, -0.2, 0.03, 0.1];
        let state = [0.12, -0.15, 0.02, 0.05];
        controller
            .step(&previous, Reference::SetPoint(0.0), Some(0.5))
            .expect("step");
        let u = controller
            .step(&state, Reference::SetPoint(1.0), Some(1.5))
            .expect("step")
            .u;
        let local = law.control(&state, Some(&previous), 1.5, 1.0);
        assert!((u - local).abs() < 1e-9 * u.abs().max(1.0), "{u} vs {local}");
    }

    #[test]
    fn law_is_clamped_to_the_input_bounds() {
        let config = SessionConfig {
            constraints: Constraints {
                u: Some([-2.0, 2.0].into()),
                ..Constraints::default()
            },
            ..SessionConfig::default()
        };
        let law = FallbackLaw::from_session_info(&info(&config));
        assert_eq!(law.control(&[0.0; 4], None, 0.0, 10.0).abs(), 2.0);
    }

    #[test]
    fn law_moves_at_most_the_du_bound() {
        let law = FallbackLaw::from_session_info(&info(&SessionConfig::default()));
        let unclamped = FallbackLaw {
            du_bounds: None,
            ..law.clone()
        };
        let free_move = unclamped.control(&[0.0; 4], None, 1.0, 10.0) - 1.0;
        assert!(free_move.abs() > 10.0, "the test needs a large move, got {free_move}");
        assert_eq!(law.control(&[0.0; 4], None, 1.0, 10.0), 1.0 + 10.0 * free_move.signum());
    }

    #[test]
    fn plan_buffer_yields_the_rest_of_the_plan_once() {
        let mut buffer = PlanBuffer::default();
        assert_eq!(buffer.at(0), None);
        buffer.refill(10, &[1.0, 2.0, 3.0]);
        assert_eq!(
            (buffer.at(11), buffer.at(12), buffer.at(13)),
            (Some(2.0), Some(3.0), None)
        );
        assert_eq!(buffer.at(9), None);
    }
}
