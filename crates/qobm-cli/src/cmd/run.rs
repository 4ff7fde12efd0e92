//! `qobm run SCRIPT [--set key=value]...`

use std::path::PathBuf;

use anyhow::Context;

/// Arguments of `qobm run`.
#[derive(clap::Args, Debug)]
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
}

fn parse_set(s: &str) -> Result<(String, String), String> {
    qobm_script::parse_set(s).map_err(|e| e.message)
}

/// Runs the script; a script error is printed as `file:line:column: message`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let mut rt = g.runtime();
    let report = rt.run_file(&args.script, &args.sets, &g.job)?;
    tracing::info!(seconds = report.seconds, "script finished");
    if let Some(p) = &args.provenance {
        report.provenance.write(p).with_context(|| format!("writing provenance to {}", p.display()))?;
    }
    Ok(())
}
