//! `qobm watch IN_DIR --out OUT_DIR [--protocol FILE] [--jobs N] [--poll SECONDS]
//! [--retry-failed] [--once]`: every acquisition folder that lands in IN_DIR is processed
//! by the protocol, unattended and exactly once, even across crashes (DESIGN.md,
//! "Unattended processing").
//!
//! * **Finding work**: file-system events (notify, debounced, the whole tree of IN_DIR, so
//!   files replaced by rename are seen) trigger a scan; a scan also runs every `--rescan`
//!   seconds so a lost or overflowed event cannot lose an acquisition. With `--poll`, or
//!   when events cannot be set up, scans run every `--poll` seconds instead.
//! * **Readiness** (`qobm_script::watch::ready`): `complete = true` and the manifest and
//!   stacks unchanged for `--settle` seconds between two looks.
//! * **Journal** `OUT_DIR/journal.jsonl` (`qobm_script::watch::journal`): queued, running,
//!   done (with `outputs_sha256`) or failed (with `error`) per version (the inputs hash);
//!   a done version is never redone, changed inputs are a new version.
//! * **Isolation**: each run is a child process (`qobm run PROTOCOL --set ACQ=... --set
//!   OUT=...`, its stdout and stderr in `run.log`), so a panic, an abort or an OOM kill
//!   fails that acquisition only; the child dies with the watcher (PR_SET_PDEATHSIG).
//!   Outputs are checked for NaN/∞ (every TIFF) before they count.
//! * **Hand-over**: a run writes into `OUT_DIR/.tmp-<acq>-<pid>/`, renamed to
//!   `OUT_DIR/<acq>/` when checked (done: outputs + `run.log` + `watch.json`; failed:
//!   `error.txt` + `run.log` + `watch.json`). A folder already there (an older version)
//!   is moved aside to `OUT_DIR/<acq>.old-<first 12 hex of its inputs hash>-a<attempt>/`,
//!   never deleted. After a crash, stale `.tmp-*` folders are removed, and a run whose
//!   folder was renamed but not yet journalled is journalled from its `watch.json`
//!   instead of being redone.
//! * **Importers** (`--import FORMAT`, with `--import-arg` flags passed on to `qobm import`,
//!   e.g. the optics): a folder without `acquisition.toml` is a source in that format (a
//!   LabVIEW folder of `.bin` frames); it is ready when its files have stopped changing for
//!   `--settle` seconds, and its version key is the hash of those files. Its run is two
//!   child processes: `qobm import FORMAT SRC --out OUT_DIR/.tmp-import-<acq>-<pid>` (a
//!   staging acquisition folder), then the protocol on that folder; both log into `run.log`.
//!   The staged manifest is kept as `imported_acquisition.toml` beside the outputs; the
//!   staging folder is removed when the run ends. Folders that do have a manifest are still
//!   processed as they are, so one watcher serves a rig's raw folders and qobm's own.
//! * **Stop**: SIGINT/SIGTERM kill the running children, remove their temporary folders
//!   and exit 0; the journal still says `running` for them (true: they did not finish),
//!   and the next start processes them again.
//!
//! Exit status: 0, or 1 with `--once` when an acquisition failed.

use std::collections::{HashSet, VecDeque};
use std::fs::File;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::{Duration, Instant, SystemTime};

use anyhow::{bail, Context};
use qobm_core::atomic;
use qobm_script::watch::journal::{Decision, History, Journal, Record, State};
use qobm_script::watch::ready::{self, Look, Tracker};
use qobm_script::watch::rfc3339_utc;

/// The default protocol, `protocols/watch_reconstruct.rhai`.
const DEFAULT_PROTOCOL: &str = include_str!("../../../../protocols/watch_reconstruct.rhai");
/// The file in each output folder that records which version it holds.
const VERSION_FILE: &str = "watch.json";
/// The child's stdout and stderr, in each output folder.
const RUN_LOG: &str = "run.log";
/// The failure reason, in a failed acquisition's output folder.
const ERROR_FILE: &str = "error.txt";
/// An imported source's staged manifest, kept in its output folder.
const IMPORTED_MANIFEST: &str = "imported_acquisition.toml";

/// The formats `--import` accepts (`qobm import`'s subcommands).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImportFormat {
    /// Folders of headerless 16-bit `.bin` frames (the LabVIEW rig).
    #[value(name = "labview-bin")]
    LabviewBin,
    /// Folders holding a hyperstack TIFF, or one TIFF per LED.
    Hyperstack,
}

impl ImportFormat {
    fn name(self) -> &'static str {
        match self {
            ImportFormat::LabviewBin => "labview-bin",
            ImportFormat::Hyperstack => "hyperstack",
        }
    }
}

/// Arguments of `qobm watch`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The folder acquisitions arrive in, one subfolder each (acquisition.toml + stacks).
    pub in_dir: PathBuf,
    /// Output folder: one subfolder per acquisition, journal.jsonl, watch.log.
    #[arg(long, value_name = "OUT_DIR")]
    pub out: PathBuf,
    /// Protocol run per acquisition with constants ACQ and OUT (default: the built-in
    /// protocols/watch_reconstruct.rhai, copied to OUT_DIR/watch_reconstruct.rhai).
    #[arg(long, value_name = "FILE")]
    pub protocol: Option<PathBuf>,
    /// Acquisitions processed at once; each child gets RAYON_NUM_THREADS = cores / N.
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub jobs: usize,
    /// Scan every SECONDS instead of using file-system events (for network drives).
    #[arg(long, value_name = "SECONDS")]
    pub poll: Option<f64>,
    /// Process acquisitions the journal says failed again (once per start).
    #[arg(long)]
    pub retry_failed: bool,
    /// Process what is there (waiting until it is ready) and exit.
    #[arg(long)]
    pub once: bool,
    /// Seconds an acquisition's manifest and stacks must stay unchanged before it runs.
    #[arg(long, default_value_t = 1.0, value_name = "SECONDS")]
    pub settle: f64,
    /// With events: also rescan the whole folder every SECONDS (against lost events).
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub rescan: f64,
    /// A parameter passed on to the protocol (`qobm run --set`). Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Folders without acquisition.toml are sources in this format, imported (`qobm
    /// import`) into a staging acquisition folder before the protocol runs.
    #[arg(long, value_name = "FORMAT")]
    pub import: Option<ImportFormat>,
    /// A flag passed on to `qobm import` (e.g. `--import-arg=--n0 --import-arg=1.4`, or
    /// `--import-arg=--optics=lab.toml`). Repeatable.
    #[arg(long = "import-arg", value_name = "ARG", allow_hyphen_values = true, requires = "import")]
    pub import_args: Vec<String>,
    /// Bounds on each protocol run, passed on to `qobm run` (a run stopped by one fails).
    #[command(flatten)]
    pub limits: super::run::LimitArgs,
}

/// One version of one acquisition, queued or running.
#[derive(Debug, Clone)]
struct Item {
    acq: String,
    inputs: String,
    attempt: u32,
    /// A source folder to import first (`--import`).
    import: bool,
}

struct Running {
    item: Item,
    child: Child,
    tmp: PathBuf,
    /// The staging acquisition folder of an imported source.
    staging: Option<PathBuf>,
    /// True while the child is `qobm import` (the protocol runs next).
    importing: bool,
}

/// The watcher's state between loop turns.
struct Watch {
    args: Args,
    in_dir: PathBuf,
    out: PathBuf,
    protocol: PathBuf,
    journal: Journal,
    history: History,
    tracker: Tracker,
    queue: VecDeque<Item>,
    running: Vec<Running>,
    retried: HashSet<(String, String)>,
    threads: usize,
    report: Reporter,
    done: usize,
    failed: usize,
}

/// Runs `qobm watch`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    if args.jobs == 0 {
        bail!("--jobs 0: must be at least 1");
    }
    for (name, v) in [("--settle", Some(args.settle)), ("--rescan", Some(args.rescan)), ("--poll", args.poll)] {
        if let Some(v) = v {
            if !(v.is_finite() && v >= 0.0) || (name != "--settle" && v == 0.0) {
                bail!("{name} {v}: must be a finite number of seconds > 0 (>= 0 for --settle)");
            }
        }
    }
    let in_dir = std::fs::canonicalize(&args.in_dir)
        .with_context(|| format!("watched folder {}", args.in_dir.display()))?;
    if !in_dir.is_dir() {
        bail!("{}: not a folder", in_dir.display());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the output folder {}", args.out.display()))?;
    let out = std::fs::canonicalize(&args.out)?;
    if out == in_dir {
        bail!("--out {}: must differ from the watched folder", out.display());
    }
    // One watcher per output folder: the lock dies with the process, even on kill -9.
    let lock_path = out.join(".watch.lock");
    let lock = File::create(&lock_path).with_context(|| format!("creating {}", lock_path.display()))?;
    if lock.try_lock().is_err() {
        bail!("{}: another qobm watch is using this output folder", out.display());
    }
    let mut report = Reporter::new(&out.join("watch.log"), g.quiet)?;
    remove_stale_temps(&out, &mut report)?;
    let protocol = match &args.protocol {
        Some(p) => std::fs::canonicalize(p).with_context(|| format!("protocol {}", p.display()))?,
        None => {
            let p = out.join("watch_reconstruct.rhai");
            atomic::write_bytes(&p, DEFAULT_PROTOCOL.as_bytes())?;
            p
        }
    };
    let (journal, records) = Journal::open(&out.join("journal.jsonl"))?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut w = Watch {
        threads: (cores / args.jobs).max(1),
        history: History::from_records(&records),
        tracker: Tracker::new(Duration::from_secs_f64(args.settle)),
        in_dir,
        out,
        protocol,
        journal,
        queue: VecDeque::new(),
        running: Vec::new(),
        retried: HashSet::new(),
        report,
        done: 0,
        failed: 0,
        args,
    };
    w.report.info(format!(
        "watching {} → {} (protocol {}, {} job(s) × {} thread(s), {} earlier journal records)",
        w.in_dir.display(),
        w.out.display(),
        w.protocol.display(),
        w.args.jobs,
        w.threads,
        records.len()
    ));
    w.recover()?;
    let result = w.main_loop(g);
    w.stop();
    drop(lock);
    result?;
    if w.args.once && w.failed > 0 {
        bail!("{} acquisition(s) failed (see {}/journal.jsonl)", w.failed, w.out.display());
    }
    Ok(())
}

/// Removes `.tmp-*` folders left in OUT_DIR by a killed run (we hold the lock, so no
/// live watcher owns them).
fn remove_stale_temps(out: &Path, report: &mut Reporter) -> anyhow::Result<()> {
    for e in std::fs::read_dir(out)? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(".tmp-") && e.path().is_dir() {
            std::fs::remove_dir_all(e.path())
                .with_context(|| format!("removing the stale temporary folder {}", e.path().display()))?;
            report.warn(format!("removed {name}, left by a run that was killed"));
        }
    }
    Ok(())
}

/// Sets up debounced file-system events on the whole tree of `dir`.
fn watch_events(
    dir: &Path,
) -> notify_debouncer_mini::notify::Result<(
    notify_debouncer_mini::Debouncer<notify_debouncer_mini::notify::RecommendedWatcher>,
    Receiver<notify_debouncer_mini::DebounceEventResult>,
)> {
    use notify_debouncer_mini::notify::RecursiveMode;
    let (tx, rx) = channel();
    let mut d = notify_debouncer_mini::new_debouncer(Duration::from_millis(200), tx)?;
    d.watcher().watch(dir, RecursiveMode::Recursive)?;
    Ok((d, rx))
}

impl Watch {
    fn main_loop(&mut self, g: &crate::Global) -> anyhow::Result<()> {
        let settle = Duration::from_secs_f64(self.args.settle);
        let (_debouncer, events, interval) = match self.args.poll {
            Some(s) => {
                self.report.info(format!("polling every {s} s"));
                (None, None, Duration::from_secs_f64(s))
            }
            None => match watch_events(&self.in_dir) {
                Ok((d, rx)) => (Some(d), Some(rx), Duration::from_secs_f64(self.args.rescan)),
                Err(e) => {
                    self.report.warn(format!(
                        "cannot watch {} for events ({e}): polling every 2 s instead",
                        self.in_dir.display()
                    ));
                    (None, None, Duration::from_secs(2))
                }
            },
        };
        let tick = Duration::from_millis(50).min(settle.max(Duration::from_millis(10)));
        let mut last_scan: Option<Instant> = None;
        let mut pending = false;
        let mut scan_now = true;
        let mut last_status = Instant::now();
        loop {
            if g.job.is_cancelled() {
                self.report.info("stop requested".to_string());
                return Ok(());
            }
            if let Some(rx) = &events {
                while let Ok(ev) = rx.try_recv() {
                    if let Err(e) = ev {
                        self.report.warn(format!("file-system events: {e}; rescanning"));
                    }
                    scan_now = true;
                }
            }
            let since = last_scan.map(|t| t.elapsed());
            let due = match since {
                None => true,
                Some(s) => s >= interval || (pending && s >= settle),
            };
            if scan_now || due {
                pending = self.scan()?;
                last_scan = Some(Instant::now());
                scan_now = false;
            }
            self.dispatch()?;
            self.reap()?;
            if self.args.once && !pending && self.queue.is_empty() && self.running.is_empty() && last_scan.is_some() {
                self.report.info(format!("--once: done ({} done, {} failed)", self.done, self.failed));
                return Ok(());
            }
            self.report.status(self.queue.len(), self.running.len(), self.done, self.failed);
            if !self.report.live() && last_status.elapsed() >= Duration::from_secs(30) {
                last_status = Instant::now();
                tracing::info!(
                    queued = self.queue.len(),
                    running = self.running.len(),
                    done = self.done,
                    failed = self.failed,
                    per_minute = format!("{:.1}", self.report.per_minute(self.done + self.failed)),
                    "watch status"
                );
            }
            std::thread::sleep(tick);
        }
    }

    /// Looks at every acquisition folder; queues the ready ones the journal says to
    /// process. Returns true while some candidate is not yet stable.
    fn scan(&mut self) -> anyhow::Result<bool> {
        let names = match ready::scan(&self.in_dir) {
            Ok(n) => n,
            Err(e) => {
                self.report.warn(format!("scanning: {e}"));
                return Ok(true);
            }
        };
        let mut pending = false;
        let now = Instant::now();
        for name in names {
            if self.queue.iter().any(|i| i.acq == name) || self.running.iter().any(|r| r.item.acq == name) {
                continue;
            }
            let dir = self.in_dir.join(&name);
            let (look, fp) = match self.args.import {
                Some(_) => ready::look_source(&dir),
                None => ready::look(&dir),
            };
            if !look.is_candidate() {
                continue;
            }
            if !self.tracker.observe(&name, &fp, now) {
                pending = true;
                continue;
            }
            let inputs = match self.tracker.inputs_sha256(&name, &dir, &look, &fp) {
                Ok(h) => h,
                Err(e) => {
                    // changed under us (e.g. replaced): look again next time
                    self.report.warn(format!("{name}: hashing the inputs: {e}"));
                    pending = true;
                    continue;
                }
            };
            let retry = self.args.retry_failed && !self.retried.contains(&(name.clone(), inputs.clone()));
            if let Decision::Process { attempt } = self.history.decide(&name, &inputs, retry) {
                if let Some(r) = self.history.last(&name, &inputs) {
                    if r.state == State::Failed {
                        self.retried.insert((name.clone(), inputs.clone()));
                    }
                }
                if let Look::Invalid(why) = &look {
                    tracing::debug!("{name}: invalid manifest ({why}); its run will fail");
                }
                let import = matches!(look, Look::Source(_));
                let item = Item { acq: name, inputs, attempt, import };
                self.record(Record::new(&item.acq, State::Queued, &item.inputs, item.attempt))?;
                self.report.info(format!("{}: queued (attempt {})", item.acq, item.attempt));
                self.queue.push_back(item);
            }
        }
        Ok(pending)
    }

    fn record(&mut self, r: Record) -> anyhow::Result<()> {
        self.journal.append(&r)?;
        self.history.apply(&r);
        Ok(())
    }

    /// Starts queued items while slots are free.
    fn dispatch(&mut self) -> anyhow::Result<()> {
        while self.running.len() < self.args.jobs {
            let Some(item) = self.queue.pop_front() else { return Ok(()) };
            let tmp = self.out.join(format!(".tmp-{}-{}", item.acq, std::process::id()));
            let staging = item
                .import
                .then(|| self.out.join(format!(".tmp-import-{}-{}", item.acq, std::process::id())));
            let started = match &staging {
                Some(st) => self.spawn_import(&item, &tmp, st),
                None => self.spawn(&self.in_dir.join(&item.acq), &tmp, true),
            };
            match started {
                Ok(child) => {
                    self.record(Record::new(&item.acq, State::Running, &item.inputs, item.attempt))?;
                    let what = if item.import { "importing" } else { "running" };
                    self.report.info(format!("{}: {what} (attempt {}, pid {})", item.acq, item.attempt, child.id()));
                    let importing = staging.is_some();
                    self.running.push(Running { item, child, tmp, staging, importing });
                }
                Err(e) => {
                    // the watcher itself cannot start a run (disk full, no exe): not the
                    // acquisition's fault, so stop rather than mark it failed
                    let _ = std::fs::remove_dir_all(&tmp);
                    if let Some(st) = &staging {
                        let _ = std::fs::remove_dir_all(st);
                    }
                    return Err(e.context(format!("starting the run of {}", item.acq)));
                }
            }
        }
        Ok(())
    }

    /// Creates the run's folder `tmp` (and its `run.log`) afresh.
    fn fresh_tmp(tmp: &Path) -> anyhow::Result<()> {
        if tmp.exists() {
            std::fs::remove_dir_all(tmp)?;
        }
        std::fs::create_dir(tmp).with_context(|| format!("creating {}", tmp.display()))?;
        File::create(tmp.join(RUN_LOG))?;
        Ok(())
    }

    /// Starts `qobm import FORMAT SRC --out STAGING [--import-arg ...]`.
    fn spawn_import(&self, item: &Item, tmp: &Path, staging: &Path) -> anyhow::Result<Child> {
        Self::fresh_tmp(tmp)?;
        if staging.exists() {
            std::fs::remove_dir_all(staging)?;
        }
        let format = self.args.import.map(ImportFormat::name).unwrap_or_default();
        let mut cmd = self.child(tmp)?;
        cmd.arg("import").arg(format).arg(self.in_dir.join(&item.acq));
        cmd.arg("--out").arg(staging).args(&self.args.import_args);
        Ok(cmd.spawn()?)
    }

    /// Starts the protocol on the acquisition folder `acq`, output into `tmp` (`fresh`:
    /// create `tmp` first; else it holds the import's log, which the run appends to).
    fn spawn(&self, acq: &Path, tmp: &Path, fresh: bool) -> anyhow::Result<Child> {
        if fresh {
            Self::fresh_tmp(tmp)?;
        }
        let mut cmd = self.child(tmp)?;
        cmd.arg("run").arg(&self.protocol);
        // quoted: a folder named "007" stays the string "007"
        cmd.arg("--set").arg(format!("ACQ=\"{}\"", acq.display()));
        cmd.arg("--set").arg(format!("OUT=\"{}\"", tmp.display()));
        for s in &self.args.sets {
            cmd.arg("--set").arg(s);
        }
        cmd.args(self.args.limits.to_args());
        Ok(cmd.spawn()?)
    }

    /// A `qobm` child logging into `tmp/run.log` (appended), dying with the watcher.
    fn child(&self, tmp: &Path) -> anyhow::Result<Command> {
        let log = std::fs::OpenOptions::new().append(true).open(tmp.join(RUN_LOG))?;
        let exe = std::env::current_exe().context("locating the qobm binary")?;
        let mut cmd = Command::new(exe);
        cmd.env("RAYON_NUM_THREADS", self.threads.to_string())
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log);
        child_dies_with_us(&mut cmd);
        Ok(cmd)
    }

    /// Collects finished children.
    fn reap(&mut self) -> anyhow::Result<()> {
        let mut i = 0;
        while i < self.running.len() {
            match self.running[i].child.try_wait()? {
                None => i += 1,
                Some(status) if self.running[i].importing && status.success() => {
                    // imported: the protocol runs on the staged acquisition next
                    let (staging, tmp) = (self.running[i].staging.clone().unwrap_or_default(), self.running[i].tmp.clone());
                    if !staging.join(qobm_core::acquisition::MANIFEST).is_file() {
                        // several IDs: the import wrote one folder per ID inside staging
                        let r = self.running.swap_remove(i);
                        let msg = format!(
                            "the source folder holds several acquisitions (IDs: {}); the watcher imports one per folder: give each its own folder",
                            subfolders(&staging).join(", ")
                        );
                        let done = self.finish(r.item, &r.tmp, status, Some(&staging), Some(msg));
                        let _ = std::fs::remove_dir_all(&staging);
                        done?;
                        continue;
                    }
                    let child = self
                        .spawn(&staging, &tmp, false)
                        .with_context(|| format!("starting the run of {}", self.running[i].item.acq))?;
                    let r = &mut self.running[i];
                    r.child = child;
                    r.importing = false;
                    let msg = format!("{}: imported; running (pid {})", r.item.acq, r.child.id());
                    self.report.info(msg);
                    i += 1;
                }
                Some(status) => {
                    let r = self.running.swap_remove(i);
                    let done = self.finish(r.item, &r.tmp, status, r.staging.as_deref(), None);
                    if let Some(st) = &r.staging {
                        let _ = std::fs::remove_dir_all(st);
                    }
                    done?;
                }
            }
        }
        Ok(())
    }

    /// Checks a finished run and hands its folder over as done or failed.
    /// `failure`: the watcher's own reason to fail the run, whatever its status.
    fn finish(
        &mut self,
        item: Item,
        tmp: &Path,
        status: ExitStatus,
        staging: Option<&Path>,
        failure: Option<String>,
    ) -> anyhow::Result<()> {
        let outcome = match failure {
            Some(msg) => Err(msg),
            None if status.success() => check_outputs(tmp),
            None => Err(error_from_log(&tmp.join(RUN_LOG), status)),
        };
        if let (Ok(()), Some(st)) = (&outcome, staging) {
            // what the import said (optics, focal shift, unmatched files) stays with the result
            let text = std::fs::read(st.join(qobm_core::acquisition::MANIFEST))?;
            atomic::write_bytes(&tmp.join(IMPORTED_MANIFEST), &text)?;
        }
        let state = if outcome.is_ok() { State::Done } else { State::Failed };
        if let Err(msg) = &outcome {
            // only the reason and the log of a failed run: no half result that looks usable
            for e in std::fs::read_dir(tmp)? {
                let e = e?;
                if e.file_name() != RUN_LOG {
                    let p = e.path();
                    if p.is_dir() { std::fs::remove_dir_all(&p)? } else { std::fs::remove_file(&p)? }
                }
            }
            atomic::write_bytes(&tmp.join(ERROR_FILE), format!("{msg}\n").as_bytes())?;
        }
        let version = serde_json::json!({
            "acquisition": item.acq, "inputs_sha256": item.inputs, "attempt": item.attempt,
            "state": state, "time": rfc3339_utc(SystemTime::now()),
        });
        atomic::write_bytes(&tmp.join(VERSION_FILE), serde_json::to_string_pretty(&version)?.as_bytes())?;
        let outputs = ready::tree_sha256(tmp, &[VERSION_FILE])?;
        let dest = self.out.join(&item.acq);
        self.move_aside(&dest)?;
        atomic::rename_synced(tmp, &dest)?;
        let rec = Record::new(&item.acq, state, &item.inputs, item.attempt);
        match outcome {
            Ok(()) => {
                self.record(rec.with_outputs(&outputs))?;
                self.done += 1;
                self.report.info(format!("{}: done", item.acq));
            }
            Err(msg) => {
                self.record(rec.with_error(&msg))?;
                self.failed += 1;
                self.report.warn(format!("{}: failed: {msg}", item.acq));
            }
        }
        Ok(())
    }

    /// Moves an existing output folder (an older version) to `<acq>.old-<hash12>-a<n>`.
    fn move_aside(&mut self, dest: &Path) -> anyhow::Result<()> {
        if !dest.exists() {
            return Ok(());
        }
        let tag = read_version(dest)
            .map(|(inputs, attempt)| format!("{}-a{attempt}", &inputs[..inputs.len().min(12)]))
            .unwrap_or_else(|| format!("unknown-{}", rfc3339_utc(SystemTime::now()).replace(':', "")));
        let base = format!("{}.old-{tag}", dest.file_name().unwrap_or_default().to_string_lossy());
        let mut aside = dest.with_file_name(&base);
        let mut n = 2;
        while aside.exists() {
            aside = dest.with_file_name(format!("{base}-{n}"));
            n += 1;
        }
        atomic::rename_synced(dest, &aside)?;
        self.report.info(format!("{}: the previous version moved to {}", dest.display(), aside.display()));
        Ok(())
    }

    /// Journals runs a crash interrupted after their folder was renamed into place.
    fn recover(&mut self) -> anyhow::Result<()> {
        let unfinished: Vec<Record> = self.history.unfinished().into_iter().cloned().collect();
        for r in unfinished {
            let dest = self.out.join(&r.acquisition);
            if read_version(&dest) != Some((r.inputs_sha256.clone(), r.attempt)) {
                self.report.info(format!(
                    "{}: attempt {} was interrupted; it runs again if its inputs are unchanged",
                    r.acquisition, r.attempt
                ));
                continue;
            }
            let rec = Record::new(&r.acquisition, State::Done, &r.inputs_sha256, r.attempt);
            let rec = match std::fs::read_to_string(dest.join(ERROR_FILE)) {
                Ok(e) => Record { state: State::Failed, ..rec }.with_error(e.trim_end()),
                Err(_) => rec.with_outputs(&ready::tree_sha256(&dest, &[VERSION_FILE])?),
            };
            self.report.info(format!(
                "{}: attempt {} had finished before the crash; journalled as {:?}",
                r.acquisition, r.attempt, rec.state
            ));
            self.record(rec)?;
        }
        Ok(())
    }

    /// Abandons running children: killed, waited for, temporary folders removed.
    fn stop(&mut self) {
        for mut r in self.running.drain(..) {
            let _ = r.child.kill();
            let _ = r.child.wait();
            let _ = std::fs::remove_dir_all(&r.tmp);
            if let Some(st) = &r.staging {
                let _ = std::fs::remove_dir_all(st);
            }
            self.report.info(format!(
                "{}: abandoned (journal: running; processed again on the next start)",
                r.item.acq
            ));
        }
        self.report.finish();
    }
}

/// The names of the folders directly in `dir`, sorted.
fn subfolders(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.path().is_dir())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// `(inputs_sha256, attempt)` from an output folder's `watch.json`.
fn read_version(dir: &Path) -> Option<(String, u32)> {
    let text = std::fs::read_to_string(dir.join(VERSION_FILE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let inputs = v.get("inputs_sha256")?.as_str()?.to_string();
    let attempt = u32::try_from(v.get("attempt")?.as_u64()?).ok()?;
    Some((inputs, attempt))
}

/// A run succeeded: it must have written something, and no TIFF may hold NaN or ∞.
fn check_outputs(tmp: &Path) -> Result<(), String> {
    let mut files = 0;
    let mut entries: Vec<_> = std::fs::read_dir(tmp)
        .map_err(|e| format!("{}: {e}", tmp.display()))?
        .flatten()
        .map(|e| e.path())
        .collect();
    entries.sort();
    for p in entries {
        let name = p.file_name().unwrap_or_default().to_string_lossy().into_owned();
        if name == RUN_LOG {
            continue;
        }
        files += 1;
        if !(name.ends_with(".tif") || name.ends_with(".tiff")) {
            continue;
        }
        let stack = qobm_core::tiff::read(&p).map_err(|e| format!("output {name} unreadable: {e}"))?;
        for v in &stack.channels {
            let bad = v.view().iter().filter(|x| !x.is_finite()).count();
            if bad > 0 {
                return Err(format!(
                    "output {name}: {bad} of {} voxels are NaN or infinite (bad input data?)",
                    v.view().len()
                ));
            }
        }
    }
    if files == 0 {
        return Err("the protocol exited successfully but wrote nothing into OUT".to_string());
    }
    Ok(())
}

/// The reason a child failed, from its log: the `error:` block (with its causes), else a
/// panic message, else the exit status and the last lines.
fn error_from_log(log: &Path, status: ExitStatus) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    let how = describe(status);
    if let Some(i) = lines.iter().rposition(|l| l.starts_with("error: ")) {
        let mut msg = lines[i].trim_start_matches("error: ").to_string();
        for l in &lines[i + 1..] {
            if !l.starts_with("  ") {
                break;
            }
            msg.push('\n');
            msg.push_str(l);
        }
        return msg;
    }
    if let Some(i) = lines.iter().rposition(|l| l.contains("panicked at")) {
        let detail = lines.get(i + 1).copied().unwrap_or_default();
        return format!("{how}: {} {detail}", lines[i]).trim_end().to_string();
    }
    let tail: Vec<&str> = lines.iter().rev().take(3).rev().copied().collect();
    if tail.is_empty() {
        how
    } else {
        format!("{how}; last log lines:\n{}", tail.join("\n"))
    }
}

fn describe(status: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            let name = match sig {
                6 => " (SIGABRT: aborted)",
                9 => " (SIGKILL: killed, e.g. out of memory)",
                11 => " (SIGSEGV)",
                15 => " (SIGTERM)",
                _ => "",
            };
            return format!("the run was killed by signal {sig}{name}");
        }
    }
    format!("the run exited with {status}")
}

/// Own process group (a terminal's Ctrl-C reaches the watcher only, which then stops its
/// children itself) and, on Linux, SIGKILL when the watcher dies, even by kill -9.
fn child_dies_with_us(cmd: &mut Command) {
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
        #[cfg(target_os = "linux")]
        {
            let parent = std::process::id() as libc::pid_t;
            // SAFETY: only async-signal-safe calls (prctl, getppid) between fork and exec.
            unsafe {
                cmd.pre_exec(move || {
                    if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    // the watcher died before prctl took effect
                    if libc::getppid() != parent {
                        return Err(std::io::Error::other("the watcher exited"));
                    }
                    Ok(())
                });
            }
        }
    }
}

/// `watch.log`, the live status line (terminal) and tracing, together.
struct Reporter {
    log: File,
    bar: Option<indicatif::ProgressBar>,
    started: Instant,
    last: (usize, usize, usize, usize),
}

impl Reporter {
    fn new(path: &Path, quiet: bool) -> anyhow::Result<Reporter> {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::new_spinner();
            b.enable_steady_tick(Duration::from_millis(200));
            b
        });
        Ok(Reporter {
            log,
            bar,
            started: Instant::now(),
            last: (usize::MAX, 0, 0, 0),
        })
    }

    fn live(&self) -> bool {
        self.bar.is_some()
    }

    fn write(&mut self, level: &str, msg: &str) {
        let line = format!("{} {level} {msg}\n", rfc3339_utc(SystemTime::now()));
        if let Err(e) = self.log.write_all(line.as_bytes()) {
            tracing::warn!("cannot write watch.log: {e}");
        }
    }

    fn info(&mut self, msg: String) {
        self.write("INFO", &msg);
        self.suspend(|| tracing::info!("{msg}"));
    }

    fn warn(&mut self, msg: String) {
        self.write("WARN", &msg);
        self.suspend(|| tracing::warn!("{msg}"));
    }

    fn suspend(&self, f: impl FnOnce()) {
        match &self.bar {
            Some(b) => b.suspend(f),
            None => f(),
        }
    }

    fn per_minute(&self, n: usize) -> f64 {
        n as f64 * 60.0 / self.started.elapsed().as_secs_f64().max(1e-3)
    }

    fn status(&mut self, queued: usize, running: usize, done: usize, failed: usize) {
        let now = (queued, running, done, failed);
        if let Some(b) = &self.bar {
            if now != self.last {
                b.set_message(format!(
                    "queued {queued} · running {running} · done {done} · failed {failed} · {:.1}/min",
                    self.per_minute(done + failed)
                ));
            }
        }
        self.last = now;
    }

    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}
