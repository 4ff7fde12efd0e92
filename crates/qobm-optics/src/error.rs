use std::path::PathBuf;

use qobm_core::CoreError;

/// Errors raised by qobm-optics. Each variant carries what a user needs to fix the input.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OpticsError {
    /// An error from qobm-core (grid, optics, FFT, I/O, cancellation).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// A parameter is outside its allowed range.
    #[error("invalid {field} = {value}: {reason}")]
    InvalidParameter {
        /// Name of the field, e.g. `na_ill`.
        field: &'static str,
        /// The offending value, formatted.
        value: String,
        /// What was expected.
        reason: String,
    },
    /// A source file holds data that cannot be a source (NaN, Inf, negative, empty).
    #[error("{path}: {reason}")]
    BadSource {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the offending pixel where known.
        reason: String,
    },
    /// An I/O error on a named file (cache entries, source files).
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

impl OpticsError {
    /// Shorthand for [`OpticsError::InvalidParameter`].
    pub fn invalid(
        field: &'static str,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        OpticsError::InvalidParameter {
            field,
            value: value.to_string(),
            reason: reason.into(),
        }
    }
}

/// Result alias for this crate.
pub type Result<T, E = OpticsError> = std::result::Result<T, E>;
