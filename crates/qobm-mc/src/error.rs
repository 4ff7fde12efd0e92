use std::path::PathBuf;

/// Errors raised by qobm-mc. Each variant names the offending field and value.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum McError {
    /// A parameter is outside its allowed range.
    #[error("invalid {field} = {value}: {reason}")]
    InvalidParameter {
        /// Name of the field, e.g. `layers[1].g`.
        field: String,
        /// The offending value, formatted.
        value: String,
        /// What was expected.
        reason: String,
    },
    /// A layer specification string could not be parsed.
    #[error("cannot parse layer spec {spec:?}: {reason}")]
    BadLayerSpec {
        /// The text that failed.
        spec: String,
        /// Why.
        reason: String,
    },
    /// An error from qobm-core (grid, optics, cancellation, I/O).
    #[error(transparent)]
    Core(Box<qobm_core::CoreError>),
    /// An error from qobm-optics (building the Source).
    #[error(transparent)]
    Optics(Box<qobm_optics::OpticsError>),
    /// An I/O error on a named file (cache entries).
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

impl McError {
    /// Shorthand for [`McError::InvalidParameter`].
    pub fn invalid(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        McError::InvalidParameter {
            field: field.into(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }
}

/// Result alias for this crate.
pub type Result<T, E = McError> = std::result::Result<T, E>;

impl From<qobm_core::CoreError> for McError {
    fn from(e: qobm_core::CoreError) -> Self {
        McError::Core(Box::new(e))
    }
}

impl From<qobm_optics::OpticsError> for McError {
    fn from(e: qobm_optics::OpticsError) -> Self {
        McError::Optics(Box::new(e))
    }
}
