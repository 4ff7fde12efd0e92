//! `qobm acquire --rig RIG.toml --plan PLAN.toml --out DIR [--set k=v]... [--dry-run]`

use std::path::PathBuf;

use anyhow::Context;
use qobm_hw::acquire::{acquire, dry_run};
use qobm_hw::plan::Plan;
use qobm_hw::rig::{split_sets, RigFile};

/// Arguments of `qobm acquire`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Rig file (`format = "qobm-rig/1"`): devices, ports, soft limits, camera, optics.
    #[arg(long)]
    pub rig: PathBuf,
    /// Plan file (`format = "qobm-plan/1"`): z planes, LEDs, order, frames, xy fields.
    #[arg(long)]
    pub plan: PathBuf,
    /// Acquisition folder to write (for a mosaic: the folder holding one per field).
    #[arg(long, required_unless_present = "dry_run")]
    pub out: Option<PathBuf>,
    /// Override a rig key (`focus.port=/dev/pts/7`) or, prefixed `plan.`, a plan key
    /// (`plan.z.planes=8`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Print the moves and the expected time; touch no device.
    #[arg(long)]
    pub dry_run: bool,
}

/// Peak resident memory of this process (VmHWM), MiB, where /proc says it.
fn peak_rss_mib() -> Option<f64> {
    qobm_recon::tile::process_status_bytes("VmHWM").map(|b| b as f64 / (1024.0 * 1024.0))
}

/// Runs (or dry-runs) the plan on the rig.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let (rig_sets, plan_sets) = split_sets(&args.set);
    let rig = RigFile::load(&args.rig, &rig_sets)
        .with_context(|| format!("reading the rig {}", args.rig.display()))?;
    let plan = Plan::load(&args.plan, &plan_sets)
        .with_context(|| format!("reading the plan {}", args.plan.display()))?;
    if args.dry_run {
        let d = dry_run(&rig, &plan).context("checking the plan against the rig")?;
        for s in &d.steps {
            println!("{s}");
        }
        println!(
            "dry run: {} frames, expected {:.1} s (no device was touched)",
            d.frames, d.seconds
        );
        return Ok(());
    }
    let out = args.out.context("--out is required")?;
    let r = acquire(&rig, &plan, &out, &g.job)
        .with_context(|| format!("acquiring into {}", out.display()))?;
    if !g.quiet {
        for f in &r.fields {
            println!("wrote {}", f.dir.display());
        }
        if let Some(m) = &r.mosaic {
            println!("wrote {}", m.display());
        }
    }
    // Always printed (even with -q): the memory test reads it.
    println!(
        "acquired {} frames in {:.2} s; peak RSS {} MiB",
        r.frames,
        r.seconds,
        peak_rss_mib().map_or("?".to_string(), |m| format!("{m:.1}"))
    );
    Ok(())
}
