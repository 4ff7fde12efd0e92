//! Lateral tiling of a reconstruction in bounded memory (issue 15).
//!
//! A field `[nz, ny, nx]` is cut into lateral tiles of one shape `[nz, ty, tx]`: a *core*
//! of `core` voxels per axis on a grid of pitch `core` (a multiple of [`CORE_ALIGN`]), plus
//! an *overlap* of `overlap` voxels on each side. Every tile is read, subtracted and solved
//! on its whole extent, and only its core is written. Tikhonov and TV tiles read the field as
//! the untiled solve's FFTs see it: periodic on the untiled solve's padded lateral grid, the
//! field and then its zero padding repeated ([`read_runs`]), so a tile at the field's edge
//! solves the untiled problem there too (its far side's data come in through the wrap, and
//! TV's background region is that padding); stack2d tiles read zeros outside the field. Cores
//! never overlap and cover the field once, so blocks handed to a
//! [`qobm_core::blocks::BlockSink`] never overlap. One OTF per pair is built on the
//! tile grid once and reused for every tile.
//!
//! * [`TileLayout`] — the geometry (core, overlap, tile shape, tile list);
//! * [`plan_tiling`] — the layout from the estimator's lateral reach ([`kernel_radius_px`])
//!   and a memory budget ([`MemoryModel`], [`default_budget`]);
//! * [`run`] — the tiled Tikhonov / TV / stack2d solve writing to sinks
//!   ([`run::reconstruct_tiled`]);
//! * [`stats`] — previews and entropy-by-depth accumulated from the streamed blocks.
//!
//! ```
//! use qobm_recon::tile::TileLayout;
//! // 300 × 300 field, 128-voxel cores, 16 voxels of overlap: 3 × 3 tiles of 160 × 160
//! let l = TileLayout::new([8, 300, 300], [128, 128], [16, 16]).unwrap();
//! assert_eq!(l.tile_shape(), [8, 160, 160]);
//! assert_eq!(l.count(), 9);
//! let t = l.tile(8);
//! assert_eq!((t.core_origin, t.core_shape), ([256, 256], [44, 44]));
//! ```

pub mod mem;
pub mod run;
pub mod stats;

use ndarray::{Array2, Array3};

use crate::pipeline::Method;
pub use crate::tv::FieldWindow;
use crate::{ReconError, Result, TikhonovPlan};
use qobm_core::fft::{self, Direction};
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{padded_shape, OtfOptions};

/// Tile cores start on multiples of this many voxels (and are this many voxels long, times
/// an integer): an OME-Zarr pyramid of up to 7 levels halves a chunk 6 times.
pub const CORE_ALIGN: usize = 64;

/// Default relative truncation error a tile's overlap is sized for: the overlap holds all
/// but ε² of the estimator kernel's energy ([`kernel_radius_px`]), so data left outside a
/// tile change its core by about ε relative (measured, tests/tiled.rs).
pub const DEFAULT_TOLERANCE: f64 = 1e-3;

/// Fraction of the PSF's energy [`psf_radius_px`] reports the radius of (logged beside the
/// kernel's, for comparison: the PSF reaches far less far than the inverse filter).
pub const PSF_ENERGY_FRACTION: f64 = 0.995;

/// Default memory budget as a fraction of `MemTotal` (/proc/meminfo).
pub const DEFAULT_BUDGET_FRACTION: f64 = 0.5;

/// One tile of a [`TileLayout`] (lateral indices, voxels).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tile {
    /// Index in raster order (row of tiles, then column).
    pub index: usize,
    /// First voxel `[y, x]` of the core in the field.
    pub core_origin: [usize; 2],
    /// Core size `[y, x]` (the core pitch, less at the far edges).
    pub core_shape: [usize; 2],
    /// Field coordinate `[y, x]` of the tile's first voxel (may be negative at the edges:
    /// what voxels outside the field read is [`read_runs`]'s).
    pub tile_origin: [i64; 2],
}

impl Tile {
    /// The field rows (axis 0) or columns (axis 1) the tile reads, clipped to the field,
    /// and where they go in the tile.
    pub fn read_range(
        &self,
        axis: usize,
        field: usize,
        tile: usize,
    ) -> (std::ops::Range<usize>, usize) {
        clipped(self.tile_origin[axis], tile, field)
    }
}

/// The field voxels `0..field` among the `len` from coordinate `t0`, and where the first of
/// them is among those `len`.
fn clipped(t0: i64, len: usize, field: usize) -> (std::ops::Range<usize>, usize) {
    let lo = t0.max(0) as usize;
    let hi = ((t0 + len as i64).max(0) as usize).min(field);
    (lo..hi.max(lo), (lo as i64 - t0) as usize)
}

/// The field rows (or columns) behind `len` tile voxels from field coordinate `t0` on an
/// axis of `field` voxels, as runs `(field range, first tile voxel)`; tile voxels in no run
/// are zeros. Without a `period` the field is alone (zeros outside it: one run, the part of
/// the tile inside the field). With a period P ≥ `field` the field repeats with period P, a
/// gap of zeros P − `field` wide after each copy: the untiled solve's padded grid, periodic,
/// as its FFTs see it (coordinate c reads field voxel c mod P when that is < `field`).
pub fn read_runs(
    t0: i64,
    len: usize,
    field: usize,
    period: Option<usize>,
) -> Vec<(std::ops::Range<usize>, usize)> {
    let Some(p) = period.filter(|&p| p >= field && p > 0) else {
        let (r, at) = clipped(t0, len, field);
        return if r.is_empty() {
            Vec::new()
        } else {
            vec![(r, at)]
        };
    };
    let mut runs = Vec::new();
    let mut i = 0usize;
    while i < len {
        let c = (t0 + i as i64).rem_euclid(p as i64) as usize;
        if c < field {
            let n = (field - c).min(len - i);
            runs.push((c..c + n, i));
            i += n;
        } else {
            i += p - c;
        }
    }
    runs
}

/// The lateral tiling of a field: core pitch, overlap and the list of tiles.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TileLayout {
    field: [usize; 3],
    core: [usize; 2],
    overlap: [usize; 2],
    counts: [usize; 2],
}

impl TileLayout {
    /// Tiles of core `core` (`[y, x]` voxels, ≥ 1) and overlap `overlap` on `field`. An axis
    /// whose size is at most its core is not cut: its core is the axis and its overlap 0.
    pub fn new(field: [usize; 3], core: [usize; 2], overlap: [usize; 2]) -> Result<TileLayout> {
        let mut c = core;
        let mut o = overlap;
        let mut counts = [1; 2];
        for a in 0..2 {
            let n = field[a + 1];
            if core[a] == 0 || n == 0 {
                return Err(ReconError::invalid(
                    "tile",
                    format!("{core:?}"),
                    format!("tile cores and the field {field:?} must be non-empty"),
                ));
            }
            if n <= core[a] {
                c[a] = n;
                o[a] = 0;
            } else {
                counts[a] = n.div_ceil(core[a]);
            }
        }
        Ok(TileLayout {
            field,
            core: c,
            overlap: o,
            counts,
        })
    }

    /// The field shape `[nz, ny, nx]`.
    pub fn field(&self) -> [usize; 3] {
        self.field
    }
    /// Core pitch `[y, x]` (voxels).
    pub fn core(&self) -> [usize; 2] {
        self.core
    }
    /// Overlap `[y, x]` on each side of a core (voxels).
    pub fn overlap(&self) -> [usize; 2] {
        self.overlap
    }
    /// Number of tiles `[along y, along x]`.
    pub fn counts(&self) -> [usize; 2] {
        self.counts
    }
    /// Total number of tiles.
    pub fn count(&self) -> usize {
        self.counts[0] * self.counts[1]
    }
    /// Whether the field is cut at all.
    pub fn is_tiled(&self) -> bool {
        self.count() > 1
    }
    /// The one shape `[nz, ty, tx]` every tile is solved on.
    pub fn tile_shape(&self) -> [usize; 3] {
        [
            self.field[0],
            self.core[0] + 2 * self.overlap[0],
            self.core[1] + 2 * self.overlap[1],
        ]
    }
    /// Tile `index` (raster order).
    pub fn tile(&self, index: usize) -> Tile {
        let (iy, ix) = (index / self.counts[1], index % self.counts[1]);
        let mut t = Tile {
            index,
            core_origin: [0; 2],
            core_shape: [0; 2],
            tile_origin: [0; 2],
        };
        for (a, i) in [iy, ix].into_iter().enumerate() {
            let o = i * self.core[a];
            t.core_origin[a] = o;
            t.core_shape[a] = self.core[a].min(self.field[a + 1] - o);
            t.tile_origin[a] = o as i64 - self.overlap[a] as i64;
        }
        t
    }
    /// Every tile, the central one (where α is chosen) first, then raster order.
    pub fn order(&self) -> Vec<usize> {
        let c = self.central();
        std::iter::once(c)
            .chain((0..self.count()).filter(|&i| i != c))
            .collect()
    }
    /// The tile holding the field's centre voxel.
    pub fn central(&self) -> usize {
        let iy = (self.field[1] / 2) / self.core[0];
        let ix = (self.field[2] / 2) / self.core[1];
        iy * self.counts[1] + ix
    }
}

/// The seam metric of a tiled volume, accumulated tile by tile: the mean |jump| between
/// the two voxels on either side of a core boundary (last voxel of one core, first of its
/// neighbour, along y or x, every plane) divided by the mean |jump| between lateral
/// neighbours inside the cores. A volume without seams gives ≈ 1; a step at the borders
/// raises it. Also per plane ([`SeamReport`]): a deep stack's object-free planes have small
/// inside jumps, so the pooled ratio alone does not say where its steps are or how large
/// they are against the volume's contrast. Keeps each core's four edge lines
/// (4 · nz · core voxels per tile).
#[derive(Debug, Clone)]
pub struct SeamMeter {
    layout: TileLayout,
    /// Per tile: first row, last row (`[nz, cx]`), first column, last column (`[nz, cy]`).
    edges: Vec<Option<[Array2<f32>; 4]>>,
    /// Per plane: sum of |jump| inside the cores and the pairs counted.
    inside: Vec<(f64, u64)>,
    /// max |x| over the cores added.
    max_abs: f32,
}

/// What [`SeamMeter::report`] measured over the borders between tiles both added.
#[derive(Debug, Clone, PartialEq)]
pub struct SeamReport {
    /// The pooled ratio over every plane ([`SeamMeter::ratio`]).
    pub ratio: f64,
    /// Per plane: mean |jump| across the borders / mean |jump| inside the cores (`None`
    /// where the plane is constant inside the cores).
    pub plane_ratios: Vec<Option<f64>>,
    /// Per plane: mean |jump| across the borders (units of x).
    pub plane_border_jumps: Vec<f64>,
    /// max |x| over the cores added (units of x): the scale a step is seen against.
    pub max_abs: f64,
}

impl SeamReport {
    /// Median of the defined per-plane ratios (`None`: none defined).
    pub fn plane_ratio_median(&self) -> Option<f64> {
        let mut v: Vec<f64> = self.plane_ratios.iter().flatten().copied().collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        Some(if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        })
    }
    /// The largest per-plane ratio and its plane (`None`: none defined).
    pub fn plane_ratio_max(&self) -> Option<(usize, f64)> {
        self.plane_ratios
            .iter()
            .enumerate()
            .filter_map(|(z, r)| r.map(|r| (z, r)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
    }
    /// The mean border jump of the plane with the largest ratio ([`SeamReport::plane_ratio_max`])
    /// over [`SeamReport::max_abs`]: how large the worst plane's step is against the volume's
    /// contrast (0 when no ratio is defined or x is 0).
    pub fn worst_plane_jump_over_max(&self) -> f64 {
        match self.plane_ratio_max() {
            Some((z, _)) if self.max_abs > 0.0 => self.plane_border_jumps[z] / self.max_abs,
            _ => 0.0,
        }
    }
    /// One line: the pooled ratio, the per-plane median and max, the worst plane's step.
    pub fn summary(&self) -> String {
        let na = || "-".to_string();
        format!(
            "{:.4} (per plane: median {}, max {}; its border jump / max |x| {:.2e})",
            self.ratio,
            self.plane_ratio_median()
                .map_or_else(na, |v| format!("{v:.3}")),
            self.plane_ratio_max()
                .map_or_else(na, |(z, v)| format!("{v:.3} at plane {z}")),
            self.worst_plane_jump_over_max()
        )
    }
    /// The report as JSON (provenance).
    pub fn to_json(&self) -> serde_json::Value {
        let max = self.plane_ratio_max();
        serde_json::json!({
            "ratio": self.ratio,
            "plane_ratio_median": self.plane_ratio_median(),
            "plane_ratio_max": max.map(|m| m.1),
            "plane_of_max_ratio": max.map(|m| m.0),
            "worst_plane_border_jump_over_max_abs": self.worst_plane_jump_over_max(),
            "max_abs": self.max_abs,
            "plane_ratios": self.plane_ratios,
            "plane_border_jumps": self.plane_border_jumps,
        })
    }
}

impl SeamMeter {
    /// A meter for the tiles of `layout`.
    pub fn new(layout: &TileLayout) -> SeamMeter {
        SeamMeter {
            layout: layout.clone(),
            edges: vec![None; layout.count()],
            inside: vec![(0.0, 0); layout.field()[0]],
            max_abs: 0.0,
        }
    }

    /// Adds tile `index`'s core (`[nz, core_y, core_x]`).
    pub fn add(&mut self, index: usize, core: ndarray::ArrayView3<f32>) -> Result<()> {
        let t = self.layout.tile(index);
        let (nz, cy, cx) = core.dim();
        if [cy, cx] != t.core_shape || nz != self.layout.field()[0] {
            return Err(ReconError::ShapeMismatch {
                context: format!("seam metric: core of tile {index}"),
                expected: vec![self.layout.field()[0], t.core_shape[0], t.core_shape[1]],
                got: vec![nz, cy, cx],
            });
        }
        for (z, plane) in core.outer_iter().enumerate() {
            let (mut s, mut n) = (0f64, 0u64);
            for (ax, len) in [(0, cy), (1, cx)] {
                if len > 1 {
                    let a = plane.slice_axis(ndarray::Axis(ax), (1..len).into());
                    let b = plane.slice_axis(ndarray::Axis(ax), (0..len - 1).into());
                    ndarray::Zip::from(a)
                        .and(b)
                        .for_each(|&p, &q| s += (p - q).abs() as f64);
                    n += a.len() as u64;
                }
            }
            self.inside[z].0 += s;
            self.inside[z].1 += n;
        }
        self.max_abs = core.iter().fold(self.max_abs, |m, &v| m.max(v.abs()));
        let line = |ax: usize, i: usize| core.index_axis(ndarray::Axis(ax), i).to_owned();
        self.edges[index] = Some([line(1, 0), line(1, cy - 1), line(2, 0), line(2, cx - 1)]);
        Ok(())
    }

    /// The ratio over the borders between tiles both added, all planes pooled; `None`
    /// without such a border (one tile, or no neighbours added) or when the inside is
    /// constant.
    pub fn ratio(&self) -> Option<f64> {
        self.report().map(|r| r.ratio)
    }

    /// The pooled and per-plane figures over the borders between tiles both added; `None`
    /// as for [`SeamMeter::ratio`].
    pub fn report(&self) -> Option<SeamReport> {
        let [ny, nx] = self.layout.counts();
        let nz = self.inside.len();
        let mut on = vec![0f64; nz];
        let mut n = 0u64;
        let mut jump = |a: &Array2<f32>, b: &Array2<f32>| {
            for (z, (ra, rb)) in a.outer_iter().zip(b.outer_iter()).enumerate() {
                ndarray::Zip::from(ra)
                    .and(rb)
                    .for_each(|&p, &q| on[z] += (p - q).abs() as f64);
            }
            n += a.ncols() as u64;
        };
        for iy in 0..ny {
            for ix in 0..nx {
                let Some(e) = &self.edges[iy * nx + ix] else {
                    continue;
                };
                if let Some(Some(r)) = (ix + 1 < nx).then(|| &self.edges[iy * nx + ix + 1]) {
                    jump(&e[3], &r[2]);
                }
                if let Some(Some(d)) = (iy + 1 < ny).then(|| &self.edges[(iy + 1) * nx + ix]) {
                    jump(&e[1], &d[0]);
                }
            }
        }
        let si: f64 = self.inside.iter().map(|p| p.0).sum();
        let ni: u64 = self.inside.iter().map(|p| p.1).sum();
        if n == 0 || ni == 0 || si <= 0.0 {
            return None;
        }
        let border: Vec<f64> = on.iter().map(|&s| s / n as f64).collect();
        let plane_ratios = border
            .iter()
            .zip(&self.inside)
            .map(|(&b, &(s, c))| (c > 0 && s > 0.0).then(|| b / (s / c as f64)))
            .collect();
        Some(SeamReport {
            ratio: (on.iter().sum::<f64>() / (n * nz as u64) as f64) / (si / ni as f64),
            plane_ratios,
            plane_border_jumps: border,
            max_abs: self.max_abs as f64,
        })
    }
}

/// Peak memory of a solve as bytes per padded voxel of the solve's grid plus bytes per
/// data voxel, per method. Values from `qobm reconstruct`'s measured peak RSS (Tikhonov
/// 26.4 B per padded voxel, TV 55 B: BENCHMARKS "`qobm reconstruct` end to end: peak
/// memory" and "TV-ADMM"), plus, tiled, the two LED regions of one pair (8 B per tile voxel).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryModel {
    /// Bytes per padded voxel (plan, spectra, solver state).
    pub per_padded: f64,
    /// Bytes per (unpadded) data voxel (stacks, differences, output).
    pub per_data: f64,
}

impl MemoryModel {
    /// The model of `method`.
    pub fn of(method: Method) -> MemoryModel {
        match method {
            Method::Tikhonov | Method::Stack2d => MemoryModel {
                per_padded: 26.4,
                per_data: 8.0,
            },
            Method::Tv => MemoryModel {
                per_padded: 55.0,
                per_data: 8.0,
            },
        }
    }
    /// Predicted peak (bytes) of a solve of `data` voxels on a padded grid of `padded`.
    pub fn bytes(&self, data: [usize; 3], padded: [usize; 3]) -> u64 {
        let n = |s: [usize; 3]| s.iter().map(|&v| v as f64).product::<f64>();
        (self.per_padded * n(padded) + self.per_data * n(data)) as u64
    }
}

/// The padded grid shape the solve of a `shape` volume runs on (the OTF's padding rules).
pub fn solve_shape(
    shape: [usize; 3],
    voxel_um: [f64; 3],
    optics: &Optics,
    pad_z: Option<usize>,
) -> Result<[usize; 3]> {
    let g = Grid::new(shape, voxel_um)?;
    Ok(padded_shape(
        &g,
        optics,
        &OtfOptions {
            pad_z,
            ..Default::default()
        },
    ))
}

/// The grid a source is built on for a 3D OTF of `grid` with `pad_z` planes and `pad_xy`
/// lateral voxels added (`None`: the OTF's own padding by the PSF, [`padded_shape`]): the
/// data grid widened laterally to the OTF's padded grid. The OTF evaluates the source on
/// its padded frequency lattice; a source built on the data grid reaches it through
/// bilinear resampling, which smooths it by a grid-dependent amount, so two solves on
/// different data grids with one padded size (a tile and a field padded to the tile's
/// padded size) would not share one estimator. A source built on this grid is the OTF's
/// lattice exactly.
pub fn source_grid(
    grid: &Grid,
    optics: &Optics,
    pad_z: Option<usize>,
    pad_xy: Option<usize>,
) -> Result<Grid> {
    let p = padded_shape(
        grid,
        optics,
        &OtfOptions {
            pad_z,
            pad_xy,
            ..Default::default()
        },
    );
    Ok(grid.with_shape([grid.shape()[0], p[1], p[2]])?)
}

/// Zero voxels added laterally to a tile of `tile` (`[nz, ty, tx]`) before its FFTs: at
/// least `overlap` (so the periodic images of the tile's own data lie at least twice the
/// overlap from its core, beyond the estimator's reach) and at least the PSF's padding
/// ([`solve_shape`]), rounded up so `ty` + pad is 2·3·5-smooth.
pub fn tile_pad_xy(
    tile: [usize; 3],
    voxel_um: [f64; 3],
    optics: &Optics,
    pad_z: Option<usize>,
    overlap: usize,
) -> Result<usize> {
    let auto = solve_shape(tile, voxel_um, optics, pad_z)?;
    let need = (auto[1] - tile[1]).max(auto[2] - tile[2]).max(overlap);
    Ok(fft::next_smooth(tile[1] + need) - tile[1])
}

/// `MemTotal` of /proc/meminfo in bytes, if readable.
pub fn mem_total_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = s.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// A memory field of this process's `/proc/self/status` (`VmRSS`, `VmHWM`, ...) in bytes, if
/// readable.
pub fn process_status_bytes(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let rest = s
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))?;
    let kb: u64 = rest.split_whitespace().next()?.parse().ok()?;
    Some(kb * 1024)
}

/// What this process will hold of its own for the rest of a run, as far as /proc says now
/// (bytes; `None` where it cannot be read): its anonymous and shared resident memory
/// (`RssAnon`, `RssShmem`: heap, stacks, what the caller holds) and its file-backed pages
/// counted as if the whole executable were paged in (`RssFile` grows while a run reaches
/// code it has not run yet, up to the size of the executable's mappings).
pub fn process_held_bytes() -> Option<u64> {
    let anon = process_status_bytes("RssAnon")? + process_status_bytes("RssShmem").unwrap_or(0);
    let file = process_status_bytes("RssFile").unwrap_or(0);
    let exe = std::fs::read_link("/proc/self/exe").ok();
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let mapped: u64 = maps
        .lines()
        .filter(|l| {
            exe.as_ref()
                .is_some_and(|e| l.split_whitespace().nth(5).map(std::path::Path::new) == Some(e))
        })
        .filter_map(|l| {
            let (a, b) = l.split_whitespace().next()?.split_once('-')?;
            Some(u64::from_str_radix(b, 16).ok()? - u64::from_str_radix(a, 16).ok()?)
        })
        .sum();
    Some(anon + file.max(mapped))
}

/// The default memory budget: [`DEFAULT_BUDGET_FRACTION`] of `MemTotal` (8 GiB when
/// /proc/meminfo cannot be read), logged.
pub fn default_budget() -> u64 {
    let b = match mem_total_bytes() {
        Some(t) => (t as f64 * DEFAULT_BUDGET_FRACTION) as u64,
        None => 8 << 30,
    };
    tracing::info!(
        budget_bytes = b,
        fraction = DEFAULT_BUDGET_FRACTION,
        "memory budget: default fraction of MemTotal"
    );
    b
}

/// Parses a size such as `8G`, `512M`, `1.5GiB` or `1000000` (bytes; K/M/G/T are powers of
/// 1024).
pub fn parse_size(s: &str) -> Result<u64> {
    let t = s.trim();
    let bad = || {
        ReconError::invalid(
            "max_memory",
            s,
            "expected a size such as 8G, 512M, 1.5GiB or a number of bytes",
        )
    };
    let cut = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(cut);
    let v: f64 = num.parse().map_err(|_| bad())?;
    let mul = match unit
        .trim()
        .to_ascii_uppercase()
        .trim_end_matches("IB")
        .trim_end_matches('B')
    {
        "" => 1u64,
        "K" => 1 << 10,
        "M" => 1 << 20,
        "G" => 1 << 30,
        "T" => 1 << 40,
        _ => return Err(bad()),
    };
    let b = v * mul as f64;
    if !(b.is_finite() && b >= 1.0) {
        return Err(bad());
    }
    Ok(b as u64)
}

/// Radius (in units of `dx`) of the disc around voxel 0 of a periodic lateral energy map
/// `e[y, x]` (FFT order, centre at voxel 0) holding `fraction` of its total, distances in µm
/// from the voxel size `[dy, dx]`.
pub fn energy_radius_map(e: &Array2<f64>, voxel_yx_um: [f64; 2], fraction: f64) -> f64 {
    let (ny, nx) = e.dim();
    let mut v: Vec<(f64, f64)> = e
        .indexed_iter()
        .map(|((y, x), &w)| {
            let sy = y.min(ny - y) as f64 * voxel_yx_um[0];
            let sx = x.min(nx - x) as f64 * voxel_yx_um[1];
            ((sy * sy + sx * sx).sqrt(), w)
        })
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = v.iter().map(|p| p.1).sum();
    if total <= 0.0 {
        return 0.0;
    }
    let mut acc = 0.0;
    for (r, w) in &v {
        acc += w;
        if acc >= fraction * total {
            return r / voxel_yx_um[1];
        }
    }
    v.last().map_or(0.0, |p| p.0 / voxel_yx_um[1])
}

/// [`energy_radius_map`] of Σ_z |h(z, y, x)|² for a real volume `h` on a periodic grid.
pub fn energy_radius(h: &Array3<f32>, voxel_yx_um: [f64; 2], fraction: f64) -> f64 {
    let (_, ny, nx) = h.dim();
    let mut e = Array2::<f64>::zeros((ny, nx));
    for plane in h.outer_iter() {
        ndarray::Zip::from(&mut e)
            .and(&plane)
            .for_each(|e, &v| *e += (v as f64) * (v as f64));
    }
    energy_radius_map(&e, voxel_yx_um, fraction)
}

/// The lateral radius (voxels) holding [`PSF_ENERGY_FRACTION`] of the energy of the 3D PSF
/// of an OTF (full spectrum, FFT order): the inverse 3D FFT, then [`energy_radius`].
pub fn psf_radius_px(otf: &Array3<C32>, voxel_yx_um: [f64; 2]) -> f64 {
    let mut h = otf.clone();
    fft::fft3(&mut h, Direction::Inverse);
    let re = h.mapv(|c| c.re);
    energy_radius(&re, voxel_yx_um, PSF_ENERGY_FRACTION)
}

/// The reach (voxels) of a Tikhonov solve's estimator: the radius holding 1 − `tol`² of the
/// energy of its impulse responses at `alpha` ([`TikhonovPlan::kernel_energy`]). Data
/// farther than this from a voxel contribute about `tol` (relative) to it.
pub fn kernel_radius_px(plan: &TikhonovPlan, alpha: f64, voxel_yx_um: [f64; 2], tol: f64) -> f64 {
    energy_radius_map(&plan.kernel_energy(alpha), voxel_yx_um, 1.0 - tol * tol)
}

/// The overlap (voxels) after which a tile core's relative L2 truncation error, estimated
/// on `data` (a region of the field the plan solves at `alpha`), is at most `tol`; and that
/// estimate.
///
/// A tile solves x_T = Σ_k K_k ⊛ (d_k · 1_T), the untiled solve x = Σ_k K_k ⊛ d_k, with K_k
/// the impulse response of pair k's estimator: in a core at distance ≥ R from the tile's
/// edge the difference is made of data farther than R only, so it is at most of the size
/// of e_R = Σ_k (K_k · 1_{|r|>R}) ⊛ d_k (which counts every datum beyond R, not only those
/// outside the tile). The estimate is ‖e_R‖₂ / ‖x‖₂ on `data`'s zero-padded grid, R found
/// by bisection (voxels of x, to 1/64 of R).
///
/// Why not an energy fraction ([`kernel_radius_px`]): ‖K_{>R}‖₂ / ‖K‖₂ is the relative
/// error for white data only (E‖e‖² = σ² ‖K_{>R}‖²); smooth objects give correlated
/// data, which weight the tail's low frequencies — where the estimator reaches farthest.
/// Why not a worst-case bound: Young's inequality ‖e‖ ≤ Σ_k ‖K_k,>R‖₁ ‖d_k‖ holds for any
/// data but is loose by the kernel's oscillation (an L1 norm of a sign-changing tail).
/// The radius searched is at most `max_px` and half the probe grid's smaller side: when the
/// estimate is still above `tol` there, that radius and its estimate are returned (the
/// caller warns; [`max_overlap`] gives the largest overlap a memory budget allows).
///
/// Each estimate recomputes the kernels and the data's spectra rather than holding them
/// ([`TikhonovPlan::masked_response_energy`]: 16 bytes per padded voxel beside the plan, within
/// what the probe's solve is planned to hold): three 3D transforms per pair and one inverse,
/// for ‖x‖ and per bisection step.
pub fn kernel_tail_radius_px(
    plan: &TikhonovPlan,
    alpha: f64,
    data: &[ndarray::ArrayView3<f32>],
    voxel_yx_um: [f64; 2],
    tol: f64,
    max_px: usize,
) -> Result<(f64, f64)> {
    let pad = plan.pad_shape();
    let x2 = plan.masked_response_energy(data, alpha, |_, _| true)?;
    if x2 == 0.0 {
        return Ok((0.0, 0.0));
    }
    let (py, px) = (pad[1], pad[2]);
    let dist = |y: usize, x: usize| {
        let sy = y.min(py - y) as f64 * voxel_yx_um[0];
        let sx = x.min(px - x) as f64 * voxel_yx_um[1];
        (sy * sy + sx * sx).sqrt() / voxel_yx_um[1]
    };
    // relative error estimate with every datum beyond r voxels
    let rel = |r: f64| -> Result<f64> {
        Ok((plan.masked_response_energy(data, alpha, |y, x| dist(y, x) > r)? / x2).sqrt())
    };
    let (mut lo, mut hi) = (0usize, (py.min(px) / 2).min(max_px));
    let mut at_hi = rel(hi as f64)?;
    if at_hi > tol {
        return Ok((hi as f64, at_hi));
    }
    // to 1/64 of the radius: the overlap needs no finer step, each step costs 3 transforms
    // per pair and one inverse
    while hi - lo > (hi / 64).max(1) {
        let mid = (lo + hi) / 2;
        let e = rel(mid as f64)?;
        if e <= tol {
            hi = mid;
            at_hi = e;
        } else {
            lo = mid;
        }
    }
    Ok((hi as f64, at_hi))
}

/// What [`plan_tiling`] decided.
#[derive(Debug, Clone)]
pub struct TilingPlan {
    /// The layout (one tile covering the field when no tiling is needed).
    pub layout: TileLayout,
    /// Predicted peak of the untiled solve (bytes).
    pub untiled_bytes: u64,
    /// Predicted peak of one tile's solve (bytes; = untiled when not tiled).
    pub tile_bytes: u64,
    /// The budget it was planned for (bytes).
    pub budget: u64,
    /// The estimator kernel's reach the overlap comes from (voxels; 0 when not measured).
    pub kernel_radius_px: f64,
}

/// Chooses the tiling of a `field` solve: untiled when its predicted peak fits `budget`
/// and no `force_core` is given; otherwise the largest square core (a multiple of
/// [`CORE_ALIGN`]) whose tile fits, or `force_core`, with `overlap` voxels on each side
/// (from [`kernel_tail_radius_px`]; each Tikhonov or TV tile padded by [`tile_pad_xy`]). Errors when even
/// a [`CORE_ALIGN`] core does not fit the budget, when a forced core is not a multiple of
/// it, or when a forced core's tile does not fit the budget.
#[allow(clippy::too_many_arguments)]
pub fn plan_tiling(
    field: [usize; 3],
    voxel_um: [f64; 3],
    optics: &Optics,
    method: Method,
    pad_z: Option<usize>,
    budget: u64,
    force_core: Option<[usize; 2]>,
    overlap: usize,
    kernel_radius_px: f64,
) -> Result<TilingPlan> {
    let model = MemoryModel::of(method);
    let untiled = model.bytes(field, solve_shape(field, voxel_um, optics, pad_z)?);
    let ov = overlap;
    let tile_bytes = |l: &TileLayout| -> Result<u64> {
        let t = l.tile_shape();
        let auto = solve_shape(t, voxel_um, optics, pad_z)?;
        if method == Method::Stack2d {
            return Ok(model.bytes(t, auto));
        }
        let p = tile_pad_xy(
            t,
            voxel_um,
            optics,
            pad_z,
            l.overlap()[0].max(l.overlap()[1]),
        )?;
        Ok(model.bytes(t, [auto[0], t[1] + p, t[2] + p]))
    };
    let layout = match force_core {
        Some(c) => {
            if c.iter().any(|&v| v == 0 || v % CORE_ALIGN != 0) {
                return Err(ReconError::invalid(
                    "tile",
                    format!("{},{}", c[0], c[1]),
                    format!("tile cores must be positive multiples of {CORE_ALIGN} voxels"),
                ));
            }
            let l = TileLayout::new(field, c, [ov, ov])?;
            let need = tile_bytes(&l)?;
            if l.is_tiled() && need > budget {
                return Err(ReconError::invalid(
                    "tile",
                    format!("{},{}", c[0], c[1]),
                    format!(
                        "a tile of {:?} ({ov} voxels of overlap) is predicted to need {need} bytes, more than the memory budget of {budget} (method {method:?}): choose smaller cores or raise --max-memory",
                        l.tile_shape()
                    ),
                ));
            }
            l
        }
        None if untiled <= budget => TileLayout::new(field, [field[1], field[2]], [0, 0])?,
        None => {
            let max_n = field[1].max(field[2]);
            let mut best = None;
            let mut c = CORE_ALIGN;
            while c < max_n {
                let l = TileLayout::new(field, [c, c], [ov, ov])?;
                if tile_bytes(&l)? <= budget {
                    best = Some(l);
                } else {
                    break;
                }
                c += CORE_ALIGN;
            }
            best.ok_or_else(|| {
                ReconError::invalid(
                    "max_memory",
                    budget,
                    format!(
                        "even a {CORE_ALIGN}×{CORE_ALIGN} core with {ov} voxels of overlap needs more (method {method:?})"
                    ),
                )
            })?
        }
    };
    let tb = if layout.is_tiled() {
        tile_bytes(&layout)?
    } else {
        untiled
    };
    Ok(TilingPlan {
        layout,
        untiled_bytes: untiled,
        tile_bytes: tb,
        budget,
        kernel_radius_px,
    })
}

/// A capped overlap leaves cores at least this many times the overlap wide: past that, a
/// tile's padded area grows faster than the truncation error it removes.
pub const MIN_CORE_PER_OVERLAP: usize = 2;

/// Step (voxels) of the overlaps [`max_overlap`] tries.
const OVERLAP_STEP: usize = 8;

/// The largest overlap (a multiple of 8 voxels, at most half the field's smaller lateral
/// side) that a memory budget allows: `plan` is [`plan_tiling`] with every argument but the
/// overlap fixed, and an overlap is allowed when its plan is untiled, or its tile fits the
/// budget and (`forced_core` false) its core is at least [`MIN_CORE_PER_OVERLAP`] times the
/// overlap. 0 when none is.
pub fn max_overlap(
    field_yx: [usize; 2],
    forced_core: bool,
    plan: impl Fn(usize) -> Result<TilingPlan>,
) -> usize {
    let allowed = |o: usize| match plan(o) {
        Err(_) => false,
        Ok(p) if !p.layout.is_tiled() || forced_core => true,
        Ok(p) => p.layout.core()[0].min(p.layout.core()[1]) >= MIN_CORE_PER_OVERLAP * o,
    };
    let hi = field_yx[0].min(field_yx[1]) / 2 / OVERLAP_STEP;
    (0..=hi)
        .rev()
        .map(|k| k * OVERLAP_STEP)
        .find(|&o| allowed(o))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn read_runs_clip_to_the_field_or_repeat_it_with_its_gap() {
        // no period: the part inside the field
        assert_eq!(read_runs(-3, 10, 5, None), vec![(0..5, 3)]);
        assert_eq!(read_runs(2, 2, 5, None), vec![(2..4, 0)]);
        assert!(read_runs(7, 3, 5, None).is_empty());
        // period 7 (field 5, gap 2): coordinates −3..9 read 4 (field), 5, 6 (gap), 0..4,
        // 5, 6 (gap), 0..2
        assert_eq!(
            read_runs(-3, 12, 5, Some(7)),
            vec![(4..5, 0), (0..5, 3), (0..2, 10)]
        );
        // a period equal to the field: no gap, the runs tile the whole length
        let r = read_runs(-2, 9, 4, Some(4));
        assert_eq!(r, vec![(2..4, 0), (0..4, 2), (0..3, 6)]);
        // a period shorter than the field is not one: the field alone
        assert_eq!(read_runs(-1, 4, 5, Some(3)), vec![(0..3, 1)]);
    }

    #[test]
    fn max_overlap_is_the_largest_that_fits_and_leaves_wide_enough_cores() {
        let o = Optics::new(0.72, 1.4, 0.7).unwrap();
        let v = [0.5, 0.12, 0.12];
        let f = [32, 2048, 2048];
        let plan = |budget: u64, core: Option<[usize; 2]>| {
            move |ov: usize| plan_tiling(f, v, &o, Method::Tikhonov, Some(0), budget, core, ov, 0.0)
        };
        let budget = 1u64 << 30;
        let m = max_overlap([2048, 2048], false, plan(budget, None));
        assert!(m > 0 && m % OVERLAP_STEP == 0, "{m}");
        let p = plan(budget, None)(m).unwrap();
        assert!(p.tile_bytes <= budget && p.layout.core()[0] >= MIN_CORE_PER_OVERLAP * m);
        // the next step up either does not fit or leaves too narrow a core
        let q = plan(budget, None)(m + OVERLAP_STEP);
        assert!(q.map_or(true, |q| q.layout.core()[0]
            < MIN_CORE_PER_OVERLAP * (m + OVERLAP_STEP)));
        // a bigger budget allows at least as much; a forced core is held to the budget only
        assert!(max_overlap([2048, 2048], false, plan(4 * budget, None)) >= m);
        let forced = max_overlap([2048, 2048], true, plan(budget, Some([128, 128])));
        assert!(plan(budget, Some([128, 128]))(forced).is_ok());
        assert!(plan(budget, Some([128, 128]))(forced + OVERLAP_STEP).is_err());
        // nothing fits a budget below one aligned core
        assert_eq!(max_overlap([2048, 2048], false, plan(1 << 20, None)), 0);
    }

    #[test]
    fn layout_covers_the_field_once_with_one_tile_shape() {
        let l = TileLayout::new([4, 300, 200], [128, 64], [10, 7]).unwrap();
        assert_eq!(l.counts(), [3, 4]);
        let mut hits = vec![0u8; 300 * 200];
        for i in 0..l.count() {
            let t = l.tile(i);
            for y in 0..t.core_shape[0] {
                for x in 0..t.core_shape[1] {
                    hits[(t.core_origin[0] + y) * 200 + t.core_origin[1] + x] += 1;
                }
            }
            let (r, off) = t.read_range(0, 300, l.tile_shape()[1]);
            assert!(r.end <= 300 && off + r.len() <= l.tile_shape()[1]);
        }
        assert!(hits.iter().all(|&h| h == 1));
        assert_eq!(l.order()[0], l.central());
        assert_eq!(l.order().len(), 12);
        // an axis no larger than its core is not cut
        let l = TileLayout::new([4, 100, 200], [128, 64], [10, 7]).unwrap();
        assert_eq!(l.tile_shape(), [4, 100, 78]);
    }

    #[test]
    fn energy_radius_of_a_gaussian_matches_the_analytic_disc() {
        // h = exp(-r²/(2σ²)): |h|² has σ' = σ/√2 and the fraction inside r is
        // 1 − exp(−r²/(2σ'²)) = 1 − exp(−r²/σ²) (independent of the numerics here).
        let (n, s) = (128usize, 6.0f64);
        let h = Array3::from_shape_fn((3, n, n), |(_, y, x)| {
            let (dy, dx) = (y.min(n - y) as f64, x.min(n - x) as f64);
            (-(dy * dy + dx * dx) / (2.0 * s * s)).exp() as f32
        });
        let f: f64 = 0.995;
        let want = s * (-(1.0 - f).ln()).sqrt();
        let got = energy_radius(&h, [0.1, 0.1], f);
        assert!((got - want).abs() < 0.6, "{got} vs {want}");
    }

    #[test]
    fn sizes_parse_and_bad_ones_are_refused() {
        assert_eq!(parse_size("8G").unwrap(), 8 << 30);
        assert_eq!(parse_size("512MiB").unwrap(), 512 << 20);
        assert_eq!(parse_size("1.5g").unwrap(), 3 << 29);
        assert_eq!(parse_size("1000").unwrap(), 1000);
        for b in ["", "G", "8Q", "-1G", "0"] {
            assert!(parse_size(b).is_err(), "{b}");
        }
    }

    #[test]
    fn plan_tiles_only_past_the_budget_and_refuses_unaligned_cores() {
        let o = Optics::new(0.72, 1.4, 0.7).unwrap();
        let v = [0.5, 0.12, 0.12];
        let f = [32, 1024, 1024];
        let p = plan_tiling(
            f,
            v,
            &o,
            Method::Tikhonov,
            Some(0),
            u64::MAX,
            None,
            40,
            20.0,
        )
        .unwrap();
        assert!(!p.layout.is_tiled());
        let budget = p.untiled_bytes / 3;
        let p = plan_tiling(f, v, &o, Method::Tikhonov, Some(0), budget, None, 40, 20.0).unwrap();
        assert!(p.layout.is_tiled() && p.tile_bytes <= budget);
        assert_eq!(p.layout.core()[0] % CORE_ALIGN, 0);
        assert_eq!(p.layout.overlap(), [40, 40]);
        // TV needs more per voxel, so its cores are no larger
        let q = plan_tiling(f, v, &o, Method::Tv, Some(0), budget, None, 40, 20.0).unwrap();
        assert!(q.layout.core()[0] <= p.layout.core()[0]);
        assert!(plan_tiling(f, v, &o, Method::Tikhonov, Some(0), 1 << 20, None, 40, 20.0).is_err());
        assert!(plan_tiling(
            f,
            v,
            &o,
            Method::Tikhonov,
            Some(0),
            0,
            Some([100, 128]),
            40,
            20.0
        )
        .is_err());
    }
}
