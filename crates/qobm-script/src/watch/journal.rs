//! The append-only journal `journal.jsonl`: one JSON object per state change of an
//! acquisition, each line written and fsync'ed before the watcher acts on it.
//!
//! A crash can tear only the line being written (each record is one `write` followed by
//! an fsync, and nothing acts on a record before its sync returns). [`Journal::open`]
//! ignores an unreadable line with a warning naming it, and when the file does not end
//! with a newline it starts the next record on a new line, so the torn fragment stays
//! where it was (in the middle, after later restarts) and the file stays appendable.
//! Losing a torn record is safe: it was never acted on, so at worst that step is redone.
//!
//! ```
//! use qobm_script::watch::journal::{Journal, Record, State};
//! let dir = tempfile::tempdir().unwrap();
//! let path = dir.path().join("journal.jsonl");
//! let (mut j, old) = Journal::open(&path).unwrap();
//! assert!(old.is_empty());
//! j.append(&Record::new("acq1", State::Queued, "ab12", 1)).unwrap();
//! drop(j);
//! let (_, back) = Journal::open(&path).unwrap();
//! assert_eq!(back[0].acquisition, "acq1");
//! assert_eq!(back[0].state, State::Queued);
//! ```

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use super::{io_err, rfc3339_utc, WatchError};

/// The state an acquisition version enters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum State {
    /// Ready and waiting for a free slot.
    Queued,
    /// Its protocol is running.
    Running,
    /// Outputs complete, under their final name.
    Done,
    /// Failed; the reason is in `error` and in `<acq>/error.txt`.
    Failed,
}

/// One line of the journal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// The acquisition's folder name inside the watched folder.
    pub acquisition: String,
    /// The state entered.
    pub state: State,
    /// When (RFC 3339, UTC).
    pub time: String,
    /// SHA-256 over the manifest and every file it names: the version key.
    pub inputs_sha256: String,
    /// SHA-256 over the output folder (see `ready::tree_sha256`), for `done`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outputs_sha256: Option<String>,
    /// The reason, for `failed`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// 1 for the first attempt at this version, 2 for the next, ...
    pub attempt: u32,
}

impl Record {
    /// A record stamped with the current time.
    pub fn new(acquisition: &str, state: State, inputs_sha256: &str, attempt: u32) -> Record {
        Record {
            acquisition: acquisition.to_string(),
            state,
            time: rfc3339_utc(SystemTime::now()),
            inputs_sha256: inputs_sha256.to_string(),
            outputs_sha256: None,
            error: None,
            attempt,
        }
    }
    /// With `outputs_sha256` set.
    pub fn with_outputs(mut self, sha256: &str) -> Record {
        self.outputs_sha256 = Some(sha256.to_string());
        self
    }
    /// With `error` set.
    pub fn with_error(mut self, error: &str) -> Record {
        self.error = Some(error.to_string());
        self
    }
}

/// The open journal, positioned for appending.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Opens (creating if needed) the journal at `path` and returns it with every valid
    /// record already in it, in order. Torn lines are ignored with a warning; the next
    /// record starts on a new line.
    pub fn open(path: &Path) -> Result<(Journal, Vec<Record>), WatchError> {
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)
            .map_err(io_err(path))?;
        let mut text = Vec::new();
        file.read_to_end(&mut text).map_err(io_err(path))?;
        let records = parse(path, &text);
        if !text.is_empty() && !text.ends_with(b"\n") {
            file.write_all(b"\n").map_err(io_err(path))?;
            file.sync_data().map_err(io_err(path))?;
        }
        Ok((
            Journal {
                path: path.to_path_buf(),
                file,
            },
            records,
        ))
    }

    /// Appends one record as a line and syncs it to disk before returning.
    pub fn append(&mut self, r: &Record) -> Result<(), WatchError> {
        let mut line = serde_json::to_vec(r).map_err(|e| WatchError::Io {
            path: self.path.clone(),
            source: std::io::Error::other(e),
        })?;
        line.push(b'\n');
        // one write call per record: a crash tears at most this line
        self.file.write_all(&line).map_err(io_err(&self.path))?;
        self.file.sync_data().map_err(io_err(&self.path))
    }

    /// The journal's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Parses journal text; unreadable (torn) lines are dropped with a warning.
fn parse(path: &Path, text: &[u8]) -> Vec<Record> {
    let mut out = Vec::new();
    for (i, l) in text.split(|&b| b == b'\n').enumerate() {
        if l.trim_ascii().is_empty() {
            continue;
        }
        match serde_json::from_slice::<Record>(l) {
            Ok(r) => out.push(r),
            Err(e) => tracing::warn!(
                "{}:{}: ignoring a torn journal line ({} bytes: {e}), left by a crash",
                path.display(),
                i + 1,
                l.len()
            ),
        }
    }
    out
}

/// What to do with an acquisition version that is ready.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// This version is done: never redo it.
    AlreadyDone,
    /// This version failed and failures are not retried.
    Failed,
    /// Process it; `attempt` is the number to journal.
    Process {
        /// 1 + the attempts this version already had.
        attempt: u32,
    },
}

/// The journal folded per acquisition and version.
#[derive(Debug, Clone, Default)]
pub struct History {
    /// acquisition → inputs hash → the last record of that version.
    versions: BTreeMap<String, BTreeMap<String, Record>>,
    /// acquisition → its last terminal (done or failed) record: what its output folder holds.
    terminal: BTreeMap<String, Record>,
}

impl History {
    /// Folds `records` in order.
    pub fn from_records(records: &[Record]) -> History {
        let mut h = History::default();
        for r in records {
            h.apply(r);
        }
        h
    }

    /// Folds one more record.
    pub fn apply(&mut self, r: &Record) {
        let v = self.versions.entry(r.acquisition.clone()).or_default();
        let keep_done = matches!(v.get(&r.inputs_sha256), Some(p) if p.state == State::Done);
        // A version once done stays done, whatever a later (duplicate) record says.
        if !keep_done {
            v.insert(r.inputs_sha256.clone(), r.clone());
        }
        if matches!(r.state, State::Done | State::Failed) {
            self.terminal.insert(r.acquisition.clone(), r.clone());
        }
    }

    /// What to do with version `inputs` of `acq` (`retry_failed`: re-queue a failed one).
    pub fn decide(&self, acq: &str, inputs: &str, retry_failed: bool) -> Decision {
        match self.versions.get(acq).and_then(|v| v.get(inputs)) {
            None => Decision::Process { attempt: 1 },
            Some(r) if r.state == State::Done => Decision::AlreadyDone,
            Some(r) if r.state == State::Failed && !retry_failed => Decision::Failed,
            Some(r) => Decision::Process {
                attempt: r.attempt + 1,
            },
        }
    }

    /// The last record of version `inputs` of `acq`.
    pub fn last(&self, acq: &str, inputs: &str) -> Option<&Record> {
        self.versions.get(acq).and_then(|v| v.get(inputs))
    }

    /// The last done or failed record of `acq` (the version its output folder holds).
    pub fn terminal(&self, acq: &str) -> Option<&Record> {
        self.terminal.get(acq)
    }

    /// Versions whose last record is queued or running: interrupted by a crash or a stop.
    pub fn unfinished(&self) -> Vec<&Record> {
        self.versions
            .values()
            .flat_map(|v| v.values())
            .filter(|r| matches!(r.state, State::Queued | State::Running))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(acq: &str, state: State, inputs: &str, attempt: u32) -> Record {
        Record::new(acq, state, inputs, attempt)
    }

    #[test]
    fn torn_last_line_is_ignored_and_the_file_stays_appendable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.jsonl");
        let (mut j, _) = Journal::open(&path).unwrap();
        j.append(&rec("a", State::Running, "h1", 1)).unwrap();
        drop(j);
        // a crash mid-write: half a record, no newline
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(br#"{"acquisition":"a","state":"do"#).unwrap();
        drop(f);
        let (mut j, recs) = Journal::open(&path).unwrap();
        assert_eq!(recs.len(), 1);
        j.append(&rec("a", State::Done, "h1", 1).with_outputs("o"))
            .unwrap();
        drop(j);
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<_> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert!(lines[1].ends_with(r#""state":"do"#));
        // the fragment is now in the middle: still ignored, on every later open
        for _ in 0..2 {
            let (_, recs) = Journal::open(&path).unwrap();
            assert_eq!(recs.len(), 2);
            assert_eq!(recs[1].state, State::Done);
        }
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            text,
            "open alone writes nothing"
        );
    }

    #[test]
    fn records_on_both_sides_of_a_torn_line_are_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.jsonl");
        let q = serde_json::to_string(&rec("a", State::Queued, "h", 1)).unwrap();
        let r = serde_json::to_string(&rec("a", State::Running, "h", 1)).unwrap();
        std::fs::write(&path, format!("{q}\n{{\"acquisition\":\"a\",\"sta\n{r}\n")).unwrap();
        let (_, recs) = Journal::open(&path).unwrap();
        let states: Vec<_> = recs.iter().map(|r| r.state).collect();
        assert_eq!(states, vec![State::Queued, State::Running]);
    }

    #[test]
    fn history_decides_per_version() {
        let mut h = History::default();
        h.apply(&rec("a", State::Queued, "v1", 1));
        h.apply(&rec("a", State::Running, "v1", 1));
        // crashed while running: processed again as attempt 2
        assert_eq!(h.decide("a", "v1", false), Decision::Process { attempt: 2 });
        assert_eq!(h.unfinished().len(), 1);
        h.apply(&rec("a", State::Done, "v1", 2).with_outputs("o"));
        assert_eq!(h.decide("a", "v1", true), Decision::AlreadyDone);
        assert!(h.unfinished().is_empty());
        // a late duplicate record does not undo done
        h.apply(&rec("a", State::Running, "v1", 3));
        assert_eq!(h.decide("a", "v1", false), Decision::AlreadyDone);
        // changed inputs: a new version
        assert_eq!(h.decide("a", "v2", false), Decision::Process { attempt: 1 });
        h.apply(&rec("a", State::Failed, "v2", 1).with_error("bad"));
        assert_eq!(h.decide("a", "v2", false), Decision::Failed);
        assert_eq!(h.decide("a", "v2", true), Decision::Process { attempt: 2 });
        assert_eq!(h.terminal("a").map(|r| r.state), Some(State::Failed));
        assert_eq!(h.decide("b", "v1", false), Decision::Process { attempt: 1 });
    }
}
