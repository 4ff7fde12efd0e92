//! Monte Carlo primitives (qobm-mc): `mc_source`, the qOBM illumination source S(u).

use qobm_core::{Grid, Optics};
use qobm_mc::{mc_source, Fibre, Layer, McMethod, McSourceOptions, Tissue};
use qobm_optics::Source;
use rhai::{Engine, Map};

use crate::opt_enum;
use crate::registry::{OptType, OptionSpec, PrimitiveSpec, Registry, RhaiResult};

/// The tissue presets of `mc_source` (names as `Tissue::preset` takes them) or `custom`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TissueKind {
    Preset(&'static str),
    Custom,
}
opt_enum!(TissueKind {
    "grey_matter" => TissueKind::Preset("grey_matter"),
    "white_matter" => TissueKind::Preset("white_matter"),
    "intralipid_1pct" => TissueKind::Preset("intralipid_1pct"),
    "custom" => TissueKind::Custom,
});
opt_enum!(McMethod { "adjoint" => McMethod::Adjoint, "forward" => McMethod::Forward });
use crate::values::rust_err;
use crate::Ctx;

/// Registers the Monte Carlo primitives (and the `Source` type if no one did yet).
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    engine.register_type_with_name::<Source>("Source");
    let d = McSourceOptions::default();
    let f = Fibre::default();
    let spec = reg.add(
        PrimitiveSpec::new(
            "mc_source",
            "mc_source(grid: Grid, optics: Optics, opts?: Map) -> Source",
            "qOBM illumination source S(u) at the focal plane by Monte Carlo (adjoint, exact; cached)",
        )
        .option(OptionSpec::new("tissue", OptType::choice::<TissueKind>(), "tissue preset at 720 nm (custom: give n, mua_per_cm, mus_per_cm, g)").default("grey_matter"))
        .option(OptionSpec::new("n", OptType::Float, "tissue refractive index (overrides the preset)").min(1.0))
        .option(OptionSpec::new("mua_per_cm", OptType::Float, "absorption coefficient (overrides the preset)").unit("1/cm").min(0.0))
        .option(OptionSpec::new("mus_per_cm", OptType::Float, "scattering coefficient (overrides the preset)").unit("1/cm").min(0.0))
        .option(OptionSpec::new("g", OptType::Float, "Henyey–Greenstein anisotropy (overrides the preset)").gt(-1.0).lt(1.0))
        .option(OptionSpec::new("tissue_thickness_cm", OptType::Float, "tissue thickness; 0 = semi-infinite").default(0.0).unit("cm").min(0.0))
        .option(OptionSpec::new("coverslip_um", OptType::Float, "glass coverslip (n 1.52) on the tissue; 0 = none").default(0.0).unit("µm").min(0.0))
        .option(OptionSpec::new("depth_um", OptType::Float, "focal plane depth below the tissue surface").default(d.depth_um).unit("µm").min(0.0))
        .option(OptionSpec::new("fov_radius_um", OptType::Float, "field-of-view radius on the objective axis").default(d.fov_radius_um).unit("µm").gt(0.0))
        .option(OptionSpec::new("fibre_core_mm", OptType::Float, "fibre core diameter").default(f.core_diameter_mm).unit("mm").gt(0.0))
        .option(OptionSpec::new("fibre_na", OptType::Float, "fibre numerical aperture").default(f.na).gt(0.0).lt(1.0))
        .option(OptionSpec::new("fibre_cant_deg", OptType::Float, "fibre tilt from the surface normal").default(f.cant_deg).unit("deg").min(0.0).lt(90.0))
        .option(OptionSpec::new("fibre_offset_mm", OptType::Float, "fibre face distance from the objective axis").default(f.offset_mm).unit("mm").min(0.0))
        .option(OptionSpec::new("target_rel_err", OptType::Float, "stop when S's relative standard error in the pupil is below this").default(d.target_rel_err).gt(0.0))
        .option(OptionSpec::new("max_photons", OptType::Int, "photon budget").default(d.max_photons as i64).min(1.0))
        .option(OptionSpec::new("seed", OptType::Int, "random seed").default(d.seed as i64).min(0.0))
        .option(OptionSpec::new("method", OptType::choice::<McMethod>(), "estimator").default("adjoint"))
        .option(OptionSpec::new("cache", OptType::Bool, "use the result cache ($QOBM_CACHE/mc)").default(true)),
    );
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("mc_source", move |g: Grid, o: Optics, m: Map| {
        run(&s, &c, g, o, Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("mc_source", move |g: Grid, o: Optics| {
        run(&s, &c, g, o, None)
    });
}

fn run(
    spec: &PrimitiveSpec,
    ctx: &Ctx,
    grid: Grid,
    optics: Optics,
    m: Option<Map>,
) -> RhaiResult<Source> {
    let o = spec.parse(m)?;
    let mut tissue = match o.choice("tissue")? {
        TissueKind::Custom => Tissue {
            name: "custom".into(),
            n: optics.n0(),
            mua_per_cm: 0.0,
            mus_per_cm: 0.0,
            g: 0.0,
        },
        TissueKind::Preset(name) => Tissue::preset(name).map_err(|e| rust_err(&e))?,
    };
    if let Some(v) = o.opt_f64("n") {
        tissue.n = v;
    }
    if let Some(v) = o.opt_f64("mua_per_cm") {
        tissue.mua_per_cm = v;
    }
    if let Some(v) = o.opt_f64("mus_per_cm") {
        tissue.mus_per_cm = v;
    }
    if let Some(v) = o.opt_f64("g") {
        tissue.g = v;
    }
    if o.has("n") || o.has("mua_per_cm") || o.has("mus_per_cm") || o.has("g") {
        tissue = Tissue::custom(tissue.n, tissue.mua_per_cm, tissue.mus_per_cm, tissue.g)
            .map_err(|e| rust_err(&e))?;
    }
    let thick = o.f64("tissue_thickness_cm")?;
    let cover = o.f64("coverslip_um")?;
    let cover_layers = if cover > 0.0 {
        vec![Layer::new(1.52, 0.0, 0.0, 0.0, cover * 1e-4).map_err(|e| rust_err(&e))?]
    } else {
        Vec::new()
    };
    let seed = o.usize("seed")? as u64;
    let opts = McSourceOptions {
        tissue,
        tissue_thickness_cm: if thick > 0.0 { thick } else { f64::INFINITY },
        cover_layers,
        depth_um: o.f64("depth_um")?,
        fov_radius_um: o.f64("fov_radius_um")?,
        fibre: Fibre {
            core_diameter_mm: o.f64("fibre_core_mm")?,
            na: o.f64("fibre_na")?,
            cant_deg: o.f64("fibre_cant_deg")?,
            offset_mm: o.f64("fibre_offset_mm")?,
            height_mm: None,
        },
        target_rel_err: o.f64("target_rel_err")?,
        max_photons: o.usize("max_photons")? as u64,
        seed,
        method: o.choice("method")?,
        cache: o.bool("cache")?,
        ..McSourceOptions::default()
    };
    ctx.provenance().seed("mc_source", seed);
    let r = ctx
        .timed("mc_source", || mc_source(&opts, &grid, &optics, &ctx.job()))
        .map_err(|e| rust_err(&e))?;
    tracing::info!(photons = r.stats.photons, rel_err = r.stats.rel_err, stop = ?r.stats.stop, cache_hit = r.stats.cache_hit, "mc_source");
    Ok(r.source)
}
