//! Simulation primitives (qobm-sim): `simulate`, a qOBM acquisition of a scene written as an
//! acquisition folder (DESIGN.md), with `truth_dn.tif` inside it.

use std::path::{Path, PathBuf};

use qobm_core::{Grid, Optics};
use qobm_optics::Source;
use qobm_sim::phantom::TissueParams;
use qobm_sim::simulate::{
    named_scene, scene_from_tiff, simulate, truth_path, write_acquisition, Model, Scene, SimOptions,
};
use rhai::{Engine, ImmutableString, Map};

use crate::opt_enum;
use crate::registry::{OptType, OptionSpec, Opts, PrimitiveSpec, Registry, RhaiResult};
use crate::values::{rust_err, Vol};
use crate::Ctx;

opt_enum!(Model { "auto" => Model::Auto, "born" => Model::Born, "multislice" => Model::Multislice });

/// The declaration of `simulate`'s options — also the flags of `qobm simulate`.
pub fn simulate_spec() -> PrimitiveSpec {
    let d = SimOptions::default();
    let c = &d.camera;
    PrimitiveSpec::new(
        "simulate",
        "simulate(scene: String, opts: Map) -> String\nsimulate(dn: Volume, optics: Optics, opts: Map) -> String",
        "Simulates a 4-LED qOBM acquisition (first-Born or multi-slice, camera noise) of a named scene, a dn TIFF or a dn volume into the folder `out`; returns the folder",
    )
    .option(OptionSpec::new("out", OptType::Str, "acquisition folder to write (truth_dn.tif goes beside it)").required())
    .option(OptionSpec::new("model", OptType::choice::<Model>(), "forward model; auto: born below auto_threshold_rad of phase delay").default("auto"))
    .option(OptionSpec::new("auto_threshold_rad", OptType::Float, "largest phase delay max|k0 ∫dn dz| for which auto picks first-Born").default(d.auto_threshold_rad).unit("rad").min(0.0))
    .option(OptionSpec::new("source", OptType::Any("Source"), "S(u) of the LED at azimuth 0 (default: tilted Gaussian lobe truncated to the pupil)"))
    .option(OptionSpec::new("lobe_centre_frac", OptType::Float, "default lobe: centre off-axis, in units of NA").default(d.lobe_centre_frac).min(0.0))
    .option(OptionSpec::new("lobe_width_frac", OptType::Float, "default lobe: Gaussian width, in units of NA").default(d.lobe_width_frac).gt(0.0))
    .option(OptionSpec::new("leds", OptType::Int, "2 (0/180 deg) or 4 (0/90/180/270 deg)").default(4_i64).min(2.0).max(4.0))
    .option(OptionSpec::new("stride", OptType::Int, "multi-slice source-grid stride (weights binned, totals kept)").default(d.stride as i64).min(1.0))
    .option(OptionSpec::new("substeps", OptType::Int, "multi-slice sub-slices per voxel slab").default(d.substeps as i64).min(1.0))
    .option(OptionSpec::new("wide_angle", OptType::Bool, "multi-slice wide-angle (1/cos theta) phase screens").default(d.wide_angle))
    .option(OptionSpec::new("camera", OptType::Bool, "16-bit camera with noise (false: noiseless 32-bit I/I0)").default(d.camera_on))
    .option(OptionSpec::new("photons", OptType::Float, "photo-electrons per pixel at the background").default(c.photons_bg).unit("e-").gt(0.0))
    .option(OptionSpec::new("read_noise_e", OptType::Float, "read noise RMS").default(c.read_noise_e).unit("e-").min(0.0))
    .option(OptionSpec::new("gain_e_per_adu", OptType::Float, "conversion gain").default(c.gain_e_per_adu).unit("e-/ADU").gt(0.0))
    .option(OptionSpec::new("offset_adu", OptType::Float, "camera offset").default(c.offset_adu).unit("ADU").min(0.0))
    .option(OptionSpec::new("frames", OptType::Int, "frames averaged per focal plane").default(c.frames as i64).min(1.0))
    .option(OptionSpec::new("seed", OptType::Int, "camera noise seed").default(c.seed as i64).min(0.0))
    .option(OptionSpec::new("wavelength_um", OptType::Float, "vacuum wavelength for a dn TIFF scene").default(0.72).unit("µm").gt(0.0))
    .option(OptionSpec::new("n0", OptType::Float, "background index for a dn TIFF scene").default(1.533).gt(0.0))
    .option(OptionSpec::new("na", OptType::Float, "detection NA for a dn TIFF scene").default(0.7).gt(0.0).below("n0"))
}

/// The simulation options of options parsed by [`simulate_spec`] (the `simulate`
/// primitive and `qobm simulate` both call this).
pub fn sim_options(o: &Opts) -> RhaiResult<SimOptions> {
    let mut opts = SimOptions {
        model: o.choice("model")?,
        auto_threshold_rad: o.f64("auto_threshold_rad")?,
        source: o.cast::<Source>("source")?,
        lobe_centre_frac: o.f64("lobe_centre_frac")?,
        lobe_width_frac: o.f64("lobe_width_frac")?,
        stride: o.usize("stride")?,
        substeps: o.usize("substeps")?,
        wide_angle: o.bool("wide_angle")?,
        camera_on: o.bool("camera")?,
        ..SimOptions::default()
    };
    opts.set("leds", &o.i64("leds")?.to_string())
        .map_err(|e| rust_err(&e))?;
    opts.camera.photons_bg = o.f64("photons")?;
    opts.camera.read_noise_e = o.f64("read_noise_e")?;
    opts.camera.gain_e_per_adu = o.f64("gain_e_per_adu")?;
    opts.camera.offset_adu = o.f64("offset_adu")?;
    opts.camera.frames = o.usize("frames")?;
    opts.camera.seed = o.usize("seed")? as u64;
    Ok(opts)
}

/// The optics of a dn TIFF scene, from options parsed by [`simulate_spec`].
pub fn tiff_scene_optics(o: &Opts) -> RhaiResult<Optics> {
    super::core::optics_from(o)
}

/// Registers `simulate`.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    let spec = reg.add(simulate_spec());
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("simulate", move |scene: ImmutableString, m: Map| {
        run(&s, &c, SceneArg::Name(scene.to_string()), Some(m))
    });
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("simulate", move |scene: ImmutableString| {
        run(&s, &c, SceneArg::Name(scene.to_string()), None)
    });
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("simulate", move |dn: Vol, o: Optics, m: Map| {
        run(&s, &c, SceneArg::Volume(dn, o), Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("simulate", move |dn: Vol, o: Optics| {
        run(&s, &c, SceneArg::Volume(dn, o), None)
    });

    let d = TissueParams::default();
    let spec = reg.add(
        PrimitiveSpec::new(
            "tissue_phantom",
            "tissue_phantom(grid: Grid, opts?: Map) -> Volume",
            "A seeded tissue scene Δn (seed Figs. 3–4): band-limited texture, axon-like tubes, cell bodies with nuclei; deterministic for a seed",
        )
        .option(OptionSpec::new("background_rms_dn", OptType::Float, "RMS Δn of the texture").default(d.background_rms_dn).min(0.0))
        .option(OptionSpec::new("correlation_um", OptType::Float, "texture correlation length").default(d.correlation_um).unit("µm").gt(0.0))
        .option(OptionSpec::new("axons", OptType::Int, "number of axon-like tubes").default(d.axons as i64).min(0.0))
        .option(OptionSpec::new("axon_dn", OptType::Float, "Δn of a tube").default(d.axon_dn))
        .option(OptionSpec::new("cells", OptType::Int, "number of cell bodies, each with a nucleus").default(8).min(0.0))
        .option(OptionSpec::new("cell_dn", OptType::Float, "Δn of a cell body").default(d.cell_dn))
        .option(OptionSpec::new("nucleus_dn", OptType::Float, "Δn a nucleus adds to its cell").default(d.nucleus_dn))
        .option(OptionSpec::new("seed", OptType::Int, "random seed").default(d.seed as i64).min(0.0)),
    );
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("tissue_phantom", move |g: Grid, m: Map| {
        tissue_phantom(&s, &c, g, Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("tissue_phantom", move |g: Grid| {
        tissue_phantom(&s, &c, g, None)
    });
}

fn tissue_phantom(spec: &PrimitiveSpec, ctx: &Ctx, g: Grid, m: Option<Map>) -> RhaiResult<Vol> {
    let o = spec.parse(m)?;
    let p = TissueParams {
        background_rms_dn: o.f64("background_rms_dn")?,
        correlation_um: o.f64("correlation_um")?,
        axons: o.usize("axons")?,
        axon_dn: o.f64("axon_dn")?,
        cells: o.usize("cells")?,
        cell_dn: o.f64("cell_dn")?,
        nucleus_dn: o.f64("nucleus_dn")?,
        seed: o.usize("seed")? as u64,
        ..TissueParams::default()
    };
    ctx.provenance().seed("tissue_phantom", p.seed);
    Ok(ctx.timed("tissue_phantom", || qobm_sim::phantom::tissue(&g, &p)))
}

enum SceneArg {
    Name(String),
    Volume(Vol, Optics),
}

fn run(spec: &PrimitiveSpec, ctx: &Ctx, scene: SceneArg, m: Option<Map>) -> RhaiResult<String> {
    let o = spec.parse(m)?;
    let out = PathBuf::from(o.str("out")?);
    let opts = sim_options(&o)?;
    let scene = match scene {
        SceneArg::Volume(dn, optics) => Scene {
            name: dn
                .meta()
                .get("source_file")
                .cloned()
                .unwrap_or_else(|| "volume".into()),
            description: "dn volume from a script".into(),
            dn,
            optics,
        },
        SceneArg::Name(name) if name.ends_with(".tif") || name.ends_with(".tiff") => {
            let optics = tiff_scene_optics(&o)?;
            let p = Path::new(&name);
            let s = scene_from_tiff(p, optics).map_err(|e| rust_err(&e))?;
            if let Err(e) = ctx.provenance().input_file(p) {
                tracing::warn!("provenance: cannot hash {}: {e}", p.display());
            }
            s
        }
        SceneArg::Name(name) => named_scene(&name).map_err(|e| rust_err(&e))?,
    };
    if opts.camera_on {
        ctx.provenance().seed("simulate", opts.camera.seed);
    }
    let job = ctx.job();
    let r = ctx.timed("simulate", || {
        simulate(&scene, &opts, &job).map_err(|e| rust_err(&e))
    })?;
    ctx.timed("simulate: write", || {
        write_acquisition(&r, &out, &job).map_err(|e| rust_err(&e))
    })?;
    {
        let mut p = ctx.provenance();
        p.param("simulate.model", r.model.name().into());
        p.param("simulate.model_reason", r.reason.clone().into());
        for f in [out.join("acquisition.toml"), truth_path(&out)] {
            if let Err(e) = p.output_file(&f) {
                tracing::warn!("provenance: cannot hash {}: {e}", f.display());
            }
        }
    }
    Ok(out.display().to_string())
}
