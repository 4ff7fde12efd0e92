//! Optics primitives (qobm-optics): illumination sources, `pair`, `otf2d`, `otf3d`,
//! `otf_apply`, `otf_volume`, `focal_shift`.
//!
//! | Rhai type | Rust type | properties |
//! |---|---|---|
//! | `Source` | [`Source`] | `shape`, `total`, `centroid` ([fy, fx] cycles/µm) |
//! | `Illumination` | [`Illumination`] | `is_pair` |
//! | `Otf` | `Arc<Otf>` | `pad` (padded shape), `input_shape`, `is_pair`, `target`, `i0` |

use std::path::Path;
use std::sync::Arc;

use qobm_core::{Grid, Optics, Volume};
use qobm_optics::{
    focal_shift, otf2d, otf3d_cached, pair, Illumination, Method, Otf, OtfCache, OtfOptions,
    Source, Target,
};
use rhai::{Dynamic, Engine, ImmutableString, Map, FLOAT};

use crate::opt_enum;
use crate::registry::{
    OptType, OptionError, OptionSpec, Opts, PrimitiveSpec, Registry, RhaiResult,
};
use crate::values::{float_array, rust_err, script_err, shape_array, CVol, Vol};
use crate::Ctx;

/// A computed OTF as scripts hold it (cheap to clone).
pub type OtfRef = Arc<Otf>;

/// Registers the optics primitives and the `Source`, `Illumination` and `Otf` types.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    types(engine);
    sources(engine, reg, ctx);
    otfs(engine, reg, ctx);
    focal(engine, reg);
}

fn types(engine: &mut Engine) {
    engine.register_type_with_name::<Source>("Source");
    engine.register_get("shape", |s: &mut Source| {
        let [ny, nx] = s.shape();
        shape_array([1, ny, nx])
    });
    engine.register_get("total", |s: &mut Source| s.total() as FLOAT);
    engine.register_get("centroid", |s: &mut Source| float_array(&s.centroid()));
    engine.register_type_with_name::<Illumination>("Illumination");
    engine.register_get("is_pair", |i: &mut Illumination| {
        matches!(i, Illumination::Pair(..))
    });
    engine.register_type_with_name::<OtfRef>("Otf");
    engine.register_get("pad", |o: &mut OtfRef| shape_array(o.pad));
    engine.register_get("input_shape", |o: &mut OtfRef| shape_array(o.input_shape));
    engine.register_get("is_pair", |o: &mut OtfRef| o.pair);
    engine.register_get("i0", |o: &mut OtfRef| o.i0 as FLOAT);
    engine.register_get("target", |o: &mut OtfRef| match o.target {
        Target::Dn => "dn".to_string(),
        _ => "v".to_string(),
    });
}

fn sources(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    reg.add(PrimitiveSpec::new(
        "source_disc",
        "source_disc(grid: Grid, optics: Optics, na_ill: float) -> Source",
        "Uniform disc source |u| ≤ na_ill/λ0 (intensity weights)",
    ));
    engine.register_fn("source_disc", |g: Grid, o: Optics, na: FLOAT| {
        Source::disc(&g, &o, na).map_err(|e| rust_err(&e))
    });
    reg.add(PrimitiveSpec::new(
        "source_annulus",
        "source_annulus(grid: Grid, optics: Optics, na_in: float, na_out: float) -> Source",
        "Uniform annulus source na_in/λ0 ≤ |u| ≤ na_out/λ0",
    ));
    engine.register_fn(
        "source_annulus",
        |g: Grid, o: Optics, a: FLOAT, b: FLOAT| {
            Source::annulus(&g, &o, a, b).map_err(|e| rust_err(&e))
        },
    );
    reg.add(PrimitiveSpec::new(
        "source_half_disc",
        "source_half_disc(grid: Grid, optics: Optics, na_ill: float, azimuth_deg: float) -> Source",
        "Half of the disc of na_ill on the side of azimuth_deg (°, from +x toward +y)",
    ));
    engine.register_fn(
        "source_half_disc",
        |g: Grid, o: Optics, na: FLOAT, az: FLOAT| {
            Source::half_disc(&g, &o, na, az).map_err(|e| rust_err(&e))
        },
    );
    reg.add(PrimitiveSpec::new(
        "source_ramp",
        "source_ramp(grid: Grid, optics: Optics, na_ill: float, azimuth_deg: float) -> Source",
        "Linear ramp over the disc of na_ill, rising toward azimuth_deg (°)",
    ));
    engine.register_fn("source_ramp", |g: Grid, o: Optics, na: FLOAT, az: FLOAT| {
        Source::ramp(&g, &o, na, az).map_err(|e| rust_err(&e))
    });
    let spec = reg.add(
        PrimitiveSpec::new(
            "source_lobe",
            "source_lobe(grid: Grid, optics: Optics, opts?: Map) -> Source",
            "Tilted Gaussian lobe exp(−|λ0u − c|²/2σ²), c at centre_na along azimuth_deg",
        )
        .option(
            OptionSpec::new("centre_na", OptType::Float, "lobe centre (NA units)")
                .default(0.6)
                .min(0.0),
        )
        .option(
            OptionSpec::new("azimuth_deg", OptType::Float, "lobe direction")
                .default(0.0)
                .unit("deg"),
        )
        .option(
            OptionSpec::new("width_na", OptType::Float, "Gaussian σ (NA units)")
                .default(0.25)
                .gt(0.0),
        ),
    );
    let s = spec.clone();
    engine.register_fn("source_lobe", move |g: Grid, o: Optics, m: Map| {
        lobe(&s, g, o, Some(m))
    });
    let s = spec;
    engine.register_fn("source_lobe", move |g: Grid, o: Optics| {
        lobe(&s, g, o, None)
    });

    reg.add(PrimitiveSpec::new(
        "source_file",
        "source_file(path: string, grid: Grid) -> Source",
        "Reads source.tif (fftshift order); resampled with a warning if its grid differs",
    ));
    let c = ctx.clone();
    engine.register_fn("source_file", move |p: ImmutableString, g: Grid| -> RhaiResult<Source> {
        let path = Path::new(p.as_str());
        let s = Source::read(path, &g).map_err(|e| rust_err(&e))?;
        if let Err(e) = c.provenance().input_file(path) {
            tracing::warn!(file = %path.display(), error = %e, "could not hash the source file");
        }
        Ok(s)
    });
    reg.add(PrimitiveSpec::new(
        "save_source",
        "save_source(source: Source, path: string)",
        "Writes a source as source.tif (32-bit, fftshift order), creating the folder",
    ));
    engine.register_fn(
        "save_source",
        |s: Source, p: ImmutableString| -> RhaiResult<()> {
            let p = Path::new(p.as_str());
            if let Some(d) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(d)
                    .map_err(|e| script_err(format!("save_source: {}: {e}", d.display())))?;
            }
            s.write(p).map_err(|e| rust_err(&e))
        },
    );
    reg.add(PrimitiveSpec::new(
        "rotate_source",
        "rotate_source(source: Source, azimuth_deg: float) -> Source",
        "Source rotated counter-clockwise by azimuth_deg (exact for multiples of 90° on square grids)",
    ));
    engine.register_fn("rotate_source", |s: Source, az: FLOAT| s.rotated(az));
    reg.add(PrimitiveSpec::new(
        "mirror_source",
        "mirror_source(source: Source, axis: string) -> Source",
        "Source mirrored: axis \"x\" flips u_x, \"y\" flips u_y",
    ));
    engine.register_fn(
        "mirror_source",
        |s: Source, axis: ImmutableString| -> RhaiResult<Source> {
            match axis.as_str() {
                "x" => Ok(s.mirrored_x()),
                "y" => Ok(s.mirrored_y()),
                a => Err(script_err(format!(
                    "mirror_source: axis must be \"x\" or \"y\", got {a:?}"
                ))),
            }
        },
    );
    reg.add(PrimitiveSpec::new(
        "normalize_source",
        "normalize_source(source: Source) -> Source",
        "Source scaled to total weight 1",
    ));
    engine.register_fn("normalize_source", |s: Source| s.normalized());
    reg.add(PrimitiveSpec::new(
        "pair",
        "pair(source: Source, azimuth_deg: float) -> Illumination",
        "Opposed LED pair: source rotated by azimuth_deg and by azimuth_deg + 180°",
    ));
    engine.register_fn("pair", |s: Source, az: FLOAT| pair(&s, az));
    reg.add(PrimitiveSpec::new(
        "single",
        "single(source: Source) -> Illumination",
        "One LED as an Illumination (the OTF of I/I0 − 1)",
    ));
    engine.register_fn("single", |s: Source| Illumination::Single(s));

    reg.add(PrimitiveSpec::new(
        "source_volume",
        "source_volume(source: Source, optics: Optics) -> Volume",
        "S(u) as a [1, ny, nx] volume in fftshift order (u = 0 at [ny/2, nx/2], voxel the frequency pitch in cycles/µm), with the pupil NA/λ0 and the fraction of S inside it in its metadata (pupil_radius, in_pupil)",
    ));
    engine.register_fn("source_volume", |s: Source, o: Optics| -> RhaiResult<Vol> {
        let sh = s.shifted();
        let (ny, nx) = sh.dim();
        let [py, px] = s.pitch();
        let g = Grid::new([1, ny, nx], [1.0, py, px]).map_err(|e| rust_err(&e))?;
        let r = o.na() / o.wavelength_um();
        let (mut inside, mut total) = (0.0, 0.0);
        for ((y, x), w) in sh.indexed_iter() {
            let (fy, fx) = (
                (y as f64 - (ny / 2) as f64) * py,
                (x as f64 - (nx / 2) as f64) * px,
            );
            total += w;
            if fy * fy + fx * fx <= r * r {
                inside += w;
            }
        }
        let data = sh.mapv(|w| w as f32).insert_axis(ndarray::Axis(0));
        let mut v = Vol::new(g, data).map_err(|e| rust_err(&e))?;
        v.set_meta("quantity", "S(u)");
        v.set_meta("pupil_radius", r.to_string());
        v.set_meta(
            "in_pupil",
            (if total > 0.0 { inside / total } else { 0.0 }).to_string(),
        );
        Ok(v)
    });
}

fn lobe(spec: &PrimitiveSpec, g: Grid, o: Optics, m: Option<Map>) -> RhaiResult<Source> {
    let p = spec.parse(m)?;
    Source::lobe(
        &g,
        &o,
        p.f64("centre_na")?,
        p.f64("azimuth_deg")?,
        p.f64("width_na")?,
    )
    .map_err(|e| rust_err(&e))
}

fn illum(v: &Dynamic) -> RhaiResult<Illumination> {
    if let Some(s) = v.clone().try_cast::<Source>() {
        return Ok(Illumination::Single(s));
    }
    v.clone().try_cast::<Illumination>().ok_or_else(|| {
        script_err(format!(
            "expected a Source or an Illumination (pair), got {}",
            v.type_name()
        ))
    })
}

opt_enum!(Target { "dn" => Target::Dn, "v" => Target::V });
opt_enum!(Method { "fast" => Method::Fast, "reference" => Method::Reference });

/// The declaration of `otf3d`'s options — also the OTF flags of `qobm otf`.
pub fn otf3d_spec() -> PrimitiveSpec {
    PrimitiveSpec::new(
        "otf3d",
        "otf3d(grid: Grid, optics: Optics, source_or_pair, opts?: Map) -> Otf",
        "Non-paraxial epi-mode 3D OTF (first Born) on the padded grid; cached",
    )
    .option(
        OptionSpec::new(
            "target",
            OptType::choice::<Target>(),
            "maps from Δn or from V (scattering potential)",
        )
        .default("dn"),
    )
    .option(
        OptionSpec::new(
            "method",
            OptType::choice::<Method>(),
            "evaluation (reference: the slow loop kept for tests)",
        )
        .default("fast"),
    )
    .option(
        OptionSpec::new(
            "pad_z",
            OptType::Int,
            "planes added along z (default: from the PSF extent; 0 = exactly the grid)",
        )
        .min(0.0),
    )
    .option(
        OptionSpec::new(
            "pad_xy",
            OptType::Int,
            "pixels added along y and x (default: from the PSF extent; 0 = exactly the grid)",
        )
        .min(0.0),
    )
    .option(
        OptionSpec::new(
            "cache",
            OptType::Bool,
            "use the OTF cache ($QOBM_CACHE or the user cache dir)",
        )
        .default(true),
    )
}

/// The OTF options and whether to use the cache, from options parsed by [`otf3d_spec`].
pub fn otf_options(p: &Opts) -> Result<(OtfOptions, bool), OptionError> {
    let opts = OtfOptions {
        target: p.choice("target")?,
        method: p.choice("method")?,
        pad_z: p.opt_usize("pad_z")?,
        pad_xy: p.opt_usize("pad_xy")?,
    };
    Ok((opts, p.bool("cache")?))
}

fn otfs(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    reg.add(PrimitiveSpec::new(
        "otf2d",
        "otf2d(grid: Grid, optics: Optics, source_or_pair) -> CVolume",
        "2D weak-phase OTF (seed Eq. 9) w.r.t. φ, [1, ny, nx], FFT order",
    ));
    engine.register_fn(
        "otf2d",
        |g: Grid, o: Optics, s: Dynamic| -> RhaiResult<CVol> {
            let il = illum(&s)?;
            let t = otf2d(&g, &o, &il).map_err(|e| rust_err(&e))?;
            let sh = g.shape();
            let grid = g.with_shape([1, sh[1], sh[2]]).map_err(|e| rust_err(&e))?;
            let (ny, nx) = t.dim();
            Volume::new(
                grid,
                t.into_shape_with_order((1, ny, nx))
                    .map_err(|e| script_err(e.to_string()))?,
            )
            .map_err(|e| rust_err(&e))
        },
    );
    let spec = reg.add(otf3d_spec());
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("otf3d", move |g: Grid, o: Optics, il: Dynamic, m: Map| {
        run_otf3d(&s, &c, g, o, il, Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("otf3d", move |g: Grid, o: Optics, il: Dynamic| {
        run_otf3d(&s, &c, g, o, il, None)
    });

    reg.add(PrimitiveSpec::new(
        "otf_apply",
        "otf_apply(otf: Otf, x: Volume) -> Volume",
        "First-Born forward model: zero-pad, FFT, × OTF, iFFT, crop (I/I0 − 1 or the pair difference)",
    ));
    let c = ctx.clone();
    engine.register_fn("otf_apply", move |o: OtfRef, x: Vol| -> RhaiResult<Vol> {
        let y = c
            .timed("otf_apply", || o.apply(x.view()))
            .map_err(|e| rust_err(&e))?;
        Volume::new(*x.grid(), y).map_err(|e| rust_err(&e))
    });
    reg.add(PrimitiveSpec::new(
        "otf_volume",
        "otf_volume(otf: Otf) -> CVolume",
        "The OTF's data T(q_z, q_y, q_x) on its padded grid, FFT order",
    ));
    engine.register_fn("otf_volume", |o: OtfRef| -> RhaiResult<CVol> {
        Volume::new(o.grid, o.data.clone()).map_err(|e| rust_err(&e))
    });
}

fn run_otf3d(
    spec: &PrimitiveSpec,
    ctx: &Ctx,
    g: Grid,
    o: Optics,
    il: Dynamic,
    m: Option<Map>,
) -> RhaiResult<OtfRef> {
    let p = spec.parse(m)?;
    let il = illum(&il)?;
    let (opts, use_cache) = otf_options(&p)?;
    let cache = if use_cache {
        OtfCache::from_env()
    } else {
        None
    };
    let otf = ctx
        .timed("otf3d", || {
            otf3d_cached(&g, &o, &il, &opts, cache.as_ref(), &ctx.job())
        })
        .map_err(|e| rust_err(&e))?;
    Ok(Arc::new(otf))
}

fn focal(engine: &mut Engine, reg: &mut Registry) {
    reg.add(PrimitiveSpec::new(
        "focal_shift",
        "focal_shift(stage_step_um: float, n_immersion: float, n0: float, na: float) -> Map",
        "In-sample focal step for a stage step: #{paraxial_um, marginal_um, pupil_mean_um, least_squares_um}",
    ));
    engine.register_fn(
        "focal_shift",
        |ds: FLOAT, ni: FLOAT, n0: FLOAT, na: FLOAT| -> RhaiResult<Map> {
            let f = focal_shift(ds, ni, n0, na).map_err(|e| rust_err(&e))?;
            let mut m = Map::new();
            m.insert("paraxial_um".into(), Dynamic::from_float(f.paraxial_um));
            m.insert("marginal_um".into(), Dynamic::from_float(f.marginal_um));
            m.insert("pupil_mean_um".into(), Dynamic::from_float(f.pupil_mean_um));
            m.insert(
                "least_squares_um".into(),
                Dynamic::from_float(f.least_squares_um),
            );
            Ok(m)
        },
    );
}
