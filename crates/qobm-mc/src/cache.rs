//! Content-addressed cache of [`crate::mc_source`] results.
//!
//! Key: SHA-256 of the canonical JSON of every option, the grid (shape, voxel size), the optics
//! and [`CODE_VERSION`]. Entry: one JSON file `<key>.json` holding the flux histogram, its
//! error and the run statistics, plus a SHA-256 of that payload; a corrupt or mismatching entry
//! is reported in the log, ignored and overwritten. Writes go to a temporary file in the same
//! directory and are renamed into place (atomic on POSIX).

use std::path::PathBuf;

use ndarray::Array2;
use qobm_core::{Grid, Optics};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::source::{McSourceOptions, McStats};
use crate::{McError, Result};

/// Bumped whenever the transport or scoring changes what a given input produces.
pub const CODE_VERSION: &str = concat!("qobm-mc/", env!("CARGO_PKG_VERSION"), "/kernel-1");

#[derive(Serialize)]
struct KeyInput<'a> {
    code: &'a str,
    opts: KeyOpts<'a>,
    shape: [usize; 3],
    voxel_um: [f64; 3],
    wavelength_um: f64,
    n0: f64,
    na: f64,
}

/// The options that change the result (not the cache settings or the visitation picture).
#[derive(Serialize)]
struct KeyOpts<'a> {
    tissue: &'a crate::Tissue,
    tissue_thickness_cm: f64,
    cover_layers: &'a [crate::Layer],
    n_above: f64,
    n_below: f64,
    depth_um: f64,
    fov_radius_um: f64,
    fibre: &'a crate::Fibre,
    target_rel_err: f64,
    max_photons: u64,
    max_seconds: Option<f64>,
    batch_size: u64,
    seed: u64,
    method: crate::McMethod,
    rotation_samples: u32,
    mirror: bool,
    roulette_threshold: f64,
}

#[derive(Serialize, Deserialize)]
struct Payload {
    key: String,
    ny: usize,
    nx: usize,
    /// f64 bit patterns (exact round trip)
    flux: Vec<u64>,
    flux_err: Vec<u64>,
    stats: McStats,
}

#[derive(Serialize, Deserialize)]
struct Entry {
    /// SHA-256 (hex) of `payload`.
    checksum: String,
    /// The payload as a JSON string (checksummed byte for byte).
    payload: String,
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

pub(crate) fn key(o: &McSourceOptions, grid: &Grid, optics: &Optics) -> Result<String> {
    let k = KeyInput {
        code: CODE_VERSION,
        opts: KeyOpts {
            tissue: &o.tissue,
            tissue_thickness_cm: o.tissue_thickness_cm,
            cover_layers: &o.cover_layers,
            n_above: o.n_above,
            n_below: o.n_below,
            depth_um: o.depth_um,
            fov_radius_um: o.fov_radius_um,
            fibre: &o.fibre,
            target_rel_err: o.target_rel_err,
            max_photons: o.max_photons,
            max_seconds: o.max_seconds,
            batch_size: o.batch_size,
            seed: o.seed,
            method: o.method,
            rotation_samples: o.rotation_samples,
            mirror: o.mirror,
            roulette_threshold: o.roulette_threshold,
        },
        shape: grid.shape(),
        voxel_um: grid.voxel_um(),
        wavelength_um: optics.wavelength_um(),
        n0: optics.n0(),
        na: optics.na(),
    };
    // infinite thickness serialises as null, which is unambiguous here
    let s = serde_json::to_string(&k)
        .map_err(|e| McError::invalid("cache key", "options", e.to_string()))?;
    Ok(hex(&Sha256::digest(s.as_bytes())))
}

/// The cache directory: `opts.cache_dir`, else `$QOBM_CACHE/mc`, else `<user cache>/qobm/mc`.
pub fn cache_dir(o: &McSourceOptions) -> Option<PathBuf> {
    if let Some(d) = &o.cache_dir {
        return Some(d.clone());
    }
    if let Some(d) = std::env::var_os("QOBM_CACHE") {
        return Some(PathBuf::from(d).join("mc"));
    }
    dirs::cache_dir().map(|d| d.join("qobm").join("mc"))
}

pub(crate) fn load(
    o: &McSourceOptions,
    key: &str,
    grid: &Grid,
) -> Option<(Array2<f64>, Array2<f64>, McStats)> {
    let path = cache_dir(o)?.join(format!("{key}.json"));
    let text = std::fs::read_to_string(&path).ok()?;
    let bad = |why: &str| {
        tracing::warn!(path = %path.display(), why, "mc cache: corrupt entry ignored, recomputing");
        None
    };
    let Ok(entry) = serde_json::from_str::<Entry>(&text) else {
        return bad("not a cache entry");
    };
    if hex(&Sha256::digest(entry.payload.as_bytes())) != entry.checksum {
        return bad("checksum mismatch");
    }
    let Ok(p) = serde_json::from_str::<Payload>(&entry.payload) else {
        return bad("bad payload");
    };
    let [_, ny, nx] = grid.shape();
    if p.key != key
        || p.ny != ny
        || p.nx != nx
        || p.flux.len() != ny * nx
        || p.flux_err.len() != ny * nx
    {
        return bad("key or shape mismatch");
    }
    let flux =
        Array2::from_shape_vec((ny, nx), p.flux.into_iter().map(f64::from_bits).collect()).ok()?;
    let err = Array2::from_shape_vec(
        (ny, nx),
        p.flux_err.into_iter().map(f64::from_bits).collect(),
    )
    .ok()?;
    if flux
        .iter()
        .chain(err.iter())
        .any(|v| !(v.is_finite() && *v >= 0.0))
    {
        return bad("non-finite or negative values");
    }
    tracing::info!(path = %path.display(), "mc cache hit");
    Some((flux, err, p.stats))
}

pub(crate) fn store(
    o: &McSourceOptions,
    key: &str,
    flux: &Array2<f64>,
    flux_err: &Array2<f64>,
    stats: &McStats,
) -> Result<PathBuf> {
    let dir = cache_dir(o)
        .ok_or_else(|| McError::invalid("cache_dir", "none", "no cache directory available"))?;
    std::fs::create_dir_all(&dir).map_err(|source| McError::Io {
        path: dir.clone(),
        source,
    })?;
    let (ny, nx) = flux.dim();
    let p = Payload {
        key: key.to_string(),
        ny,
        nx,
        flux: flux.iter().map(|v| v.to_bits()).collect(),
        flux_err: flux_err.iter().map(|v| v.to_bits()).collect(),
        stats: stats.clone(),
    };
    let payload = serde_json::to_string(&p)
        .map_err(|e| McError::invalid("cache entry", key, e.to_string()))?;
    let entry = Entry {
        checksum: hex(&Sha256::digest(payload.as_bytes())),
        payload,
    };
    let text = serde_json::to_string(&entry)
        .map_err(|e| McError::invalid("cache entry", key, e.to_string()))?;
    let path = dir.join(format!("{key}.json"));
    qobm_core::atomic::write_bytes(&path, text.as_bytes())?;
    Ok(path)
}
