//! Errors of qobm-cluster.

use std::path::PathBuf;

/// Errors raised by qobm-cluster; each names the store, field, task or file concerned.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClusterError {
    /// A plan, store or mosaic that is not what it must be.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file or store at fault.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// An I/O error on a named path.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An error from qobm-core (files, sinks, cancellation).
    #[error(transparent)]
    Core(#[from] qobm_core::CoreError),
    /// An error from qobm-recon (the reconstruction of a field); boxed, as it is large.
    #[error(transparent)]
    Recon(Box<qobm_recon::ReconError>),
}

impl From<qobm_recon::ReconError> for ClusterError {
    fn from(e: qobm_recon::ReconError) -> ClusterError {
        ClusterError::Recon(Box::new(e))
    }
}

/// Result with [`ClusterError`].
pub type Result<T> = std::result::Result<T, ClusterError>;
