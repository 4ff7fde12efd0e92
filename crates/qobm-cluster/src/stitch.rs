//! Registration and blending of neighbouring fields into one image (`qobm cluster stitch`).
//!
//! A mosaic's fields are OME-Zarr images (as [`qobm_core::blocks::create_sink`] writes them)
//! with the stage position of each field's voxel `[0, 0]`. [`stitch_fields`] places them and
//! writes one OME-Zarr image of the whole mosaic:
//!
//! 1. **Registration** ([`register_pair`], [`phase_correlate`]): for every pair of fields
//!    whose nominal (stage) placements overlap by at least [`MIN_OVERLAP_VOX`] voxels in y
//!    and x, the overlap window of level 0 is read from both and projected along z (the mean
//!    over all planes, read [`Z_SLAB`] planes at a time: the stage moves in y and x only, so
//!    every plane has the same lateral offset, and the depth mean keeps the texture of every
//!    plane while averaging the noise down), then phase-correlated: `sin²`-windowed,
//!    normalised cross-power spectrum, integer peak refined to 1/[`UPSAMPLE`] voxel by a
//!    local upsampled DFT and a parabola through the fine samples. Shifts up to half the
//!    window are found; since a window that stays put biases the peak towards zero, the
//!    window of the second field is moved by the integer shift found and correlated again
//!    (at most [`REFINE_PASSES`] times). The confidence is `1 − second / peak`, `second`
//!    the highest correlation more than [`PEAK_EXCLUSION_VOX`] voxels from the peak
//!    (0 = ambiguous or no texture, 1 = unique). A pair below
//!    [`StitchOptions::min_confidence`] keeps its nominal offset; one whose correction
//!    exceeds [`StitchOptions::max_shift_um`] is rejected with a warning.
//! 2. **Global positions** ([`solve_positions`]): weighted least squares over the accepted
//!    pair offsets (weight = confidence), field 0 fixed at its stage position and every other
//!    field pulled weakly ([`PRIOR_WEIGHT`]) towards its own, so a field with no accepted
//!    pair keeps its stage position. Residuals are reported per pair.
//! 3. **Blending**: the mosaic grid is the bounding box (level-0 voxels) of the placed
//!    fields' footprints; it is written block by block on the `chunk_yx` grid through
//!    `create_sink` (OME-Zarr, NGFF scale in µm, pyramid; the stage position of its voxel
//!    `[0, 0]` in the `qobm` attributes as `stitch_origin_um`). Each output voxel is the
//!    feathered mean of the fields covering it, each weighted by the product over y and x of
//!    its distance (voxels) to the nearest edge of its footprint — a linear ramp across
//!    every overlap. A footprint is a field's voxels' extent, half a voxel beyond its
//!    outermost voxel centres, where the edge value is used. Fractional positions are
//!    resampled by bilinear interpolation in y and x ([`Resample::Linear`]), or rounded to
//!    the voxel ([`Resample::Nearest`]: values copied unblurred, placement off by up to ½
//!    voxel). Voxels no field covers are 0 and counted.
//!
//! Memory: per worker thread, one output block (`chunk_yx` × all planes) plus the part of
//! each field under it; blocks are computed a thread-count at a time, block row by block
//! row (a field chunk under several output blocks is decoded once for each). Progress per
//! pair and per block row through [`Job`], cancellable between groups of blocks;
//! [`StitchOptions::resume`] keeps the blocks an interrupted run of the same placement wrote.
//!
//! ```no_run
//! use qobm_cluster::stitch::{stitch_fields, FieldImage, StitchOptions};
//! use std::path::Path;
//! let store = Path::new("mosaic.zarr");
//! let fields = vec![
//!     FieldImage { name: "f0".into(), path: store.join("fields/f0"), origin_um: [0.0, 0.0] },
//!     FieldImage { name: "f1".into(), path: store.join("fields/f1"), origin_um: [0.0, 220.0] },
//! ];
//! let report = stitch_fields(&fields, &StitchOptions::for_store(store), &Default::default()).unwrap();
//! println!("{:?} voxels at {:?}, {} pairs", report.shape, report.out, report.pairs.len());
//! ```

// The crate's ClusterError holds qobm_recon::ReconError unboxed (error.rs, not this module's);
// boxing it there would make this allowance unnecessary.
#![allow(clippy::result_large_err)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::{Array2, Array3, ArrayView2, Zip};
use qobm_core::blocks::{create_sink, OutputFormat, SinkSpec};
use qobm_core::fft::{fft2_planes, Direction};
use qobm_core::progress::Job;
use qobm_core::{Grid, C32};
use rayon::prelude::*;
use zarrs::array::Array;
use zarrs::filesystem::FilesystemStore;

use crate::{ClusterError, Result};

/// Smallest overlap (level-0 voxels, in y and in x) for a pair of fields to be registered.
pub const MIN_OVERLAP_VOX: usize = 8;
/// The sub-voxel peak is sampled at 1/`UPSAMPLE` voxel around the integer peak.
pub const UPSAMPLE: usize = 20;
/// Half-width (voxels) of the square around the peak that the confidence's second peak
/// is looked for outside of.
pub const PEAK_EXCLUSION_VOX: usize = 2;
/// Weight of each field's own stage position in [`solve_positions`], relative to a pair of
/// confidence 1.
pub const PRIOR_WEIGHT: f64 = 1e-4;
/// Most correlations of one pair (each re-centred on the integer shift found before).
pub const REFINE_PASSES: usize = 3;
/// Planes read at a time for the z-projection.
pub const Z_SLAB: usize = 8;
/// Tolerance (voxels) for a position to count as inside a field.
const EDGE_EPS: f64 = 1e-6;

/// One field of the mosaic.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldImage {
    /// The field's name (from `mosaic.toml`), used in reports and errors.
    pub name: String,
    /// An OME-Zarr image (NGFF 0.5, axes z, y, x in µm, float32) as `create_sink` writes it.
    pub path: PathBuf,
    /// Stage position `[y, x]` (µm) of the field's voxel `[0, 0]`, from `mosaic.toml`.
    pub origin_um: [f64; 2],
}

/// How the fields covering one output voxel are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Blend {
    /// Weighted mean, each field's weight ramping linearly from its edges (no seams).
    Feather,
    /// Each voxel from the one field whose edges are farthest (a hard cut, for comparison).
    HardCut,
}

/// How a field's fractional position is applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resample {
    /// Bilinear interpolation in y and x at the exact position.
    Linear,
    /// The position rounded to the nearest voxel; values copied unchanged.
    Nearest,
}

/// What [`stitch_fields`] does.
#[derive(Debug, Clone, PartialEq)]
pub struct StitchOptions {
    /// Refine the stage positions by phase correlation of the overlaps; `false` places every
    /// field at its stage position.
    pub refine: bool,
    /// Largest correction (µm, Euclidean in y, x) of a pair's stage offset that is accepted;
    /// a pair measuring more is rejected with a warning and keeps its nominal offset.
    pub max_shift_um: f64,
    /// Pairs whose correlation confidence (0..1, see the module doc) is below this keep their
    /// nominal offset.
    pub min_confidence: f64,
    /// The mosaic image written (`STORE.zarr/mosaic` from [`StitchOptions::for_store`]).
    pub out: PathBuf,
    /// Lateral chunk `[y, x]` (voxels) of the mosaic's level 0; blocks are written on it.
    pub chunk_yx: [usize; 2],
    /// Keep the blocks an interrupted run with the same placement already wrote.
    pub resume: bool,
    /// How overlapping fields are combined.
    pub blend: Blend,
    /// How fractional positions are applied.
    pub resample: Resample,
}

impl StitchOptions {
    /// The defaults, writing `store/mosaic`: refine, 20 µm largest correction, confidence
    /// 0.3, 256 × 256 chunks, feathered, linear resampling, no resume.
    ///
    /// ```
    /// let o = qobm_cluster::stitch::StitchOptions::for_store(std::path::Path::new("m.zarr"));
    /// assert_eq!(o.out, std::path::Path::new("m.zarr/mosaic"));
    /// assert!(o.refine);
    /// ```
    pub fn for_store(store: &Path) -> StitchOptions {
        StitchOptions {
            refine: true,
            max_shift_um: 20.0,
            min_confidence: 0.3,
            out: store.join("mosaic"),
            chunk_yx: [256, 256],
            resume: false,
            blend: Blend::Feather,
            resample: Resample::Linear,
        }
    }
}

/// The outcome of correlating one pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairStatus {
    /// The measured offset is used.
    Accepted,
    /// Confidence below [`StitchOptions::min_confidence`]: the nominal offset is kept.
    LowConfidence,
    /// Correction beyond [`StitchOptions::max_shift_um`]: rejected, the nominal offset kept.
    BeyondMaxShift,
}

/// The registration of two overlapping fields. Offsets are of field `b`'s voxel `[0, 0]`
/// from field `a`'s, in level-0 voxels `[y, x]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PairShift {
    /// Index of the first field (in the list given).
    pub a: usize,
    /// Index of the second field.
    pub b: usize,
    /// The offset from the stage positions (voxels).
    pub nominal_vox: [f64; 2],
    /// The offset the correlation measured (voxels), whatever its status.
    pub measured_vox: [f64; 2],
    /// The correlated window `[y, x]` (voxels).
    pub overlap_vox: [usize; 2],
    /// Peak uniqueness in 0..1 (see the module doc).
    pub confidence: f64,
    /// Whether the measured offset is used.
    pub status: PairStatus,
    /// After [`stitch_fields`]: the placed offset minus the used one, Euclidean (voxels).
    pub residual_vox: Option<f64>,
}

impl PairShift {
    /// The offset the global solve uses: measured when accepted, else nominal (voxels).
    pub fn used_vox(&self) -> [f64; 2] {
        match self.status {
            PairStatus::Accepted => self.measured_vox,
            _ => self.nominal_vox,
        }
    }

    /// The measured correction of the nominal offset (voxels).
    pub fn correction_vox(&self) -> [f64; 2] {
        [
            self.measured_vox[0] - self.nominal_vox[0],
            self.measured_vox[1] - self.nominal_vox[1],
        ]
    }
}

/// What [`stitch_fields`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct StitchReport {
    /// The mosaic image written.
    pub out: PathBuf,
    /// The mosaic's level-0 shape `[z, y, x]` (voxels).
    pub shape: [usize; 3],
    /// Voxel size `[z, y, x]` (µm), the fields'.
    pub voxel_um: [f64; 3],
    /// Stage position `[y, x]` (µm) of the mosaic's voxel `[0, 0]`.
    pub origin_um: [f64; 2],
    /// Per field: the placed stage position `[y, x]` (µm) of its voxel `[0, 0]`.
    pub positions_um: Vec<[f64; 2]>,
    /// Every registered pair, with its residual.
    pub pairs: Vec<PairShift>,
    /// Voxels of the mosaic no field covers (written as 0).
    pub uncovered_voxels: u64,
    /// Blocks computed and written by this run.
    pub blocks_written: usize,
    /// Blocks kept from an interrupted run ([`StitchOptions::resume`]).
    pub blocks_resumed: usize,
}

/// The result of [`phase_correlate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correlation {
    /// The shift `s` (voxels `[y, x]`) with `b[u] ≈ a[u + s]`.
    pub shift_vox: [f64; 2],
    /// Peak uniqueness in 0..1: `1 - second / peak`.
    pub confidence: f64,
}

/// A field opened for reading.
struct OpenField {
    name: String,
    path: PathBuf,
    array: Array<FilesystemStore>,
    /// Level-0 shape `[z, y, x]`.
    shape: [usize; 3],
    voxel_um: [f64; 3],
    /// Stage position in voxels `[y, x]`.
    nominal_vox: [f64; 2],
}

fn invalid(path: &Path, reason: impl Into<String>) -> ClusterError {
    ClusterError::Invalid {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl OpenField {
    fn open(f: &FieldImage) -> Result<OpenField> {
        let bad = |r: String| invalid(&f.path, format!("field {:?}: {r}", f.name));
        if !f.path.is_dir() {
            return Err(bad("no OME-Zarr image here".into()));
        }
        if !f.origin_um.iter().all(|v| v.is_finite()) {
            return Err(bad(format!(
                "stage position {:?} µm is not finite",
                f.origin_um
            )));
        }
        let info = qobm_core::sink::zarr::read_info(&f.path).map_err(|e| bad(e.to_string()))?;
        if info.axes != ["z", "y", "x"] {
            return Err(bad(format!("axes {:?}, expected z, y, x", info.axes)));
        }
        let l0 = info
            .levels
            .first()
            .ok_or_else(|| bad("no multiscale level".into()))?;
        if l0.data_type != "float32" || l0.shape.len() != 3 || l0.scale.len() != 3 {
            return Err(bad(format!(
                "level 0 is {} of shape {:?}, expected a float32 z, y, x volume",
                l0.data_type, l0.shape
            )));
        }
        let voxel_um = [l0.scale[0], l0.scale[1], l0.scale[2]];
        if !voxel_um.iter().all(|&v| v.is_finite() && v > 0.0) {
            return Err(bad(format!("voxel size {voxel_um:?} µm")));
        }
        let shape = [
            l0.shape[0] as usize,
            l0.shape[1] as usize,
            l0.shape[2] as usize,
        ];
        if shape.contains(&0) {
            return Err(bad(format!("empty level 0 {shape:?}")));
        }
        let store = Arc::new(FilesystemStore::new(&f.path).map_err(|e| bad(format!("{e}")))?);
        let array = Array::open(store, &format!("/{}", l0.path))
            .map_err(|e| bad(format!("level {:?}: {e}", l0.path)))?;
        Ok(OpenField {
            name: f.name.clone(),
            path: f.path.clone(),
            array,
            shape,
            voxel_um,
            nominal_vox: [f.origin_um[0] / voxel_um[1], f.origin_um[1] / voxel_um[2]],
        })
    }

    /// Level 0 rows `y`, columns `x`, planes `z` as `[z, y, x]`. Allocates.
    fn read(
        &self,
        z: std::ops::Range<usize>,
        y: std::ops::Range<usize>,
        x: std::ops::Range<usize>,
    ) -> Result<Array3<f32>> {
        let dims = (z.len(), y.len(), x.len());
        let sub = [
            z.start as u64..z.end as u64,
            y.start as u64..y.end as u64,
            x.start as u64..x.end as u64,
        ];
        let v: Vec<f32> = self
            .array
            .retrieve_array_subset(&sub)
            .map_err(|e| invalid(&self.path, format!("field {:?}: zarr: {e}", self.name)))?;
        let a = Array3::from_shape_vec(dims, v).map_err(|e| {
            invalid(
                &self.path,
                format!("field {:?}: zarr subset: {e}", self.name),
            )
        })?;
        if let Some(((zz, yy, xx), v)) = a.indexed_iter().find(|(_, v)| !v.is_finite()) {
            return Err(invalid(
                &self.path,
                format!(
                    "field {:?}: voxel [{}, {}, {}] is {v}",
                    self.name,
                    z.start + zz,
                    y.start + yy,
                    x.start + xx
                ),
            ));
        }
        Ok(a)
    }

    /// The mean over all planes of rows `y`, columns `x`, read [`Z_SLAB`] planes at a time.
    fn projection(
        &self,
        y: std::ops::Range<usize>,
        x: std::ops::Range<usize>,
    ) -> Result<Array2<f64>> {
        let nz = self.shape[0];
        let mut acc = Array2::<f64>::zeros((y.len(), x.len()));
        for z0 in (0..nz).step_by(Z_SLAB) {
            let slab = self.read(z0..(z0 + Z_SLAB).min(nz), y.clone(), x.clone())?;
            for plane in slab.outer_iter() {
                Zip::from(&mut acc)
                    .and(&plane)
                    .for_each(|a, &v| *a += v as f64);
            }
        }
        acc /= nz as f64;
        Ok(acc)
    }
}

/// Opens and checks every field: same voxel size and depth as the first, readable level 0.
fn open_fields(fields: &[FieldImage], out: &Path) -> Result<Vec<OpenField>> {
    if fields.is_empty() {
        return Err(invalid(
            out,
            "no fields to stitch (the field list is empty)",
        ));
    }
    let open: Vec<OpenField> = fields.iter().map(OpenField::open).collect::<Result<_>>()?;
    let first = &open[0];
    for f in &open[1..] {
        let same_voxel =
            (0..3).all(|a| (f.voxel_um[a] - first.voxel_um[a]).abs() <= 1e-9 * first.voxel_um[a]);
        if !same_voxel {
            return Err(invalid(
                &f.path,
                format!(
                    "field {:?}: voxel size {:?} µm differs from field {:?}'s {:?} µm",
                    f.name, f.voxel_um, first.name, first.voxel_um
                ),
            ));
        }
        if f.shape[0] != first.shape[0] {
            return Err(invalid(
                &f.path,
                format!(
                    "field {:?}: {} planes, field {:?} has {}",
                    f.name, f.shape[0], first.name, first.shape[0]
                ),
            ));
        }
    }
    Ok(open)
}

/// The overlap window of `b` in `a`'s frame for the rounded nominal offset `rd`: rows and
/// columns of `a` (`b`'s are these minus `rd`), or `None` under [`MIN_OVERLAP_VOX`].
fn overlap_window(
    a: &OpenField,
    b: &OpenField,
    rd: [i64; 2],
) -> Option<[std::ops::Range<usize>; 2]> {
    let axis = |k: usize| {
        let (na, nb) = (a.shape[k + 1] as i64, b.shape[k + 1] as i64);
        let lo = rd[k].max(0);
        let hi = (rd[k] + nb).min(na);
        (hi - lo >= MIN_OVERLAP_VOX as i64).then_some(lo as usize..hi as usize)
    };
    Some([axis(0)?, axis(1)?])
}

fn shift_range(r: &std::ops::Range<usize>, d: i64) -> std::ops::Range<usize> {
    (r.start as i64 - d) as usize..(r.end as i64 - d) as usize
}

fn register_open(
    fa: &OpenField,
    fb: &OpenField,
    ia: usize,
    ib: usize,
    opts: &StitchOptions,
) -> Result<Option<PairShift>> {
    let nominal = [
        fb.nominal_vox[0] - fa.nominal_vox[0],
        fb.nominal_vox[1] - fa.nominal_vox[1],
    ];
    let mut rd = [nominal[0].round() as i64, nominal[1].round() as i64];
    let Some(mut win) = overlap_window(fa, fb, rd) else {
        return Ok(None);
    };
    // The window stays put while the content shifts, which biases the peak towards 0 in
    // proportion to the shift: re-correlate on the window moved by the integer part found
    // until the remaining shift is under half a voxel.
    let mut pass = 0;
    let (c, measured) = loop {
        let [wy, wx] = win.clone();
        let pa = fa.projection(wy.clone(), wx.clone())?;
        let pb = fb.projection(shift_range(&wy, rd[0]), shift_range(&wx, rd[1]))?;
        let c = phase_correlate(pa.view(), pb.view())?;
        let measured = [rd[0] as f64 + c.shift_vox[0], rd[1] as f64 + c.shift_vox[1]];
        pass += 1;
        let step = c.shift_vox.map(|v| v.round() as i64);
        if step == [0, 0] || pass == REFINE_PASSES || c.confidence < opts.min_confidence {
            break (c, measured);
        }
        let next = [rd[0] + step[0], rd[1] + step[1]];
        match overlap_window(fa, fb, next) {
            Some(w) => {
                rd = next;
                win = w;
            }
            None => break (c, measured),
        }
    };
    let [wy, wx] = win;
    let mut pair = PairShift {
        a: ia,
        b: ib,
        nominal_vox: nominal,
        measured_vox: measured,
        overlap_vox: [wy.len(), wx.len()],
        confidence: c.confidence,
        status: PairStatus::Accepted,
        residual_vox: None,
    };
    let [cy, cx] = pair.correction_vox();
    let correction_um = (cy * fa.voxel_um[1]).hypot(cx * fa.voxel_um[2]);
    if c.confidence < opts.min_confidence {
        pair.status = PairStatus::LowConfidence;
        tracing::info!(a = %fa.name, b = %fb.name, confidence = c.confidence, "low-confidence overlap: nominal offset kept");
    } else if correction_um > opts.max_shift_um {
        pair.status = PairStatus::BeyondMaxShift;
        tracing::warn!(a = %fa.name, b = %fb.name, correction_um, max_shift_um = opts.max_shift_um, "overlap shift beyond the largest accepted: rejected, nominal offset kept");
    }
    Ok(Some(pair))
}

/// Registers fields `a` and `b` (indices `ia`, `ib` in the report) by phase correlation of
/// their nominal overlap's z-projection; `None` when their stage placements overlap by
/// less than [`MIN_OVERLAP_VOX`] voxels. Errors name the field that cannot be read or does
/// not match the other's voxel size or depth.
pub fn register_pair(
    a: &FieldImage,
    b: &FieldImage,
    ia: usize,
    ib: usize,
    opts: &StitchOptions,
) -> Result<Option<PairShift>> {
    let open = open_fields(&[a.clone(), b.clone()], &opts.out)?;
    register_open(&open[0], &open[1], ia, ib, opts)
}

/// `sin²` window of length `n` (never 0 on a sample).
fn hann(n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| {
            (std::f64::consts::PI * (i as f64 + 0.5) / n as f64)
                .sin()
                .powi(2)
        })
        .collect()
}

/// Signed frequency index of bin `k` of `n`.
fn signed(k: usize, n: usize) -> f64 {
    if k > n / 2 {
        k as f64 - n as f64
    } else {
        k as f64
    }
}

/// Phase correlation of two images of the same shape (at least 4 × 4): the shift `s`
/// (voxels) with `b[u] ≈ a[u + s]`, |s| below half the size on each axis, to about
/// 1/[`UPSAMPLE`] voxel or better, and the peak's confidence. Each image's mean is removed
/// and a `sin²` window applied; the cross-power spectrum is normalised to unit magnitude
/// (bins below 1e-6 of the largest magnitude are dropped). Allocates a few copies.
pub fn phase_correlate(a: ArrayView2<'_, f64>, b: ArrayView2<'_, f64>) -> Result<Correlation> {
    let (ny, nx) = a.dim();
    if b.dim() != a.dim() || ny < 4 || nx < 4 {
        return Err(invalid(
            Path::new(""),
            format!(
                "phase correlation of shapes {:?} and {:?}: need equal shapes of at least 4 x 4",
                a.dim(),
                b.dim()
            ),
        ));
    }
    let (wy, wx) = (hann(ny), hann(nx));
    let prep = |m: ArrayView2<'_, f64>| {
        let mean = m.mean().unwrap_or(0.0);
        Array3::from_shape_fn((1, ny, nx), |(_, y, x)| {
            C32::new(((m[[y, x]] - mean) * wy[y] * wx[x]) as f32, 0.0)
        })
    };
    let (mut fa, mut fb) = (prep(a), prep(b));
    fft2_planes(&mut fa, Direction::Forward);
    fft2_planes(&mut fb, Direction::Forward);
    let mut r = Array2::<C32>::zeros((ny, nx));
    Zip::from(&mut r)
        .and(&fa.index_axis(ndarray::Axis(0), 0))
        .and(&fb.index_axis(ndarray::Axis(0), 0))
        .for_each(|r, &p, &q| *r = p * q.conj());
    let top = r.iter().map(|c| c.norm()).fold(0.0f32, f32::max);
    r.mapv_inplace(|c| {
        let m = c.norm();
        if top > 0.0 && m > 1e-6 * top {
            c / m
        } else {
            C32::new(0.0, 0.0)
        }
    });
    let mut surf = r.clone().insert_axis(ndarray::Axis(0));
    fft2_planes(&mut surf, Direction::Inverse);
    let surf = surf.index_axis(ndarray::Axis(0), 0).mapv(|c| c.re as f64);
    let ((iy, ix), peak) =
        surf.indexed_iter()
            .fold(((0, 0), f64::NEG_INFINITY), |best, (i, &v)| {
                if v > best.1 {
                    (i, v)
                } else {
                    best
                }
            });
    let wrap = |d: usize, n: usize| d.min(n - d);
    let second = surf
        .indexed_iter()
        .filter(|((y, x), _)| {
            wrap(y.abs_diff(iy), ny) > PEAK_EXCLUSION_VOX
                || wrap(x.abs_diff(ix), nx) > PEAK_EXCLUSION_VOX
        })
        .map(|(_, &v)| v)
        .fold(0.0f64, f64::max);
    let confidence = if peak > 0.0 {
        (1.0 - second / peak).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let coarse = [signed(iy, ny), signed(ix, nx)];
    let shift_vox = if peak > 0.0 {
        upsampled_peak(&r, coarse)
    } else {
        coarse
    };
    Ok(Correlation {
        shift_vox,
        confidence,
    })
}

/// The maximum of the inverse DFT of `r` (evaluated at fractional positions, frequencies
/// signed) within ±1 voxel of `coarse`, sampled at 1/[`UPSAMPLE`] voxel and refined by a
/// parabola through the best sample and its neighbours on each axis. Separable: costs
/// `(2·UPSAMPLE + 1) · (ny·nx + (2·UPSAMPLE + 1)·ny)` complex products.
fn upsampled_peak(r: &Array2<C32>, coarse: [f64; 2]) -> [f64; 2] {
    let (ny, nx) = r.dim();
    let m = 2 * UPSAMPLE + 1;
    let offs: Vec<f64> = (0..m)
        .map(|i| (i as f64 - UPSAMPLE as f64) / UPSAMPLE as f64)
        .collect();
    let tau = 2.0 * std::f64::consts::PI;
    // Kernels e^{+2πi k t / n} for the fine positions t = coarse + off.
    let kern = |n: usize, c: f64| {
        Array2::from_shape_fn((m, n), |(i, k)| {
            let ph = tau * signed(k, n) * (c + offs[i]) / n as f64;
            num_complex::Complex::<f64>::new(ph.cos(), ph.sin())
        })
    };
    let (ky, kx) = (kern(ny, coarse[0]), kern(nx, coarse[1]));
    // t[y, j] = Σ_kx r[y, kx] · kx[j, kx]
    let r64 = r.mapv(|c| num_complex::Complex::<f64>::new(c.re as f64, c.im as f64));
    let t = r64.dot(&kx.t());
    // c[i, j] = Σ_ky ky[i, ky] · t[ky, j]
    let c = ky.dot(&t).mapv(|v| v.re);
    let ((bi, bj), _) = c
        .indexed_iter()
        .fold(((0, 0), f64::NEG_INFINITY), |best, (i, &v)| {
            if v > best.1 {
                (i, v)
            } else {
                best
            }
        });
    let para = |l: f64, c0: f64, r: f64| {
        let den = l - 2.0 * c0 + r;
        if den < 0.0 {
            (0.5 * (l - r) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let dy = if bi > 0 && bi + 1 < m {
        para(c[[bi - 1, bj]], c[[bi, bj]], c[[bi + 1, bj]])
    } else {
        0.0
    };
    let dx = if bj > 0 && bj + 1 < m {
        para(c[[bi, bj - 1]], c[[bi, bj]], c[[bi, bj + 1]])
    } else {
        0.0
    };
    let step = 1.0 / UPSAMPLE as f64;
    [
        coarse[0] + offs[bi] + dy * step,
        coarse[1] + offs[bj] + dx * step,
    ]
}

/// Global positions (voxels `[y, x]`, per field) from the stage positions `nominal_vox`
/// and the pair offsets: weighted least squares of `p[b] - p[a] = used_vox` over the
/// accepted pairs (weight = confidence) plus [`PRIOR_WEIGHT`] · |p[i] - nominal[i]|² for
/// every field, field 0 fixed at its stage position (Cholesky of the normal equations,
/// dense: fine for a few thousand fields). Errors on a pair naming a field out of range.
pub fn solve_positions(nominal_vox: &[[f64; 2]], pairs: &[PairShift]) -> Result<Vec<[f64; 2]>> {
    let n = nominal_vox.len();
    if n == 0 {
        return Err(invalid(Path::new(""), "no fields to place"));
    }
    if let Some(p) = pairs.iter().find(|p| p.a >= n || p.b >= n || p.a == p.b) {
        return Err(invalid(
            Path::new(""),
            format!(
                "pair ({}, {}) does not name two of the {n} fields",
                p.a, p.b
            ),
        ));
    }
    let mut out = nominal_vox.to_vec();
    if n == 1 {
        return Ok(out);
    }
    let m = n - 1; // unknowns: fields 1..n
    let mut mat = nalgebra::DMatrix::<f64>::zeros(m, m);
    let mut rhs = nalgebra::DMatrix::<f64>::zeros(m, 2);
    for i in 1..n {
        mat[(i - 1, i - 1)] += PRIOR_WEIGHT;
        for ax in 0..2 {
            rhs[(i - 1, ax)] += PRIOR_WEIGHT * nominal_vox[i][ax];
        }
    }
    for p in pairs.iter().filter(|p| p.status == PairStatus::Accepted) {
        let w = p.confidence.max(0.0);
        let t = p.used_vox();
        // Residual p_b - p_a - t; field 0 is a constant.
        for (f, sign) in [(p.a, -1.0), (p.b, 1.0)] {
            if f == 0 {
                continue;
            }
            for (g, sign2) in [(p.a, -1.0), (p.b, 1.0)] {
                if g != 0 {
                    mat[(f - 1, g - 1)] += w * sign * sign2;
                }
            }
            for ax in 0..2 {
                // Move the known terms (t, and p_0 when in the pair) to the right.
                let mut known = t[ax];
                if p.a == 0 {
                    known += nominal_vox[0][ax];
                }
                if p.b == 0 {
                    known -= nominal_vox[0][ax];
                }
                rhs[(f - 1, ax)] += w * sign * known;
            }
        }
    }
    let chol = nalgebra::Cholesky::new(mat).ok_or_else(|| {
        invalid(
            Path::new(""),
            "the normal equations of the placement are not positive definite (non-finite \
             confidence or offset?)",
        )
    })?;
    let sol = chol.solve(&rhs);
    for i in 1..n {
        out[i] = [sol[(i - 1, 0)], sol[(i - 1, 1)]];
    }
    if out.iter().flatten().any(|v| !v.is_finite()) {
        return Err(invalid(Path::new(""), "the placement is not finite"));
    }
    Ok(out)
}

/// One axis of a field's contribution to one output index: the lower source index (in the
/// loaded region), the interpolation fraction towards the next and the edge ramp weight.
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    frac: f32,
    ramp: f64,
}

/// The tap of output global coordinate `g` for a field placed at `pos` with `n` samples,
/// the loaded region starting at sample `start`; `None` outside the field's footprint
/// `[pos − ½, pos + n − ½)` (its voxels' extent). Within half a voxel beyond the outermost
/// voxel centres the edge value is used, so sub-voxel placements leave no uncovered sliver
/// at the mosaic's border. The ramp is the distance (voxels) to the footprint's edge.
fn tap(g: f64, pos: f64, n: usize, start: usize) -> Option<Tap> {
    let u = g - pos;
    let last = (n - 1) as f64;
    if u < -0.5 - EDGE_EPS || u >= last + 0.5 - EDGE_EPS {
        return None;
    }
    let ramp = (u + 0.5).min(last + 0.5 - u).max(EDGE_EPS);
    let u = u.clamp(0.0, last);
    let i0 = (u.floor() as usize).min(n.saturating_sub(2));
    let i1 = (i0 + 1).min(n - 1);
    Some(Tap {
        i0: i0 - start,
        i1: i1 - start,
        frac: (u - i0 as f64) as f32,
        ramp,
    })
}

/// The samples of a field (placed at `pos` with `n` samples on one axis) needed for the
/// global voxels `g0..g1` of that axis (see [`tap`]).
fn span_needed(g0: f64, g1: f64, pos: f64, n: usize) -> Option<std::ops::Range<usize>> {
    let lo = (g0 - pos - 0.5 - EDGE_EPS).floor().max(0.0);
    let hi = ((g1 - 1.0 - pos + EDGE_EPS).floor() + 2.0).min(n as f64);
    (hi > lo).then_some(lo as usize..hi as usize)
}

/// A field's part loaded for one output block.
struct Loaded<'a> {
    field: &'a OpenField,
    pos: [f64; 2],
    /// The loaded part's first sample `[y, x]` in the field.
    start: [usize; 2],
    data: Array3<f32>,
}

/// Reads, from every field that covers the output block at `at` (`[y, x]` in the mosaic
/// whose voxel `[0, 0]` is global voxel `origin`) of lateral size `size`, the part it needs.
fn load_for_block<'a>(
    open: &'a [OpenField],
    pos: &[[f64; 2]],
    origin: [f64; 2],
    at: [usize; 2],
    size: [usize; 2],
) -> Result<Vec<Loaded<'a>>> {
    let mut loaded = Vec::new();
    for (f, p) in open.iter().zip(pos) {
        let span = |k: usize| {
            let g0 = origin[k] + at[k] as f64;
            span_needed(g0, g0 + size[k] as f64, p[k], f.shape[k + 1])
        };
        if let (Some(ry), Some(rx)) = (span(0), span(1)) {
            loaded.push(Loaded {
                field: f,
                pos: *p,
                start: [ry.start, rx.start],
                data: f.read(0..f.shape[0], ry, rx)?,
            });
        }
    }
    Ok(loaded)
}

/// Computes one output block: rows `y0..y0+by`, columns `x0..x0+bx` of the mosaic whose
/// voxel `[0, 0]` is at global voxel `origin`. Returns the block and its uncovered voxels.
fn blend_block(
    loaded: &[Loaded<'_>],
    origin: [f64; 2],
    y0: usize,
    x0: usize,
    [nz, by, bx]: [usize; 3],
    blend: Blend,
) -> (Array3<f32>, u64) {
    struct Contrib<'b> {
        l: &'b Loaded<'b>,
        ys: Vec<Option<Tap>>,
        xs: Vec<Option<Tap>>,
        w: Array2<f64>,
    }
    let mut cs: Vec<Contrib<'_>> = Vec::new();
    for l in loaded {
        let [_, ny, nx] = l.field.shape;
        let ys: Vec<_> = (0..by)
            .map(|y| tap(origin[0] + (y0 + y) as f64, l.pos[0], ny, l.start[0]))
            .collect();
        let xs: Vec<_> = (0..bx)
            .map(|x| tap(origin[1] + (x0 + x) as f64, l.pos[1], nx, l.start[1]))
            .collect();
        if ys.iter().all(Option::is_none) || xs.iter().all(Option::is_none) {
            continue;
        }
        let w = Array2::from_shape_fn((by, bx), |(y, x)| match (ys[y], xs[x]) {
            (Some(a), Some(b)) => a.ramp * b.ramp,
            _ => 0.0,
        });
        cs.push(Contrib { l, ys, xs, w });
    }
    // Normalise the weights (feather) or keep only the largest (hard cut).
    let mut uncovered = 0u64;
    for y in 0..by {
        for x in 0..bx {
            let total: f64 = cs.iter().map(|c| c.w[[y, x]]).sum();
            if total <= 0.0 {
                uncovered += nz as u64;
                continue;
            }
            match blend {
                Blend::Feather => cs.iter_mut().for_each(|c| c.w[[y, x]] /= total),
                Blend::HardCut => {
                    let best = cs
                        .iter()
                        .enumerate()
                        .fold((0, f64::NEG_INFINITY), |b, (i, c)| {
                            if c.w[[y, x]] > b.1 {
                                (i, c.w[[y, x]])
                            } else {
                                b
                            }
                        })
                        .0;
                    for (i, c) in cs.iter_mut().enumerate() {
                        c.w[[y, x]] = if i == best { 1.0 } else { 0.0 };
                    }
                }
            }
        }
    }
    let mut out = Array3::<f32>::zeros((nz, by, bx));
    for c in &cs {
        let d = &c.l.data;
        for z in 0..nz {
            let plane = d.index_axis(ndarray::Axis(0), z);
            for (y, ty) in c.ys.iter().enumerate() {
                let Some(ty) = ty else { continue };
                let (r0, r1) = (plane.row(ty.i0), plane.row(ty.i1));
                for (x, tx) in c.xs.iter().enumerate() {
                    let w = c.w[[y, x]] as f32;
                    let Some(tx) = tx.filter(|_| w > 0.0) else {
                        continue;
                    };
                    let lo = r0[tx.i0] + tx.frac * (r0[tx.i1] - r0[tx.i0]);
                    let hi = r1[tx.i0] + tx.frac * (r1[tx.i1] - r1[tx.i0]);
                    out[[z, y, x]] += w * (lo + ty.frac * (hi - lo));
                }
            }
        }
    }
    (out, uncovered)
}

/// The mosaic's extent on one axis: first and one-past-last global voxel whose centre lies
/// in some field's footprint (see [`tap`]).
fn extent(pos: &[[f64; 2]], fields: &[OpenField], ax: usize) -> (i64, i64) {
    let lo = pos
        .iter()
        .map(|p| (p[ax] - 0.5 - EDGE_EPS).ceil() as i64)
        .min()
        .unwrap_or(0);
    let hi = pos
        .iter()
        .zip(fields)
        .map(|(p, f)| (p[ax] + f.shape[ax + 1] as f64 - 0.5 - EDGE_EPS).ceil() as i64)
        .max()
        .unwrap_or(0);
    (lo, hi)
}

/// Registers the overlapping pairs of `fields` (when `opts.refine`), solves their positions
/// and writes the feathered mosaic to `opts.out` (see the module doc). Errors name the
/// field at fault (missing or unreadable image, voxel size or depth unlike the first
/// field's) or the output; an empty list is an error.
pub fn stitch_fields(
    fields: &[FieldImage],
    opts: &StitchOptions,
    job: &Job,
) -> Result<StitchReport> {
    if !(opts.max_shift_um.is_finite() && opts.max_shift_um >= 0.0) {
        return Err(invalid(
            &opts.out,
            format!("max_shift_um = {} must be ≥ 0", opts.max_shift_um),
        ));
    }
    if !(0.0..=1.0).contains(&opts.min_confidence) {
        return Err(invalid(
            &opts.out,
            format!("min_confidence = {} must be in 0..=1", opts.min_confidence),
        ));
    }
    let open = open_fields(fields, &opts.out)?;
    let voxel_um = open[0].voxel_um;
    let nz = open[0].shape[0];
    let nominal: Vec<[f64; 2]> = open.iter().map(|f| f.nominal_vox).collect();

    let mut pairs = Vec::new();
    if opts.refine {
        let cand: Vec<(usize, usize)> = (0..open.len())
            .flat_map(|a| (a + 1..open.len()).map(move |b| (a, b)))
            .filter(|&(a, b)| {
                let d = [0, 1].map(|k| (nominal[b][k] - nominal[a][k]).round() as i64);
                overlap_window(&open[a], &open[b], d).is_some()
            })
            .collect();
        job.start("stitch: register overlaps", cand.len() as u64);
        pairs = cand
            .par_iter()
            .map(|&(a, b)| {
                job.check()?;
                let p = register_open(&open[a], &open[b], a, b, opts)?;
                job.inc(1);
                Ok(p)
            })
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .flatten()
            .collect();
        job.finish();
    }
    let mut pos = solve_positions(&nominal, &pairs)?;
    for p in &mut pairs {
        if p.status == PairStatus::Accepted {
            let t = p.used_vox();
            let r = [0, 1].map(|k| pos[p.b][k] - pos[p.a][k] - t[k]);
            p.residual_vox = Some(r[0].hypot(r[1]));
        }
    }
    if opts.resample == Resample::Nearest {
        pos.iter_mut()
            .for_each(|p| *p = [p[0].round(), p[1].round()]);
    }

    let (y_lo, y_hi) = extent(&pos, &open, 0);
    let (x_lo, x_hi) = extent(&pos, &open, 1);
    let (ny, nx) = ((y_hi - y_lo) as usize, (x_hi - x_lo) as usize);
    let origin = [y_lo as f64, x_lo as f64];
    let origin_um = [origin[0] * voxel_um[1], origin[1] * voxel_um[2]];
    let grid = Grid::new([nz, ny, nx], voxel_um)?;
    let chunk_yx = [opts.chunk_yx[0].min(ny), opts.chunk_yx[1].min(nx)];
    let placement: Vec<String> = open
        .iter()
        .zip(&pos)
        .map(|(f, p)| format!("{}@[{:.6},{:.6}]", f.name, p[0], p[1]))
        .collect();
    let mut meta = BTreeMap::new();
    meta.insert("stitch_origin_um".into(), format!("{origin_um:?}"));
    meta.insert("stitch_placement_vox".into(), placement.join(" "));
    meta.insert("stitch_blend".into(), format!("{:?}", opts.blend));
    let spec = SinkSpec {
        path: opts.out.clone(),
        grid,
        format: OutputFormat::OmeZarr,
        chunk_yx,
        resume: opts.resume,
        meta,
    };
    let mut sink = create_sink(&spec)?;

    let rows: Vec<usize> = (0..ny).step_by(chunk_yx[0]).collect();
    job.start("stitch: blend", rows.len() as u64);
    let (mut uncovered, mut written, mut resumed) = (0u64, 0usize, 0usize);
    for &y0 in &rows {
        job.check()?;
        let by = chunk_yx[0].min(ny - y0);
        let cols: Vec<usize> = (0..nx).step_by(chunk_yx[1]).collect();
        let mut todo = Vec::new();
        for &x0 in &cols {
            let bx = chunk_yx[1].min(nx - x0);
            if sink.has_block([0, y0, x0], [nz, by, bx])? {
                resumed += 1;
            } else {
                todo.push((x0, bx));
            }
        }
        // A few blocks at a time, one per thread, each reading only what it covers.
        for group in todo.chunks(rayon::current_num_threads().max(1)) {
            job.check()?;
            let blocks: Vec<(usize, Array3<f32>, u64)> = group
                .par_iter()
                .map(|&(x0, bx)| {
                    let loaded = load_for_block(&open, &pos, origin, [y0, x0], [by, bx])?;
                    let (b, u) = blend_block(&loaded, origin, y0, x0, [nz, by, bx], opts.blend);
                    Ok((x0, b, u))
                })
                .collect::<Result<_>>()?;
            for (x0, b, u) in blocks {
                sink.write_block([0, y0, x0], b.view())?;
                uncovered += u;
                written += 1;
            }
        }
        job.inc(1);
    }
    job.finish();
    sink.finish()?;
    let bad = pairs
        .iter()
        .filter(|p| p.status != PairStatus::Accepted)
        .count();
    tracing::info!(out = %opts.out.display(), shape = ?[nz, ny, nx], pairs = pairs.len(), not_accepted = bad, uncovered, "mosaic stitched");
    Ok(StitchReport {
        out: opts.out.clone(),
        shape: [nz, ny, nx],
        voxel_um,
        origin_um,
        positions_um: pos
            .iter()
            .map(|p| [p[0] * voxel_um[1], p[1] * voxel_um[2]])
            .collect(),
        pairs,
        uncovered_voxels: uncovered,
        blocks_written: written,
        blocks_resumed: resumed,
    })
}

/// The seam metric of a mosaic plane (used by the tests and for diagnostics): the mean
/// |difference| between neighbouring voxels whose `owner` differs, over the mean
/// |difference| between neighbours with the same owner (y and x neighbours). ≈ 1 when the
/// borders between owners are invisible; `None` when either set is empty.
pub fn seam_metric(plane: ArrayView2<'_, f32>, owner: ArrayView2<'_, usize>) -> Option<f64> {
    let (mut across, mut na, mut within, mut nw) = (0.0f64, 0u64, 0.0f64, 0u64);
    let (ny, nx) = plane.dim();
    for y in 0..ny {
        for x in 0..nx {
            for (yy, xx) in [(y + 1, x), (y, x + 1)] {
                if yy >= ny || xx >= nx {
                    continue;
                }
                let j = (plane[[y, x]] - plane[[yy, xx]]).abs() as f64;
                if owner[[y, x]] != owner[[yy, xx]] {
                    across += j;
                    na += 1;
                } else {
                    within += j;
                    nw += 1;
                }
            }
        }
    }
    (na > 0 && nw > 0 && within > 0.0).then(|| (across / na as f64) / (within / nw as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::s;

    /// 150 random Gaussian beads (σ 1.5–3 voxels), shifted by `s`: a broadband texture.
    fn texture(ny: usize, nx: usize, s: [f64; 2]) -> Array2<f64> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
        let beads: Vec<[f64; 4]> = (0..150)
            .map(|_| {
                [
                    rng.gen_range(-10.0..ny as f64 + 10.0),
                    rng.gen_range(-10.0..nx as f64 + 10.0),
                    rng.gen_range(1.5..3.0),
                    rng.gen_range(0.5..1.0),
                ]
            })
            .collect();
        Array2::from_shape_fn((ny, nx), |(y, x)| {
            let (y, x) = (y as f64 + s[0], x as f64 + s[1]);
            beads
                .iter()
                .map(|b| {
                    b[3] * (-((y - b[0]).powi(2) + (x - b[1]).powi(2)) / (2.0 * b[2] * b[2])).exp()
                })
                .sum()
        })
    }

    #[test]
    fn phase_correlation_finds_integer_and_fractional_shifts() {
        for s in [[0.0, 0.0], [0.4, -0.45], [-0.3, 0.2], [1.4, 2.7]] {
            let a = texture(64, 48, [0.0, 0.0]);
            let b = texture(64, 48, s);
            let c = phase_correlate(a.view(), b.view()).unwrap();
            for k in 0..2 {
                assert!(
                    (c.shift_vox[k] - s[k]).abs() < 0.1,
                    "{s:?}: found {:?}",
                    c.shift_vox
                );
            }
            assert!(c.confidence > 0.5, "{s:?}: confidence {}", c.confidence);
        }
    }

    #[test]
    fn flat_images_have_no_confidence() {
        let a = Array2::from_elem((16, 16), 2.0);
        let c = phase_correlate(a.view(), a.view()).unwrap();
        assert_eq!(c.confidence, 0.0);
        assert!(phase_correlate(a.view(), a.slice(s![..8, ..])).is_err());
    }

    #[test]
    fn positions_follow_accepted_pairs_and_stage_otherwise() {
        let nominal = [[0.0, 0.0], [0.0, 100.0], [100.0, 0.0]];
        let pair = |a, b, m: [f64; 2], status| PairShift {
            a,
            b,
            nominal_vox: [0.0; 2],
            measured_vox: m,
            overlap_vox: [10, 10],
            confidence: 1.0,
            status,
            residual_vox: None,
        };
        let pairs = [
            pair(0, 1, [2.0, 103.0], PairStatus::Accepted),
            pair(0, 2, [150.0, 0.0], PairStatus::BeyondMaxShift),
        ];
        let p = solve_positions(&nominal, &pairs).unwrap();
        assert_eq!(p[0], [0.0, 0.0]);
        assert!(
            (p[1][0] - 2.0).abs() < 1e-3 && (p[1][1] - 103.0).abs() < 1e-3,
            "{p:?}"
        );
        assert!(
            (p[2][0] - 100.0).abs() < 1e-9 && p[2][1].abs() < 1e-9,
            "{p:?}"
        );
        assert!(solve_positions(&nominal, &[pair(0, 3, [0.0; 2], PairStatus::Accepted)]).is_err());
    }
}
