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
use qobm_core::blocks::BlockSink;
use qobm_core::{Grid, Volume};

/// Fine bins per plane.
const FINE: usize = 1 << 14;

/// The fine per-plane histograms: bins of one width from one start, shared by every plane.
#[derive(Debug, Clone)]
struct Fine {
    /// Start and width of the fine bins.
    lo: f64,
    width: f64,
    hist: Vec<Vec<u32>>,
}

impl Fine {
    fn bin(&mut self, z: usize, v: f64) {
        if self.width == 0.0 {
            // first value: a range of ±1e-3 around it (Δn units), widened as needed
            self.width = 2e-3 / FINE as f64;
            self.lo = v - 1e-3;
        }
        loop {
            // q in [0, FINE): its floor is its truncation, so no floor call is needed
            let q = (v - self.lo) / self.width;
            if (0.0..FINE as f64).contains(&q) {
                self.hist[z][q as usize] += 1;
                return;
            }
            self.widen(q < 0.0);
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
}

/// Accumulates a downsampled copy and per-plane histograms of a streamed volume.
#[derive(Debug, Clone)]
pub struct StreamStats {
    grid: Grid,
    factor: usize,
    /// Sum of each f × f cell's voxels; the mean divides by the cell's voxel count in the
    /// field (cells at the far edges hold fewer), so every voxel must be added once.
    sum: Array3<f32>,
    fine: Fine,
    min: f32,
    max: f32,
}

impl StreamStats {
    /// For a volume on `grid`, downsampled laterally so the preview is at most `max_side`
    /// voxels on a side (factor a power of two, so it divides the 64-voxel block pitch).
    /// Allocates [`StreamStats::held_bytes`]: `nz × (ny/f) × (nx/f) × 4` bytes and
    /// `nz × 64` KiB of histograms.
    pub fn new(grid: Grid, max_side: usize) -> StreamStats {
        let [nz, ny, nx] = grid.shape();
        let f = Self::factor_for([ny, nx], max_side);
        let (py, px) = (ny.div_ceil(f), nx.div_ceil(f));
        StreamStats {
            grid,
            factor: f,
            sum: Array3::zeros((nz, py, px)),
            fine: Fine {
                lo: 0.0,
                width: 0.0,
                hist: vec![vec![0; FINE]; nz],
            },
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
        }
    }

    fn factor_for([ny, nx]: [usize; 2], max_side: usize) -> usize {
        let mut f = 1;
        while ny.max(nx).div_ceil(f) > max_side.max(1) {
            f *= 2;
        }
        f
    }

    /// Bytes [`StreamStats::new`] allocates for a `[nz, ny, nx]` volume and `max_side`
    /// (held for the whole stream, beside every block's solve).
    pub fn held_bytes(shape: [usize; 3], max_side: usize) -> u64 {
        let [nz, ny, nx] = shape;
        let f = Self::factor_for([ny, nx], max_side);
        let cells = (nz * ny.div_ceil(f) * nx.div_ceil(f)) as u64;
        4 * cells + (nz * FINE * std::mem::size_of::<u32>()) as u64
    }

    /// The lateral downsampling factor.
    pub fn factor(&self) -> usize {
        self.factor
    }

    /// Adds a block at `origin` (`[z, y, x]`) of the volume. Errors on a NaN/Inf value.
    pub fn add(&mut self, origin: [usize; 3], data: ArrayView3<f32>) -> Result<()> {
        let f = self.factor;
        let [nz, ny, nx] = self.grid.shape();
        let (bz, by, bx) = data.dim();
        if origin[0] + bz > nz || origin[1] + by > ny || origin[2] + bx > nx {
            return Err(ReconError::ShapeMismatch {
                context: format!("streamed statistics: block at {origin:?} does not fit"),
                expected: vec![nz, ny, nx],
                got: vec![origin[0] + bz, origin[1] + by, origin[2] + bx],
            });
        }
        // Voxels in raster order (z, y, x), as the histogram's range grows in that order;
        // one pass per row: the finite check, min/max, the pooled sums (f columns per
        // output cell) and the histogram.
        let mut row = vec![0f32; bx];
        for (z, plane) in data.outer_iter().enumerate() {
            let gz = origin[0] + z;
            for (y, line) in plane.outer_iter().enumerate() {
                let gy = origin[1] + y;
                let vals: &[f32] = match line.as_slice() {
                    Some(v) => v,
                    None => {
                        row.iter_mut().zip(line.iter()).for_each(|(d, &v)| *d = v);
                        &row
                    }
                };
                let mut sum = self.sum.slice_mut(ndarray::s![gz, gy / f, ..]);
                // rows of the owned (standard-layout) accumulator are contiguous
                let Some(sum) = sum.as_slice_mut() else {
                    return Err(ReconError::invalid(
                        "streamed statistics",
                        "layout",
                        "accumulator rows are not contiguous",
                    ));
                };
                let (mut gx, mut left) = (origin[2] / f, f - origin[2] % f);
                let (mut lo, mut hi) = (self.min, self.max);
                for (x, &v) in vals.iter().enumerate() {
                    if !v.is_finite() {
                        return Err(ReconError::NonFinite {
                            source_name: "streamed dn".into(),
                            plane: gz,
                            y: gy,
                            x: origin[2] + x,
                            value: v,
                        });
                    }
                    sum[gx] += v;
                    left -= 1;
                    if left == 0 {
                        (gx, left) = (gx + 1, f);
                    }
                    lo = lo.min(v);
                    hi = hi.max(v);
                    self.fine.bin(gz, v as f64);
                }
                (self.min, self.max) = (lo, hi);
            }
        }
        Ok(())
    }

    /// Adds the block at `origin` with `shape` read back from `sink`
    /// ([`BlockSink::read_block`]): a tile a resumed run skips enters the previews and the
    /// entropy as if it had been solved again. Allocates the block (`shape` × 4 bytes).
    pub fn add_from_sink(
        &mut self,
        sink: &dyn BlockSink,
        origin: [usize; 3],
        shape: [usize; 3],
    ) -> Result<()> {
        let mut block = Array3::<f32>::zeros(shape);
        sink.read_block(origin, block.view_mut())?;
        self.add(origin, block.view())
    }

    /// The downsampled volume (mean of each f × f cell of the field), its voxel size scaled
    /// by f. Meant for a volume whose every voxel was added once: a cell not yet (wholly)
    /// added reads low.
    pub fn preview(&self) -> Result<Volume<f32>> {
        let v = self.grid.voxel_um();
        let f = self.factor as f64;
        let g = Grid::new(
            [self.sum.dim().0, self.sum.dim().1, self.sum.dim().2],
            [v[0], v[1] * f, v[2] * f],
        )?;
        let [_, ny, nx] = self.grid.shape();
        let f = self.factor;
        // voxels of the field in the cells of row / column i of the preview
        let span = |i: usize, n: usize| (n - i * f).min(f) as f32;
        let a = ndarray::Array3::from_shape_fn(self.sum.dim(), |(z, y, x)| {
            self.sum[[z, y, x]] / (span(y, ny) * span(x, nx))
        });
        Ok(Volume::new(g, a)?)
    }

    /// Entropy (bits) of each plane over `bins` bins of the global [min, max], as
    /// [`crate::metrics::entropy_per_plane`] computes it on the whole volume.
    pub fn entropy(&self, bins: usize) -> Vec<f64> {
        let bins = bins.max(1);
        let (lo, hi) = (self.min as f64, self.max as f64);
        self.fine
            .hist
            .iter()
            .map(|h| {
                if hi.is_nan() || lo.is_nan() || hi <= lo {
                    return 0.0;
                }
                let mut coarse = vec![0u64; bins];
                let mut n = 0u64;
                for (i, &c) in h.iter().enumerate().filter(|(_, &c)| c > 0) {
                    let centre = self.fine.lo + (i as f64 + 0.5) * self.fine.width;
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

    /// The blocks of a `[ny, nx]` field at pitch 32, raster order.
    fn raster(ny: usize, nx: usize, nz: usize) -> Vec<([usize; 3], [usize; 3])> {
        let mut v = Vec::new();
        for y in (0..ny).step_by(32) {
            for x in (0..nx).step_by(32) {
                v.push(([0, y, x], [nz, 32.min(ny - y), 32.min(nx - x)]));
            }
        }
        v
    }

    fn bits(a: &[f64]) -> Vec<u64> {
        a.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn tiles_read_back_from_a_sink_give_the_same_previews_and_entropy() {
        use qobm_core::blocks::{create_sink, BlockSink, MemSink, OutputFormat, SinkSpec};
        let (nz, ny, nx) = (3, 96, 80);
        let g = Grid::new([nz, ny, nx], [0.5, 0.1, 0.1]).unwrap();
        let a = Array3::from_shape_fn((nz, ny, nx), |(z, y, x)| {
            let r = ((y as f32 - 40.0).powi(2) + (x as f32 - 30.0).powi(2)).sqrt();
            0.02 * (-r / (5.0 + z as f32)).exp() - 1e-3 * ((x * 7 + y * 3) % 11) as f32 / 11.0
        });
        let block =
            |o: [usize; 3], sh: [usize; 3]| a.slice(s![.., o[1]..o[1] + sh[1], o[2]..o[2] + sh[2]]);
        let order = raster(ny, nx, nz);
        // The whole volume accumulated once, in raster order.
        let mut whole = StreamStats::new(g, 40);
        for &(o, sh) in &order {
            whole.add(o, block(o, sh)).unwrap();
        }
        // An "earlier run" wrote every other block to a sink; the resumed run reads those
        // back and adds the rest as it solves them, in the same order.
        let dir = std::env::temp_dir().join(format!("qobm-stats-sink-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let spec = SinkSpec {
            path: dir.join("dn.tif"),
            grid: g,
            format: OutputFormat::Tiff,
            chunk_yx: [32, 32],
            resume: false,
            meta: Default::default(),
        };
        let mut sinks: Vec<Box<dyn BlockSink>> =
            vec![Box::new(MemSink::new(g)), create_sink(&spec).unwrap()];
        for sink in &mut sinks {
            for &(o, sh) in order.iter().step_by(2) {
                sink.write_block(o, block(o, sh)).unwrap();
            }
            let mut resumed = StreamStats::new(g, 40);
            for (i, &(o, sh)) in order.iter().enumerate() {
                if i % 2 == 0 {
                    resumed.add_from_sink(sink.as_ref(), o, sh).unwrap();
                } else {
                    resumed.add(o, block(o, sh)).unwrap();
                }
            }
            assert_eq!(bits(&resumed.entropy(256)), bits(&whole.entropy(256)));
            assert_eq!(
                resumed.preview().unwrap().view(),
                whole.preview().unwrap().view()
            );
            // A block the sink never had is an error, not a silent gap in the previews.
            let (o, sh) = order[1];
            assert!(resumed.add_from_sink(sink.as_ref(), o, sh).is_err());
        }
        std::fs::remove_dir_all(&dir).unwrap();

        // Another order (read-back tiles first, as a resume might add them): the preview
        // cells lie inside one block (pitch 32 is a multiple of the factor 4), so it is
        // bit-exact; the histogram's range grows differently, so the entropy agrees within
        // a bound (measured 0, bound 1e-3 bits relative to the whole-volume value).
        let mut other = StreamStats::new(g, 40);
        let sink = &sinks[0];
        for &(o, sh) in order.iter().step_by(2) {
            other.add_from_sink(sink.as_ref(), o, sh).unwrap();
        }
        for &(o, sh) in order.iter().skip(1).step_by(2).rev() {
            other.add(o, block(o, sh)).unwrap();
        }
        assert_eq!(
            other.preview().unwrap().view(),
            whole.preview().unwrap().view()
        );
        let want = entropy_per_plane(a.view(), 256);
        for ((w, g), o) in whole.entropy(256).iter().zip(other.entropy(256)).zip(&want) {
            eprintln!("entropy: raster {w} other order {g} whole volume {o}");
            assert!((w - g).abs() <= 1e-3 * w, "{w} vs {g}");
            assert!((w - o).abs() < 0.02 * o, "{w} vs the whole volume's {o}");
        }
    }

    #[test]
    fn blocks_off_the_pooling_grid_pool_into_the_right_cells() {
        // Column strips starting at x = 0, 6, 13, 40 (factor 4: cells cut by the strips)
        // against one whole-volume block, and against the mean of each cell directly.
        let g = Grid::new([2, 40, 56], [0.5, 0.1, 0.1]).unwrap();
        let a = Array3::from_shape_fn((2, 40, 56), |(z, y, x)| {
            1e-3 * ((x * 13 + y * 7 + z * 5) % 17) as f32 - 4e-3
        });
        let mut whole = StreamStats::new(g, 14);
        assert_eq!(whole.factor(), 4);
        whole.add([0, 0, 0], a.view()).unwrap();
        let mut strips = StreamStats::new(g, 14);
        let cuts = [0, 6, 13, 40, 56];
        for w in cuts.windows(2) {
            strips
                .add([0, 0, w[0]], a.slice(s![.., .., w[0]..w[1]]))
                .unwrap();
        }
        let (pw, ps) = (whole.preview().unwrap(), strips.preview().unwrap());
        assert_eq!(pw.shape(), [2, 10, 14]);
        for ((z, y, x), &v) in pw.view().indexed_iter() {
            let cell = a
                .slice(s![z, 4 * y..4 * y + 4, 4 * x..4 * x + 4])
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>()
                / 16.0;
            // f32 sums of 16 voxels of |v| ≤ 1.2e-2: rounding ≤ 1e-8 on the mean; a voxel
            // pooled into the wrong cell moves it by ≥ 6e-5
            assert!(
                (v as f64 - cell).abs() < 1e-8,
                "whole ({z}, {y}, {x}): {v} vs {cell}"
            );
            let s = ps.view()[[z, y, x]];
            assert!(
                (s as f64 - cell).abs() < 1e-8,
                "strips ({z}, {y}, {x}): {s} vs {cell}"
            );
        }
        assert_eq!((whole.min, whole.max), (strips.min, strips.max));
        let mut bad = a.slice(s![.., 0..3, 5..9]).to_owned();
        bad[[1, 2, 3]] = f32::INFINITY;
        let e = strips.add([0, 0, 5], bad.view()).unwrap_err().to_string();
        assert!(e.contains("streamed dn"), "{e}");
    }
}
