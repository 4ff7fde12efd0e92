//! Watched-folder processing, the pure part (DESIGN.md, "Unattended processing"): the
//! crash-safe [`journal`], the [`ready`]ness of an acquisition folder (manifest complete,
//! files stopped changing) and the version keys (hashes) of inputs and outputs. No
//! processes, no threads: `qobm watch` (and later a cluster mode) drives these.
//!
//! ```
//! use qobm_script::watch::journal::{Decision, History, Record, State};
//! let mut h = History::default();
//! assert_eq!(h.decide("acq1", "abc", false), Decision::Process { attempt: 1 });
//! h.apply(&Record::new("acq1", State::Running, "abc", 1));
//! h.apply(&Record::new("acq1", State::Done, "abc", 1).with_outputs("f00"));
//! assert_eq!(h.decide("acq1", "abc", false), Decision::AlreadyDone);
//! // new inputs: a new version, processed again
//! assert_eq!(h.decide("acq1", "abd", false), Decision::Process { attempt: 1 });
//! ```

use std::path::PathBuf;

pub mod journal;
pub mod ready;
mod time;

pub use time::rfc3339_utc;

/// An error of the watch logic, with the file it concerns.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WatchError {
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> WatchError + '_ {
    move |source| WatchError::Io {
        path: path.to_path_buf(),
        source,
    }
}
