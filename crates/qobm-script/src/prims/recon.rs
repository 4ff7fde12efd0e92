//! Reconstruction primitives (qobm-recon): `subtract`, `deconvolve`, `to_ri`, `reconstruct`.

use std::path::Path;

use qobm_core::blocks::OutputFormat;
use qobm_core::fft::PadMode;
use qobm_core::Optics;
use qobm_recon::azimuth::{AzimuthOptions, BAND_NA_FACTOR};
use qobm_recon::pipeline::{
    acquisition_source, reconstruct_with, write_outputs, AzimuthSource, Method, ModelSourceError,
    ReconOptions,
};
use qobm_recon::tile::mem::{mem_tiled, MemSolver, MemTileRequest};
use qobm_recon::tile::run::TileRequest;
use qobm_recon::TikhonovPlan;
use qobm_recon::{Alpha, Quantity, SubtractMode, SubtractOptions, TvOptions};
use rhai::{Array, Engine, ImmutableString, Map};

use super::acq::AcqRef;
use super::optics::OtfRef;
use crate::opt_enum;
use crate::registry::{
    FloatOr, OptType, OptionError, OptionSpec, Opts, PrimitiveSpec, Registry, RhaiResult,
};
use crate::values::{rust_err, script_err, CVol, Vol};
use crate::Ctx;

/// Registers `subtract`, `deconvolve`, `to_ri` and `reconstruct`.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    let spec = reg.add(
        PrimitiveSpec::new(
            "subtract",
            "subtract(a: Volume, b: Volume, opts?: Map) -> Volume",
            "(a − b)/(a + b) after the camera offset; a + b <= threshold masked to 0 and counted (meta masked_pixels)",
        )
        .option(OptionSpec::new("offset_adu", OptType::Float, "camera offset subtracted first").default(0.0).unit("ADU"))
        .option(OptionSpec::new("mode", OptType::choice::<SubtractMode>(), "normalised or raw difference").default("normalized"))
        .option(OptionSpec::new("threshold", OptType::Float, "mask pixels with a + b at or below this").default(0.0).unit("ADU"))
        .option(OptionSpec::new("flat", OptType::Any("Volume"), "flat field dividing both frames after the offset: [1, ny, nx] (every plane) or the stacks' shape; pixels where it is <= 0 are masked")),
    );
    let s = spec.clone();
    engine.register_fn("subtract", move |a: Vol, b: Vol, m: Map| {
        subtract(&s, &a, &b, Some(m))
    });
    let s = spec;
    engine.register_fn("subtract", move |a: Vol, b: Vol| subtract(&s, &a, &b, None));

    let spec = reg.add(deconvolve_spec());
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("deconvolve", move |d: Array, t: Array, m: Map| {
        deconvolve(&s, &c, d, t, Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("deconvolve", move |d: Array, t: Array| {
        deconvolve(&s, &c, d, t, None)
    });

    let spec = reg.add(
        PrimitiveSpec::new(
            "to_ri",
            "to_ri(x: Volume, opts: Map) -> Volume",
            "absolute index n from Δn (n0 + Δn) or from V (exact inverse of seed Eq. 11)",
        )
        .option(
            OptionSpec::new("n0", OptType::Float, "background index")
                .required()
                .gt(0.0),
        )
        .option(
            OptionSpec::new("wavelength_um", OptType::Float, "vacuum wavelength (for V)")
                .default(0.72)
                .unit("µm")
                .gt(0.0),
        )
        .option(
            OptionSpec::new("quantity", OptType::choice::<Quantity>(), "what x holds")
                .default("dn"),
        ),
    );
    engine.register_fn("to_ri", move |x: Vol, m: Map| to_ri(&spec, &x, m));

    reg.add(PrimitiveSpec::new(
        "effective_slice",
        "effective_slice(otfs: [Otf]) -> float",
        "stack2d's slice thickness Δz (µm, seed Eq. 3) calibrated from 3D OTFs on the stack's own z grid (pad_z: 0): dz · T(q⊥, q_z = 0) / mean_qz T, least squares",
    ));
    engine.register_fn("effective_slice", move |otfs: Array| -> RhaiResult<f64> {
        let otfs: Vec<OtfRef> = cast_all(otfs, "effective_slice", "otfs", "an Otf")?;
        let Some(first) = otfs.first() else {
            return Err(script_err("effective_slice: no OTF given"));
        };
        if let Some((i, t)) = otfs.iter().enumerate().find(|(_, t)| t.pad[0] != t.input_shape[0]) {
            return Err(script_err(format!(
                "effective_slice: otfs[{i}] is padded along z ({} planes for {}): compute it with pad_z: 0",
                t.pad[0], t.input_shape[0]
            )));
        }
        let views: Vec<_> = otfs.iter().map(|t| t.data.view()).collect();
        qobm_recon::effective_slice_um(&views, first.grid.voxel_um()[0]).map_err(|e| rust_err(&e))
    });

    let spec = reg.add(estimate_azimuth_spec());
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("estimate_azimuth", move |a: Vol, b: Vol, m: Map| {
        estimate_azimuth(&s, &c, &a, &b, Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("estimate_azimuth", move |a: Vol, b: Vol| {
        estimate_azimuth(&s, &c, &a, &b, None)
    });

    let spec = reg.add(reconstruct_spec());
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn(
        "reconstruct",
        move |a: ImmutableString, o: ImmutableString, m: Map| recon(&s, &c, &a, &o, Some(m)),
    );
    let (s, c) = (spec, ctx.clone());
    engine.register_fn(
        "reconstruct",
        move |a: ImmutableString, o: ImmutableString| recon(&s, &c, &a, &o, None),
    );

    reg.add(PrimitiveSpec::new(
        "acquisition_source",
        "acquisition_source(acq: Acquisition, grid: Grid) -> Source",
        "S(u) for azimuth 0 as the reconstruction takes it: [source] file (an error if missing), else mc_source of the manifest's [source] model (tissue + fibre, through the Monte Carlo cache), else the default lobe with a warning",
    ));
    let c = ctx.clone();
    engine.register_fn(
        "acquisition_source",
        move |a: AcqRef, g: qobm_core::Grid| -> RhaiResult<qobm_optics::Source> {
            let job = c.job();
            let (s, desc) = c.timed("acquisition_source", || {
                acquisition_source(&a, &g, Some(&mc_model_source), &job).map_err(|e| rust_err(&e))
            })?;
            if let Some(p) = a.source_path() {
                if let Err(e) = c.provenance().input_file(&p) {
                    tracing::warn!("provenance: cannot hash {}: {e}", p.display());
                }
            }
            c.provenance().param("source", desc.into());
            Ok(s)
        },
    );
}

fn subtract(spec: &PrimitiveSpec, a: &Vol, b: &Vol, m: Option<Map>) -> RhaiResult<Vol> {
    let o = spec.parse(m)?;
    let opts = SubtractOptions {
        offset_adu: o.f64("offset_adu")? as f32,
        mode: o.choice("mode")?,
        flat: o.cast::<Vol>("flat")?,
        threshold: o.f64("threshold")? as f32,
    };
    qobm_recon::subtract(a, b, &opts).map_err(|e| rust_err(&e))
}

/// The declaration of `estimate_azimuth`.
fn estimate_azimuth_spec() -> PrimitiveSpec {
    let d = AzimuthOptions::default();
    PrimitiveSpec::new(
        "estimate_azimuth",
        "estimate_azimuth(a: Volume, b: Volume, opts?: Map) -> Map",
        "illumination azimuth (°, the manifest's azimuth_deg convention) of the opposed pair (a, b) from the spectrum of (a − b)/(a + b), with its uncertainty: #{ azimuth_deg, sigma_deg, axis_deg, sigma_fit_deg, sigma_bands_deg, sign_skewness, modulation, band_cpum }",
    )
    .option(OptionSpec::new("offset_adu", OptType::Float, "camera offset subtracted from a and b first").default(0.0).unit("ADU"))
    .option(OptionSpec::new("na", OptType::Float, "detection NA: caps the band at 1.2·NA/λ0 (the default: 0.9 × Nyquist)").gt(0.0))
    .option(OptionSpec::new("wavelength_um", OptType::Float, "vacuum wavelength (with na)").default(0.72).unit("µm").gt(0.0))
    .option(OptionSpec::new("q_min_cpum", OptType::Float, "lowest lateral frequency used (default 3 grid steps)").unit("cycles/µm").min(0.0))
    .option(OptionSpec::new("q_max_cpum", OptType::Float, "highest lateral frequency used").unit("cycles/µm").gt(0.0).conflicts_with("na"))
    .option(OptionSpec::new("bands", OptType::Int, "annular frequency bands fitted separately (their scatter enters sigma_deg)").default(d.bands as i64).min(2.0))
    .option(OptionSpec::new("window_deg", OptType::Float, "half-width of the angular window fitted around the spectrum's null").default(d.window_deg).unit("°").min(10.0).max(60.0))
}

fn estimate_azimuth(
    spec: &PrimitiveSpec,
    ctx: &Ctx,
    a: &Vol,
    b: &Vol,
    m: Option<Map>,
) -> RhaiResult<Map> {
    let o = spec.parse(m)?;
    let off = o.f64("offset_adu")? as f32;
    let (a, b) = (a.map(|&v| v - off), b.map(|&v| v - off));
    let q_max = match o.opt_f64("na") {
        Some(na) => Some(BAND_NA_FACTOR * na / o.f64("wavelength_um")?),
        None => o.opt_f64("q_max_cpum"),
    };
    let opts = AzimuthOptions {
        q_min_cpum: o.opt_f64("q_min_cpum"),
        q_max_cpum: q_max,
        bands: o.usize("bands")?,
        window_deg: o.f64("window_deg")?,
        ..Default::default()
    };
    let e = qobm_recon::azimuth::estimate_pair_azimuth(&a, &b, &opts, &ctx.job())
        .map_err(|e| rust_err(&e))?;
    let mut r = Map::new();
    for (k, v) in [
        ("azimuth_deg", e.azimuth_deg),
        ("sigma_deg", e.sigma_deg),
        ("axis_deg", e.axis_deg),
        ("sigma_fit_deg", e.sigma_fit_deg),
        ("sigma_bands_deg", e.sigma_bands_deg),
        ("sign_skewness", e.sign_skewness),
        ("modulation", e.modulation),
    ] {
        r.insert(k.into(), v.into());
    }
    let band: Array = e.band_cpum.iter().map(|&v| v.into()).collect();
    r.insert("band_cpum".into(), band.into());
    Ok(r)
}

fn to_ri(spec: &PrimitiveSpec, x: &Vol, m: Map) -> RhaiResult<Vol> {
    let o = spec.parse(Some(m))?;
    let n0 = o.f64("n0")?;
    // NA does not enter to_ri; any valid value below n0 will do.
    let optics = Optics::new(o.f64("wavelength_um")?, n0, (0.1f64).min(n0 * 0.5))
        .map_err(|e| rust_err(&e))?;
    qobm_recon::to_ri(x, o.choice("quantity")?, &optics).map_err(|e| rust_err(&e))
}

/// The elements of a script array as `T`; an element of another type is an error
/// `<who>: <what>[i] is <type>, not <expected>`.
fn cast_all<T: Clone + Send + Sync + 'static>(
    a: Array,
    who: &str,
    what: &str,
    expected: &str,
) -> RhaiResult<Vec<T>> {
    a.into_iter()
        .enumerate()
        .map(|(i, v)| {
            let t = v.type_name();
            v.try_cast::<T>()
                .ok_or_else(|| script_err(format!("{who}: {what}[{i}] is {t}, not {expected}")))
        })
        .collect()
}

/// The names of the `alpha` option's automatic rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlphaRule {
    /// Generalised cross-validation over the OTF support (`"auto"` or `"gcv"`).
    Gcv,
    /// Morozov's discrepancy principle, τ = 1.
    Discrepancy,
}

opt_enum!(AlphaRule { "auto" => AlphaRule::Gcv, "gcv" => AlphaRule::Gcv, "discrepancy" => AlphaRule::Discrepancy });
opt_enum!(Method { "tikhonov" => Method::Tikhonov, "tv" => Method::Tv, "stack2d" => Method::Stack2d });
opt_enum!(PadMode { "zero" => PadMode::Zero, "reflect" => PadMode::Reflect });
opt_enum!(SubtractMode { "normalized" => SubtractMode::Normalized, "difference" => SubtractMode::Difference });
opt_enum!(OutputFormat { "tiff" => OutputFormat::Tiff, "ome-zarr" => OutputFormat::OmeZarr });
opt_enum!(Quantity { "dn" => Quantity::Dn, "v" => Quantity::V });
opt_enum!(AzimuthSource { "manifest" => AzimuthSource::Manifest, "estimate" => AzimuthSource::Estimate });

/// The solver options shared by `deconvolve` and `reconstruct` (and `qobm reconstruct`):
/// method, α, padding and the TV options, with their defaults and ranges.
fn solver_option_specs(spec: PrimitiveSpec, method_doc: &'static str) -> PrimitiveSpec {
    let d = TvOptions::default();
    spec.option(OptionSpec::new("method", OptType::choice::<Method>(), method_doc).default("tikhonov"))
        .option(
            OptionSpec::new(
                "alpha",
                OptType::float_or::<AlphaRule>(),
                "Tikhonov α: a number in |T|² units (0 = least squares), \"auto\"/\"gcv\" (GCV over the OTF support) or \"discrepancy\" (Morozov)",
            )
            .default("auto")
            .min(0.0),
        )
        .option(
            OptionSpec::new("alpha_rel", OptType::Float, "Tikhonov α as a fraction of max Σ|T|²")
                .min(0.0)
                .conflicts_with("alpha"),
        )
        .option(
            OptionSpec::new("pad", OptType::choice::<PadMode>(), "padding of the stacks to the OTF grid (reflect: mirror along z into added planes)")
                .default("zero"),
        )
        .option(OptionSpec::new("tv_iter", OptType::Int, "TV iteration cap").default(d.max_iter as i64).min(1.0))
        .option(
            OptionSpec::new("tv_tol", OptType::Float, "TV stops when an iteration changes x by less than this, relative to ‖x‖ (0: always tv_iter iterations)")
                .default(d.tol)
                .min(0.0),
        )
        .option(
            OptionSpec::new("tv_lambda", OptType::Float, "TV weight λ (data term normalised by max Σ|T|²)")
                .default(d.lambda)
                .min(0.0),
        )
        .option(
            OptionSpec::new("tv_ridge", OptType::Float, "TV ridge weight of ½ r‖x‖² (pins the mean the data cannot see)")
                .default(d.ridge)
                .min(0.0),
        )
        .option(
            OptionSpec::new("tv_z_weight", OptType::Float, "TV multiplier of the z-gradient weight (< 1: less axial spread)")
                .default(d.z_weight)
                .min(0.0),
        )
        .option(
            OptionSpec::new("tv_mean_ridge", OptType::Float, "TV ridge weight on the local lateral means (which difference data barely see)")
                .default(d.mean_ridge)
                .min(0.0),
        )
        .option(
            OptionSpec::new("tv_mean_ridge_um", OptType::Float, "σ (µm) of the Gaussian window of tv_mean_ridge's local means (far wider than the field: whole planes)")
                .default(d.mean_ridge_um)
                .gt(0.0),
        )
        .option(
            OptionSpec::new("tv_relax", OptType::Float, "TV ADMM over-relaxation (1 = plain ADMM)")
                .default(d.relax)
                .gt(0.0)
                .lt(2.0),
        )
}

/// The declaration of `deconvolve`'s options.
pub fn deconvolve_spec() -> PrimitiveSpec {
    solver_option_specs(
        PrimitiveSpec::new(
            "deconvolve",
            "deconvolve(stacks: [Volume], otfs: [Otf], opts?: Map) -> Volume",
            "normalised-difference stacks + their pair OTFs → Δn or V (Tikhonov, seed Eq. 17, or TV-ADMM)",
        ),
        "deconvolution method (stack2d: otfs are otf2d CVolumes, needs slice_um and wavelength_um)",
    )
    .option(OptionSpec::new("slice_um", OptType::Float, "stack2d: slice thickness Δz of seed Eq. 3 (effective_slice(otfs3d) gives the OTF-calibrated one)").unit("µm").gt(0.0))
    .option(OptionSpec::new("wavelength_um", OptType::Float, "stack2d: vacuum wavelength (phase → Δn)").unit("µm").gt(0.0))
    .option(OptionSpec::new("max_memory", OptType::Any("bytes or \"8G\""), "memory budget of the solve: a number of bytes or a size such as 8G or 512M (K/M/G/T = powers of 1024); tikhonov and tv are tiled laterally when the untiled solve's predicted peak exceeds it (default: half of MemTotal)"))
    .option(OptionSpec::new("tile", OptType::FloatList, "force lateral tiling with cores of [y, x] voxels (multiples of 64; tikhonov and tv)"))
}

/// The tiling request of `deconvolve`'s `max_memory` and `tile` options.
fn deconvolve_tiling(o: &Opts) -> RhaiResult<MemTileRequest> {
    let budget = match o.get("max_memory") {
        None => qobm_recon::tile::default_budget(),
        Some(v) if v.is_int() => u64::try_from(v.as_int().unwrap_or(0))
            .ok()
            .filter(|&b| b > 0)
            .ok_or_else(|| script_err(format!("deconvolve: max_memory = {v} bytes must be > 0")))?,
        Some(v) => match v.clone().into_string() {
            Ok(t) => qobm_recon::tile::parse_size(&t).map_err(|e| rust_err(&e))?,
            Err(t) => {
                return Err(script_err(format!(
                    "deconvolve: max_memory must be a number of bytes or a size such as \"8G\", got {t}"
                )))
            }
        },
    };
    let core = match o.floats("tile") {
        None if o.has("tile") => return Err(script_err("deconvolve: tile must be [y, x], two voxel counts")),
        None => None,
        Some(v) => match v[..] {
            [y, x] if [y, x].iter().all(|c| c.fract() == 0.0 && *c >= 1.0 && *c < 1e9) => {
                Some([y as usize, x as usize])
            }
            _ => {
                return Err(script_err(format!(
                    "deconvolve: tile = {v:?}: expected [y, x], two whole voxel counts (multiples of 64)"
                )))
            }
        },
    };
    Ok(MemTileRequest {
        core,
        ..MemTileRequest::with_budget(budget)
    })
}

/// The declaration of `reconstruct`'s options — also the flags of `qobm reconstruct`.
pub fn reconstruct_spec() -> PrimitiveSpec {
    solver_option_specs(
        PrimitiveSpec::new(
            "reconstruct",
            "reconstruct(acq_dir: String, out_dir: String, opts?: Map) -> Volume",
            "acquisition folder → Δn (returned) + dn.tif, ri.tif, previews, entropy.csv, Δn line profiles, provenance.json in out_dir; a convenience for the steps protocols/reconstruct.rhai spells out (read_acquisition, load_stacks, subtract, acquisition_source, otf3d, deconvolve, to_ri, save, preview), same dn.tif bit for bit",
        ),
        "tikhonov (seed Eq. 17), tv (TV-ADMM, Δn ≥ 0) or stack2d (per-plane 2D baseline)",
    )
    .option(OptionSpec::new("pad_z", OptType::Int, "planes added along z against wrap-around (0: the periodic model, measured best)").default(0).min(0.0))
    .option(OptionSpec::new("flat", OptType::Any("Volume"), "flat field dividing every LED frame after the camera offset ([1, ny, nx] or the stacks' shape)"))
    .option(OptionSpec::new("profile_at_um", OptType::Vec3, "point [z, y, x] µm from voxel 0 the Δn line profiles pass through (default: the largest |Δn|)").unit("µm"))
    .option(OptionSpec::new("max_memory", OptType::Str, "memory budget of the whole process, e.g. 8G or 512M (K/M/G/T = powers of 1024): what the process holds when the solve is planned (and, tiled in memory, the returned volumes) counts against it; when the in-memory solve would exceed what is left, tikhonov solves the whole field on the OTF's lateral band if that fits (the exact untiled answer), and otherwise the field is tiled laterally (default: half of MemTotal)"))
    .option(OptionSpec::new("tile", OptType::Str, "force lateral tiling with cores of \"Y,X\" voxels (multiples of 64)"))
    .option(OptionSpec::new("overlap", OptType::Int, "tiled: force this overlap (voxels on each side of a core) instead of the one measured from the estimator's reach on the central probe").min(0.0))
    .option(OptionSpec::new("resume", OptType::Bool, "tiled: keep the tiles an interrupted run of the same output already wrote and verified").default(false))
    .option(OptionSpec::new("format", OptType::choice::<OutputFormat>(), "format of dn and ri in a tiled run").default("tiff"))
    .option(OptionSpec::new("azimuth", OptType::choice::<AzimuthSource>(), "pair azimuths of the OTFs: the manifest's, or estimated from each pair's data (estimate_azimuth; a disagreement beyond 5° (AZIMUTH_WARN_DEG) is warned about either way)").default("manifest"))
}

/// The tiling request of options parsed by [`reconstruct_spec`]: `max_memory` (default
/// [`qobm_recon::tile::default_budget`]), `tile` ("Y,X" cores), `overlap`, `resume`.
pub fn tile_request(o: &Opts) -> RhaiResult<TileRequest> {
    let budget = match o.opt_str("max_memory") {
        Some(s) => qobm_recon::tile::parse_size(&s).map_err(|e| rust_err(&e))?,
        None => qobm_recon::tile::default_budget(),
    };
    let core = match o.opt_str("tile") {
        None => None,
        Some(t) => {
            let v: Vec<Option<usize>> = t.split(',').map(|p| p.trim().parse().ok()).collect();
            match v[..] {
                [Some(y), Some(x)] => Some([y, x]),
                _ => {
                    return Err(script_err(format!(
                        "invalid tile = {t:?}: expected \"Y,X\", two voxel counts (multiples of 64)"
                    )))
                }
            }
        }
    };
    Ok(TileRequest {
        core,
        overlap: o.opt_usize("overlap")?,
        resume: o.bool("resume")?,
        ..TileRequest::with_budget(budget)
    })
}

/// The α rule of a parsed `alpha` / `alpha_rel` pair (they exclude each other).
pub fn alpha_option(o: &Opts) -> Result<Alpha, OptionError> {
    if let Some(r) = o.opt_f64("alpha_rel") {
        return Ok(Alpha::Relative(r));
    }
    Ok(match o.float_or::<AlphaRule>("alpha")? {
        FloatOr::Float(a) => Alpha::Fixed(a),
        FloatOr::Choice(AlphaRule::Gcv) => Alpha::Gcv,
        FloatOr::Choice(AlphaRule::Discrepancy) => Alpha::Discrepancy { tau: 1.0 },
    })
}

/// The TV options of a parsed option map (voxel size and warm start set by the caller).
fn tv_options(o: &Opts) -> Result<TvOptions, OptionError> {
    Ok(TvOptions {
        max_iter: o.usize("tv_iter")?,
        tol: o.f64("tv_tol")?,
        lambda: o.f64("tv_lambda")?,
        ridge: o.f64("tv_ridge")?,
        z_weight: o.f64("tv_z_weight")?,
        mean_ridge: o.f64("tv_mean_ridge")?,
        mean_ridge_um: o.f64("tv_mean_ridge_um")?,
        relax: o.f64("tv_relax")?,
        ..Default::default()
    })
}

/// The pipeline options of options parsed by [`reconstruct_spec`] (the `reconstruct`
/// primitive and `qobm reconstruct` both call this).
pub fn recon_options(o: &Opts) -> RhaiResult<ReconOptions> {
    Ok(ReconOptions {
        method: o.choice("method")?,
        alpha: alpha_option(o)?,
        pad: o.choice("pad")?,
        tv: tv_options(o)?,
        otf_pad_z: Some(o.usize("pad_z")?),
        flat: o.cast::<Vol>("flat")?,
        azimuth: o.choice("azimuth")?,
        tiling: Some(tile_request(o)?),
        ..Default::default()
    })
}

fn deconvolve(
    spec: &PrimitiveSpec,
    ctx: &Ctx,
    stacks: Array,
    otfs: Array,
    m: Option<Map>,
) -> RhaiResult<Vol> {
    let o = spec.parse(m)?;
    let alpha = alpha_option(&o)?;
    let pad: PadMode = o.choice("pad")?;
    let method: Method = o.choice("method")?;
    let stacks: Vec<Vol> = cast_all(stacks, "deconvolve", "stacks", "a Volume")?;
    if method == Method::Stack2d {
        return deconvolve_stack2d(&o, ctx, &stacks, otfs, alpha);
    }
    let otfs: Vec<OtfRef> = cast_all(otfs, "deconvolve", "otfs", "an Otf")?;
    if stacks.is_empty() || stacks.len() != otfs.len() {
        return Err(script_err(format!(
            "deconvolve: {} stacks and {} OTFs: give one OTF per stack (at least one)",
            stacks.len(),
            otfs.len()
        )));
    }
    let grid = *stacks[0].grid();
    if let Some(t) = otfs.iter().find(|t| t.pad[0] > grid.shape()[0]) {
        tracing::warn!(
            "deconvolve: the OTF has {} z planes for stacks of {}: the added planes are fitted \
             as measured {} planes, which biases Δn (BENCHMARKS \"z padding\"); otf3d(..., \
             #{{ pad_z: 0 }}) puts the OTF on the stacks' own z grid",
            t.pad[0],
            grid.shape()[0],
            if pad == PadMode::Reflect {
                "mirrored"
            } else {
                "zero"
            }
        );
    }
    let data: Vec<_> = stacks.iter().map(|v| v.view()).collect();
    let job = ctx.job();
    let tv_opts = TvOptions {
        voxel_um: grid.voxel_um(),
        warm_alpha: alpha,
        ..tv_options(&o)?
    };
    let solver = match method {
        Method::Tv => MemSolver::Tv(tv_opts.clone()),
        _ => MemSolver::Tikhonov,
    };
    let refs: Vec<&qobm_optics::Otf> = otfs.iter().map(|t| t.as_ref()).collect();
    let req = deconvolve_tiling(&o)?;
    let tiled = mem_tiled(
        &data,
        &refs,
        grid.voxel_um(),
        pad,
        &solver,
        alpha,
        &req,
        &job,
    )
    .map_err(|e| rust_err(&e))?;
    let (x, alpha_used, tiling) = match tiled {
        Some(t) => {
            let l = &t.plan.layout;
            let desc = format!(
                "{}x{} core {:?} overlap {:?} tile {:?} expected peak {} bytes (untiled {}, budget {})",
                l.counts()[0],
                l.counts()[1],
                l.core(),
                l.overlap(),
                l.tile_shape(),
                t.plan.tile_bytes,
                t.plan.untiled_bytes,
                t.plan.budget
            );
            (t.x, t.alpha.0, Some(desc))
        }
        None => {
            let views: Vec<_> = otfs.iter().map(|t| t.data.view()).collect();
            let plan = TikhonovPlan::new(&views, grid.shape(), pad).map_err(|e| rust_err(&e))?;
            if method == Method::Tv {
                let r = qobm_recon::tv(&plan, &data, &tv_opts, &job).map_err(|e| rust_err(&e))?;
                (r.x, r.warm_alpha, None)
            } else {
                let (x, c) = plan.solve(&data, alpha, &job).map_err(|e| rust_err(&e))?;
                (x, c.alpha, None)
            }
        }
    };
    let mut v = Vol::new(grid, x).map_err(|e| rust_err(&e))?;
    if let Some(t) = tiling {
        v.set_meta("tiles", t);
    }
    // The metadata the pipeline gives its Δn (pipeline::reconstruct_with), so a protocol
    // built from the primitives writes the same dn.tif as `qobm reconstruct`.
    let quantity = match otfs[0].target {
        qobm_optics::Target::V => "v",
        _ => "dn",
    };
    v.set_meta("quantity", quantity);
    v.set_meta("method", format!("{method:?}").to_lowercase());
    v.set_meta("alpha", alpha_used.to_string());
    Ok(v)
}

/// `deconvolve(..., #{ method: "stack2d" })`: every plane with the 2D OTFs (`otf2d`
/// CVolumes, one plane each), phase → Δn with `slice_um` (seed Eq. 3).
fn deconvolve_stack2d(
    o: &Opts,
    ctx: &Ctx,
    stacks: &[Vol],
    otfs: Array,
    alpha: Alpha,
) -> RhaiResult<Vol> {
    let t2: Vec<CVol> = cast_all(otfs, "deconvolve (stack2d)", "otfs", "a CVolume from otf2d")?;
    if stacks.is_empty() || stacks.len() != t2.len() {
        return Err(script_err(format!(
            "deconvolve (stack2d): {} stacks and {} 2D OTFs: give one per stack (at least one)",
            stacks.len(),
            t2.len()
        )));
    }
    if let Some((i, t)) = t2.iter().enumerate().find(|(_, t)| t.shape()[0] != 1) {
        return Err(script_err(format!(
            "deconvolve (stack2d): otfs[{i}] has {} planes: a 2D OTF (otf2d) has one",
            t.shape()[0]
        )));
    }
    let need = |k: &str| {
        o.opt_f64(k)
            .ok_or_else(|| script_err(format!("deconvolve (stack2d): option {k} is required")))
    };
    let (slice, wl) = (need("slice_um")?, need("wavelength_um")?);
    let views: Vec<_> = t2
        .iter()
        .map(|t| t.view().index_axis_move(ndarray::Axis(0), 0))
        .collect();
    let data: Vec<_> = stacks.iter().map(|v| v.view()).collect();
    let k0 = 2.0 * std::f64::consts::PI / wl;
    let (x, c) = qobm_recon::stack2d(&data, &views, alpha, k0, slice, &ctx.job())
        .map_err(|e| rust_err(&e))?;
    let mut v = Vol::new(*stacks[0].grid(), x).map_err(|e| rust_err(&e))?;
    v.set_meta("quantity", "dn");
    v.set_meta("method", "stack2d");
    v.set_meta("alpha", c.alpha.to_string());
    Ok(v)
}

fn recon(spec: &PrimitiveSpec, ctx: &Ctx, acq: &str, out: &str, m: Option<Map>) -> RhaiResult<Vol> {
    let o = spec.parse(m)?;
    let opts = recon_options(&o)?;
    let acq_dir = Path::new(acq);
    let rec = reconstruct_with(acq_dir, &opts, Some(&mc_model_source), &ctx.job())
        .map_err(|e| rust_err(&e))?;
    let files = write_outputs(
        &rec,
        acq_dir,
        Path::new(out),
        o.to_json(),
        o.vec3("profile_at_um"),
    )
    .map_err(|e| rust_err(&e))?;
    for f in files {
        if let Err(e) = ctx.provenance().output_file(&f) {
            tracing::warn!("provenance: cannot hash {}: {e}", f.display());
        }
    }
    Ok(rec.dn)
}

/// The Monte Carlo source of an acquisition whose manifest names `[source] model`
/// (`mc_source` through its cache), with the description provenance records. What the
/// `reconstruct` primitive and `qobm reconstruct` pass to the pipeline.
pub fn mc_model_source(
    a: &qobm_core::acquisition::Acquisition,
    g: &qobm_core::Grid,
    j: &qobm_core::progress::Job,
) -> Result<(qobm_optics::Source, String), ModelSourceError> {
    let m = a
        .source_model
        .as_ref()
        .ok_or("the manifest has no [source] model")?;
    let r = qobm_mc::model_source(m, g, &a.optics, j)?;
    Ok((
        r.source,
        format!(
            "Monte Carlo source ({} photons, rel. err {:.3})",
            r.stats.photons, r.stats.rel_err
        ),
    ))
}
