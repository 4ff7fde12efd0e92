//! Summary statistics of a volume, deterministic for any thread count.

use ndarray::ArrayView3;
use rayon::prelude::*;

/// Fixed chunk length of the parallel reduction (independent of the thread count, so
/// the f64 sums are bitwise reproducible).
const CHUNK: usize = 1 << 16;

/// Summary of the finite voxels of a volume.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stats {
    /// Number of voxels.
    pub count: usize,
    /// Number of NaN or ±Inf voxels (excluded from everything below).
    pub nonfinite: usize,
    /// Minimum (NaN if no finite voxel).
    pub min: f64,
    /// Maximum (NaN if no finite voxel).
    pub max: f64,
    /// Sum.
    pub sum: f64,
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// Root mean square.
    pub rms: f64,
}

#[derive(Clone, Copy)]
struct Acc {
    n: usize,
    bad: usize,
    min: f64,
    max: f64,
    sum: f64,
    sum2: f64,
}

impl Acc {
    const EMPTY: Acc = Acc {
        n: 0,
        bad: 0,
        min: f64::INFINITY,
        max: f64::NEG_INFINITY,
        sum: 0.0,
        sum2: 0.0,
    };
    fn merge(self, o: Acc) -> Acc {
        Acc {
            n: self.n + o.n,
            bad: self.bad + o.bad,
            min: self.min.min(o.min),
            max: self.max.max(o.max),
            sum: self.sum + o.sum,
            sum2: self.sum2 + o.sum2,
        }
    }
}

fn chunk_acc(c: &[f32]) -> Acc {
    let mut a = Acc::EMPTY;
    for &v in c {
        if v.is_finite() {
            let v = v as f64;
            a.n += 1;
            a.min = a.min.min(v);
            a.max = a.max.max(v);
            a.sum += v;
            a.sum2 += v * v;
        } else {
            a.bad += 1;
        }
    }
    a
}

/// Statistics of the finite voxels (f64 accumulation, fixed chunking; does not allocate
/// unless the view is not in standard layout).
///
/// ```
/// let a = ndarray::Array3::from_shape_vec((1, 1, 4), vec![1.0f32, 2.0, 3.0, f32::NAN]).unwrap();
/// let s = qobm_script::stats::stats(a.view());
/// assert_eq!((s.min, s.max, s.mean, s.nonfinite), (1.0, 3.0, 2.0, 1));
/// ```
pub fn stats(v: ArrayView3<f32>) -> Stats {
    let std_layout = v.as_standard_layout();
    let slice = std_layout.as_slice().unwrap_or(&[]);
    let parts: Vec<Acc> = slice.par_chunks(CHUNK).map(chunk_acc).collect();
    let a = parts.into_iter().fold(Acc::EMPTY, Acc::merge);
    let n = a.n as f64;
    let (min, max, mean, std, rms) = if a.n == 0 {
        (f64::NAN, f64::NAN, f64::NAN, f64::NAN, f64::NAN)
    } else {
        let mean = a.sum / n;
        let var = (a.sum2 / n - mean * mean).max(0.0);
        (a.min, a.max, mean, var.sqrt(), (a.sum2 / n).sqrt())
    };
    Stats {
        count: slice.len(),
        nonfinite: a.bad,
        min,
        max,
        sum: a.sum,
        mean,
        std,
        rms,
    }
}
