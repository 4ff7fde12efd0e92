//! Normalised difference of an opposed LED pair, guarded against a + b ≈ 0.

use ndarray::{Array3, Axis};
use rayon::prelude::*;

use crate::error::source_name;
use crate::util::check_finite;
use crate::{ReconError, Result};
use qobm_core::Volume;

/// What [`subtract`] computes from the offset- and flat-corrected frames a', b'.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum SubtractMode {
    /// (a' − b') / (a' + b'): the dimensionless normalised difference the 3D OTF models.
    #[default]
    Normalized,
    /// a' − b' in counts (raw OBM/DPC image), for display only.
    Difference,
}

impl std::str::FromStr for SubtractMode {
    type Err = ReconError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "normalized" | "normalised" => Ok(SubtractMode::Normalized),
            "difference" => Ok(SubtractMode::Difference),
            _ => Err(ReconError::invalid(
                "mode",
                s,
                "expected \"normalized\" or \"difference\"",
            )),
        }
    }
}

/// Options of [`subtract`].
#[derive(Debug, Clone, Default)]
pub struct SubtractOptions {
    /// Camera offset in ADU (counts), subtracted from both frames before anything else.
    pub offset_adu: f32,
    /// Normalised difference (default) or raw difference.
    pub mode: SubtractMode,
    /// Optional flat field dividing both frames after the offset: shape `[1, ny, nx]`
    /// (applied to every plane) or the stacks' shape. Pixels where it is ≤ 0 are masked.
    pub flat: Option<Volume<f32>>,
    /// Pixels where a' + b' ≤ `threshold` (counts) are set to 0 and counted.
    pub threshold: f32,
}

/// (a − b)/(a + b) after the camera offset and optional flat field (seed §2: the OBM/DPC
/// image; normalised so the 3D OTF of DESIGN.md applies).
///
/// Pixels where a' + b' ≤ `opts.threshold` (or where the flat is ≤ 0) are set to 0, never
/// NaN; their number is stored in the result's metadata as `masked_pixels` and logged.
/// A NaN/Inf in an input is an error naming the input (its `file` metadata when present)
/// and the plane. Allocates the result.
///
/// ```
/// use qobm_core::{Grid, Volume};
/// use qobm_recon::{subtract, SubtractOptions};
/// let g = Grid::new([1, 1, 2], [1.0; 3]).unwrap();
/// let a = Volume::from_vec(g, vec![3.0, 0.0]).unwrap();
/// let b = Volume::from_vec(g, vec![1.0, 0.0]).unwrap();
/// let d = subtract(&a, &b, &SubtractOptions::default()).unwrap();
/// assert_eq!(d.view()[[0, 0, 0]], 0.5);
/// assert_eq!(d.view()[[0, 0, 1]], 0.0);
/// assert_eq!(d.meta()["masked_pixels"], "1");
/// ```
pub fn subtract(a: &Volume<f32>, b: &Volume<f32>, opts: &SubtractOptions) -> Result<Volume<f32>> {
    let name_a = source_name(a.meta(), "stack a");
    let name_b = source_name(b.meta(), "stack b");
    if a.shape() != b.shape() {
        return Err(ReconError::ShapeMismatch {
            context: format!("subtract: {name_b} vs {name_a}"),
            expected: a.shape().to_vec(),
            got: b.shape().to_vec(),
        });
    }
    if !opts.offset_adu.is_finite() {
        return Err(ReconError::invalid(
            "offset_adu",
            opts.offset_adu,
            "must be finite",
        ));
    }
    if !opts.threshold.is_finite() {
        return Err(ReconError::invalid(
            "threshold",
            opts.threshold,
            "must be finite",
        ));
    }
    check_finite(a.view(), &name_a)?;
    check_finite(b.view(), &name_b)?;
    let [nz, ny, nx] = a.shape();
    let flat_view = opts.flat.as_ref().map(|f| (f, f.view()));
    let flat = match &flat_view {
        None => None,
        Some((f, fview)) => {
            let fs = f.shape();
            if !(fs == [1, ny, nx] || fs == [nz, ny, nx]) {
                return Err(ReconError::ShapeMismatch {
                    context: "subtract: flat field (expected [1, ny, nx] or the stack shape)"
                        .into(),
                    expected: vec![nz, ny, nx],
                    got: fs.to_vec(),
                });
            }
            check_finite(f.view(), &source_name(f.meta(), "flat field"))?;
            Some(
                fview
                    .broadcast((nz, ny, nx))
                    .ok_or_else(|| ReconError::ShapeMismatch {
                        context: "subtract: flat field broadcast".into(),
                        expected: vec![nz, ny, nx],
                        got: fs.to_vec(),
                    })?,
            )
        }
    };
    let kernel = Kernel::new(opts);
    let mut out = Array3::<f32>::zeros((nz, ny, nx));
    let av = a.view();
    let bv = b.view();
    let masked: u64 = out
        .axis_iter_mut(Axis(0))
        .into_par_iter()
        .enumerate()
        .map(|(z, mut plane)| {
            let mut n = 0u64;
            for y in 0..ny {
                for x in 0..nx {
                    let fl = flat.as_ref().map_or(1.0, |f| f[[z, y, x]]);
                    n += kernel.apply(&mut plane[[y, x]], av[[z, y, x]], bv[[z, y, x]], fl);
                }
            }
            n
        })
        .sum();
    let thr = kernel.thr;
    if masked > 0 {
        tracing::warn!(
            masked,
            total = nz * ny * nx,
            "subtract: {masked} pixels with a + b <= {thr} set to 0 ({name_a} - {name_b})"
        );
    } else {
        tracing::debug!("subtract: no masked pixels ({name_a} - {name_b})");
    }
    let (off, thr, mode) = (kernel.off, kernel.thr, kernel.mode);
    let mut v = Volume::new(*a.grid(), out)?;
    v.set_meta("masked_pixels", masked.to_string());
    v.set_meta("subtract_mode", format!("{mode:?}").to_lowercase());
    v.set_meta("offset_adu", off.to_string());
    v.set_meta("threshold", thr.to_string());
    v.set_meta("subtract_inputs", format!("{name_a} - {name_b}"));
    Ok(v)
}

/// The per-pixel rule of [`subtract`]: offset, flat, mask, then (a' − b')/(a' + b') or
/// a' − b', computed in f64 and rounded once to f32. Shared with the tiled reader, which
/// applies it row by row to the planes it reads, so both give the same bits.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Kernel {
    off: f64,
    thr: f64,
    mode: SubtractMode,
}

impl Kernel {
    /// The rule of `opts` (its flat field aside: the caller passes each pixel's value).
    pub(crate) fn new(opts: &SubtractOptions) -> Kernel {
        Kernel {
            off: opts.offset_adu as f64,
            thr: opts.threshold as f64,
            mode: opts.mode,
        }
    }

    /// Writes the result for frames `va`, `vb` and flat value `fl` to `o`; returns 1 when
    /// the pixel is masked (set to 0), else 0.
    #[inline]
    pub(crate) fn apply(&self, o: &mut f32, va: f32, vb: f32, fl: f32) -> u64 {
        let fl = fl as f64;
        if fl <= 0.0 {
            *o = 0.0;
            return 1;
        }
        let pa = (va as f64 - self.off) / fl;
        let pb = (vb as f64 - self.off) / fl;
        let s = pa + pb;
        if s <= self.thr || s <= 0.0 && self.mode == SubtractMode::Normalized {
            *o = 0.0;
            return 1;
        }
        *o = match self.mode {
            SubtractMode::Normalized => ((pa - pb) / s) as f32,
            SubtractMode::Difference => (pa - pb) as f32,
        };
        0
    }

    /// [`Kernel::apply`] over one row: `a`, `b`, `out` (and `flat`, when given) of equal
    /// length. Returns the number of masked pixels.
    pub(crate) fn row(&self, out: &mut [f32], a: &[f32], b: &[f32], flat: Option<&[f32]>) -> u64 {
        match flat {
            None => out
                .iter_mut()
                .zip(a.iter().zip(b))
                .map(|(o, (&va, &vb))| self.apply(o, va, vb, 1.0))
                .sum(),
            Some(f) => out
                .iter_mut()
                .zip(a.iter().zip(b).zip(f))
                .map(|(o, ((&va, &vb), &fl))| self.apply(o, va, vb, fl))
                .sum(),
        }
    }
}
