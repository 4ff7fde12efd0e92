//! Previews and entropy-by-depth from a volume streamed block by block, without reloading it.
//!
//! [`StreamStats::add`] takes each block written to the Δn sink: a lateral mean-pooling
//! downsampler (factor `f`, every plane kept) feeds the previews, and a per-plane histogram
//! over a range that doubles when a value falls outside it (exact re-binning: bin pairs
//! merge) feeds the entropy. [`StreamStats::entropy`] re-bins the fine histogram into the
//! 256 bins over the volume's global [min, max] that
//! [`crate::metrics::entropy_per_plane`] uses, assigning each fine bin by its centre.

use ndarray::{Array3, ArrayView3};

use crate::{ReconError, Result};
use qobm_core::{Grid, Volume};

/// Fine bins per plane.
const FINE: usize = 1 << 14;

/// Accumulates a downsampled copy and per-plane histograms of a streamed volume.
#[derive(Debug, Clone)]
pub struct StreamStats {
    grid: Grid,
    factor: usize,
    sum: Array3<f64>,
    count: Array3<u32>,
    /// Start and width of the fine bins (shared by every plane).
    lo: f64,
    width: f64,
    hist: Vec<Vec<u32>>,
    min: f32,
    max: f32,
}

impl StreamStats {
    /// For a volume on `grid`, downsampled laterally so the preview is at most `max_side`
    /// voxels on a side (factor a power of two, so it divides the 64-voxel block pitch).
    /// Allocates `nz × (ny/f) × (nx/f) × 12` bytes and `nz × 64` KiB of histograms.
    pub fn new(grid: Grid, max_side: usize) -> StreamStats {
        let [nz, ny, nx] = grid.shape();
        let mut f = 1;
        while ny.max(nx).div_ceil(f) > max_side.max(1) {
            f *= 2;
        }
        let (py, px) = (ny.div_ceil(f), nx.div_ceil(f));
        StreamStats {
            grid,
            factor: f,
            sum: Array3::zeros((nz, py, px)),
            count: Array3::zeros((nz, py, px)),
            lo: 0.0,
            width: 0.0,
            hist: vec![vec![0; FINE]; nz],
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
        }
    }

    /// The lateral downsampling factor.
    pub fn factor(&self) -> usize {
        self.factor
    }

    /// Adds a block at `origin` (`[z, y, x]`) of the volume. Errors on a NaN/Inf value.
    pub fn add(&mut self, origin: [usize; 3], data: ArrayView3<f32>) -> Result<()> {
        let f = self.factor;
        for ((z, y, x), &v) in data.indexed_iter() {
            let (gz, gy, gx) = (origin[0] + z, origin[1] + y, origin[2] + x);
            if !v.is_finite() {
                return Err(ReconError::NonFinite {
                    source_name: "streamed dn".into(),
                    plane: gz,
                    y: gy,
                    x: gx,
                    value: v,
                });
            }
            self.sum[[gz, gy / f, gx / f]] += v as f64;
            self.count[[gz, gy / f, gx / f]] += 1;
            self.min = self.min.min(v);
            self.max = self.max.max(v);
            self.bin(gz, v as f64);
        }
        Ok(())
    }

    fn bin(&mut self, z: usize, v: f64) {
        if self.width == 0.0 {
            // first value: a range of ±1e-3 around it (Δn units), widened as needed
            self.width = 2e-3 / FINE as f64;
            self.lo = v - 1e-3;
        }
        loop {
            let k = ((v - self.lo) / self.width).floor();
            if k >= 0.0 && k < FINE as f64 {
                self.hist[z][k as usize] += 1;
                return;
            }
            self.widen(k < 0.0);
        }
    }

    /// Doubles the range toward lower (`down`) or higher values, merging bin pairs.
    fn widen(&mut self, down: bool) {
        let half = FINE / 2;
        for h in &mut self.hist {
            let merged: Vec<u32> = (0..half).map(|i| h[2 * i] + h[2 * i + 1]).collect();
            h.fill(0);
            let at = if down { half } else { 0 };
            h[at..at + half].copy_from_slice(&merged);
        }
        if down {
            self.lo -= self.width * FINE as f64;
        }
        self.width *= 2.0;
    }

    /// The downsampled volume (mean of each f × f cell), its voxel size scaled by f.
    pub fn preview(&self) -> Result<Volume<f32>> {
        let v = self.grid.voxel_um();
        let f = self.factor as f64;
        let g = Grid::new(
            [self.sum.dim().0, self.sum.dim().1, self.sum.dim().2],
            [v[0], v[1] * f, v[2] * f],
        )?;
        let a = ndarray::Zip::from(&self.sum)
            .and(&self.count)
            .map_collect(|&s, &c| if c > 0 { (s / c as f64) as f32 } else { 0.0 });
        Ok(Volume::new(g, a)?)
    }

    /// Entropy (bits) of each plane over `bins` bins of the global [min, max], as
    /// [`crate::metrics::entropy_per_plane`] computes it on the whole volume.
    pub fn entropy(&self, bins: usize) -> Vec<f64> {
        let bins = bins.max(1);
        let (lo, hi) = (self.min as f64, self.max as f64);
        self.hist
            .iter()
            .map(|h| {
                if hi.is_nan() || lo.is_nan() || hi <= lo {
                    return 0.0;
                }
                let mut coarse = vec![0u64; bins];
                let mut n = 0u64;
                for (i, &c) in h.iter().enumerate().filter(|(_, &c)| c > 0) {
                    let centre = self.lo + (i as f64 + 0.5) * self.width;
                    let k = ((centre - lo) / (hi - lo) * bins as f64).floor().max(0.0) as usize;
                    coarse[k.min(bins - 1)] += c as u64;
                    n += c as u64;
                }
                crate::metrics::histogram_entropy_bits(&coarse, n)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::entropy_per_plane;
    use ndarray::s;

    #[test]
    fn streamed_stats_match_the_whole_volume() {
        let g = Grid::new([3, 96, 80], [0.5, 0.1, 0.1]).unwrap();
        let a = Array3::from_shape_fn((3, 96, 80), |(z, y, x)| {
            let r = ((y as f32 - 40.0).powi(2) + (x as f32 - 30.0).powi(2)).sqrt();
            0.02 * (-r / (5.0 + z as f32)).exp() - 1e-3 * ((x * 7 + y * 3) % 11) as f32 / 11.0
        });
        let mut st = StreamStats::new(g, 40);
        assert_eq!(st.factor(), 4);
        for (y0, x0) in [(0, 0), (0, 64), (64, 0), (64, 64)] {
            let b = a.slice(s![.., y0..(y0 + 64).min(96), x0..(x0 + 64).min(80)]);
            st.add([0, y0, x0], b).unwrap();
        }
        let want = entropy_per_plane(a.view(), 256);
        let got = st.entropy(256);
        for (w, g) in want.iter().zip(&got) {
            assert!((w - g).abs() < 0.02 * w, "{w} vs {g}");
        }
        let p = st.preview().unwrap();
        assert_eq!(p.shape(), [3, 24, 20]);
        let cell = a.slice(s![1, 8..12, 4..8]).mean().unwrap();
        assert!((p.view()[[1, 2, 1]] - cell).abs() < 1e-7);
        assert_eq!(p.grid().voxel_um()[2], 0.4);
        let mut bad = a.slice(s![.., 0..2, 0..2]).to_owned();
        bad[[0, 1, 1]] = f32::NAN;
        assert!(st.add([0, 0, 0], bad.view()).is_err());
    }
}
