use qobm_core::CoreError;

/// Errors raised by qobm-sim. Each variant carries what a user needs to fix the input.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// An error from qobm-core (grid, I/O, cancellation, ...).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// An error from qobm-optics (source, OTF).
    #[error(transparent)]
    Optics(#[from] qobm_optics::OpticsError),
    /// A simulation option is outside its allowed range.
    #[error("invalid option {field} = {value}: {reason}")]
    InvalidOption {
        /// Name of the option, e.g. `stride`.
        field: String,
        /// The offending value, formatted.
        value: String,
        /// What was expected.
        reason: String,
    },
    /// A named scene does not exist.
    #[error("unknown scene {name:?}; known scenes: {known}")]
    UnknownScene {
        /// The name that was asked for.
        name: String,
        /// The names that exist, comma separated.
        known: String,
    },
}

impl SimError {
    /// Shorthand for [`SimError::InvalidOption`].
    pub fn invalid(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        SimError::InvalidOption {
            field: field.into(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }
}
