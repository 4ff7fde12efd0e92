//! Progress reporting and cancellation for long kernels, free of any UI crate.
//!
//! Kernels take a [`&Job`](Job); the CLI installs an indicatif-backed [`Progress`] and a
//! Ctrl-C handler that calls [`Job::cancel`]. Kernels call [`Job::check`] between units of
//! work and return [`CoreError::Cancelled`] when asked to stop.
//!
//! ```
//! let job = qobm_core::progress::Job::silent();
//! job.start("otf3d", 10);
//! job.inc(10);
//! assert!(job.check().is_ok());
//! job.cancel();
//! assert!(job.check().is_err());
//! ```

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::{CoreError, Result};

/// Receives progress of one task at a time.
pub trait Progress: Send + Sync {
    /// A task named `name` with `total` units begins.
    fn start(&self, name: &str, total: u64);
    /// `n` more units are done.
    fn inc(&self, n: u64);
    /// The current task ended.
    fn finish(&self);
}

struct Silent;
impl Progress for Silent {
    fn start(&self, _: &str, _: u64) {}
    fn inc(&self, _: u64) {}
    fn finish(&self) {}
}

/// A cancellation flag plus a progress sink; cheap to clone.
#[derive(Clone)]
pub struct Job {
    cancel: Arc<AtomicBool>,
    progress: Arc<dyn Progress>,
}

impl std::fmt::Debug for Job {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Job")
            .field("cancelled", &self.is_cancelled())
            .finish()
    }
}

impl Default for Job {
    fn default() -> Self {
        Job::silent()
    }
}

impl Job {
    /// No progress output, never cancelled unless [`Job::cancel`] is called.
    pub fn silent() -> Job {
        Job {
            cancel: Arc::new(AtomicBool::new(false)),
            progress: Arc::new(Silent),
        }
    }
    /// A job reporting to `progress`, sharing the cancellation flag `cancel`.
    pub fn new(cancel: Arc<AtomicBool>, progress: Arc<dyn Progress>) -> Job {
        Job { cancel, progress }
    }
    /// Asks every kernel holding this job to stop.
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }
    /// Whether cancellation was requested.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
    /// `Err(Cancelled)` once cancellation was requested.
    pub fn check(&self) -> Result<()> {
        if self.is_cancelled() {
            Err(CoreError::Cancelled)
        } else {
            Ok(())
        }
    }
    /// Starts a task of `total` units.
    pub fn start(&self, name: &str, total: u64) {
        self.progress.start(name, total);
    }
    /// Reports `n` more units done.
    pub fn inc(&self, n: u64) {
        self.progress.inc(n);
    }
    /// Ends the current task.
    pub fn finish(&self) {
        self.progress.finish();
    }
}
