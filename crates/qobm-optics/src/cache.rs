//! A content-addressed on-disk cache of 3D OTFs.
//!
//! The key is a SHA-256 over everything the OTF depends on: padded grid (shape, voxel
//! size), optics (λ0, n0, NA), the illumination (kind and each source's
//! [`Source::content_hash`](crate::Source::content_hash)), method, target, and the code
//! version ([`OTF_CODE_VERSION`] + crate version). An entry is one file `<key>.otf`:
//!
//! ```text
//! "QOBMOTF\0" | u32 format = 1 | [u8; 32] key | 3×u64 padded shape | 3×u64 input shape
//! | 3×f64 voxel µm | u8 target | u8 method | u8 pair | u8 0 | f64 I0 | u64 payload bytes
//! | payload: nz·ny·nx × (f32 re, f32 im), little endian, FFT order
//! | [u8; 32] SHA-256 of everything before it
//! ```
//!
//! A read checks the size, magic, format, key, shape and checksum; any mismatch is logged
//! and the entry recomputed (never trusted). Writes go to a temporary file in the cache
//! directory and are renamed into place, so a reader never sees half an entry. Cache
//! failures (unwritable directory, ...) are logged and never fail the computation.

use std::path::{Path, PathBuf};

use ndarray::Array3;
use qobm_core::progress::Job;
use qobm_core::{CoreError, Grid, Optics, C32};
use sha2::{Digest, Sha256};

use crate::otf::{padded_shape, Method, Otf, OtfOptions, Target};
use crate::{otf3d, Illumination, Result};

/// Bumped whenever a change to the OTF code changes its results.
pub const OTF_CODE_VERSION: u32 = 1;

const MAGIC: &[u8; 8] = b"QOBMOTF\0";
const FORMAT: u32 = 1;
const HEADER: usize = 8 + 4 + 32 + 24 + 24 + 24 + 4 + 8 + 8;

/// An OTF cache directory.
///
/// ```
/// use qobm_core::{progress::Job, Grid, Optics};
/// use qobm_optics::{otf3d_cached, pair, OtfCache, OtfOptions, Source};
/// let dir = std::env::temp_dir().join(format!("qobm-otf-cache-doc-{}", std::process::id()));
/// let cache = OtfCache::at(&dir);
/// let g = Grid::new([4, 16, 16], [0.5, 0.2, 0.2]).unwrap();
/// let o = Optics::new(0.72, 1.4, 0.7).unwrap();
/// let il = pair(&Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap(), 0.0);
/// let opts = OtfOptions::default();
/// let a = otf3d_cached(&g, &o, &il, &opts, Some(&cache), &Job::silent()).unwrap();
/// let b = cache.lookup(&g, &o, &il, &opts).expect("second call is a file read");
/// assert_eq!(a.data, b.data);
/// std::fs::remove_dir_all(&dir).unwrap();
/// ```
#[derive(Debug, Clone)]
pub struct OtfCache {
    dir: PathBuf,
}

impl OtfCache {
    /// A cache in `dir` (created on first write).
    pub fn at(dir: impl Into<PathBuf>) -> OtfCache {
        OtfCache { dir: dir.into() }
    }

    /// `$QOBM_CACHE` if set and non-empty, else the user cache dir + `qobm/otf`; `None`
    /// when neither is known.
    pub fn from_env() -> Option<OtfCache> {
        match std::env::var_os("QOBM_CACHE") {
            Some(d) if !d.is_empty() => Some(OtfCache::at(PathBuf::from(d))),
            _ => dirs::cache_dir().map(|d| OtfCache::at(d.join("qobm").join("otf"))),
        }
    }

    /// The cache directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The content key (hex SHA-256) of an OTF request.
    pub fn key(grid: &Grid, optics: &Optics, illum: &Illumination, opts: &OtfOptions) -> [u8; 32] {
        let pad = padded_shape(grid, optics, opts);
        let mut h = Sha256::new();
        h.update(b"qobm-otf-cache/1");
        h.update(OTF_CODE_VERSION.to_le_bytes());
        h.update(env!("CARGO_PKG_VERSION").as_bytes());
        for n in grid.shape().into_iter().chain(pad) {
            h.update((n as u64).to_le_bytes());
        }
        for v in
            grid.voxel_um()
                .into_iter()
                .chain([optics.wavelength_um(), optics.n0(), optics.na()])
        {
            h.update(v.to_bits().to_le_bytes());
        }
        h.update([target_byte(opts.target), method_byte(opts.method)]);
        match illum {
            Illumination::Single(s) => {
                h.update(b"single");
                h.update(s.content_hash());
            }
            Illumination::Pair(a, b) => {
                h.update(b"pair");
                h.update(a.content_hash());
                h.update(b.content_hash());
            }
        }
        h.finalize().into()
    }

    fn path(&self, key: &[u8; 32]) -> PathBuf {
        self.dir.join(format!("{}.otf", hex(key)))
    }

    /// The cached OTF of this request, if a valid entry exists. A corrupt, truncated or
    /// mismatching entry is logged and ignored.
    pub fn lookup(
        &self,
        grid: &Grid,
        optics: &Optics,
        illum: &Illumination,
        opts: &OtfOptions,
    ) -> Option<Otf> {
        let key = OtfCache::key(grid, optics, illum, opts);
        let path = self.path(&key);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "OTF cache entry unreadable: recomputing");
                return None;
            }
        };
        match decode(&bytes, &key, grid) {
            Ok(otf) => {
                tracing::debug!(file = %path.display(), "OTF cache hit");
                Some(otf)
            }
            Err(reason) => {
                tracing::warn!(file = %path.display(), reason, "corrupt OTF cache entry: recomputing");
                None
            }
        }
    }

    /// Stores `otf` under its request's key (atomic: temp file + rename). Errors are
    /// logged, not returned.
    pub fn store(
        &self,
        grid: &Grid,
        optics: &Optics,
        illum: &Illumination,
        opts: &OtfOptions,
        otf: &Otf,
    ) {
        let key = OtfCache::key(grid, optics, illum, opts);
        let path = self.path(&key);
        if let Err(e) = self.write_atomic(&path, &encode(otf, &key)) {
            tracing::warn!(file = %path.display(), error = %e, "could not write the OTF cache entry");
        }
    }

    fn write_atomic(&self, path: &Path, bytes: &[u8]) -> std::result::Result<(), CoreError> {
        std::fs::create_dir_all(&self.dir).map_err(|source| CoreError::Io {
            path: self.dir.clone(),
            source,
        })?;
        qobm_core::atomic::write_bytes(path, bytes)
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn target_byte(t: Target) -> u8 {
    match t {
        Target::Dn => 0,
        Target::V => 1,
    }
}

fn method_byte(m: Method) -> u8 {
    match m {
        Method::Fast => 0,
        Method::Reference => 1,
    }
}

fn encode(otf: &Otf, key: &[u8; 32]) -> Vec<u8> {
    let n = otf.data.len();
    let mut b = Vec::with_capacity(HEADER + 8 * n + 32);
    b.extend_from_slice(MAGIC);
    b.extend_from_slice(&FORMAT.to_le_bytes());
    b.extend_from_slice(key);
    for s in otf.pad.into_iter().chain(otf.input_shape) {
        b.extend_from_slice(&(s as u64).to_le_bytes());
    }
    for v in otf.grid.voxel_um() {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b.extend_from_slice(&[
        target_byte(otf.target),
        method_byte(otf.method),
        otf.pair as u8,
        0,
    ]);
    b.extend_from_slice(&otf.i0.to_le_bytes());
    b.extend_from_slice(&((8 * n) as u64).to_le_bytes());
    for v in otf.data.iter() {
        b.extend_from_slice(&v.re.to_le_bytes());
        b.extend_from_slice(&v.im.to_le_bytes());
    }
    let sum: [u8; 32] = Sha256::digest(&b).into();
    b.extend_from_slice(&sum);
    b
}

fn decode(b: &[u8], key: &[u8; 32], grid: &Grid) -> std::result::Result<Otf, String> {
    if b.len() < HEADER + 32 {
        return Err(format!(
            "{} bytes, shorter than the {}-byte header",
            b.len(),
            HEADER + 32
        ));
    }
    let (body, sum) = b.split_at(b.len() - 32);
    let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap_or([0; 8]));
    let f64_at = |o: usize| f64::from_le_bytes(b[o..o + 8].try_into().unwrap_or([0; 8]));
    if &b[..8] != MAGIC {
        return Err("bad magic".into());
    }
    let fmt = u32::from_le_bytes(b[8..12].try_into().unwrap_or([0; 4]));
    if fmt != FORMAT {
        return Err(format!("format {fmt}, expected {FORMAT}"));
    }
    if &b[12..44] != key {
        return Err("key in the file differs from its name".into());
    }
    let pad = [u64_at(44), u64_at(52), u64_at(60)].map(|v| v as usize);
    let input = [u64_at(68), u64_at(76), u64_at(84)].map(|v| v as usize);
    let voxel = [f64_at(92), f64_at(100), f64_at(108)];
    let flags = &b[116..120];
    let i0 = f64_at(120);
    let payload = u64_at(128) as u128;
    let n = pad.iter().map(|&v| v as u128).product::<u128>();
    if payload != 8 * n || (HEADER as u128 + payload + 32) != b.len() as u128 {
        return Err(format!(
            "size {} does not match shape {pad:?} (payload {payload} bytes)",
            b.len()
        ));
    }
    let want: [u8; 32] = Sha256::digest(body).into();
    if want.as_slice() != sum {
        return Err("checksum mismatch".into());
    }
    if input != grid.shape() {
        return Err(format!(
            "input shape {input:?} differs from the request {:?}",
            grid.shape()
        ));
    }
    let pgrid = Grid::new(pad, voxel).map_err(|e| e.to_string())?;
    let data: Vec<C32> = body[HEADER..]
        .chunks_exact(8)
        .map(|c| {
            let re = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            let im = f32::from_le_bytes([c[4], c[5], c[6], c[7]]);
            C32::new(re, im)
        })
        .collect();
    let data = Array3::from_shape_vec((pad[0], pad[1], pad[2]), data).map_err(|e| e.to_string())?;
    let target = if flags[0] == 0 { Target::Dn } else { Target::V };
    let method = if flags[1] == 0 {
        Method::Fast
    } else {
        Method::Reference
    };
    Ok(Otf {
        grid: pgrid,
        data,
        target,
        pad,
        input_shape: input,
        method,
        pair: flags[2] != 0,
        i0,
    })
}

/// [`otf3d`] through `cache`: a valid cached entry is read instead of recomputed; a fresh
/// result is stored. `None` computes without caching.
pub fn otf3d_cached(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    cache: Option<&OtfCache>,
    job: &Job,
) -> Result<Otf> {
    if let Some(c) = cache {
        if let Some(otf) = c.lookup(grid, optics, illum, opts) {
            return Ok(otf);
        }
    }
    let otf = otf3d(grid, optics, illum, opts, job)?;
    if let Some(c) = cache {
        c.store(grid, optics, illum, opts, &otf);
    }
    Ok(otf)
}
