//! Errors of the control core. Solver outcomes are not errors: see [`crate::SolveStatus`].

/// A configuration that cannot make a controller. `field` is the dotted wire name of
/// the offending field, e.g. `constraints.states[1].index`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// One field, or a combination named by its main field, is invalid.
    #[error("{field}: {reason}")]
    Field {
        /// Dotted path of the field on the wire.
        field: String,
        /// What is wrong with it, in words a user can act on.
        reason: String,
    },
}

impl ConfigError {
    /// Shorthand for [`ConfigError::Field`].
    pub fn field(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ConfigError::Field {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// A step input that the controller refuses. The controller state is left untouched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepError {
    /// The state vector has the wrong length or a non-finite entry.
    #[error("state must hold {expected} finite numbers, got {got}")]
    BadState {
        /// The plant's number of states.
        expected: usize,
        /// A description of what was received, e.g. "3" or "a non-finite value at index 2".
        got: String,
    },
    /// `measured` is missing, has the wrong length or a non-finite entry (a session with
    /// an estimator), or is given to a session without one.
    #[error("measured must hold {expected} finite numbers (one per estimator.measured), got {got}")]
    BadMeasured {
        /// The number of measured states (0: the session has no estimator and takes
        /// `state`).
        expected: usize,
        /// A description of what was received.
        got: String,
    },
    /// The reference is non-finite, or of the wrong shape for the session's outputs.
    #[error("reference must be {expected}, got {got}")]
    BadReference {
        /// The shapes accepted, in words.
        expected: String,
        /// A description of what was received.
        got: String,
    },
    /// `u_applied` is not finite, or does not have one value per input.
    #[error("u_applied must be {expected}, got {got}")]
    BadAppliedInput {
        /// What is accepted, in words.
        expected: String,
        /// What was received.
        got: String,
    },
    /// `lead` is beyond the largest accepted prediction lead.
    #[error("lead must be at most {max} samples, got {got}")]
    BadLead {
        /// The largest accepted lead.
        max: u32,
        /// The lead received.
        got: u32,
    },
    /// The optimisation produced a non-finite force, e.g. from a state so large that the
    /// prediction overflows. Nothing is returned, so that no NaN reaches a cart.
    #[error("the solution is not finite (inputs too large for the model)")]
    NonFiniteResult,
}

impl StepError {
    /// `u_applied` of the wrong length or with a non-finite value, for `inputs` inputs.
    pub(crate) fn bad_applied_input(inputs: usize, got: String) -> Self {
        let expected = if inputs == 1 {
            "finite".to_string()
        } else {
            format!("{inputs} finite numbers (one per input)")
        };
        StepError::BadAppliedInput { expected, got }
    }
}
