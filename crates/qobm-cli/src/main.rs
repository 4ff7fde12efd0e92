//! The `qobm` command-line tool: `qobm run`, `qobm info`, `qobm primitives`, ... Each
//! subcommand lives in its own file under `cmd/` (see `cmd/mod.rs` for how to add one).
//!
//! Exit codes: 0 success, 1 failure (the error and its causes on stderr), 2 usage error.
//! Logs go to stderr (`-v` more, `-q` only errors; `RUST_LOG` overrides).
//!
//! The workspace-level end-to-end tests (scripts, exit codes, `info`, `primitives`,
//! Ctrl-C) are this crate's integration tests, `tests/cli_*.rs`; see `tests/README.md`
//! at the repository root.

use std::io::IsTerminal;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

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

/// qobm: epi-mode 3D refractive-index tomography (qOBM) — scripts, simulation,
/// reconstruction.
#[derive(Parser, Debug)]
#[command(name = "qobm", version = VERSION, propagate_version = true)]
struct Cli {
    /// More log output (-v debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Only errors; no progress bars.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
    #[command(subcommand)]
    command: cmd::Command,
}

/// What every subcommand gets: the job (progress + Ctrl-C cancellation) and flags.
pub struct Global {
    /// Pass `&g.job` to long kernels.
    pub job: Job,
    /// `-q` was given.
    pub quiet: bool,
}

impl Global {
    /// A script runtime with every primitive, recording this build's commit.
    pub fn runtime(&self) -> qobm_script::Runtime {
        qobm_script::Runtime::new().with_commit(GIT_COMMIT)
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

fn main() -> ExitCode {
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

    let cancel = Arc::new(AtomicBool::new(false));
    let job = Job::new(cancel, Arc::new(progress::BarProgress::new(cli.quiet)));
    let j = job.clone();
    if let Err(e) = ctrlc::set_handler(move || {
        if j.is_cancelled() {
            eprintln!("interrupted twice: exiting now");
            std::process::exit(130);
        }
        eprintln!("cancelling (Ctrl-C again to exit at once)...");
        j.cancel();
    }) {
        tracing::warn!("cannot install the Ctrl-C handler: {e}");
    }

    let g = Global {
        job,
        quiet: cli.quiet,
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
            ExitCode::from(1)
        }
    }
}
