//! `qobm reconstruct ACQ_DIR --out DIR [--method tikhonov|tv|stack2d] [--alpha A|auto]`:
//! the flags are the `reconstruct` primitive's declared options (see [`super::spec_args`]).

use std::path::PathBuf;

use anyhow::Context;
use qobm_recon::pipeline::{reconstruct_with, write_outputs};
use qobm_recon::tile::run::{reconstruct_to_dir, TiledOutput};
use qobm_script::prims::recon::mc_model_source;
use qobm_script::prims::recon::{recon_options, reconstruct_spec};

use super::spec_args::{SpecArgs, SpecSource};

/// The `reconstruct` primitive's declaration.
#[derive(Debug)]
pub struct ReconstructSpec;

impl SpecSource for ReconstructSpec {
    fn spec() -> qobm_script::PrimitiveSpec {
        reconstruct_spec()
    }
    const ALIASES: &'static [(&'static str, &'static str)] = &[("profile_at_um", "profile-at")];
}

/// Arguments of `qobm reconstruct`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Acquisition folder (acquisition.toml + one stack per LED, optional source.tif).
    pub acq_dir: PathBuf,
    /// Output folder (created): dn.tif, ri.tif, previews, entropy.csv, provenance.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Flat-field TIFF dividing every LED frame after the camera offset (one plane, or the
    /// stacks' shape; pixels where it is <= 0 are masked).
    #[arg(long)]
    pub flat: Option<PathBuf>,
    /// The reconstruction options, as the `reconstruct` primitive declares them.
    #[command(flatten)]
    pub opts: SpecArgs<ReconstructSpec>,
}

/// Reconstructs the acquisition and writes every output into `--out`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let mut opts = recon_options(&args.opts).map_err(|e| anyhow::anyhow!("{e}"))?;
    if let Some(p) = &args.flat {
        opts.flat = Some(
            qobm_core::tiff::read_volume(p)
                .with_context(|| format!("--flat {}: reading the flat field", p.display()))?,
        );
    }
    if let Some(req) = opts.tiling.clone() {
        let out = TiledOutput {
            dir: args.out.clone(),
            format: args.opts.choice("format")?,
            params: {
                let mut p = args.opts.to_json();
                p["flat"] = args.flat.as_ref().map(|p| p.display().to_string()).into();
                p
            },
        };
        let tiled = reconstruct_to_dir(&args.acq_dir, &opts, &req, &out, Some(&mc_model_source), &g.job)
            .with_context(|| format!("reconstructing {} (tiled)", args.acq_dir.display()))?;
        if let Some((r, files)) = tiled {
            let note = if r.banded {
                format!(
                    ", whole field on the OTF's lateral band (the exact untiled solve): {} blocks written, {} resumed",
                    r.tiles_written, r.tiles_skipped
                )
            } else {
                format!(
                    ", tiled: {} tiles written, {} resumed",
                    r.tiles_written, r.tiles_skipped
                )
            };
            report(g, &args, r.alpha, &note, &r.warnings, &r.timings, files)?;
            if !g.quiet {
                if let Some(kb) = peak_rss_kb() {
                    println!("  peak RSS {kb} kB");
                }
            }
            return Ok(());
        }
    }
    let rec = reconstruct_with(&args.acq_dir, &opts, Some(&mc_model_source), &g.job)
        .with_context(|| format!("reconstructing {}", args.acq_dir.display()))?;
    let mut params = args.opts.to_json();
    params["flat"] = args.flat.as_ref().map(|p| p.display().to_string()).into();
    let files = write_outputs(
        &rec,
        &args.acq_dir,
        &args.out,
        params,
        args.opts.vec3("profile_at_um"),
    )
    .with_context(|| format!("writing {}", args.out.display()))?;
    report(g, &args, rec.alpha, "", &rec.warnings, &rec.timings, files)?;
    Ok(())
}

/// Logs the warnings and prints α, the timings and the files written (unless quiet).
fn report(
    g: &crate::Global,
    args: &Args,
    alpha: (f64, f64),
    note: &str,
    warnings: &[String],
    timings: &[(String, f64)],
    files: Vec<PathBuf>,
) -> anyhow::Result<()> {
    for w in warnings {
        tracing::warn!("{w}");
    }
    if !g.quiet {
        println!(
            "alpha = {:.3e} (alpha/max|T|^2 = {:.3e}), method {}{note}",
            alpha.0,
            alpha.1,
            args.opts.str("method")?
        );
        for (k, v) in timings {
            println!("  {k:<16} {v:8.2} s");
        }
        for f in files {
            println!("wrote {}", f.display());
        }
    }
    Ok(())
}

/// This process's peak resident set (`VmHWM` of /proc/self/status, kB), if readable.
pub fn peak_rss_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let l = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    l.split_whitespace().nth(1)?.parse().ok()
}
