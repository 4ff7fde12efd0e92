//! Small shared helpers: finiteness scans, deterministic f64 reductions, half-spectrum weights.

use ndarray::{Array3, ArrayView3};
use rayon::prelude::*;

use crate::{ReconError, Result};

/// Fixed chunk length of every parallel reduction (results independent of the thread count).
pub(crate) const CHUNK: usize = 1 << 14;

/// Errors with the first NaN/Inf sample of `a` (in C order), naming `name` and the plane.
pub(crate) fn check_finite(a: ArrayView3<f32>, name: &str) -> Result<()> {
    let bad = a
        .outer_iter()
        .into_par_iter()
        .enumerate()
        .filter_map(|(z, plane)| {
            plane
                .indexed_iter()
                .find(|(_, v)| !v.is_finite())
                .map(|((y, x), v)| (z, y, x, *v))
        })
        .min_by_key(|t| t.0);
    match bad {
        Some((plane, y, x, value)) => Err(ReconError::NonFinite {
            source_name: name.to_string(),
            plane,
            y,
            x,
            value,
        }),
        None => Ok(()),
    }
}

/// Weight of half-spectrum column `ix` (of `nh = nx/2 + 1`) in a full-spectrum sum:
/// 1 for the DC column and (for even `nx`) the Nyquist column, 2 otherwise.
#[inline]
pub(crate) fn half_weight(ix: usize, nx: usize) -> f64 {
    if ix == 0 || (nx & 1 == 0 && ix == nx / 2) {
        1.0
    } else {
        2.0
    }
}

/// Standard-layout slice of an array (copies only when the layout is not standard).
pub(crate) fn std_slice<T: Clone>(a: &mut Array3<T>) -> &mut [T] {
    if !a.is_standard_layout() {
        *a = a.as_standard_layout().into_owned();
    }
    a.as_slice_mut().unwrap_or(&mut [])
}

/// Shape of an array view as `[usize; 3]`.
pub(crate) fn shape3<T>(a: &ArrayView3<T>) -> [usize; 3] {
    let s = a.shape();
    [s[0], s[1], s[2]]
}
