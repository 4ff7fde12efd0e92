//! Reconstruction primitives (qobm-recon): `subtract`, `to_ri`, `reconstruct`.

use std::path::Path;

use qobm_core::Optics;
use qobm_recon::pipeline::{reconstruct, write_outputs, Method, ReconOptions};
use qobm_recon::{Alpha, Quantity, SubtractMode, SubtractOptions, TvOptions};
use rhai::{Engine, ImmutableString, Map};

use crate::registry::{OptType, OptionSpec, PrimitiveSpec, Registry, RhaiResult};
use crate::values::{rust_err, script_err, Vol};
use crate::Ctx;

/// Registers `subtract`, `to_ri` and `reconstruct`.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    let spec = reg.add(
        PrimitiveSpec::new(
            "subtract",
            "subtract(a: Volume, b: Volume, opts?: Map) -> Volume",
            "(a − b)/(a + b) after the camera offset; a + b <= threshold masked to 0 and counted (meta masked_pixels)",
        )
        .option(OptionSpec::new("offset_adu", OptType::Float, "camera offset subtracted first").default(0.0).unit("ADU"))
        .option(OptionSpec::new("mode", OptType::Choice(&["normalized", "difference"]), "normalised or raw difference").default("normalized"))
        .option(OptionSpec::new("threshold", OptType::Float, "mask pixels with a + b at or below this").default(0.0).unit("ADU")),
    );
    let s = spec.clone();
    engine.register_fn("subtract", move |a: Vol, b: Vol, m: Map| {
        subtract(&s, &a, &b, Some(m))
    });
    let s = spec;
    engine.register_fn("subtract", move |a: Vol, b: Vol| subtract(&s, &a, &b, None));

    let spec = reg.add(
        PrimitiveSpec::new(
            "to_ri",
            "to_ri(x: Volume, opts: Map) -> Volume",
            "absolute index n from Δn (n0 + Δn) or from V (exact inverse of seed Eq. 11)",
        )
        .option(OptionSpec::new("n0", OptType::Float, "background index").required())
        .option(
            OptionSpec::new("wavelength_um", OptType::Float, "vacuum wavelength (for V)")
                .default(0.72)
                .unit("µm"),
        )
        .option(
            OptionSpec::new("quantity", OptType::Choice(&["dn", "v"]), "what x holds")
                .default("dn"),
        ),
    );
    engine.register_fn("to_ri", move |x: Vol, m: Map| to_ri(&spec, &x, m));

    let spec = reg.add(
        PrimitiveSpec::new(
            "reconstruct",
            "reconstruct(acq_dir: String, out_dir: String, opts?: Map) -> Volume",
            "acquisition folder → Δn (returned) + dn.tif, ri.tif, previews, entropy.csv, provenance.json in out_dir",
        )
        .option(OptionSpec::new("method", OptType::Choice(&["tikhonov", "tv", "stack2d"]), "deconvolution method").default("tikhonov"))
        .option(OptionSpec::new("alpha", OptType::Str, "\"auto\" (GCV), \"discrepancy\" or a number in |T|² units").default("auto"))
        .option(OptionSpec::new("pad", OptType::Choice(&["zero", "reflect"]), "padding of the stacks to the OTF grid").default("zero"))
        .option(OptionSpec::new("tv_iter", OptType::Int, "TV iteration cap").default(80_i64)),
    );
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
}

fn subtract(spec: &PrimitiveSpec, a: &Vol, b: &Vol, m: Option<Map>) -> RhaiResult<Vol> {
    let o = spec.parse(m)?;
    let mode: SubtractMode = o.str("mode")?.parse().map_err(|e| rust_err(&e))?;
    let opts = SubtractOptions {
        offset_adu: o.f64("offset_adu")? as f32,
        mode,
        flat: None,
        threshold: o.f64("threshold")? as f32,
    };
    qobm_recon::subtract(a, b, &opts).map_err(|e| rust_err(&e))
}

fn to_ri(spec: &PrimitiveSpec, x: &Vol, m: Map) -> RhaiResult<Vol> {
    let o = spec.parse(Some(m))?;
    let n0 = o.f64("n0")?;
    // NA does not enter to_ri; any valid value below n0 will do.
    let optics = Optics::new(o.f64("wavelength_um")?, n0, (0.1f64).min(n0 * 0.5))
        .map_err(|e| rust_err(&e))?;
    let q = if o.str("quantity")? == "v" {
        Quantity::V
    } else {
        Quantity::Dn
    };
    qobm_recon::to_ri(x, q, &optics).map_err(|e| rust_err(&e))
}

fn recon(spec: &PrimitiveSpec, ctx: &Ctx, acq: &str, out: &str, m: Option<Map>) -> RhaiResult<Vol> {
    let o = spec.parse(m)?;
    let method: Method = o.str("method")?.parse().map_err(|e| rust_err(&e))?;
    let alpha = match o.str("alpha")?.as_str() {
        "auto" | "gcv" => Alpha::Gcv,
        "discrepancy" => Alpha::Discrepancy { tau: 1.0 },
        s => Alpha::Fixed(s.parse::<f64>().map_err(|_| {
            script_err(format!(
                "reconstruct: alpha = {s:?}: expected auto, discrepancy or a number"
            ))
        })?),
    };
    let pad = if o.str("pad")? == "reflect" {
        qobm_core::fft::PadMode::Reflect
    } else {
        qobm_core::fft::PadMode::Zero
    };
    let iters = o.i64("tv_iter")?;
    if iters < 1 {
        return Err(script_err(format!(
            "reconstruct: tv_iter = {iters}: must be >= 1"
        )));
    }
    let opts = ReconOptions {
        method,
        alpha,
        pad,
        tv: TvOptions {
            max_iter: iters as usize,
            ..Default::default()
        },
        ..Default::default()
    };
    let acq_dir = Path::new(acq);
    let rec = reconstruct(acq_dir, &opts, &ctx.job()).map_err(|e| rust_err(&e))?;
    let params = serde_json::json!({"method": o.str("method")?, "alpha": o.str("alpha")?, "pad": o.str("pad")?, "tv_iter": iters});
    let files = write_outputs(&rec, acq_dir, Path::new(out), params).map_err(|e| rust_err(&e))?;
    for f in files {
        if let Err(e) = ctx.provenance().output_file(&f) {
            tracing::warn!("provenance: cannot hash {}: {e}", f.display());
        }
    }
    Ok(rec.dn)
}
