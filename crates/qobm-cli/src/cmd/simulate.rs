//! `qobm simulate --scene NAME|FILE.tif --out DIR [--model born|multislice|auto]
//! [--photons N] [--seed S] ...`: a simulated qOBM acquisition folder, `truth_dn.tif`
//! inside it. The flags are the `simulate` primitive's declared options (see
//! [`super::spec_args`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use qobm_script::prims::sim::{sim_options, simulate_spec, tiff_scene_optics};
use qobm_sim::simulate::{
    named_scene, scene_from_tiff, simulate, truth_path, write_acquisition, SCENES,
};

use super::spec_args::{SpecArgs, SpecSource};

/// The `simulate` primitive's declaration.
#[derive(Debug)]
pub struct SimulateSpec;

impl SpecSource for SimulateSpec {
    fn spec() -> qobm_script::PrimitiveSpec {
        simulate_spec()
    }
}

/// Arguments of `qobm simulate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A named scene (seed-bead, weak-bead, weak-bead-6um, cell, tissue) or a Δn TIFF file.
    #[arg(long)]
    pub scene: String,
    /// The simulation options, as the `simulate` primitive declares them.
    #[command(flatten)]
    pub opts: SpecArgs<SimulateSpec>,
}

fn script_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

/// Runs `qobm simulate`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let opts = sim_options(&args.opts).map_err(script_err)?;
    let out = PathBuf::from(args.opts.str("out")?);
    let scene = if args.scene.ends_with(".tif") || args.scene.ends_with(".tiff") {
        let optics = tiff_scene_optics(&args.opts).map_err(script_err)?;
        scene_from_tiff(Path::new(&args.scene), optics)
            .with_context(|| format!("reading scene {}", args.scene))?
    } else {
        named_scene(&args.scene).with_context(|| {
            format!(
                "scene {:?} (named scenes: {})",
                args.scene,
                SCENES.join(", ")
            )
        })?
    };
    let t = Instant::now();
    let r = simulate(&scene, &opts, &g.job).context("simulating")?;
    write_acquisition(&r, &out, &g.job).with_context(|| format!("writing {}", out.display()))?;
    if !g.quiet {
        println!(
            "{}: {} LEDs, {:?}, model {} ({}), {:.1} s",
            out.display(),
            r.leds.len(),
            scene.dn.shape(),
            r.model.name(),
            r.reason,
            t.elapsed().as_secs_f64()
        );
        println!("truth: {}", truth_path(&out).display());
        let sat: u64 = r.exposure.iter().map(|e| e.saturated).sum();
        if sat > 0 {
            println!("warning: {sat} pixels saturated at 65535 ADU");
        }
    }
    Ok(())
}
