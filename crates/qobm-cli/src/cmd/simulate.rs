//! `qobm simulate --scene NAME|FILE.tif --out DIR [--model born|multislice|auto]
//! [--set key=value]...`: a simulated qOBM acquisition folder, `truth_dn.tif` inside it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use qobm_core::Optics;
use qobm_sim::simulate::{
    named_scene, scene_from_tiff, simulate, truth_path, write_acquisition, Model, SimOptions,
    SCENES,
};

/// Arguments of `qobm simulate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A named scene (seed-bead, weak-bead, weak-bead-6um, cell, tissue) or a Δn TIFF file.
    #[arg(long)]
    pub scene: String,
    /// Acquisition folder to write (created); truth_dn.tif is written beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Forward model: born, multislice, or auto (born when the largest phase delay is small).
    #[arg(long, default_value = "auto")]
    pub model: String,
    /// Option key=value (repeatable): stride, substeps, wide_angle, camera, photons,
    /// read_noise_e, gain_e_per_adu, offset_adu, frames, seed, leds, lobe_centre_frac,
    /// lobe_width_frac, auto_threshold_rad; for a TIFF scene also wavelength_um, n0, na.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Runs `qobm simulate`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let mut opts = SimOptions {
        model: Model::parse(&args.model)?,
        ..SimOptions::default()
    };
    let (mut wl, mut n0, mut na) = (0.72, 1.533, 0.7);
    for kv in &args.set {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--set {kv}: expected key=value"))?;
        let (k, v) = (k.trim(), v.trim());
        let num = |v: &str| {
            v.parse::<f64>()
                .with_context(|| format!("--set {k}={v}: expected a number"))
        };
        match k {
            "wavelength_um" => wl = num(v)?,
            "n0" => n0 = num(v)?,
            "na" => na = num(v)?,
            _ => opts.set(k, v).with_context(|| format!("--set {kv}"))?,
        }
    }
    let scene = if args.scene.ends_with(".tif") || args.scene.ends_with(".tiff") {
        let optics = Optics::new(wl, n0, na)?;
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
    write_acquisition(&r, &args.out, &g.job)
        .with_context(|| format!("writing {}", args.out.display()))?;
    if !g.quiet {
        println!(
            "{}: {} LEDs, {:?}, model {} ({}), {:.1} s",
            args.out.display(),
            r.leds.len(),
            scene.dn.shape(),
            r.model.name(),
            r.reason,
            t.elapsed().as_secs_f64()
        );
        println!("truth: {}", truth_path(&args.out).display());
        let sat: u64 = r.exposure.iter().map(|e| e.saturated).sum();
        if sat > 0 {
            println!("warning: {sat} pixels saturated at 65535 ADU");
        }
    }
    Ok(())
}
