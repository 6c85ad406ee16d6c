//! Why a model is refused.

/// A refused model: the field it names (`ode.v`, `definitions.den`, `states[2]`,
/// relative to the model) and why, with the column of a parse or name error.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ModelError {
    /// An expression that does not parse, or names something unknown, at `column`
    /// (1-based, in characters).
    #[error("{field}: {reason} at column {column}")]
    Expression {
        /// The field whose expression it is.
        field: String,
        /// The column of the offending token.
        column: usize,
        /// What is wrong there.
        reason: String,
    },
    /// The model as a whole is wrong: a missing equation, a name used twice, a cycle,
    /// a limit exceeded, a value that is not finite.
    #[error("{field}: {reason}")]
    Model {
        /// The field it concerns.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

impl ModelError {
    pub(crate) fn parse(field: &str, column: usize, reason: impl Into<String>) -> Self {
        Self::Expression {
            field: field.to_string(),
            column,
            reason: reason.into(),
        }
    }

    pub(crate) fn model(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Model {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// The field the error names, relative to the model.
    pub fn field(&self) -> &str {
        match self {
            Self::Expression { field, .. } | Self::Model { field, .. } => field,
        }
    }

    /// The column of an expression error.
    pub fn column(&self) -> Option<usize> {
        match self {
            Self::Expression { column, .. } => Some(*column),
            Self::Model { .. } => None,
        }
    }

    /// What is wrong, with the column of an expression error, without the field.
    pub fn reason(&self) -> String {
        match self {
            Self::Expression { column, reason, .. } => format!("{reason} at column {column}"),
            Self::Model { reason, .. } => reason.clone(),
        }
    }
}
