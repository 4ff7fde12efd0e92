//! Per-task state: `tasks/task-N.jsonl`, one JSON event per line, appended and synced
//! (started, field skipped, field done, done, failed), and the status of every task read
//! from these files, the Slurm logs (`logs/task-N.out`) and, when given, the queue.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::plan::Plan;
use crate::{ClusterError, Result};

/// One line of a task's state file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// The task started (or restarted after a requeue or a kill).
    Started {
        /// Host name.
        host: String,
        /// Process id.
        pid: u32,
        /// `SLURM_JOB_ID`, when under Slurm.
        slurm_job_id: Option<String>,
        /// `SLURM_ARRAY_JOB_ID`, when under Slurm.
        slurm_array_job_id: Option<String>,
        /// `SLURM_RESTART_COUNT` (requeues), when under Slurm.
        slurm_restart_count: Option<u32>,
        /// Seconds since the Unix epoch.
        time_unix_s: u64,
    },
    /// A field whose image was already complete and matched its digest: not redone.
    FieldSkipped {
        /// The field's name.
        field: String,
        /// SHA-256 of its image ([`crate::task::field_digest`]).
        sha256: String,
    },
    /// A field reconstructed into its image.
    FieldDone {
        /// The field's name.
        field: String,
        /// SHA-256 of its image ([`crate::task::field_digest`]).
        sha256: String,
        /// Tiles solved and written by this run.
        tiles_written: usize,
        /// Tiles kept from an interrupted run (verified against the journal).
        tiles_resumed: usize,
        /// Wall time (s).
        seconds: f64,
    },
    /// Every field of the task is done.
    Done {
        /// Seconds since the Unix epoch.
        time_unix_s: u64,
    },
    /// The task stopped on an error.
    Failed {
        /// The error, with its causes.
        reason: String,
        /// Seconds since the Unix epoch.
        time_unix_s: u64,
    },
}

/// Seconds since the Unix epoch (0 when the clock is before it).
pub fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// `tasks/task-N.jsonl` of `store`.
pub fn state_path(store: &Path, task: usize) -> PathBuf {
    store.join("tasks").join(format!("task-{task}.jsonl"))
}

/// `logs/task-N.out` of `store` (the batch script's `--output`, also what `run-local`
/// writes).
pub fn log_path(store: &Path, task: usize) -> PathBuf {
    store.join("logs").join(format!("task-{task}.out"))
}

/// A task's state file, open for appending.
#[derive(Debug)]
pub struct StateFile {
    path: PathBuf,
    file: File,
}

impl StateFile {
    /// Opens (creating) task `task`'s state file in `store`. A torn last line (a kill while appending) is cut off first.
    pub fn open(store: &Path, task: usize) -> Result<StateFile> {
        let path = state_path(store, task);
        if let Ok(text) = std::fs::read(&path) {
            let complete = text.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            if complete < text.len() {
                let f = OpenOptions::new().write(true).open(&path);
                f.and_then(|f| f.set_len(complete as u64))
                    .map_err(|source| ClusterError::Io {
                        path: path.clone(),
                        source,
                    })?;
            }
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|source| ClusterError::Io {
                path: path.clone(),
                source,
            })?;
        Ok(StateFile { path, file })
    }

    /// Appends `e` as one line and syncs it to disk.
    pub fn append(&mut self, e: &Event) -> Result<()> {
        let mut line = serde_json::to_string(e).map_err(|err| ClusterError::Invalid {
            path: self.path.clone(),
            reason: err.to_string(),
        })?;
        line.push('\n');
        let io = |source| ClusterError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.write_all(line.as_bytes()).map_err(io)?;
        self.file.sync_data().map_err(|source| ClusterError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

/// The events of task `task` (none when it never started). A torn last line (a kill while
/// appending) is dropped; a bad line elsewhere is an error naming the file and line.
pub fn read_events(store: &Path, task: usize) -> Result<Vec<Event>> {
    let path = state_path(store, task);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => return Err(ClusterError::Io { path, source }),
    };
    let complete = text.rfind('\n').map_or(0, |i| i + 1);
    text[..complete]
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| ClusterError::Invalid {
                path: path.clone(),
                reason: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

/// Where a task is.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum TaskState {
    /// Every field done.
    Done,
    /// Started and not finished, and the queue says it is running.
    Running,
    /// Started and not finished, and no queue says it runs: without a queue to ask (a
    /// `run-local` worker, or no `squeue`), or out of the queue (killed, waiting to be
    /// requeued).
    Started,
    /// In the queue, not started yet.
    Pending,
    /// Stopped on an error.
    Failed {
        /// The reason from its state file.
        reason: String,
        /// The last error line of its log, if any.
        log: Option<String>,
    },
    /// Not started and not queued.
    Remaining,
}

/// One task's status.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskStatus {
    /// The task index.
    pub task: usize,
    /// Its fields.
    pub fields: Vec<String>,
    /// Fields done (or skipped as already done) so far.
    pub fields_done: usize,
    /// Times it started.
    pub starts: usize,
    /// Where it is.
    #[serde(flatten)]
    pub state: TaskState,
}

/// The last line of `log` naming an error (`error`, `panicked`, `CANCELLED`), else the last
/// non-empty line.
pub fn last_error_line(log: &Path) -> Option<String> {
    let text = std::fs::read_to_string(log).ok()?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines
        .iter()
        .rev()
        .find(|l| {
            let l = l.to_ascii_lowercase();
            l.contains("error") || l.contains("panicked") || l.contains("cancelled")
        })
        .or(lines.last())
        .map(|l| l.trim().to_string())
}

/// What the queue says of the plan's tasks: task index → Slurm state (`RUNNING`,
/// `PENDING`, ...); `None` when no queue was asked.
pub type Queue = Option<BTreeMap<usize, String>>;

/// The status of every task of `plan` in `store`; `queue` tells running from pending.
pub fn status(store: &Path, plan: &Plan, queue: &Queue) -> Result<Vec<TaskStatus>> {
    let mut out = Vec::with_capacity(plan.tasks.len());
    for (task, fields) in plan.tasks.iter().enumerate() {
        let ev = read_events(store, task)?;
        let starts = ev
            .iter()
            .filter(|e| matches!(e, Event::Started { .. }))
            .count();
        // Fields done since the task's last start (a redone field counts once).
        let mut done: Vec<&str> = Vec::new();
        for e in &ev {
            if let Event::FieldDone { field, .. } | Event::FieldSkipped { field, .. } = e {
                if !done.contains(&field.as_str()) {
                    done.push(field);
                }
            }
        }
        let q = queue
            .as_ref()
            .and_then(|q| q.get(&task))
            .map(String::as_str);
        let state = match ev.last() {
            Some(Event::Done { .. }) => TaskState::Done,
            Some(Event::Failed { reason, .. }) if !matches!(q, Some("RUNNING" | "PENDING")) => {
                TaskState::Failed {
                    reason: reason.clone(),
                    log: last_error_line(&crate::state::log_path(store, task)),
                }
            }
            None => match q {
                Some("RUNNING") => TaskState::Running,
                Some(_) => TaskState::Pending,
                None => TaskState::Remaining,
            },
            _ => match q {
                Some("RUNNING") => TaskState::Running,
                Some("PENDING") => TaskState::Pending,
                _ => TaskState::Started,
            },
        };
        out.push(TaskStatus {
            task,
            fields: fields
                .iter()
                .map(|&i| plan.fields[i].name.clone())
                .collect(),
            fields_done: done.len(),
            starts,
            state,
        });
    }
    Ok(out)
}

/// `tasks/slurm-jobs`: the job ids `--submit` got from `sbatch`, one a line.
pub fn jobs_path(store: &Path) -> PathBuf {
    store.join("tasks").join("slurm-jobs")
}

/// Records a submitted job id (appended and synced).
pub fn record_job(store: &Path, job_id: &str) -> Result<()> {
    let path = jobs_path(store);
    let io = |source| ClusterError::Io {
        path: path.clone(),
        source,
    };
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(io)?;
    writeln!(f, "{job_id}").map_err(io)?;
    f.sync_data().map_err(io)
}

/// The job ids recorded by [`record_job`].
pub fn recorded_jobs(store: &Path) -> Vec<String> {
    std::fs::read_to_string(jobs_path(store))
        .map(|t| {
            t.lines()
                .map(|l| l.trim().to_string())
                .filter(|l| !l.is_empty())
                .collect()
        })
        .unwrap_or_default()
}

/// Parses `squeue -h -r -o "%i %T"` output for the array jobs `jobs`: lines `JOB_TASK STATE`
/// → task index → state.
pub fn parse_squeue(text: &str, jobs: &[String]) -> BTreeMap<usize, String> {
    let mut m = BTreeMap::new();
    for l in text.lines() {
        let mut it = l.split_whitespace();
        let (Some(id), Some(st)) = (it.next(), it.next()) else {
            continue;
        };
        let Some((job, task)) = id.split_once('_') else {
            continue;
        };
        if !jobs.iter().any(|j| j == job) {
            continue;
        }
        // A pending array prints `JOB_[0-5]`: every index in the range.
        let task = task.trim_start_matches('[').trim_end_matches(']');
        for part in task.split(',') {
            let part = part.split('%').next().unwrap_or(part);
            let (a, b) = part.split_once('-').unwrap_or((part, part));
            if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                for t in a..=b {
                    m.insert(t, st.to_string());
                }
            }
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squeue_lines_map_tasks_including_pending_ranges() {
        let t = "12_3 RUNNING\n12_[4-5,7] PENDING\n99_0 RUNNING\n";
        let m = parse_squeue(t, &["12".to_string()]);
        assert_eq!(m.get(&3).map(String::as_str), Some("RUNNING"));
        assert_eq!(m.get(&5).map(String::as_str), Some("PENDING"));
        assert_eq!(m.get(&7).map(String::as_str), Some("PENDING"));
        assert!(!m.contains_key(&6) && !m.contains_key(&0));
    }

    #[test]
    fn events_round_trip_and_a_torn_tail_is_dropped() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("tasks")).unwrap();
        let mut s = StateFile::open(d.path(), 2).unwrap();
        s.append(&Event::Done { time_unix_s: 5 }).unwrap();
        let mut f = OpenOptions::new()
            .append(true)
            .open(state_path(d.path(), 2))
            .unwrap();
        f.write_all(b"{\"event\":\"fai").unwrap();
        assert_eq!(
            read_events(d.path(), 2).unwrap(),
            vec![Event::Done { time_unix_s: 5 }]
        );
        assert!(read_events(d.path(), 3).unwrap().is_empty());
    }
}
