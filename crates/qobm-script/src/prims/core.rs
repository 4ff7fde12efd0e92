//! Core primitives: constructors (`grid`, `optics`, `zeros`, `sphere`), file I/O (`open`,
//! `save`, `preview`), inspection (`info`, `stats`), FFTs and small volume arithmetic
//! (`add`, `sub`, `scale`, `crop`, `slice`, `real`, `imag`, `abs`), run parameters and
//! provenance (`param`, `note`, `write_provenance`).

use std::path::Path;

use ndarray::{s, Array3, Axis, Zip};
use qobm_core::fft::{self, Direction};
use qobm_core::{preview, tiff, CoreError, Grid, Optics, Volume, C32};
use rhai::{Array, Dynamic, Engine, ImmutableString, Map, FLOAT, INT};

use crate::opt_enum;
use crate::registry::{OptType, OptionSpec, Opts, PrimitiveSpec, Registry, RhaiResult};
use crate::runtime::dynamic_to_json;
use crate::stats::stats;
use crate::values::{
    array_to_shape, array_to_vec3, float_array, rust_err, script_err, shape_array, CVol, Vol,
};
use crate::Ctx;

/// Registers the core primitives.
pub fn register(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    constructors(engine, reg);
    random(engine, reg, ctx);
    files(engine, reg, ctx);
    arithmetic(engine, reg, ctx);
    inspection(engine, reg);
    run_params(engine, reg, ctx);
    figures(engine, reg, ctx);
}

/// The declaration of `optics`' options (0 < NA < n0) — also the optics flags of `qobm otf`.
pub fn optics_spec() -> PrimitiveSpec {
    PrimitiveSpec::new(
        "optics",
        "optics(opts: Map) -> Optics",
        "Optical parameters, validated (0 < NA < n0)",
    )
    .option(
        OptionSpec::new("wavelength_um", OptType::Float, "vacuum wavelength λ0")
            .default(0.72)
            .unit("µm")
            .gt(0.0),
    )
    .option(
        OptionSpec::new("n0", OptType::Float, "background refractive index")
            .required()
            .gt(0.0),
    )
    .option(
        OptionSpec::new("na", OptType::Float, "detection numerical aperture")
            .required()
            .gt(0.0)
            .below("n0"),
    )
}

/// The optics of options parsed by [`optics_spec`].
pub fn optics_from(o: &Opts) -> RhaiResult<Optics> {
    Optics::new(o.f64("wavelength_um")?, o.f64("n0")?, o.f64("na")?).map_err(|e| rust_err(&e))
}

// Pixel format of `save`.
opt_enum!(tiff::PixelFormat { "f32" => tiff::PixelFormat::F32, "u16" => tiff::PixelFormat::U16 });

/// BigTIFF container choice of `save`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BigTiff {
    Auto,
    Yes,
    No,
}
opt_enum!(BigTiff { "auto" => BigTiff::Auto, "yes" => BigTiff::Yes, "no" => BigTiff::No });

/// What `preview` draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PreviewKind {
    Ortho,
    Mip,
    Fourier,
}
opt_enum!(PreviewKind { "ortho" => PreviewKind::Ortho, "mip" => PreviewKind::Mip, "fourier" => PreviewKind::Fourier });

fn constructors(engine: &mut Engine, reg: &mut Registry) {
    reg.add(PrimitiveSpec::new(
        "grid",
        "grid(shape: [int; 3], voxel_um: [float; 3]) -> Grid",
        "Sampling grid: shape [z, y, x] and voxel size [dz, dy, dx] in µm",
    ));
    engine.register_fn("grid", |shape: Array, voxel: Array| -> RhaiResult<Grid> {
        let s = array_to_shape(&shape, "shape")?;
        let v = array_to_vec3(&voxel, "voxel_um")?;
        Grid::new(s, v).map_err(|e| rust_err(&e))
    });

    let spec = reg.add(optics_spec());
    engine.register_fn("optics", move |m: Map| -> RhaiResult<Optics> {
        optics_from(&spec.parse(Some(m))?)
    });

    reg.add(PrimitiveSpec::new(
        "zeros",
        "zeros(grid: Grid) -> Volume",
        "A volume of zeros on a grid (allocates 4 bytes/voxel)",
    ));
    engine.register_fn("zeros", |g: Grid| Vol::zeros(g));

    let spec = reg.add(
        PrimitiveSpec::new(
            "sphere",
            "sphere(grid: Grid, opts: Map) -> Volume",
            "Binary test sphere: dn inside radius_um of the centre, 0 outside (real phantoms: qobm-sim)",
        )
        .option(OptionSpec::new("radius_um", OptType::Float, "sphere radius").required().unit("µm").gt(0.0))
        .option(OptionSpec::new("dn", OptType::Float, "value inside (index step n - n0)").default(0.01))
        .option(OptionSpec::new("center_um", OptType::Vec3, "centre [z, y, x]; default: the grid centre").unit("µm")),
    );
    engine.register_fn("sphere", move |g: Grid, m: Map| -> RhaiResult<Vol> {
        let o = spec.parse(Some(m))?;
        let r = o.f64("radius_um")?;
        if !(r.is_finite() && r > 0.0) {
            return Err(rust_err(&CoreError::invalid(
                "radius_um",
                r,
                "must be finite and > 0 µm",
            )));
        }
        let dn = o.f64("dn")? as f32;
        let c = match o.floats("center_um") {
            Some(c) => [c[0], c[1], c[2]],
            None => g.centre_um(),
        };
        let s = g.shape();
        let mut a = Array3::<f32>::zeros((s[0], s[1], s[2]));
        a.indexed_iter_mut().for_each(|((z, y, x), v)| {
            // DESIGN.md's voxel coordinates: voxel [k, j, i] at (k·dz, j·dy, i·dx)
            let p = g.voxel_um_at([z, y, x]);
            let d2: f64 = (0..3).map(|a| (p[a] - c[a]).powi(2)).sum();
            if d2 <= r * r {
                *v = dn;
            }
        });
        Vol::new(g, a).map_err(|e| rust_err(&e))
    });
}

fn random(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    let spec = reg.add(
        PrimitiveSpec::new(
            "noise",
            "noise(grid: Grid, opts?: Map) -> Volume",
            "Gaussian white noise (mean 0), seeded: one RNG stream per z-plane, identical for any thread count",
        )
        .option(OptionSpec::new("sigma", OptType::Float, "standard deviation").default(1.0).min(0.0))
        .option(OptionSpec::new("seed", OptType::Int, "RNG seed (recorded in the provenance)").default(0_i64).min(0.0)),
    );
    fn noise(spec: &PrimitiveSpec, ctx: &Ctx, g: Grid, m: Option<Map>) -> RhaiResult<Vol> {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        use rayon::prelude::*;
        let o = spec.parse(m)?;
        let sigma = o.f64("sigma")?;
        let seed = o.usize("seed")? as u64;
        {
            let mut p = ctx.provenance();
            let k = p.seeds.keys().filter(|k| k.starts_with("noise")).count();
            p.seed(format!("noise[{k}]"), seed);
        }
        let s = g.shape();
        let mut a = Array3::<f32>::zeros((s[0], s[1], s[2]));
        a.axis_iter_mut(Axis(0))
            .into_par_iter()
            .enumerate()
            .for_each(|(z, mut plane)| {
                // Stream per plane index (never per thread): seed + (z+1)·golden-ratio constant,
                // expanded by SplitMix64 inside seed_from_u64.
                let stream = seed.wrapping_add((z as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(stream);
                for v in plane.iter_mut() {
                    let x: f64 = rand_distr::StandardNormal.sample(&mut rng);
                    *v = (sigma * x) as f32;
                }
            });
        Vol::new(g, a).map_err(|e| rust_err(&e))
    }
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("noise", move |g: Grid, m: Map| noise(&s, &c, g, Some(m)));
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("noise", move |g: Grid| noise(&s, &c, g, None));
}

fn record_input(ctx: &Ctx, path: &Path) {
    if let Err(e) = ctx.provenance().input_file(path) {
        tracing::warn!("provenance: cannot hash {}: {e}", path.display());
    }
}

fn record_output(ctx: &Ctx, path: &Path) {
    if let Err(e) = ctx.provenance().output_file(path) {
        tracing::warn!("provenance: cannot hash {}: {e}", path.display());
    }
}

fn make_parent(path: &Path) -> RhaiResult<()> {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => std::fs::create_dir_all(d)
            .map_err(|e| script_err(format!("cannot create folder {}: {e}", d.display()))),
        _ => Ok(()),
    }
}

fn files(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    reg.add(PrimitiveSpec::new(
        "open",
        "open(path: String) -> Volume",
        "Reads a single-channel TIFF stack (8/16/32-bit, ImageJ, BigTIFF) with its voxel size",
    ));
    let c = ctx.clone();
    engine.register_fn("open", move |path: ImmutableString| -> RhaiResult<Vol> {
        let p = Path::new(path.as_str());
        let mut v = c
            .timed("open", || tiff::read_volume(p))
            .map_err(|e| rust_err(&e))?;
        v.set_meta("source_file", path.to_string());
        record_input(&c, p);
        Ok(v)
    });

    reg.add(PrimitiveSpec::new(
        "open_channels",
        "open_channels(path: String) -> [Volume]",
        "Reads every channel of a TIFF hyperstack as an array of volumes",
    ));
    let c = ctx.clone();
    engine.register_fn(
        "open_channels",
        move |path: ImmutableString| -> RhaiResult<Array> {
            let p = Path::new(path.as_str());
            let st = c
                .timed("open", || tiff::read(p))
                .map_err(|e| rust_err(&e))?;
            record_input(&c, p);
            Ok(st.channels.into_iter().map(Dynamic::from).collect())
        },
    );

    let spec = reg.add(
        PrimitiveSpec::new(
            "save",
            "save(vol: Volume, path: String, opts?: Map)\nsave(vol: CVolume, path: String, opts?: Map)",
            "Writes an ImageJ hyperstack TIFF with the voxel size (CVolume: 2 channels, real and imaginary)",
        )
        .option(
            OptionSpec::new("format", OptType::choice::<tiff::PixelFormat>(), "pixel format (u16 rounds and clamps to 0..65535)")
                .default("f32"),
        )
        .option(
            OptionSpec::new("bigtiff", OptType::choice::<BigTiff>(), "BigTIFF container (auto: past 4 GiB)")
                .default("auto"),
        ),
    );
    fn write_opts(spec: &PrimitiveSpec, m: Option<Map>) -> RhaiResult<tiff::WriteOptions> {
        let o = spec.parse(m)?;
        let bigtiff = match o.choice("bigtiff")? {
            BigTiff::Yes => Some(true),
            BigTiff::No => Some(false),
            BigTiff::Auto => None,
        };
        Ok(tiff::WriteOptions {
            format: o.choice("format")?,
            bigtiff,
            ..Default::default()
        })
    }
    fn save_real(
        spec: &PrimitiveSpec,
        c: &Ctx,
        v: &Vol,
        path: &str,
        m: Option<Map>,
    ) -> RhaiResult<()> {
        let w = write_opts(spec, m)?;
        let p = Path::new(path);
        make_parent(p)?;
        c.timed("save", || tiff::write(p, &[v], &w))
            .map_err(|e| rust_err(&e))?;
        record_output(c, p);
        Ok(())
    }
    fn save_complex(
        spec: &PrimitiveSpec,
        c: &Ctx,
        v: &CVol,
        path: &str,
        m: Option<Map>,
    ) -> RhaiResult<()> {
        let w = write_opts(spec, m)?;
        let p = Path::new(path);
        make_parent(p)?;
        let (re, im) = (v.map(|z: &C32| z.re), v.map(|z: &C32| z.im));
        c.timed("save", || tiff::write(p, &[&re, &im], &w))
            .map_err(|e| rust_err(&e))?;
        record_output(c, p);
        Ok(())
    }
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("save", move |v: Vol, p: ImmutableString, m: Map| {
        save_real(&s, &c, &v, &p, Some(m))
    });
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("save", move |v: Vol, p: ImmutableString| {
        save_real(&s, &c, &v, &p, None)
    });
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("save", move |v: CVol, p: ImmutableString, m: Map| {
        save_complex(&s, &c, &v, &p, Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("save", move |v: CVol, p: ImmutableString| {
        save_complex(&s, &c, &v, &p, None)
    });

    let spec = reg.add(
        PrimitiveSpec::new("preview", "preview(vol: Volume, path: String, opts?: Map)", "Writes a PNG preview of a volume")
            .option(
                OptionSpec::new(
                    "kind",
                    OptType::choice::<PreviewKind>(),
                    "ortho: xy/xz/yz through the centre; mip: depth-coded max projection; fourier: log|FFT| kx-ky, kx-kz",
                )
                .default("ortho"),
            ),
    );
    fn preview(
        spec: &PrimitiveSpec,
        c: &Ctx,
        v: &Vol,
        path: &str,
        m: Option<Map>,
    ) -> RhaiResult<()> {
        let kind: PreviewKind = spec.parse(m)?.choice("kind")?;
        let p = Path::new(path);
        make_parent(p)?;
        let r = c.timed("preview", || match kind {
            PreviewKind::Mip => preview::depth_mip(v, p),
            PreviewKind::Fourier => preview::fourier_views(v, p),
            PreviewKind::Ortho => preview::orthoslices(v, p),
        });
        r.map_err(|e| rust_err(&e))?;
        record_output(c, p);
        Ok(())
    }
    let (s, c) = (spec.clone(), ctx.clone());
    engine.register_fn("preview", move |v: Vol, p: ImmutableString, m: Map| {
        preview(&s, &c, &v, &p, Some(m))
    });
    let (s, c) = (spec, ctx.clone());
    engine.register_fn("preview", move |v: Vol, p: ImmutableString| {
        preview(&s, &c, &v, &p, None)
    });
}

fn same_grid<T, U>(what: &str, a: &Volume<T>, b: &Volume<U>) -> RhaiResult<()>
where
    T: Clone,
    U: Clone,
{
    if a.shape() != b.shape() {
        return Err(rust_err(&CoreError::ShapeMismatch {
            context: what.to_string(),
            expected: a.shape().to_vec(),
            got: b.shape().to_vec(),
        }));
    }
    if a.grid().voxel_um() != b.grid().voxel_um() {
        return Err(script_err(format!(
            "{what}: voxel sizes differ: {:?} vs {:?} µm",
            a.grid().voxel_um(),
            b.grid().voxel_um()
        )));
    }
    Ok(())
}

fn binary<T>(what: &str, a: &Volume<T>, b: &Volume<T>, f: fn(T, T) -> T) -> RhaiResult<Volume<T>>
where
    T: Clone + Copy + Send + Sync,
{
    same_grid(what, a, b)?;
    let mut out = a.view().to_owned();
    Zip::from(&mut out)
        .and(&b.view())
        .par_for_each(|o, &b| *o = f(*o, b));
    let mut v = Volume::new(*a.grid(), out).map_err(|e| rust_err(&e))?;
    for (k, val) in a.meta() {
        v.set_meta(k.clone(), val.clone());
    }
    Ok(v)
}

fn scaled<T>(a: &Volume<T>, f: impl Fn(T) -> T + Sync + Send) -> RhaiResult<Volume<T>>
where
    T: Clone + Copy + Send + Sync,
{
    let mut out = a.view().to_owned();
    out.par_map_inplace(|v| *v = f(*v));
    let mut v = Volume::new(*a.grid(), out).map_err(|e| rust_err(&e))?;
    for (k, val) in a.meta() {
        v.set_meta(k.clone(), val.clone());
    }
    Ok(v)
}

fn arithmetic(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    reg.add(PrimitiveSpec::new(
        "add",
        "add(a: Volume, b: Volume) -> Volume\nadd(a: CVolume, b: CVolume) -> CVolume",
        "Voxel-wise a + b (same grid; also the + operator; allocates the result)",
    ));
    reg.add(PrimitiveSpec::new(
        "sub",
        "sub(a: Volume, b: Volume) -> Volume\nsub(a: CVolume, b: CVolume) -> CVolume",
        "Voxel-wise a - b (same grid; also the - operator; allocates the result)",
    ));
    reg.add(PrimitiveSpec::new(
        "scale",
        "scale(a: Volume, s: float) -> Volume\nscale(a: CVolume, s: float) -> CVolume",
        "Voxel-wise s · a (also a * s; allocates the result)",
    ));
    let add_r = |a: Vol, b: Vol| binary("add", &a, &b, |x, y| x + y);
    let sub_r = |a: Vol, b: Vol| binary("sub", &a, &b, |x, y| x - y);
    let add_c = |a: CVol, b: CVol| binary("add", &a, &b, |x, y| x + y);
    let sub_c = |a: CVol, b: CVol| binary("sub", &a, &b, |x, y| x - y);
    for name in ["add", "+"] {
        engine.register_fn(name, add_r);
        engine.register_fn(name, add_c);
    }
    for name in ["sub", "-"] {
        engine.register_fn(name, sub_r);
        engine.register_fn(name, sub_c);
    }
    let scale_r = |a: Vol, s: FLOAT| scaled(&a, move |v| v * s as f32);
    let scale_c = |a: CVol, s: FLOAT| scaled(&a, move |v| v * s as f32);
    let scale_ri = |a: Vol, s: INT| scaled(&a, move |v| v * s as f32);
    let scale_ci = |a: CVol, s: INT| scaled(&a, move |v| v * s as f32);
    for name in ["scale", "*"] {
        engine.register_fn(name, scale_r);
        engine.register_fn(name, scale_c);
        engine.register_fn(name, scale_ri);
        engine.register_fn(name, scale_ci);
    }
    engine.register_fn("*", move |s: FLOAT, a: Vol| {
        scaled(&a, move |v| v * s as f32)
    });
    engine.register_fn("*", move |s: FLOAT, a: CVol| {
        scaled(&a, move |v| v * s as f32)
    });

    reg.add(PrimitiveSpec::new(
        "fft",
        "fft(vol: Volume) -> CVolume\nfft(vol: CVolume) -> CVolume",
        "Forward 3D DFT, unnormalised, FFT order (DC at [0,0,0]); result on the same grid",
    ));
    reg.add(PrimitiveSpec::new(
        "ifft",
        "ifft(vol: CVolume) -> CVolume",
        "Inverse 3D DFT scaled by 1/N (use real() for a real volume)",
    ));
    let c = ctx.clone();
    engine.register_fn("fft", move |v: Vol| -> RhaiResult<CVol> {
        c.job().check().map_err(|e| rust_err(&e))?;
        let out = c.timed("fft", || fft::fft3_real(v.view()));
        let mut r = CVol::new(*v.grid(), out).map_err(|e| rust_err(&e))?;
        r.set_meta("domain", "fourier");
        Ok(r)
    });
    let c = ctx.clone();
    engine.register_fn("fft", move |v: CVol| -> RhaiResult<CVol> {
        c.job().check().map_err(|e| rust_err(&e))?;
        let mut a = v.view().to_owned();
        c.timed("fft", || fft::fft3(&mut a, Direction::Forward));
        let mut r = CVol::new(*v.grid(), a).map_err(|e| rust_err(&e))?;
        r.set_meta("domain", "fourier");
        Ok(r)
    });
    let c = ctx.clone();
    engine.register_fn("ifft", move |v: CVol| -> RhaiResult<CVol> {
        c.job().check().map_err(|e| rust_err(&e))?;
        let mut a = v.view().to_owned();
        c.timed("ifft", || fft::fft3(&mut a, Direction::Inverse));
        let mut r = CVol::new(*v.grid(), a).map_err(|e| rust_err(&e))?;
        r.set_meta("domain", "space");
        Ok(r)
    });

    reg.add(PrimitiveSpec::new(
        "real",
        "real(vol: CVolume) -> Volume",
        "Real part",
    ));
    reg.add(PrimitiveSpec::new(
        "imag",
        "imag(vol: CVolume) -> Volume",
        "Imaginary part",
    ));
    reg.add(PrimitiveSpec::new(
        "abs",
        "abs(vol: CVolume) -> Volume\nabs(vol: Volume) -> Volume",
        "Modulus |v|",
    ));
    engine.register_fn("real", |v: CVol| v.map(|z: &C32| z.re));
    engine.register_fn("imag", |v: CVol| v.map(|z: &C32| z.im));
    engine.register_fn("abs", |v: CVol| v.map(|z: &C32| z.norm()));
    engine.register_fn("abs", |v: Vol| v.map(|x: &f32| x.abs()));

    let spec = reg.add(
        PrimitiveSpec::new(
            "crop",
            "crop(vol: Volume, opts: Map) -> Volume",
            "Sub-volume by half-open index ranges [start, end) per axis; voxel size kept (copies)",
        )
        .option(OptionSpec::new(
            "z",
            OptType::Range,
            "z index range [start, end); default: all",
        ))
        .option(OptionSpec::new(
            "y",
            OptType::Range,
            "y index range [start, end); default: all",
        ))
        .option(OptionSpec::new(
            "x",
            OptType::Range,
            "x index range [start, end); default: all",
        )),
    );
    engine.register_fn("crop", move |v: Vol, m: Map| -> RhaiResult<Vol> {
        let o = spec.parse(Some(m))?;
        let sh = v.shape();
        let mut r = [(0usize, 0usize); 3];
        for (i, ax) in ["z", "y", "x"].iter().enumerate() {
            r[i] = match o.range(ax) {
                None => (0, sh[i]),
                Some([a, b]) => {
                    if a < 0 || b <= a || b as u64 > sh[i] as u64 {
                        return Err(script_err(format!(
                            "crop: {ax} range [{a}, {b}) must satisfy 0 <= start < end <= {} (the {ax} size)",
                            sh[i]
                        )));
                    }
                    (a as usize, b as usize)
                }
            };
        }
        let view = v.view();
        let sub = view.slice(s![r[0].0..r[0].1, r[1].0..r[1].1, r[2].0..r[2].1]).to_owned();
        let g = v.grid().with_shape([r[0].1 - r[0].0, r[1].1 - r[1].0, r[2].1 - r[2].0]).map_err(|e| rust_err(&e))?;
        let mut out = Vol::new(g, sub).map_err(|e| rust_err(&e))?;
        for (k, val) in v.meta() {
            out.set_meta(k.clone(), val.clone());
        }
        Ok(out)
    });

    reg.add(PrimitiveSpec::new(
        "slice",
        "slice(vol: Volume, axis: \"z\"|\"y\"|\"x\"|int, index: int) -> Volume",
        "One plane as a 1-page volume [1, rows, cols] (z: [y,x], y: [z,x], x: [z,y]); copies",
    ));
    engine.register_fn("slice", |v: Vol, axis: ImmutableString, index: INT| {
        let a = match axis.as_str() {
            "z" => 0,
            "y" => 1,
            "x" => 2,
            other => {
                return Err(script_err(format!(
                    "slice: axis must be \"z\", \"y\" or \"x\", got \"{other}\""
                )))
            }
        };
        slice_plane(&v, a, index)
    });
    engine.register_fn("slice", |v: Vol, axis: INT, index: INT| {
        if !(0..=2).contains(&axis) {
            return Err(script_err(format!(
                "slice: axis must be 0 (z), 1 (y) or 2 (x), got {axis}"
            )));
        }
        slice_plane(&v, axis as usize, index)
    });
}

fn slice_plane(v: &Vol, axis: usize, index: INT) -> RhaiResult<Vol> {
    let n = v.shape()[axis];
    if index < 0 || index as u64 >= n as u64 {
        return Err(script_err(format!(
            "slice: index {index} out of range 0..{n} along axis {}",
            ["z", "y", "x"][axis]
        )));
    }
    let plane = v.view().index_axis(Axis(axis), index as usize).to_owned();
    let (rows, cols) = plane.dim();
    let d = v.grid().voxel_um();
    let others: Vec<usize> = (0..3).filter(|&i| i != axis).collect();
    let g = Grid::new([1, rows, cols], [d[axis], d[others[0]], d[others[1]]])
        .map_err(|e| rust_err(&e))?;
    let mut out = Vol::new(g, plane.insert_axis(Axis(0))).map_err(|e| rust_err(&e))?;
    out.set_meta("slice", format!("{}={index}", ["z", "y", "x"][axis]));
    Ok(out)
}

/// The map `stats` returns.
fn stats_map(v: &Vol) -> Map {
    let s = stats(v.view());
    let mut m = Map::new();
    m.insert("count".into(), (s.count as INT).into());
    m.insert("nonfinite".into(), (s.nonfinite as INT).into());
    m.insert("min".into(), s.min.into());
    m.insert("max".into(), s.max.into());
    m.insert("sum".into(), s.sum.into());
    m.insert("mean".into(), s.mean.into());
    m.insert("std".into(), s.std.into());
    m.insert("rms".into(), s.rms.into());
    m
}

fn inspection(engine: &mut Engine, reg: &mut Registry) {
    reg.add(PrimitiveSpec::new(
        "stats",
        "stats(vol: Volume) -> Map\nstats(vol: CVolume) -> Map",
        "count, nonfinite, min, max, sum, mean, std, rms of the finite voxels (of |v| for CVolume)",
    ));
    engine.register_fn("stats", |v: Vol| stats_map(&v));
    engine.register_fn("stats", |v: CVol| stats_map(&v.map(|z: &C32| z.norm())));

    reg.add(PrimitiveSpec::new(
        "info",
        "info(vol: Volume) -> Map",
        "shape, voxel (µm), extent (µm), min, max, mean and metadata of a volume",
    ));
    engine.register_fn("info", |v: Vol| {
        let s = stats(v.view());
        let mut m = Map::new();
        m.insert("shape".into(), shape_array(v.shape()).into());
        m.insert("voxel".into(), float_array(&v.grid().voxel_um()).into());
        m.insert("extent".into(), float_array(&v.grid().extent_um()).into());
        m.insert("min".into(), s.min.into());
        m.insert("max".into(), s.max.into());
        m.insert("mean".into(), s.mean.into());
        let meta: Map = v
            .meta()
            .iter()
            .map(|(k, v)| (k.as_str().into(), Dynamic::from(v.clone())))
            .collect();
        m.insert("meta".into(), meta.into());
        m
    });
}

fn run_params(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    reg.add(PrimitiveSpec::new(
        "param",
        "param(name: String, default: any) -> any",
        "The --set value `name` (number, bool or string), else `default`",
    ));
    let c = ctx.clone();
    engine.register_fn("param", move |name: ImmutableString, default: Dynamic| {
        c.param(&name).unwrap_or(default)
    });

    reg.add(PrimitiveSpec::new(
        "note",
        "note(key: String, value: any)",
        "Records a parameter in the run's provenance record",
    ));
    let c = ctx.clone();
    engine.register_fn("note", move |key: ImmutableString, value: Dynamic| {
        c.provenance()
            .param(key.to_string(), dynamic_to_json(&value));
    });

    reg.add(PrimitiveSpec::new(
        "write_provenance",
        "write_provenance(path: String)",
        "Writes the run's provenance record (script, version, parameters, file hashes, seeds, timings) as JSON",
    ));
    let c = ctx.clone();
    engine.register_fn(
        "write_provenance",
        move |path: ImmutableString| -> RhaiResult<()> {
            let p = std::path::Path::new(path.as_str());
            c.provenance()
                .write(p)
                .map_err(|e| script_err(format!("{}: {e}", p.display())))
        },
    );
}

/// A script array of single-plane volumes as figure panels (`who` names the caller).
fn panel_rows(who: &str, panels: Array) -> RhaiResult<Vec<Vec<Vol>>> {
    panels
        .into_iter()
        .enumerate()
        .map(|(r, row)| {
            let t = row.type_name();
            let row = row
                .into_array()
                .map_err(|_| script_err(format!("{who}: panels[{r}] is {t}, not an array")))?;
            row.into_iter()
                .enumerate()
                .map(|(c, v)| {
                    let t = v.type_name();
                    let v = v.try_cast::<Vol>().ok_or_else(|| {
                        script_err(format!("{who}: panels[{r}][{c}] is {t}, not a Volume"))
                    })?;
                    if v.shape()[0] != 1 {
                        return Err(script_err(format!(
                            "{who}: panels[{r}][{c}] has {} planes: give one plane (slice(v, \"z\", k))",
                            v.shape()[0]
                        )));
                    }
                    Ok(v)
                })
                .collect()
        })
        .collect()
}

fn strings(who: &str, what: &str, a: Array) -> RhaiResult<Vec<String>> {
    a.into_iter()
        .map(|v| {
            v.into_immutable_string()
                .map(|s| s.to_string())
                .map_err(|t| script_err(format!("{who}: {what} holds a {t}, not a string")))
        })
        .collect()
}

fn figures(engine: &mut Engine, reg: &mut Registry, ctx: &Ctx) {
    reg.add(PrimitiveSpec::new(
        "figure_grid",
        "figure_grid(path: String, columns: [String], rows: [String], panels: [[Volume]])",
        "Writes a multi-panel PNG (seed Fig. 2a–b layout): panels[row][column] single-plane volumes (slice(...)) as grey images, aspect-true from their voxel size, one grey window per column (printed under its title)",
    ));
    let c = ctx.clone();
    engine.register_fn(
        "figure_grid",
        move |path: ImmutableString, cols: Array, rows: Array, panels: Array| -> RhaiResult<()> {
            let cols = strings("figure_grid", "columns", cols)?;
            let rows = strings("figure_grid", "rows", rows)?;
            let vols = panel_rows("figure_grid", panels)?;
            let grid: Vec<Vec<qobm_core::plot::ImagePanel<'_>>> = vols
                .iter()
                .map(|r| {
                    r.iter()
                        .map(|v| {
                            let d = v.grid().voxel_um();
                            qobm_core::plot::ImagePanel {
                                image: v.view().index_axis_move(Axis(0), 0),
                                sample: (d[1], d[2]),
                            }
                        })
                        .collect()
                })
                .collect();
            let p = Path::new(path.as_str());
            make_parent(p)?;
            let cr: Vec<&str> = cols.iter().map(String::as_str).collect();
            let rr: Vec<&str> = rows.iter().map(String::as_str).collect();
            c.timed("figure_grid", || {
                qobm_core::plot::image_grid(p, &cr, &rr, &grid)
            })
            .map_err(|e| rust_err(&e))?;
            record_output(&c, p);
            Ok(())
        },
    );

    reg.add(PrimitiveSpec::new(
        "fftshift",
        "fftshift(x: Volume) -> Volume",
        "An FFT-order volume (|fft|, abs(otf_volume(t))) with zero frequency moved to index n/2 on each axis; its voxel becomes the frequency pitch 1/(N·d) (cycles/µm), so slices and figures are aspect-true in frequency",
    ));
    engine.register_fn("fftshift", |x: Vol| -> RhaiResult<Vol> {
        let sh = x.shape();
        let d = x.grid().voxel_um();
        let src = x.view();
        let out = Array3::from_shape_fn((sh[0], sh[1], sh[2]), |(k, j, i)| {
            // output index n/2 holds frequency 0
            let f = |o: usize, n: usize| (o + n - n / 2) % n;
            src[[f(k, sh[0]), f(j, sh[1]), f(i, sh[2])]]
        });
        let pitch = [0, 1, 2].map(|a| 1.0 / (sh[a] as f64 * d[a]));
        let g = Grid::new(sh, pitch).map_err(|e| rust_err(&e))?;
        let mut v = Vol::new(g, out).map_err(|e| rust_err(&e))?;
        v.set_meta("axes", "frequency (cycles/µm), zero at n/2");
        Ok(v)
    });
}
