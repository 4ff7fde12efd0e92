//! The typed values scripts handle and their property getters.
//!
//! | Rhai type | Rust type | properties |
//! |---|---|---|
//! | `Volume` | [`Vol`] = `Volume<f32>` | `shape`, `voxel` (µm), `grid`, `nz`, `ny`, `nx`, `len`, `meta` |
//! | `CVolume` | [`CVol`] = `Volume<C32>` | the same |
//! | `Grid` | [`Grid`] | `shape`, `voxel` (µm), `extent` (µm), `len` |
//! | `Optics` | [`Optics`] | `wavelength_um` (vacuum), `n0`, `na`, `k0` (rad/µm), `cutoff_freq`, `ewald_radius` (cycles/µm) |
//!
//! Volumes are Arc-backed: passing one to a primitive or storing it in a variable
//! clones a handle, never the voxels.

use qobm_core::{Grid, Optics, Volume, C32};
use rhai::{Array, Dynamic, Engine, EvalAltResult, Map, FLOAT, INT};

use crate::registry::RhaiResult;

/// A real volume as scripts see it (`Volume` in Rhai).
pub type Vol = Volume<f32>;
/// A complex volume as scripts see it (`CVolume` in Rhai), e.g. the output of `fft`.
pub type CVol = Volume<C32>;

/// Converts any Rust error into a Rhai runtime error carrying the full cause chain
/// (`outer: inner: innermost`). Rhai adds the script position of the failing call.
pub fn rust_err<E: std::error::Error + ?Sized>(e: &E) -> Box<EvalAltResult> {
    let mut msg = e.to_string();
    let mut src = e.source();
    while let Some(s) = src {
        let t = s.to_string();
        if !msg.contains(&t) {
            msg.push_str(": ");
            msg.push_str(&t);
        }
        src = s.source();
    }
    msg.into()
}

/// A Rhai runtime error from a message.
pub fn script_err(msg: impl Into<String>) -> Box<EvalAltResult> {
    msg.into().into()
}

/// A Rhai array of integers from a shape.
pub fn shape_array(s: [usize; 3]) -> Array {
    s.iter().map(|&v| Dynamic::from_int(v as INT)).collect()
}

/// A Rhai array of floats.
pub fn float_array(v: &[f64]) -> Array {
    v.iter().map(|&v| Dynamic::from_float(v as FLOAT)).collect()
}

/// Reads a `[z, y, x]` array of three non-negative integers (`what` names it in errors).
pub fn array_to_shape(a: &Array, what: &str) -> RhaiResult<[usize; 3]> {
    if a.len() != 3 {
        return Err(script_err(format!(
            "{what} must be [z, y, x] (3 integers), got {} values",
            a.len()
        )));
    }
    let mut s = [0usize; 3];
    for (i, v) in a.iter().enumerate() {
        let n = v
            .as_int()
            .map_err(|t| script_err(format!("{what}[{i}] must be an integer, got {t}")))?;
        s[i] = usize::try_from(n)
            .map_err(|_| script_err(format!("{what}[{i}] = {n} must be >= 0")))?;
    }
    Ok(s)
}

/// Reads a `[z, y, x]` array of three numbers (integers accepted).
pub fn array_to_vec3(a: &Array, what: &str) -> RhaiResult<[f64; 3]> {
    if a.len() != 3 {
        return Err(script_err(format!(
            "{what} must be [z, y, x] (3 numbers), got {} values",
            a.len()
        )));
    }
    let mut s = [0f64; 3];
    for (i, v) in a.iter().enumerate() {
        s[i] = match v.as_float() {
            Ok(f) => f,
            Err(_) => v
                .as_int()
                .map(|i| i as f64)
                .map_err(|t| script_err(format!("{what}[{i}] must be a number, got {t}")))?,
        };
    }
    Ok(s)
}

fn meta_map<T: Clone>(v: &Volume<T>) -> Map {
    v.meta()
        .iter()
        .map(|(k, v)| (k.as_str().into(), Dynamic::from(v.clone())))
        .collect()
}

fn vol_string<T: Clone>(kind: &str, v: &Volume<T>) -> String {
    let g = v.grid();
    format!("{kind}(shape {:?}, voxel {:?} µm)", g.shape(), g.voxel_um())
}

macro_rules! volume_getters {
    ($engine:expr, $ty:ty, $name:literal) => {{
        $engine.register_type_with_name::<$ty>($name);
        $engine.register_get("shape", |v: &mut $ty| shape_array(v.shape()));
        $engine.register_get("voxel", |v: &mut $ty| float_array(&v.grid().voxel_um()));
        $engine.register_get("grid", |v: &mut $ty| *v.grid());
        $engine.register_get("nz", |v: &mut $ty| v.shape()[0] as INT);
        $engine.register_get("ny", |v: &mut $ty| v.shape()[1] as INT);
        $engine.register_get("nx", |v: &mut $ty| v.shape()[2] as INT);
        $engine.register_get("len", |v: &mut $ty| v.grid().len() as INT);
        $engine.register_get("meta", |v: &mut $ty| meta_map(v));
        $engine.register_fn("to_string", |v: &mut $ty| vol_string($name, v));
        $engine.register_fn("to_debug", |v: &mut $ty| vol_string($name, v));
    }};
}

/// Registers the value types and their getters (called once per engine).
pub fn register_types(engine: &mut Engine) {
    volume_getters!(engine, Vol, "Volume");
    volume_getters!(engine, CVol, "CVolume");

    engine.register_type_with_name::<Grid>("Grid");
    engine.register_get("shape", |g: &mut Grid| shape_array(g.shape()));
    engine.register_get("voxel", |g: &mut Grid| float_array(&g.voxel_um()));
    engine.register_get("extent", |g: &mut Grid| float_array(&g.extent_um()));
    engine.register_get("len", |g: &mut Grid| g.len() as INT);
    let grid_str =
        |g: &mut Grid| format!("Grid(shape {:?}, voxel {:?} µm)", g.shape(), g.voxel_um());
    engine.register_fn("to_string", grid_str);
    engine.register_fn("to_debug", grid_str);

    engine.register_type_with_name::<Optics>("Optics");
    engine.register_get("wavelength_um", |o: &mut Optics| o.wavelength_um());
    engine.register_get("n0", |o: &mut Optics| o.n0());
    engine.register_get("na", |o: &mut Optics| o.na());
    engine.register_get("k0", |o: &mut Optics| o.k0());
    engine.register_get("cutoff_freq", |o: &mut Optics| o.cutoff_freq());
    engine.register_get("ewald_radius", |o: &mut Optics| o.ewald_radius());
    let optics_str = |o: &mut Optics| {
        format!(
            "Optics(wavelength_um {}, n0 {}, na {})",
            o.wavelength_um(),
            o.n0(),
            o.na()
        )
    };
    engine.register_fn("to_string", optics_str);
    engine.register_fn("to_debug", optics_str);
}
