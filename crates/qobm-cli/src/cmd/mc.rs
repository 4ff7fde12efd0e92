//! `qobm mc slab ...` (MCML validation mode) and `qobm mc source ...` (the qOBM source S(u)).

use std::path::PathBuf;

use anyhow::Context;
use qobm_core::{preview, Grid, Optics};
use qobm_mc::{
    mc_source, run_slab, Fibre, Layer, McMethod, McSourceOptions, SlabOptions, Stack, Tissue,
};

/// Arguments of `qobm mc`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    cmd: Sub,
}

#[derive(clap::Subcommand, Debug)]
enum Sub {
    /// MCML pencil-beam slab: specular, diffuse reflectance, absorption, transmittance ± SE
    Slab(SlabArgs),
    /// The qOBM illumination source S(u) by Monte Carlo, written as source.tif + PNGs
    Source(SourceArgs),
}

#[derive(clap::Args, Debug)]
struct SlabArgs {
    /// Layers "n,mua,mus,g,thickness_cm;..." (1/cm; thickness `inf` for a semi-infinite last layer)
    #[arg(long)]
    layers: String,
    /// Refractive index above the slab
    #[arg(long, default_value_t = 1.0)]
    n_above: f64,
    /// Refractive index below the slab
    #[arg(long, default_value_t = 1.0)]
    n_below: f64,
    /// Photon packets
    #[arg(long, default_value_t = 1_000_000)]
    photons: u64,
    /// Random seed
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print JSON
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
struct SourceArgs {
    /// Output source.tif (DESIGN.md format); PNG previews are written beside it
    #[arg(long)]
    out: PathBuf,
    /// Lateral grid size (square, pixels)
    #[arg(long, default_value_t = 256)]
    n: usize,
    /// Pixel pitch in the sample plane, µm
    #[arg(long, default_value_t = 0.108)]
    dx_um: f64,
    /// Vacuum wavelength, µm
    #[arg(long, default_value_t = 0.72)]
    wavelength_um: f64,
    /// Detection NA
    #[arg(long, default_value_t = 0.7)]
    na: f64,
    /// Tissue preset (grey_matter, white_matter, intralipid_1pct) or custom
    #[arg(long, default_value = "grey_matter")]
    tissue: String,
    /// Custom/override tissue index
    #[arg(long)]
    n_tissue: Option<f64>,
    /// Custom/override µa, 1/cm
    #[arg(long)]
    mua: Option<f64>,
    /// Custom/override µs, 1/cm
    #[arg(long)]
    mus: Option<f64>,
    /// Custom/override anisotropy g
    #[arg(long)]
    g: Option<f64>,
    /// Glass coverslip thickness on the tissue, µm (0: none)
    #[arg(long, default_value_t = 0.0)]
    coverslip_um: f64,
    /// Focal-plane depth below the tissue surface, µm
    #[arg(long, default_value_t = 50.0)]
    depth_um: f64,
    /// Field-of-view radius, µm
    #[arg(long, default_value_t = 50.0)]
    fov_radius_um: f64,
    /// Fibre core diameter, mm
    #[arg(long, default_value_t = 1.0)]
    fibre_core_mm: f64,
    /// Fibre NA
    #[arg(long, default_value_t = 0.39)]
    fibre_na: f64,
    /// Fibre tilt from the surface normal, degrees
    #[arg(long, default_value_t = 45.0)]
    fibre_cant_deg: f64,
    /// Fibre distance from the objective axis, mm
    #[arg(long, default_value_t = 7.0)]
    fibre_offset_mm: f64,
    /// Target relative standard error of S in the pupil
    #[arg(long, default_value_t = 0.02)]
    target_rel_err: f64,
    /// Photon budget
    #[arg(long, default_value_t = 20_000_000)]
    max_photons: u64,
    /// Time budget, seconds (results stopped on time are not cached or reproducible)
    #[arg(long)]
    max_seconds: Option<f64>,
    /// Random seed
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Plain forward Monte Carlo instead of the adjoint estimator
    #[arg(long)]
    forward: bool,
    /// Forward photons for the visitation-density picture (0: none)
    #[arg(long, default_value_t = 20_000)]
    visitation_photons: u64,
    /// Do not read or write the cache
    #[arg(long)]
    no_cache: bool,
}

/// Runs `qobm mc ...`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    match args.cmd {
        Sub::Slab(a) => slab(a, g),
        Sub::Source(a) => source(a, g),
    }
}

fn slab(a: SlabArgs, g: &crate::Global) -> anyhow::Result<()> {
    let stack = Stack::parse(&a.layers, a.n_above, a.n_below)?;
    let r = run_slab(
        &stack,
        &SlabOptions {
            photons: a.photons,
            seed: a.seed,
            ..SlabOptions::default()
        },
        &g.job,
    )?;
    if a.json {
        let e = |e: qobm_mc::Estimate| serde_json::json!({ "value": e.mean, "std_err": e.std_err });
        let j = serde_json::json!({
            "specular": e(r.specular),
            "diffuse_reflectance": e(r.diffuse_reflectance),
            "absorbed": e(r.absorbed),
            "total_transmittance": e(r.total_transmittance),
            "unscattered_transmittance": e(r.unscattered_transmittance),
            "photons": r.photons,
            "seed": a.seed,
            "seconds": r.seconds,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        let p = |name: &str, e: qobm_mc::Estimate| {
            println!("{name:28} {:.6} ± {:.6}", e.mean, e.std_err)
        };
        p("specular", r.specular);
        p("diffuse_reflectance", r.diffuse_reflectance);
        p("absorbed", r.absorbed);
        p("total_transmittance", r.total_transmittance);
        p("unscattered_transmittance", r.unscattered_transmittance);
        println!("{} photons in {:.2} s", r.photons, r.seconds);
    }
    Ok(())
}

fn source(a: SourceArgs, g: &crate::Global) -> anyhow::Result<()> {
    let mut tissue = if a.tissue == "custom" {
        Tissue {
            name: "custom".into(),
            n: 1.37,
            mua_per_cm: 0.0,
            mus_per_cm: 0.0,
            g: 0.0,
        }
    } else {
        Tissue::preset(&a.tissue)?
    };
    let custom = a.n_tissue.is_some() || a.mua.is_some() || a.mus.is_some() || a.g.is_some();
    tissue.n = a.n_tissue.unwrap_or(tissue.n);
    tissue.mua_per_cm = a.mua.unwrap_or(tissue.mua_per_cm);
    tissue.mus_per_cm = a.mus.unwrap_or(tissue.mus_per_cm);
    tissue.g = a.g.unwrap_or(tissue.g);
    if custom {
        tissue = Tissue::custom(tissue.n, tissue.mua_per_cm, tissue.mus_per_cm, tissue.g)?;
    }
    let grid = Grid::new([1, a.n, a.n], [1.0, a.dx_um, a.dx_um])?;
    let optics = Optics::new(a.wavelength_um, tissue.n, a.na)?;
    let cover_layers = if a.coverslip_um > 0.0 {
        vec![Layer::new(1.52, 0.0, 0.0, 0.0, a.coverslip_um * 1e-4)?]
    } else {
        Vec::new()
    };
    let opts = McSourceOptions {
        tissue,
        cover_layers,
        depth_um: a.depth_um,
        fov_radius_um: a.fov_radius_um,
        fibre: Fibre {
            core_diameter_mm: a.fibre_core_mm,
            na: a.fibre_na,
            cant_deg: a.fibre_cant_deg,
            offset_mm: a.fibre_offset_mm,
            height_mm: None,
        },
        target_rel_err: a.target_rel_err,
        max_photons: a.max_photons,
        max_seconds: a.max_seconds,
        seed: a.seed,
        method: if a.forward {
            McMethod::Forward
        } else {
            McMethod::Adjoint
        },
        visitation_photons: a.visitation_photons,
        cache: !a.no_cache,
        ..McSourceOptions::default()
    };
    let r = mc_source(&opts, &grid, &optics, &g.job)?;
    if let Some(d) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    r.source
        .write(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    let stem = a.out.with_extension("");
    let png = |suffix: &str| PathBuf::from(format!("{}{suffix}.png", stem.display()));
    let to_f32 = |x: ndarray::Array2<f64>| x.mapv(|v| v as f32);
    preview::image2d(
        to_f32(r.source.shifted()).view(),
        &png("_S"),
        preview::Scaling::MinMax,
    )?;
    preview::image2d(
        to_f32(r.std_err.shifted()).view(),
        &png("_S_err"),
        preview::Scaling::MinMax,
    )?;
    if let Some(v) = &r.visitation {
        let m = v.density.iter().cloned().fold(0.0, f64::max);
        let floor = m * 1e-6;
        let logd = v
            .density
            .mapv(|x| (x.max(floor).max(f64::MIN_POSITIVE)).log10() as f32);
        preview::image2d(logd.view(), &png("_visitation"), preview::Scaling::MinMax)?;
    }
    let s = &r.stats;
    println!(
        "{}: {:?}, {} photons in {:.1} s, rel_err {:.4} ({:?}), pupil flux {:.4e} ± {:.2e} per fibre photon{}",
        a.out.display(),
        s.method,
        s.photons,
        s.seconds,
        s.rel_err,
        s.stop,
        s.pupil_flux,
        s.pupil_flux_err,
        if s.cache_hit { " (cached)" } else { "" }
    );
    Ok(())
}
