//! The control law of a session, chosen by its config: Wang's linear MPC
//! ([`Controller`]) or nonlinear MPC on the plant's own equations
//! ([`NonlinearController`], a config with `nonlinear`). Hosts hold a [`ControlLaw`]
//! and see the same surface for both: its config and info, its size and cost, a step,
//! and for the nonlinear law the preparation phase to run after each Command.

use zmpc_proto::{EstimatorConfig, SessionConfig, SessionInfo};

use crate::controller::{Controller, Increment, Reference};
use crate::error::{ConfigError, StepError};
use crate::estimator::Estimator;
use crate::nonlinear::NonlinearController;

/// A session's controller, linear or nonlinear. The linear one, the common case, is
/// held inline, so that its step reaches its arrays through no second pointer.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
pub enum ControlLaw {
    /// Wang's MPC on the augmented incremental model.
    Linear(Controller),
    /// Nonlinear MPC by the real-time iteration.
    Nonlinear(Box<NonlinearController>),
}

impl From<Controller> for ControlLaw {
    fn from(controller: Controller) -> Self {
        ControlLaw::Linear(controller)
    }
}

impl From<NonlinearController> for ControlLaw {
    fn from(controller: NonlinearController) -> Self {
        ControlLaw::Nonlinear(Box::new(controller))
    }
}

impl ControlLaw {
    /// The law `config` asks for, validated: nonlinear with `nonlinear`, else linear.
    pub fn new(config: &SessionConfig) -> Result<Self, ConfigError> {
        Ok(match config.nonlinear {
            Some(_) => NonlinearController::new(config)?.into(),
            None => Controller::new(config)?.into(),
        })
    }

    /// The state estimator `estimator` describes, on this law's model: the
    /// steady-state Kalman filter of the linear model, or the extended Kalman filter
    /// of the nonlinear one.
    pub fn estimator(&self, estimator: &EstimatorConfig) -> Result<Estimator, ConfigError> {
        match self {
            ControlLaw::Linear(controller) => {
                let (am, bm) = controller.discrete_model();
                Estimator::new(am, bm, &controller.config().plant, estimator)
            }
            ControlLaw::Nonlinear(controller) => {
                let (states, inputs) = controller.reference_point();
                Estimator::extended(
                    controller.model(),
                    (&states, &inputs),
                    &controller.config().plant,
                    estimator,
                )
            }
        }
    }

    /// The configuration, with all defaults filled in.
    pub fn config(&self) -> &SessionConfig {
        match self {
            ControlLaw::Linear(controller) => controller.config(),
            ControlLaw::Nonlinear(controller) => controller.config(),
        }
    }

    /// What a session with this law reports.
    pub fn info(&self, id: &str) -> SessionInfo {
        match self {
            ControlLaw::Linear(controller) => controller.info(id),
            ControlLaw::Nonlinear(controller) => controller.info(id),
        }
    }

    /// The linear controller, for a linear law.
    pub fn linear(&self) -> Option<&Controller> {
        match self {
            ControlLaw::Linear(controller) => Some(controller),
            ControlLaw::Nonlinear(_) => None,
        }
    }

    /// Number of plant states n.
    pub fn n_states(&self) -> usize {
        match self {
            ControlLaw::Linear(controller) => controller.n_states(),
            ControlLaw::Nonlinear(controller) => controller.dimensions().0,
        }
    }

    /// Number of inputs m.
    pub fn n_inputs(&self) -> usize {
        match self {
            ControlLaw::Linear(controller) => controller.n_inputs(),
            ControlLaw::Nonlinear(controller) => controller.dimensions().1,
        }
    }

    /// Number of outputs p: the reference's width.
    pub fn n_outputs(&self) -> usize {
        match self {
            ControlLaw::Linear(controller) => controller.n_outputs(),
            ControlLaw::Nonlinear(controller) => controller.reference_width(),
        }
    }

    /// Samples in a Command's plan: nc, or the horizon N.
    pub fn plan_len(&self) -> usize {
        match self {
            ControlLaw::Linear(controller) => controller.config().nc,
            ControlLaw::Nonlinear(controller) => controller.horizon(),
        }
    }

    /// Rows of the QP solved each sample.
    pub fn qp_rows(&self) -> usize {
        match self {
            ControlLaw::Linear(controller) => controller.qp().n_constraints(),
            ControlLaw::Nonlinear(controller) => controller.qp_rows(),
        }
    }

    /// An upper bound on the multiply-adds of one sample's work, to decide where a host
    /// runs it ([`Controller::worst_case_work`], [`NonlinearController::worst_case_work`]).
    pub fn worst_case_work(&self) -> usize {
        match self {
            ControlLaw::Linear(controller) => controller.worst_case_work(),
            ControlLaw::Nonlinear(controller) => controller.worst_case_work(),
        }
    }

    /// An estimate of the heap bytes the law holds.
    pub fn footprint_bytes(&self) -> usize {
        match self {
            ControlLaw::Linear(controller) => controller.footprint_bytes(),
            ControlLaw::Nonlinear(controller) => controller.footprint_bytes(),
        }
    }

    /// u(k−1).
    pub fn previous_u(&self) -> &[f64] {
        match self {
            ControlLaw::Linear(controller) => controller.previous_u(),
            ControlLaw::Nonlinear(controller) => controller.previous_u(),
        }
    }

    /// Forgets what the law remembers between samples.
    pub fn reset(&mut self) {
        match self {
            ControlLaw::Linear(controller) => controller.reset(),
            ControlLaw::Nonlinear(controller) => controller.reset(),
        }
    }

    /// The preparation phase of the nonlinear law, for the next sample; nothing for
    /// the linear law, whose step is prepared at construction.
    pub fn prepare(&mut self) {
        if let ControlLaw::Nonlinear(controller) = self {
            controller.prepare();
        }
    }

    /// Takes over another law's memory for a retune: false, changing nothing, when the
    /// other is of another kind or dimensions.
    pub fn carry_over(&mut self, from: &ControlLaw) -> bool {
        match (self, from) {
            (ControlLaw::Linear(controller), ControlLaw::Linear(from)) => controller.carry_over(from),
            (ControlLaw::Nonlinear(controller), ControlLaw::Nonlinear(from)) => controller.carry_over(from),
            _ => false,
        }
    }

    /// One step for `state`, as the Command answering `seq` (its `solve_ns` left 0 for
    /// the caller). `skipped` is the number of samples missed since the last answered
    /// one (0 normally, more after a gap in seq).
    pub(crate) fn step(
        &mut self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
        increment: Increment,
        skipped: u64,
        seq: u64,
    ) -> Result<zmpc_proto::Command, StepError> {
        match self {
            ControlLaw::Linear(controller) => Ok(controller
                .step_with(state, reference, u_applied, increment)?
                .command(seq, 0)),
            ControlLaw::Nonlinear(controller) => {
                controller.skip(usize::try_from(skipped).unwrap_or(usize::MAX));
                Ok(controller.step(state, reference, u_applied)?.command(seq, 0))
            }
        }
    }
}
