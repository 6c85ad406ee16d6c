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
    /// The reference is non-finite, or a preview of the wrong length.
    #[error("reference must be one finite number or {np} finite numbers (r(k+1..k+np)), got {got}")]
    BadReference {
        /// The prediction horizon.
        np: usize,
        /// A description of what was received.
        got: String,
    },
    /// `u_applied` is not finite.
    #[error("u_applied must be finite, got {0}")]
    BadAppliedInput(f64),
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
