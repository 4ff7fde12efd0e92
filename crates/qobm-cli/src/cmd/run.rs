//! `qobm run SCRIPT [--set key=value]... [--max-ops N] [--timeout SECONDS]`

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;

/// Arguments of `qobm run`.
#[derive(clap::Args, Debug)]
#[command(after_help = "Exit codes: 0 success, 1 failure (script error, bad input), \
                        2 usage error, 124 stopped by --max-ops or --timeout, \
                        130 interrupted by Ctrl-C or SIGTERM.")]
pub struct Args {
    /// The Rhai script to run.
    pub script: PathBuf,
    /// A parameter visible to the script as a constant `key` (and in `params`, or via
    /// `param("key", default)`): integers, floats and true/false are parsed, anything
    /// else is a string. Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_set)]
    pub sets: Vec<(String, String)>,
    /// Also write the run's provenance record (JSON) to this file.
    #[arg(long, value_name = "FILE")]
    pub provenance: Option<PathBuf>,
    /// Bounds on the run.
    #[command(flatten)]
    pub limits: LimitArgs,
}

/// `--max-ops` and `--timeout`: bounds for unattended runs (shared by `qobm run` and
/// `qobm watch`, which passes them on to each child run).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct LimitArgs {
    /// Stop the script after N Rhai operations (exit code 124).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub max_ops: Option<u64>,
    /// Stop the run after SECONDS of wall-clock time, cancelling a running primitive
    /// (exit code 124).
    #[arg(long, value_name = "SECONDS", value_parser = parse_seconds)]
    pub timeout: Option<f64>,
}

impl LimitArgs {
    /// The runtime's bounds.
    pub fn limits(&self) -> qobm_script::Limits {
        qobm_script::Limits {
            max_ops: self.max_ops,
            timeout: self.timeout.map(Duration::from_secs_f64),
        }
    }
    /// The same flags as command-line arguments (for a child `qobm run`).
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(n) = self.max_ops {
            a.extend(["--max-ops".to_string(), n.to_string()]);
        }
        if let Some(t) = self.timeout {
            a.extend(["--timeout".to_string(), t.to_string()]);
        }
        a
    }
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v < 1e9 => Ok(v),
        _ => Err(format!("'{s}': expected a number of seconds > 0")),
    }
}

fn parse_set(s: &str) -> Result<(String, String), String> {
    qobm_script::parse_set(s).map_err(|e| e.message)
}

/// Runs the script; a script error is printed as `file:line:column: message`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let mut rt = g.runtime();
    rt.set_limits(args.limits.limits());
    let report = rt.run_file(&args.script, &args.sets, &g.job)?;
    tracing::info!(seconds = report.seconds, "script finished");
    if let Some(p) = &args.provenance {
        report
            .provenance
            .write(p)
            .with_context(|| format!("writing provenance to {}", p.display()))?;
    }
    Ok(())
}
