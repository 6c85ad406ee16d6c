//! The edge agent's fallbacks when a command does not arrive in time.
//!
//! 1. [`PlanBuffer`]: the next element of the last command's `u_plan` (packetized
//!    predictive control).
//! 2. [`FallbackLaw`]: the unconstrained receding-horizon law computed locally from the
//!    SessionInfo gains, u(k) = u(k−1) + K_y·r(k) − K_mpc·x_aug(k), clamped to the
//!    session's input bounds.

use zmpc_proto::{Bounds, InputBounds, SessionInfo};

/// The last command's plan, by sample: the inputs of sample `first + i` are
/// plan[i·m .. (i+1)·m].
#[derive(Debug, Clone, Default)]
pub struct PlanBuffer {
    /// The sample of the plan's first inputs.
    first: u64,
    /// u(first..first+nc−1) of the last command, time-major, inputs inner.
    plan: Vec<f64>,
    /// The number of inputs m.
    inputs: usize,
}

impl PlanBuffer {
    /// Replaces the plan with that of a fresh command for sample `first`, of `inputs`
    /// inputs per sample.
    pub fn refill(&mut self, first: u64, plan: &[f64], inputs: usize) {
        self.first = first;
        self.plan.clear();
        self.plan.extend_from_slice(plan);
        self.inputs = inputs.max(1);
    }

    /// The sample the plan starts at, if there is one.
    pub fn first(&self) -> Option<u64> {
        (!self.plan.is_empty()).then_some(self.first)
    }

    /// The planned inputs for `sample`, if the plan covers it.
    pub fn at(&self, sample: u64) -> Option<&[f64]> {
        let offset = usize::try_from(sample.checked_sub(self.first)?).ok()?;
        let m = self.inputs.max(1);
        self.plan.get(offset.checked_mul(m)?..(offset + 1).checked_mul(m)?)
    }
}

/// The local unconstrained law from a session's gains.
#[derive(Debug, Clone, PartialEq)]
pub struct FallbackLaw {
    /// K_y (m × p).
    ky: Vec<Vec<f64>>,
    /// K_mpc (m × (n+p)) on x_aug = [Δx(k); y(k)].
    kmpc: Vec<Vec<f64>>,
    /// The output matrix C by rows, y = C·x.
    outputs: Vec<Vec<f64>>,
    /// The session's input amplitude bounds, if any.
    u_bounds: Option<InputBounds>,
    /// The session's input move bounds, if any.
    du_bounds: Option<InputBounds>,
    /// Where the law holds.
    region: Region,
    /// The inputs applied where it does not: 0, or a model session's input_reference.
    outside: Vec<f64>,
}

/// Where a session's gain law holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Region {
    /// A linear session's: everywhere.
    Everywhere,
    /// The nonlinear cart's, designed at the upright: near it.
    NearUpright,
    /// A nonlinear model session's: nowhere (its inputs are held at input_reference).
    Nowhere,
}

impl FallbackLaw {
    /// The law of a configured session.
    pub fn from_session_info(info: &SessionInfo) -> Self {
        let outputs = zmpc_control::linear_model(&info.config.plant).map_or_else(
            |_| Vec::new(),
            |model| model.c.row_iter().map(|row| row.iter().copied().collect()).collect(),
        );
        let region = match (&info.config.nonlinear, &info.config.plant) {
            (None, _) => Region::Everywhere,
            (Some(_), zmpc_proto::Plant::Model(_)) => Region::Nowhere,
            (Some(_), _) => Region::NearUpright,
        };
        Self {
            ky: info.gains.ky.clone(),
            kmpc: info.gains.kmpc.clone(),
            outputs,
            u_bounds: info.config.constraints.u.clone(),
            du_bounds: info.config.constraints.du.clone(),
            region,
            outside: match &info.config.nonlinear {
                Some(nonlinear) if region == Region::Nowhere && !nonlinear.input_reference.is_empty() => {
                    nonlinear.input_reference.clone()
                }
                _ => vec![0.0; info.config.plant.n_inputs()],
            },
        }
    }

    /// The angle within which a nonlinear session's gain law, designed at the upright,
    /// is used: |θ| < 0.3 rad (θ unwrapped, as the session measures it).
    pub const UPRIGHT_ANGLE: f64 = 0.3;

    /// Whether the law holds at `state`: always for a linear session; for the nonlinear
    /// cart only near the upright ([`FallbackLaw::UPRIGHT_ANGLE`]), the force being 0
    /// elsewhere; for a nonlinear model session nowhere, its inputs being held at its
    /// input_reference.
    pub fn holds_at(&self, state: &[f64]) -> bool {
        match self.region {
            Region::Everywhere => true,
            Region::NearUpright => state.get(2).is_some_and(|theta| theta.abs() < Self::UPRIGHT_ANGLE),
            Region::Nowhere => false,
        }
    }

    /// u(k) from x(k), x(k−1) (None: take Δx = 0), u(k−1) and r(k) (one value per
    /// output); where the law does not hold ([`FallbackLaw::holds_at`]), 0 or a model
    /// session's input_reference. Always finite for finite inputs; each move is clamped to its Δu bounds,
    /// then each input to its amplitude bounds, as the constrained controller would keep
    /// them. An input whose law is not finite holds u(k−1).
    pub fn control(
        &self,
        state: &[f64],
        previous_state: Option<&[f64]>,
        previous_u: &[f64],
        reference: &[f64],
    ) -> Vec<f64> {
        if !self.holds_at(state) {
            return self.outside.clone();
        }
        let n = self.outputs.first().map_or(0, Vec::len);
        let clamp = |value: f64, bounds: Option<Bounds>| match bounds {
            Some(bounds) => value.clamp(bounds.min, bounds.max),
            None => value,
        };
        let mut x_aug: Vec<f64> = (0..n)
            .map(
                |i| match (state.get(i), previous_state.and_then(|previous| previous.get(i))) {
                    (Some(x), Some(previous)) => x - previous,
                    _ => 0.0,
                },
            )
            .collect();
        x_aug.extend(
            self.outputs
                .iter()
                .map(|row| row.iter().zip(state).map(|(c, x)| c * x).sum::<f64>()),
        );
        (0..self.ky.len())
            .map(|input| {
                let held = previous_u.get(input).copied().unwrap_or(0.0);
                let set_point: f64 = self.ky[input].iter().zip(reference).map(|(k, r)| k * r).sum();
                let feedback: f64 = self.kmpc[input].iter().zip(&x_aug).map(|(k, x)| k * x).sum();
                let du = clamp(
                    set_point - feedback,
                    self.du_bounds.as_ref().and_then(|b| b.of_input(input)),
                );
                let u = clamp(held + du, self.u_bounds.as_ref().and_then(|b| b.of_input(input)));
                if u.is_finite() { u } else { held }
            })
            .collect()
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
            .step(&previous, Reference::SetPoint(0.0), Some(&[0.5]))
            .expect("step");
        let u = controller
            .step(&state, Reference::SetPoint(1.0), Some(&[1.5]))
            .expect("step")
            .u[0];
        let local = law.control(&state, Some(&previous), &[1.5], &[1.0])[0];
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
        assert_eq!(law.control(&[0.0; 4], None, &[0.0], &[10.0])[0].abs(), 2.0);
    }

    #[test]
    fn law_moves_at_most_the_du_bound() {
        let law = FallbackLaw::from_session_info(&info(&SessionConfig::default()));
        let unclamped = FallbackLaw {
            du_bounds: None,
            ..law.clone()
        };
        let free_move = unclamped.control(&[0.0; 4], None, &[1.0], &[10.0])[0] - 1.0;
        assert!(free_move.abs() > 10.0, "the test needs a large move, got {free_move}");
        assert_eq!(
            law.control(&[0.0; 4], None, &[1.0], &[10.0]),
            [1.0 + 10.0 * free_move.signum()]
        );
    }

    #[test]
    fn plan_buffer_yields_the_rest_of_the_plan_once() {
        let mut buffer = PlanBuffer::default();
        assert_eq!(buffer.at(0), None);
        buffer.refill(10, &[1.0, 2.0, 3.0], 1);
        assert_eq!(
            (buffer.at(11), buffer.at(12), buffer.at(13)),
            (Some(&[2.0][..]), Some(&[3.0][..]), None)
        );
        assert_eq!(buffer.at(9), None);
        buffer.refill(4, &[1.0, -1.0, 2.0, -2.0], 2);
        assert_eq!(buffer.at(5), Some(&[2.0, -2.0][..]));
        assert_eq!(buffer.at(6), None);
    }

    /// With two inputs and two outputs the law is still the controller's first move.
    #[test]
    fn law_equals_the_unconstrained_controller_with_two_inputs_and_outputs() {
        let config: SessionConfig = zmpc_proto::decode_json(
            br#"{"plant": {"state_space": {"a": [[0, 1, 0], [0.5, 0, 0.2], [0, 0.3, -1]], "b": [[0, 0], [1, 0.2], [0, 1]],
                 "c": [[1, 0, 0], [0, 0, 1]]}}, "rw": 0.05, "constraints": {}}"#,
            usize::MAX,
        )
        .expect("decodes");
        let law = FallbackLaw::from_session_info(&info(&config));
        let mut controller = Controller::new(&config).expect("valid");
        let previous = [0.1, -0.2, 0.3];
        let state = [0.12, -0.15, 0.25];
        controller
            .step(&previous, Reference::SetPoints(&[0.0, 0.0]), None)
            .expect("step");
        let u = controller
            .step(&state, Reference::SetPoints(&[1.0, -0.5]), Some(&[0.5, 0.1]))
            .expect("step")
            .u
            .to_vec();
        let local = law.control(&state, Some(&previous), &[0.5, 0.1], &[1.0, -0.5]);
        for (a, b) in u.iter().zip(&local) {
            assert!((a - b).abs() < 1e-9 * a.abs().max(1.0), "{u:?} vs {local:?}");
        }
    }

    /// A nonlinear session's law acts near the upright only: 0 N with the pendulum down.
    #[test]
    fn a_nonlinear_sessions_law_holds_near_the_upright_only() {
        let config: SessionConfig =
            serde_json::from_str(r#"{"plant": {"cart_pendulum": {}}, "nonlinear": {}}"#).expect("config");
        let info = zmpc_control::NonlinearController::new(&config)
            .expect("valid")
            .info("t");
        let law = FallbackLaw::from_session_info(&info);
        let near = [0.1, 0.0, 0.2, 0.0];
        assert!(law.holds_at(&near));
        let u = law.control(&near, Some(&[0.1, 0.0, 0.19, 0.0]), &[0.0], &[0.0]);
        assert!(u[0] != 0.0 && u[0].abs() <= 40.0, "{u:?}");
        for down in [[0.0, 0.0, std::f64::consts::PI, 0.0], [0.0, 0.0, -0.31, 0.0]] {
            assert!(!law.holds_at(&down));
            assert_eq!(law.control(&down, None, &[5.0], &[0.0]), vec![0.0]);
        }
    }
}
