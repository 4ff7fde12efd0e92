//! `qobm reconstruct ACQ_DIR --out DIR [--method tikhonov|tv|stack2d] [--alpha A|auto]`

use std::path::PathBuf;

use anyhow::Context;
use qobm_core::fft::PadMode;
use qobm_recon::pipeline::{reconstruct, write_outputs, Method, ReconOptions};
use qobm_recon::{Alpha, TvOptions};

/// Arguments of `qobm reconstruct`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Acquisition folder (acquisition.toml + one stack per LED, optional source.tif).
    pub acq_dir: PathBuf,
    /// Output folder (created): dn.tif, ri.tif, previews, entropy.csv, provenance.json.
    #[arg(long)]
    pub out: PathBuf,
    /// tikhonov (seed Eq. 17), tv (TV-ADMM, Δn ≥ 0) or stack2d (per-plane 2D baseline).
    #[arg(long, default_value = "tikhonov")]
    pub method: String,
    /// Regularisation α in |T|² units, "auto" (GCV over the OTF support) or "discrepancy".
    #[arg(long, default_value = "auto")]
    pub alpha: String,
    /// Regularisation as a fraction of max Σ|T|² (overrides --alpha).
    #[arg(long)]
    pub alpha_rel: Option<f64>,
    /// Padding of the stacks to the OTF grid: zero (default) or reflect (mirror along z,
    /// into the planes --pad-z adds).
    #[arg(long, default_value = "zero")]
    pub pad: String,
    /// Planes added along z against wrap-around (default 0: the periodic model on the
    /// stack's own planes, which measured best; see BENCHMARKS "z padding").
    #[arg(long, default_value_t = 0)]
    pub pad_z: usize,
    /// Point the Δn line profiles (profile_x/z.csv/.png) pass through, `Z,Y,X` in µm from
    /// voxel 0 (default: the voxel of largest |Δn|).
    #[arg(long, value_delimiter = ',', value_name = "Z,Y,X")]
    pub profile_at: Option<Vec<f64>>,
    /// Flat-field TIFF dividing every LED frame after the camera offset (one plane, or the
    /// stacks' shape; pixels where it is <= 0 are masked).
    #[arg(long)]
    pub flat: Option<PathBuf>,
    /// TV: iteration cap.
    #[arg(long, default_value_t = TvOptions::default().max_iter)]
    pub tv_iter: usize,
    /// TV: weight λ (data term normalised by max Σ|T|²).
    #[arg(long, default_value_t = TvOptions::default().lambda)]
    pub tv_lambda: f64,
    /// TV: ridge weight of ½ r‖x‖² (pins the mean the difference data cannot see).
    #[arg(long, default_value_t = TvOptions::default().ridge)]
    pub tv_ridge: f64,
    /// TV: multiplier of the z-gradient weight (< 1: less axial spread, > 1: more).
    #[arg(long, default_value_t = TvOptions::default().z_weight)]
    pub tv_z_weight: f64,
    /// TV: weight of the ridge on the plane means (which difference data cannot see).
    #[arg(long, default_value_t = TvOptions::default().mean_ridge)]
    pub tv_mean_ridge: f64,
    /// TV: ADMM over-relaxation in (0, 2) (1 = plain ADMM).
    #[arg(long, default_value_t = TvOptions::default().relax)]
    pub tv_relax: f64,
}

/// Reconstructs the acquisition and writes every output into `--out`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let method: Method = args.method.parse()?;
    let alpha = match args.alpha.as_str() {
        "auto" | "gcv" => Alpha::Gcv,
        "discrepancy" => Alpha::Discrepancy { tau: 1.0 },
        s => Alpha::Fixed(
            s.parse::<f64>()
                .with_context(|| format!("--alpha {s}: expected a number, auto or discrepancy"))?,
        ),
    };
    let pad = match args.pad.as_str() {
        "zero" => PadMode::Zero,
        "reflect" => PadMode::Reflect,
        s => anyhow::bail!("--pad {s}: expected zero or reflect"),
    };
    let flat = match &args.flat {
        Some(p) => Some(
            qobm_core::tiff::read_volume(p)
                .with_context(|| format!("--flat {}: reading the flat field", p.display()))?,
        ),
        None => None,
    };
    let opts = ReconOptions {
        method,
        flat,
        alpha: args.alpha_rel.map_or(alpha, Alpha::Relative),
        pad,
        otf_pad_z: Some(args.pad_z),
        tv: TvOptions {
            max_iter: args.tv_iter,
            lambda: args.tv_lambda,
            ridge: args.tv_ridge,
            z_weight: args.tv_z_weight,
            mean_ridge: args.tv_mean_ridge,
            relax: args.tv_relax,
            ..Default::default()
        },
        ..Default::default()
    };
    let at = match args.profile_at.as_deref() {
        None => None,
        Some(&[z, y, x]) => Some([z, y, x]),
        Some(v) => anyhow::bail!("--profile-at needs three numbers Z,Y,X (µm), got {v:?}"),
    };
    let rec = reconstruct(&args.acq_dir, &opts, &g.job)
        .with_context(|| format!("reconstructing {}", args.acq_dir.display()))?;
    let params = serde_json::json!({
        "method": args.method, "alpha": args.alpha, "alpha_rel": args.alpha_rel, "pad": args.pad, "pad_z": args.pad_z,
        "flat": args.flat.as_ref().map(|p| p.display().to_string()),
        "tv_iter": args.tv_iter, "tv_lambda": args.tv_lambda, "tv_ridge": args.tv_ridge,
        "tv_z_weight": args.tv_z_weight, "tv_mean_ridge": args.tv_mean_ridge, "tv_relax": args.tv_relax,
    });
    let files = write_outputs(&rec, &args.acq_dir, &args.out, params, at)
        .with_context(|| format!("writing {}", args.out.display()))?;
    for w in &rec.warnings {
        tracing::warn!("{w}");
    }
    if !g.quiet {
        println!(
            "alpha = {:.3e} (alpha/max|T|^2 = {:.3e}), method {}",
            rec.alpha.0, rec.alpha.1, args.method
        );
        for (k, v) in &rec.timings {
            println!("  {k:<16} {v:8.2} s");
        }
        for f in files {
            println!("wrote {}", f.display());
        }
    }
    Ok(())
}
