//! The `qobm` command-line tool: `qobm run`, `qobm info`, `qobm primitives`, ... Each
//! subcommand lives in its own file under `cmd/` (see `cmd/mod.rs` for how to add one).
//!
//! Exit codes: 0 success, 1 failure (the error and its causes on stderr), 2 usage error,
//! 124 a `--timeout` or `--max-ops` limit stopped the run, 130 interrupted (Ctrl-C or
//! SIGTERM cancelled the running primitive; no output of the run was completed).
//! Logs go to stderr (`-v` more, `-q` only errors; `RUST_LOG` overrides).
//!
//! The workspace-level end-to-end tests (scripts, exit codes, `info`, `primitives`,
//! Ctrl-C) are this crate's integration tests, `tests/cli_*.rs`; see `tests/README.md`
//! at the repository root.

use std::io::IsTerminal;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use clap::Parser;
use qobm_core::progress::Job;

mod cmd;
mod progress;

/// The git commit this binary was built from ("unknown" outside a git checkout).
pub const GIT_COMMIT: &str = env!("QOBM_GIT_COMMIT");
const VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (",
    env!("QOBM_GIT_COMMIT"),
    ")"
);

/// Exit code when a `--timeout` or `--max-ops` limit stopped the run.
pub const EXIT_LIMIT: u8 = 124;
/// Exit code when Ctrl-C (SIGINT) or SIGTERM cancelled the run.
pub const EXIT_INTERRUPTED: u8 = 130;

/// qobm: epi-mode 3D refractive-index tomography (qOBM) — scripts, simulation,
/// reconstruction.
#[derive(Parser, Debug)]
#[command(
    name = "qobm",
    version = VERSION,
    propagate_version = true,
    after_help = "Exit codes: 0 success, 1 failure, 2 usage error, 124 a --timeout or \
                  --max-ops limit stopped the run, 130 interrupted (Ctrl-C or SIGTERM)."
)]
pub(crate) struct Cli {
    /// More log output (-v debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Only errors; no progress bars.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
    #[command(subcommand)]
    pub(crate) command: cmd::Command,
}

/// What every subcommand gets: the job (progress + Ctrl-C cancellation) and flags.
pub struct Global {
    /// Pass `&g.job` to long kernels.
    pub job: Job,
    /// `-q` was given.
    pub quiet: bool,
    signals: Arc<Signals>,
}

/// What the Ctrl-C/SIGTERM handler acts on.
struct Signals {
    /// A signal arrived (the run ends with [`EXIT_INTERRUPTED`] if it fails).
    received: AtomicBool,
    /// The job of the running repl line, cancelled instead of the process's job.
    line: Mutex<Option<Job>>,
}

impl Global {
    /// A script runtime with every primitive, recording this build's commit.
    pub fn runtime(&self) -> qobm_script::Runtime {
        qobm_script::Runtime::new().with_commit(GIT_COMMIT)
    }
    /// A fresh job for one repl line: Ctrl-C cancels it (not the process's job) until
    /// the next call.
    pub fn line_job(&self) -> Job {
        let job = Job::new(
            Arc::new(AtomicBool::new(false)),
            Arc::new(progress::BarProgress::new(self.quiet)),
        );
        let mut slot = self.signals.line.lock().unwrap_or_else(|p| p.into_inner());
        *slot = Some(job.clone());
        job
    }
}

/// The exit code of a failed command: a limit, an interruption, or a plain failure.
fn exit_code(e: &anyhow::Error, interrupted: bool) -> u8 {
    use qobm_script::ErrorKind;
    let kind = e
        .chain()
        .find_map(|c| c.downcast_ref::<qobm_script::ScriptError>())
        .map(|s| s.kind);
    match kind {
        Some(ErrorKind::MaxOps | ErrorKind::Timeout) => EXIT_LIMIT,
        _ if interrupted => EXIT_INTERRUPTED,
        Some(ErrorKind::Cancelled) => EXIT_INTERRUPTED,
        _ => 1,
    }
}

fn init_logging(verbose: u8, quiet: bool) {
    use tracing_subscriber::EnvFilter;
    let level = match (quiet, verbose) {
        (true, _) => "error",
        (false, 0) => "info",
        (false, 1) => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(level));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::stderr().is_terminal())
        .without_time()
        .try_init();
}

/// Fixes glibc malloc's mmap threshold at 1 MiB: blocks of that size or more get their own
/// mapping, returned to the system when freed. By default glibc raises the
/// threshold to the size of each mapped block freed (up to 32 MiB) and then serves blocks
/// below it from its heaps, one per thread, which keep freed pages for later use by that
/// thread only: with rayon's threads a run's resident memory grows past the peak the memory
/// plans count (`--max-memory`). A fixed threshold also stops the raising. Does nothing on
/// other C libraries.
fn fixed_mmap_threshold() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: called before any thread is started; sets one allocator parameter.
    if unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20) } == 0 {
        tracing::warn!("could not fix malloc's mmap threshold: resident memory may exceed the --max-memory plans");
    }
}

fn main() -> ExitCode {
    // Rust ignores SIGPIPE, so printing into a closed pipe (`qobm info f.tif | head`) makes
    // println! panic; the default action ends the process quietly, as for other Unix tools.
    // qobm writes to no other pipe (children's stdin is not piped).
    // SAFETY: called before any thread is started; sets a signal's disposition only.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // --help and --version exit 0, usage errors 2 (clap's codes).
            let code = e.exit_code();
            let _ = e.print();
            return ExitCode::from(u8::try_from(code).unwrap_or(2));
        }
    };
    init_logging(cli.verbose, cli.quiet);
    fixed_mmap_threshold();

    let cancel = Arc::new(AtomicBool::new(false));
    let job = Job::new(cancel, Arc::new(progress::BarProgress::new(cli.quiet)));
    let signals = Arc::new(Signals {
        received: AtomicBool::new(false),
        line: Mutex::new(None),
    });
    let (j, s) = (job.clone(), signals.clone());
    if let Err(e) = ctrlc::set_handler(move || {
        s.received.store(true, Ordering::SeqCst);
        let line = s.line.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let target = line.unwrap_or_else(|| j.clone());
        if target.is_cancelled() {
            eprintln!("interrupted twice: exiting now");
            std::process::exit(i32::from(EXIT_INTERRUPTED));
        }
        eprintln!("cancelling (Ctrl-C again to exit at once)...");
        target.cancel();
    }) {
        tracing::warn!("cannot install the Ctrl-C handler: {e}");
    }

    let g = Global {
        job,
        quiet: cli.quiet,
        signals,
    };
    match cli.command.run(&g) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let mut shown = e.to_string();
            eprintln!("error: {shown}");
            for cause in e.chain().skip(1) {
                // Skip causes whose text the message above already quotes.
                let c = cause.to_string();
                if !shown.contains(&c) {
                    eprintln!("  caused by: {c}");
                    shown.push('\n');
                    shown.push_str(&c);
                }
            }
            ExitCode::from(exit_code(&e, g.signals.received.load(Ordering::SeqCst)))
        }
    }
}
