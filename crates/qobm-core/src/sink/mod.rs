//! Streaming file sinks behind [`crate::blocks::create_sink`]: a BigTIFF written block by
//! block with positioned writes ([`tiff`]) and an OME-Zarr store with a pyramid ([`zarr`]),
//! both resumable through a block [`journal`].

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ndarray::ArrayView3;

use crate::blocks::check_block;
use crate::{CoreError, Grid, Result};

pub(crate) mod journal;
pub(crate) mod tiff;
pub mod zarr;

use journal::{Entry, Journal};

/// The name an output is written under until it is complete: `.<name>.tmp-partial` beside
/// it (a [`crate::atomic::is_temp_name`], so folder scanners leave it alone). Unlike
/// [`crate::atomic::temp_path`] it is the same for every process, so a resumed run finds
/// the interrupted run's file.
pub fn partial_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".to_string());
    let p = path.with_file_name(format!(".{name}.tmp-partial"));
    debug_assert!(crate::atomic::is_temp_name(&format!(".{name}.tmp-partial")));
    p
}

/// The block journal kept beside (TIFF) a partial output: `<partial>.journal`.
pub fn journal_path(partial: &Path) -> PathBuf {
    let name = partial
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    partial.with_file_name(format!("{name}.journal"))
}

/// Maps an I/O error to [`CoreError::Io`] naming `path`.
pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CoreError + '_ {
    move |source| CoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The smallest and largest value of `data`; an error naming `what` and the voxel (in the
/// whole volume) when a value is NaN or infinite — a sink never writes one silently.
pub(crate) fn finite_range(
    data: &ArrayView3<'_, f32>,
    origin: [usize; 3],
    what: &str,
) -> Result<[f32; 2]> {
    // min/max ignore NaN, so one pass over the values first, the voxel searched only on
    // error; in logical order (a contiguous block's memory order), as ties of ±0 resolve.
    fn scan<'a>(vals: impl Iterator<Item = &'a f32>) -> ([f32; 2], bool) {
        let (mut r, mut ok) = ([f32::INFINITY, f32::NEG_INFINITY], true);
        for &v in vals {
            r = [r[0].min(v), r[1].max(v)];
            ok &= v.is_finite();
        }
        (r, ok)
    }
    let (range, finite) = match data.as_slice() {
        Some(s) => match lane_scan(s) {
            // a zero extreme: its sign is what the sequential scan gives
            (r, _) if r[0] == 0.0 || r[1] == 0.0 => scan(s.iter()),
            done => done,
        },
        None => scan(data.iter()),
    };
    if finite {
        return Ok(range);
    }
    match data.indexed_iter().find(|(_, v)| !v.is_finite()) {
        Some(((z, y, x), &v)) => Err(CoreError::invalid(
            "block",
            v,
            format!(
                "{what}: voxel [{}, {}, {}] is not finite",
                origin[0] + z,
                origin[1] + y,
                origin[2] + x
            ),
        )),
        None => Ok(range),
    }
}

/// [`finite_range`]'s scan of a contiguous block in independent lanes of plain comparisons
/// (which the compiler vectorises): the same extremes as the sequential `min`/`max` scan
/// whenever they are not zero (a nonzero value has one bit pattern; NaN is skipped by both),
/// and whether every value is finite (v·0 is 0 exactly for finite v).
fn lane_scan(s: &[f32]) -> ([f32; 2], bool) {
    const L: usize = 16;
    let (mut lo, mut hi, mut z) = ([f32::INFINITY; L], [f32::NEG_INFINITY; L], [0f32; L]);
    let chunks = s.chunks_exact(L);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..L {
            let v = c[i];
            lo[i] = if v < lo[i] { v } else { lo[i] };
            hi[i] = if v > hi[i] { v } else { hi[i] };
            z[i] += v * 0.0;
        }
    }
    let mut r = [f32::INFINITY, f32::NEG_INFINITY];
    let mut zero = 0f32;
    for &v in rest {
        r = [
            if v < r[0] { v } else { r[0] },
            if v > r[1] { v } else { r[1] },
        ];
        zero += v * 0.0;
    }
    for i in 0..L {
        r = [
            if lo[i] < r[0] { lo[i] } else { r[0] },
            if hi[i] > r[1] { hi[i] } else { r[1] },
        ];
        zero += z[i];
    }
    (r, zero == 0.0)
}

/// Which blocks of one output are on disk and verified: those written by this run and
/// those of an interrupted run that [`crate::blocks::BlockSink::has_block`] re-checked.
#[derive(Debug)]
pub(crate) struct Ledger {
    grid: Grid,
    what: String,
    journal: Journal,
    /// Blocks written in this run, by origin: shape and value range.
    written: BTreeMap<[usize; 3], ([usize; 3], [f32; 2])>,
    /// Journal blocks re-verified in this run.
    verified: Mutex<BTreeSet<[usize; 3]>>,
}

impl Ledger {
    /// Opens the journal at `path` for `identity` when `resume` (`.1` = true when an
    /// earlier run's journal was found), else starts a new one.
    pub fn open(
        grid: Grid,
        what: &str,
        path: &Path,
        identity: &str,
        resume: bool,
    ) -> Result<(Ledger, bool)> {
        let old = if resume {
            Journal::open(path, identity)?
        } else {
            None
        };
        let found = old.is_some();
        let journal = match old {
            Some(j) => j,
            None => Journal::create(path, identity)?,
        };
        if found {
            tracing::info!(output = what, blocks = journal.entries().len(), "resuming");
        }
        Ok((
            Ledger {
                grid,
                what: what.to_string(),
                journal,
                written: BTreeMap::new(),
                verified: Mutex::new(BTreeSet::new()),
            },
            found,
        ))
    }

    /// The journal's path.
    pub fn journal_path(&self) -> &Path {
        self.journal.path()
    }

    /// The journal's entry for exactly this block, if any.
    pub fn journaled(&self, origin: [usize; 3], shape: [usize; 3]) -> Option<&Entry> {
        self.journal
            .entries()
            .get(&origin)
            .filter(|e| e.shape == shape)
    }

    /// Records that the journal's block at `origin` was re-read and still matches.
    pub fn mark_verified(&self, origin: [usize; 3]) {
        if let Ok(mut v) = self.verified.lock() {
            v.insert(origin);
        }
    }

    fn live(&self) -> Vec<([usize; 3], [usize; 3], [f32; 2])> {
        let verified = self.verified.lock().map(|v| v.clone()).unwrap_or_default();
        let mut out: Vec<_> = self.written.iter().map(|(&o, &(s, r))| (o, s, r)).collect();
        for o in verified {
            if let (Some(e), false) = (
                self.journal.entries().get(&o),
                self.written.contains_key(&o),
            ) {
                out.push((o, e.shape, e.range));
            }
        }
        out
    }

    /// Checks that a block fits the grid and overlaps no block of this output (rewriting a
    /// journal block at the same origin and shape is allowed: it replaces it).
    pub fn check_new(&self, origin: [usize; 3], shape: [usize; 3]) -> Result<()> {
        check_block(&self.grid, origin, shape, &self.what)?;
        for (o, s, _) in self.live() {
            if o == origin && s == shape && !self.written.contains_key(&o) {
                continue;
            }
            if (0..3).all(|a| origin[a] < o[a] + s[a] && o[a] < origin[a] + shape[a]) {
                return Err(CoreError::invalid(
                    "block",
                    format!("{origin:?} + {shape:?}"),
                    format!("{}: overlaps the block written at {o:?} + {s:?}", self.what),
                ));
            }
        }
        Ok(())
    }

    /// Journals a block whose data is written (the zarr sink also syncs and re-reads it; the TIFF
    /// sink leaves the sync to `finish`, a resume re-hashing the bytes on disk).
    pub fn record(&mut self, entry: Entry) -> Result<()> {
        self.written
            .insert(entry.origin, (entry.shape, entry.range));
        if let Ok(mut v) = self.verified.lock() {
            v.remove(&entry.origin);
        }
        self.journal.append(entry)
    }

    /// The value range of the whole volume, or an error when the blocks written and
    /// verified do not cover it (the partial output is kept for a resumed run).
    pub fn complete(&self) -> Result<[f32; 2]> {
        let live = self.live();
        let n: u64 = live
            .iter()
            .map(|(_, s, _)| s.iter().map(|&d| d as u64).product::<u64>())
            .sum();
        let want = self.grid.len() as u64;
        if n != want {
            return Err(CoreError::invalid(
                "blocks",
                format!("{n} of {want} voxels"),
                format!(
                    "{}: the blocks written do not cover the volume; the partial output is \
                     kept for a resumed run",
                    self.what
                ),
            ));
        }
        Ok(live
            .iter()
            .fold([f32::INFINITY, f32::NEG_INFINITY], |r, (_, _, b)| {
                [r[0].min(b[0]), r[1].max(b[1])]
            }))
    }
}

#[cfg(test)]
mod range_tests {
    use super::*;

    /// The sequential scan finite_range used before the lane scan.
    fn sequential(s: &[f32]) -> ([u32; 2], bool) {
        let mut r = [f32::INFINITY, f32::NEG_INFINITY];
        for &v in s {
            r = [r[0].min(v), r[1].max(v)];
        }
        (
            [r[0].to_bits(), r[1].to_bits()],
            s.iter().all(|v| v.is_finite()),
        )
    }

    #[test]
    fn range_is_the_sequential_scans_bits_and_non_finite_values_are_named() {
        let mut x = 0x2545_f491u32;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x as f32 / u32::MAX as f32) - 0.5
        };
        let base: Vec<f32> = (0..1000).map(|_| next()).collect();
        let nonneg: Vec<f32> = base.iter().map(|v| v.abs()).collect();
        let mut zeros = nonneg.clone();
        zeros[3] = -0.0;
        zeros[500] = 0.0;
        let mut signed_zero_max: Vec<f32> = nonneg.iter().map(|v| -v).collect();
        signed_zero_max[7] = 0.0;
        signed_zero_max[8] = -0.0;
        for (name, v) in [
            ("mixed", base.clone()),
            ("short", base[..13].to_vec()),
            ("empty", Vec::new()),
            ("zero min", zeros),
            ("zero max", signed_zero_max),
        ] {
            let a = ndarray::Array3::from_shape_vec((1, 1, v.len()), v.clone()).unwrap();
            let r = finite_range(&a.view(), [0, 0, 0], "t").unwrap();
            let (want, _) = sequential(&v);
            assert_eq!([r[0].to_bits(), r[1].to_bits()], want, "{name}");
        }
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut v = base.clone();
            v[997] = bad;
            let a = ndarray::Array3::from_shape_vec((1, 10, 100), v).unwrap();
            let e = finite_range(&a.view(), [2, 30, 40], "dn.tif")
                .unwrap_err()
                .to_string();
            assert!(e.contains("dn.tif") && e.contains("[2, 39, 137]"), "{e}");
        }
    }
}
