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
//! failures (unwritable directory, ...) are logged and never fail the computation. Entries
//! are streamed to and from the file (no encoded copy of the OTF in memory).
//!
//! ## Limits
//!
//! * **Entry size**: a request whose entry would exceed the entry limit (default
//!   [`DEFAULT_MAX_ENTRY_BYTES`], `$QOBM_OTF_CACHE_MAX_ENTRY`) is neither looked up nor
//!   stored — recomputing the fast OTF is cheaper than writing and reading it at that size —
//!   and a log line (info) says so.
//! * **Directory size**: after each store, the `*.otf` entries are evicted oldest first (by
//!   modification time; a hit refreshes it) until their total is at most the cap (default
//!   [`DEFAULT_MAX_TOTAL_BYTES`], `$QOBM_OTF_CACHE_MAX_TOTAL`).
//!
//! Both variables take a byte count with an optional binary suffix (`512M`, `4G`, `0` stores
//! nothing); an unparsable value is logged (warning) and the default used.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use ndarray::Array3;
use qobm_core::progress::Job;
use qobm_core::{CoreError, Grid, Optics, C32};
use sha2::{Digest, Sha256};

use crate::otf::{padded_shape, HalfOtf, Method, Otf, OtfOptions, Target};
use crate::{otf3d, otf3d_half, Illumination, Result};

/// Bumped whenever a change to the OTF code changes its results.
pub const OTF_CODE_VERSION: u32 = 1;

const MAGIC: &[u8; 8] = b"QOBMOTF\0";
const FORMAT: u32 = 1;
const HEADER: usize = 8 + 4 + 32 + 24 + 24 + 24 + 4 + 8 + 8;

/// Default largest entry stored or looked up (bytes): 256 MiB, an OTF of 32 M voxels.
pub const DEFAULT_MAX_ENTRY_BYTES: u64 = 256 << 20;
/// Default cap on the total size of a cache directory's entries (bytes): 2 GiB.
pub const DEFAULT_MAX_TOTAL_BYTES: u64 = 2 << 30;
/// Environment variable overriding [`DEFAULT_MAX_ENTRY_BYTES`].
pub const ENV_MAX_ENTRY: &str = "QOBM_OTF_CACHE_MAX_ENTRY";
/// Environment variable overriding [`DEFAULT_MAX_TOTAL_BYTES`].
pub const ENV_MAX_TOTAL: &str = "QOBM_OTF_CACHE_MAX_TOTAL";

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
    max_entry: u64,
    max_total: u64,
}

impl OtfCache {
    /// A cache in `dir` (created on first write) with the default limits.
    pub fn at(dir: impl Into<PathBuf>) -> OtfCache {
        OtfCache {
            dir: dir.into(),
            max_entry: DEFAULT_MAX_ENTRY_BYTES,
            max_total: DEFAULT_MAX_TOTAL_BYTES,
        }
    }

    /// The same cache with these limits (bytes): the largest entry stored or looked up,
    /// and the cap on the directory's total (module docs, "Limits").
    pub fn with_limits(self, max_entry_bytes: u64, max_total_bytes: u64) -> OtfCache {
        OtfCache {
            max_entry: max_entry_bytes,
            max_total: max_total_bytes,
            ..self
        }
    }

    /// `$QOBM_CACHE` if set and non-empty, else the user cache dir + `qobm/otf`; `None`
    /// when neither is known. Limits from `$QOBM_OTF_CACHE_MAX_ENTRY` and
    /// `$QOBM_OTF_CACHE_MAX_TOTAL` (module docs, "Limits").
    pub fn from_env() -> Option<OtfCache> {
        let c = match std::env::var_os("QOBM_CACHE") {
            Some(d) if !d.is_empty() => OtfCache::at(PathBuf::from(d)),
            _ => OtfCache::at(dirs::cache_dir()?.join("qobm").join("otf")),
        };
        let limit = |var: &str, default: u64| {
            match std::env::var(var) {
            Err(std::env::VarError::NotPresent) => default,
            Ok(v) => parse_bytes(&v).unwrap_or_else(|| {
                tracing::warn!(variable = var, value = %v, default_bytes = default, "not a byte count (e.g. 512M, 4G): using the default");
                default
            }),
            Err(e) => {
                tracing::warn!(variable = var, error = %e, default_bytes = default, "unreadable: using the default");
                default
            }
        }
        };
        let (e, t) = (
            limit(ENV_MAX_ENTRY, DEFAULT_MAX_ENTRY_BYTES),
            limit(ENV_MAX_TOTAL, DEFAULT_MAX_TOTAL_BYTES),
        );
        Some(c.with_limits(e, t))
    }

    /// The cache directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The largest entry (bytes) stored or looked up.
    pub fn max_entry_bytes(&self) -> u64 {
        self.max_entry
    }

    /// The cap (bytes) on the total size of the directory's entries.
    pub fn max_total_bytes(&self) -> u64 {
        self.max_total
    }

    /// The size (bytes) of this request's entry: header, 8 bytes per padded voxel, checksum.
    pub fn entry_bytes(grid: &Grid, optics: &Optics, opts: &OtfOptions) -> u64 {
        let pad = padded_shape(grid, optics, opts);
        let n = pad.iter().map(|&v| v as u64).product::<u64>();
        (HEADER as u64 + 32).saturating_add(n.saturating_mul(8))
    }

    /// Whether a request's entry is within the entry limit (logged at `level` when not).
    fn fits(&self, grid: &Grid, optics: &Optics, opts: &OtfOptions, storing: bool) -> bool {
        let bytes = OtfCache::entry_bytes(grid, optics, opts);
        if bytes <= self.max_entry {
            return true;
        }
        if storing {
            tracing::info!(
                entry_bytes = bytes,
                max_entry_bytes = self.max_entry,
                "OTF cache: entry over the size limit not stored (recomputing is cheaper; {ENV_MAX_ENTRY} raises the limit)"
            );
        }
        false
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
        if !self.fits(grid, optics, opts, false) {
            return None;
        }
        let key = OtfCache::key(grid, optics, illum, opts);
        let path = self.path(&key);
        let file = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "OTF cache entry unreadable: recomputing");
                return None;
            }
        };
        match decode(file, &key, grid) {
            Ok(otf) => {
                tracing::debug!(file = %path.display(), "OTF cache hit");
                // Eviction is oldest first by modification time: a hit makes the entry young.
                if let Err(e) = std::fs::File::options()
                    .append(true)
                    .open(&path)
                    .and_then(|f| f.set_modified(SystemTime::now()))
                {
                    tracing::debug!(file = %path.display(), error = %e, "could not refresh the entry's time");
                }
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
        if !self.fits(grid, optics, opts, true) {
            return;
        }
        let key = OtfCache::key(grid, optics, illum, opts);
        let path = self.path(&key);
        if let Err(e) = self.write_atomic(&path, otf, &key) {
            tracing::warn!(file = %path.display(), error = %e, "could not write the OTF cache entry");
            return;
        }
        self.evict(&path);
    }

    fn write_atomic(
        &self,
        path: &Path,
        otf: &Otf,
        key: &[u8; 32],
    ) -> std::result::Result<(), CoreError> {
        std::fs::create_dir_all(&self.dir).map_err(|source| CoreError::Io {
            path: self.dir.clone(),
            source,
        })?;
        qobm_core::atomic::write_with(path, |w| encode(otf, key, w))
    }

    /// Removes the oldest `*.otf` entries (modification time) until the directory's entries
    /// total at most the cap; `keep` (the entry just written) is never removed.
    fn evict(&self, keep: &Path) {
        let entries = match std::fs::read_dir(&self.dir) {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(dir = %self.dir.display(), error = %e, "OTF cache: could not list the directory to apply its size cap");
                return;
            }
        };
        let mut files: Vec<(bool, SystemTime, u64, PathBuf)> = entries
            .filter_map(|e| e.ok())
            .filter(|e| e.path().extension().is_some_and(|x| x == "otf"))
            .filter_map(|e| {
                let m = e.metadata().ok()?;
                let t = m.modified().unwrap_or(SystemTime::UNIX_EPOCH);
                Some((e.path() == keep, t, m.len(), e.path()))
            })
            .collect();
        let mut total: u64 = files.iter().map(|f| f.2).sum();
        // the kept entry last, then oldest first
        files.sort_by(|a, b| (a.0, a.1, &a.3).cmp(&(b.0, b.1, &b.3)));
        for (is_keep, _, len, path) in files {
            if total <= self.max_total || is_keep {
                break;
            }
            match std::fs::remove_file(&path) {
                Ok(()) => {
                    total -= len;
                    tracing::info!(file = %path.display(), bytes = len, cap_bytes = self.max_total, "OTF cache: evicted the oldest entry (directory over its size cap; {ENV_MAX_TOTAL} sets it)");
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => total -= len,
                Err(e) => {
                    tracing::warn!(file = %path.display(), error = %e, "OTF cache: could not evict");
                }
            }
        }
    }
}

/// A byte count with an optional binary suffix (`K`, `M`, `G`, `T`, case-insensitive, an
/// optional trailing `B`/`iB`): `"512M"` = 512·2²⁰. `None` when not of that form.
fn parse_bytes(s: &str) -> Option<u64> {
    let t = s.trim().to_ascii_uppercase();
    let t = t
        .strip_suffix("IB")
        .or_else(|| t.strip_suffix('B'))
        .unwrap_or(&t);
    let (num, shift) = match t.chars().last()? {
        'K' => (&t[..t.len() - 1], 10),
        'M' => (&t[..t.len() - 1], 20),
        'G' => (&t[..t.len() - 1], 30),
        'T' => (&t[..t.len() - 1], 40),
        _ => (t, 0),
    };
    num.trim().parse::<u64>().ok()?.checked_mul(1u64 << shift)
}

/// A writer that hashes what passes through it.
struct Hashing<W> {
    inner: W,
    hash: Sha256,
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hash.update(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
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

/// The header (module docs) of `otf`'s entry.
fn header(otf: &Otf, key: &[u8; 32]) -> Vec<u8> {
    let n = otf.data.len();
    let mut b = Vec::with_capacity(HEADER);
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
    b
}

/// Bytes of payload converted per block when streaming an entry.
const BLOCK: usize = 1 << 20;

/// Writes `otf`'s entry (module docs) to `w`, payload converted block by block.
fn encode(otf: &Otf, key: &[u8; 32], w: &mut impl Write) -> std::io::Result<()> {
    let mut h = Hashing {
        inner: w,
        hash: Sha256::new(),
    };
    h.write_all(&header(otf, key))?;
    let mut buf = Vec::with_capacity(BLOCK);
    for v in otf.data.iter() {
        buf.extend_from_slice(&v.re.to_le_bytes());
        buf.extend_from_slice(&v.im.to_le_bytes());
        if buf.len() >= BLOCK {
            h.write_all(&buf)?;
            buf.clear();
        }
    }
    h.write_all(&buf)?;
    let sum: [u8; 32] = h.hash.finalize().into();
    h.inner.write_all(&sum)
}

/// Reads and checks an entry (module docs) from `file`, payload converted block by block
/// into the OTF (no copy of the file in memory).
fn decode(file: std::fs::File, key: &[u8; 32], grid: &Grid) -> std::result::Result<Otf, String> {
    let len = file.metadata().map_err(|e| e.to_string())?.len();
    if len < (HEADER + 32) as u64 {
        return Err(format!(
            "{len} bytes, shorter than the {}-byte header",
            HEADER + 32
        ));
    }
    let mut r = std::io::BufReader::with_capacity(BLOCK, file);
    let mut b = vec![0u8; HEADER];
    r.read_exact(&mut b).map_err(|e| e.to_string())?;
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
    if payload != 8 * n || (HEADER as u128 + payload + 32) != len as u128 {
        return Err(format!(
            "size {len} does not match shape {pad:?} (payload {payload} bytes)"
        ));
    }
    if input != grid.shape() {
        return Err(format!(
            "input shape {input:?} differs from the request {:?}",
            grid.shape()
        ));
    }
    let pgrid = Grid::new(pad, voxel).map_err(|e| e.to_string())?;
    let mut hash = Sha256::new();
    hash.update(&b);
    let n = n as usize;
    let mut data: Vec<C32> = Vec::with_capacity(n);
    let mut block = vec![0u8; BLOCK];
    while data.len() < n {
        let m = (8 * (n - data.len())).min(BLOCK);
        r.read_exact(&mut block[..m]).map_err(|e| e.to_string())?;
        hash.update(&block[..m]);
        data.extend(block[..m].chunks_exact(8).map(|c| {
            let re = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            let im = f32::from_le_bytes([c[4], c[5], c[6], c[7]]);
            C32::new(re, im)
        }));
    }
    let mut sum = [0u8; 32];
    r.read_exact(&mut sum).map_err(|e| e.to_string())?;
    let want: [u8; 32] = hash.finalize().into();
    if want != sum {
        return Err("checksum mismatch".into());
    }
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

/// The half spectrum ([`HalfOtf`]) of [`otf3d`] through `cache`: a request within the
/// cache's entry limit is served as [`otf3d_cached`] (the full OTF is read or computed and
/// stored) and then halved; a larger one (or `None`) is built by [`otf3d_half`] without the
/// full OTF ever existing. Both give the same values bit for bit.
pub fn otf3d_half_cached(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    cache: Option<&OtfCache>,
    job: &Job,
) -> Result<HalfOtf> {
    match cache {
        Some(c) if OtfCache::entry_bytes(grid, optics, opts) <= c.max_entry => {
            let full = otf3d_cached(grid, optics, illum, opts, Some(c), job)?;
            Ok(HalfOtf::from_full(&full))
        }
        Some(c) => {
            c.fits(grid, optics, opts, true);
            otf3d_half(grid, optics, illum, opts, job)
        }
        None => otf3d_half(grid, optics, illum, opts, job),
    }
}
