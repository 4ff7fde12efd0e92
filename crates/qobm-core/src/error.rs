use std::path::PathBuf;

/// Errors raised by qobm-core. Each variant carries what a user needs to fix the input.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CoreError {
    /// A parameter is outside its allowed range.
    #[error("invalid {field} = {value}: {reason}")]
    InvalidParameter {
        /// Name of the field, e.g. `na`.
        field: &'static str,
        /// The offending value, formatted.
        value: String,
        /// What was expected.
        reason: String,
    },
    /// Two arrays that must agree in shape do not.
    #[error("shape mismatch in {context}: expected {expected:?}, got {got:?}")]
    ShapeMismatch {
        /// Where the mismatch was found.
        context: String,
        /// Shape that was expected.
        expected: Vec<usize>,
        /// Shape that was found.
        got: Vec<usize>,
    },
    /// An I/O error on a named file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file exists but its content is not what it claims or what qobm supports.
    #[error("{path}: {reason}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong, with offsets or values where known.
        reason: String,
    },
    /// A TIFF file is malformed, lies about its content or uses an unsupported feature.
    #[error("{path}: {kind}")]
    Tiff {
        /// The file.
        path: PathBuf,
        /// What is wrong (typed, with offsets and values).
        #[source]
        kind: crate::tiff::TiffError,
    },
    /// The operation was cancelled by the user.
    #[error("cancelled")]
    Cancelled,
}

impl CoreError {
    /// Shorthand for [`CoreError::InvalidParameter`].
    pub fn invalid(
        field: &'static str,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        CoreError::InvalidParameter {
            field,
            value: value.to_string(),
            reason: reason.into(),
        }
    }
}
