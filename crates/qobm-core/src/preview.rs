//! PNG previews of volumes: orthogonal slices, depth-coded maximum-intensity projections,
//! log-magnitude Fourier views, plain 2D images and line plots.
//!
//! * Grey levels come from a [`Scaling`]; the default maps the 0.5th–99.5th percentile
//!   of the finite values shown to black–white.
//! * Panels of volumes are **aspect-corrected**: one output pixel is the same physical
//!   length (µm, or cycles/µm for Fourier views) along every axis, resampled nearest-
//!   neighbour, with the longest side capped at [`MAX_SIDE`] pixels.
//! * Files are written to a temporary name in the same directory and renamed.
//!
//! ```
//! use qobm_core::{preview, Grid, Volume};
//! let g = Grid::new([8, 16, 16], [0.5, 0.25, 0.25]).unwrap();
//! let v = Volume::from_vec(g, (0..8 * 16 * 16).map(|i| (i % 7) as f32).collect()).unwrap();
//! let path = std::env::temp_dir().join(format!("qobm-preview-doc-{}.png", std::process::id()));
//! preview::orthoslices(&v, &path).unwrap();
//! std::fs::remove_file(&path).unwrap();
//! ```

use std::path::Path;

use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use ndarray::{Array2, Array3, ArrayView2, Axis};

use crate::fft::{self, Direction};
use crate::{CoreError, Result, Volume, C32};

/// Longest side of a preview panel in pixels (larger volumes are shown coarser).
pub const MAX_SIDE: usize = 1024;
/// Grey level of the gaps between panels.
const GAP_GREY: u8 = 40;
/// Gap between panels in pixels.
const GAP: usize = 4;

/// How values map to grey levels.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Scaling {
    /// The minimum and maximum of the finite values map to black and white.
    MinMax,
    /// The `low`-th and `high`-th percentiles (0..=100) map to black and white.
    Percentile {
        /// Lower percentile, e.g. 0.5.
        low: f64,
        /// Upper percentile, e.g. 99.5.
        high: f64,
    },
    /// A fixed window in data units.
    Fixed {
        /// Value shown black.
        min: f32,
        /// Value shown white.
        max: f32,
    },
}

impl Default for Scaling {
    fn default() -> Self {
        Scaling::Percentile {
            low: 0.5,
            high: 99.5,
        }
    }
}

impl Scaling {
    /// The `(black, white)` window for `values` (non-finite values ignored; allocates a
    /// copy of the finite values for percentiles).
    pub fn window(&self, values: impl Iterator<Item = f32>) -> (f32, f32) {
        match *self {
            Scaling::Fixed { min, max } => (min, max),
            Scaling::MinMax => values
                .filter(|v| v.is_finite())
                .fold(None, |acc: Option<(f32, f32)>, v| match acc {
                    None => Some((v, v)),
                    Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
                })
                .unwrap_or((0.0, 0.0)),
            Scaling::Percentile { low, high } => {
                let mut v: Vec<f32> = values.filter(|v| v.is_finite()).collect();
                (percentile(&mut v, low), percentile(&mut v, high))
            }
        }
    }
}

/// The `p`-th percentile (0..=100, nearest rank on `(n-1) p / 100`) of finite `v`
/// (reorders `v`); 0 for an empty slice.
pub fn percentile(v: &mut [f32], p: f64) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let k = ((p.clamp(0.0, 100.0) / 100.0) * (v.len() - 1) as f64).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    *x
}

/// Grey level 0..=255 of `v` in the window `(lo, hi)`; NaN and empty windows give 0.
fn grey(v: f32, lo: f32, hi: f32) -> u8 {
    let t = (v - lo) / (hi - lo);
    if t.is_nan() || hi <= lo {
        return if v > lo { 255 } else { 0 };
    }
    (t.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// An RGB canvas.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize, bg: [u8; 3]) -> Canvas {
        let px = bg.iter().copied().cycle().take(w * h * 3).collect();
        Canvas { w, h, px }
    }
    fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = (y * self.w + x) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }
    /// Draws `img` (grey levels, rows × cols) resampled to `out_h × out_w` at `(x0, y0)`.
    fn blit(&mut self, img: &Array2<u8>, x0: usize, y0: usize, out_w: usize, out_h: usize) {
        let (rows, cols) = img.dim();
        for oy in 0..out_h {
            let r = ((oy * rows) / out_h).min(rows - 1);
            for ox in 0..out_w {
                let c = ((ox * cols) / out_w).min(cols - 1);
                let g = img[[r, c]];
                self.set(x0 + ox, y0 + oy, [g, g, g]);
            }
        }
    }
    fn save(&self, path: &Path) -> Result<()> {
        save_png(path, &self.px, self.w, self.h, ExtendedColorType::Rgb8)
    }
}

/// Encodes a PNG in memory and writes it via a temporary file + rename.
fn save_png(path: &Path, px: &[u8], w: usize, h: usize, ct: ExtendedColorType) -> Result<()> {
    let mut buf = Vec::new();
    let (w32, h32) = (
        u32::try_from(w).map_err(|_| CoreError::invalid("width", w, "too large for PNG"))?,
        u32::try_from(h).map_err(|_| CoreError::invalid("height", h, "too large for PNG"))?,
    );
    PngEncoder::new(&mut buf)
        .write_image(px, w32, h32, ct)
        .map_err(|e| CoreError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(crate::tiff::temp_name(&name));
    std::fs::write(&tmp, &buf).map_err(|e| CoreError::Io {
        path: tmp.clone(),
        source: e,
    })?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        CoreError::Io {
            path: path.to_path_buf(),
            source: e,
        }
    })
}

/// Scale factor: pixels per µm so that the finest axis gets ≥ 1 pixel per sample, capped
/// by [`MAX_SIDE`] on the longest extent.
fn pixels_per_um(pitch_um: &[f64], extent_um: &[f64]) -> f64 {
    let fine = pitch_um.iter().copied().fold(f64::INFINITY, f64::min);
    let longest = extent_um.iter().copied().fold(0.0, f64::max);
    (1.0 / fine).min(MAX_SIDE as f64 / longest)
}

fn to_grey(a: ArrayView2<f32>, lo: f32, hi: f32) -> Array2<u8> {
    a.map(|&v| grey(v, lo, hi))
}

/// Writes xy, xz and yz slices through the centre as one PNG (default [`Scaling`]).
///
/// Layout: xy top-left, xz below it (z downwards), yz to its right (z to the right), as
/// in Fiji's orthogonal views; aspect-corrected for the voxel size.
pub fn orthoslices(vol: &Volume<f32>, path: &Path) -> Result<()> {
    orthoslices_scaled(vol, path, Scaling::default())
}

/// [`orthoslices`] with an explicit scaling (computed over the three slices together).
pub fn orthoslices_scaled(vol: &Volume<f32>, path: &Path, scaling: Scaling) -> Result<()> {
    let [nz, ny, nx] = vol.shape();
    let [dz, dy, dx] = vol.grid().voxel_um();
    let v = vol.view();
    let xy = v.index_axis(Axis(0), nz / 2);
    let xz = v.index_axis(Axis(1), ny / 2);
    let yz = v.index_axis(Axis(2), nx / 2).reversed_axes(); // [y, z]
    let (lo, hi) = scaling.window(xy.iter().chain(xz.iter()).chain(yz.iter()).copied());
    let [lz, ly, lx] = [nz as f64 * dz, ny as f64 * dy, nx as f64 * dx];
    let s = pixels_per_um(&[dz, dy, dx], &[lz + ly, lx + lz]);
    let px = |l: f64| ((l * s).round() as usize).max(1);
    let (wx, hy, dzp) = (px(lx), px(ly), px(lz));
    let mut c = Canvas::new(wx + GAP + dzp, hy + GAP + dzp, [GAP_GREY; 3]);
    c.blit(&to_grey(xy, lo, hi), 0, 0, wx, hy);
    c.blit(&to_grey(xz, lo, hi), 0, hy + GAP, wx, dzp);
    c.blit(&to_grey(yz, lo, hi), wx + GAP, 0, dzp, hy);
    c.save(path)
}

/// Height in pixels of the depth key under a [`depth_mip`] image.
pub const DEPTH_KEY: usize = 24;

/// Hue in degrees for depth index `z` of `nz`: red (0°) at the top, violet (270°) deepest.
pub fn depth_hue(z: usize, nz: usize) -> f64 {
    if nz <= 1 {
        0.0
    } else {
        270.0 * z as f64 / (nz - 1) as f64
    }
}

/// HSV (hue in degrees, s and v in 0..=1) to 8-bit RGB.
fn hsv(h: f64, s: f64, v: f64) -> [u8; 3] {
    let c = v * s;
    let hp = (h.rem_euclid(360.0)) / 60.0;
    let x = c * (1.0 - (hp % 2.0 - 1.0).abs());
    let (r, g, b) = match hp as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|u| ((u + m).clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// The maximum over z and the z index where it occurs, per (y, x) (allocates two planes).
/// NaN voxels are skipped; a column of NaN gives NaN at depth 0.
pub fn mip_with_depth(vol: &Volume<f32>) -> (Array2<f32>, Array2<usize>) {
    let [_, ny, nx] = vol.shape();
    let mut m = Array2::from_elem((ny, nx), f32::NAN);
    let mut d = Array2::zeros((ny, nx));
    for (z, plane) in vol.view().outer_iter().enumerate() {
        ndarray::Zip::from(&mut m)
            .and(&mut d)
            .and(&plane)
            .for_each(|m, d, &v| {
                if v > *m || (m.is_nan() && !v.is_nan()) {
                    *m = v;
                    *d = z;
                }
            });
    }
    (m, d)
}

/// Depth-coded maximum-intensity projection (as the seed's Fig. 4): brightness is the
/// percentile-scaled maximum along z, hue the depth where it occurs ([`depth_hue`]).
/// Aspect-corrected for dx/dy. Below the image, a depth key [`DEPTH_KEY`] pixels tall: a
/// hue bar from the first plane (left) to the last (right), labelled with their depths
/// in µm (0 and `(nz - 1) dz`).
pub fn depth_mip(vol: &Volume<f32>, path: &Path) -> Result<()> {
    let [nz, ny, nx] = vol.shape();
    let [_, dy, dx] = vol.grid().voxel_um();
    let (m, d) = mip_with_depth(vol);
    let (lo, hi) = Scaling::default().window(m.iter().copied());
    let s = pixels_per_um(&[dy, dx], &[ny as f64 * dy, nx as f64 * dx]);
    let (w, h) = (
        ((nx as f64 * dx * s).round() as usize).max(1),
        ((ny as f64 * dy * s).round() as usize).max(1),
    );
    let mut c = Canvas::new(w, h + DEPTH_KEY, [0; 3]);
    for ox in 0..w {
        let hue = if w > 1 {
            270.0 * ox as f64 / (w - 1) as f64
        } else {
            0.0
        };
        for oy in h + 2..h + 10 {
            c.set(ox, oy, hsv(hue, 1.0, 1.0));
        }
    }
    let deepest = label((nz.saturating_sub(1)) as f64 * vol.grid().voxel_um()[0]);
    text(&mut c, "0", 0, h + 12, [255; 3]);
    text(
        &mut c,
        &deepest,
        w.saturating_sub(deepest.len() * 8),
        h + 12,
        [255; 3],
    );
    for oy in 0..h {
        let r = ((oy * ny) / h).min(ny - 1);
        for ox in 0..w {
            let col = ((ox * nx) / w).min(nx - 1);
            let val = grey(m[[r, col]], lo, hi) as f64 / 255.0;
            c.set(ox, oy, hsv(depth_hue(d[[r, col]], nz), 1.0, val));
        }
    }
    c.save(path)
}

/// `log10(1 + |F|)` of the volume's 3D DFT on two planes, fftshifted (zero frequency at
/// index `n/2`): kx–ky at qz = 0 (`[ny, nx]`) and kx–kz at qy = 0 (`[nz, nx]`).
///
/// By the projection-slice theorem the qz = 0 plane of the 3D DFT is the 2D DFT of the
/// sum over z (and likewise for qy = 0), so only two 2D FFTs are computed (allocates the
/// two projections).
pub fn fourier_planes(vol: &Volume<f32>) -> (Array2<f32>, Array2<f32>) {
    let v = vol.view();
    let plane = |proj: Array2<f32>| -> Array2<f32> {
        let (r, c) = proj.dim();
        let mut a =
            Array3::<C32>::from_shape_fn((1, r, c), |(_, i, j)| C32::new(proj[[i, j]], 0.0));
        fft::fft2_planes(&mut a, Direction::Forward);
        let mag = a.map(|z| (1.0 + z.norm()).log10());
        // fftshift only the two plane axes (the singleton axis is unchanged by fftshift).
        fft::fftshift(mag.view()).index_axis_move(Axis(0), 0)
    };
    let sum_z = v.sum_axis(Axis(0)); // [ny, nx]
    let sum_y = v.sum_axis(Axis(1)); // [nz, nx]
    (plane(sum_z), plane(sum_y))
}

/// Log-magnitude Fourier views (as the seed's Fig. 5 insets): kx–ky at qz = 0 on the left,
/// kx–kz at qy = 0 on the right (kz downwards), fftshifted, aspect-corrected in cycles/µm.
/// Grey levels span the 1st–99.9th percentile of `log10(1 + |F|)` over both planes (the
/// DC peak would otherwise swamp the rest). See [`fourier_planes`].
pub fn fourier_views(vol: &Volume<f32>, path: &Path) -> Result<()> {
    let [nz, ny, nx] = vol.shape();
    let [dz, dy, dx] = vol.grid().voxel_um();
    let (kxy, kxz) = fourier_planes(vol);
    let (lo, hi) = Scaling::Percentile {
        low: 1.0,
        high: 99.9,
    }
    .window(kxy.iter().chain(kxz.iter()).copied());
    // Extents 1/d (cycles/µm), pitches 1/(n d).
    let (ex, ey, ez) = (1.0 / dx, 1.0 / dy, 1.0 / dz);
    let s = pixels_per_um(
        &[ex / nx as f64, ey / ny as f64, ez / nz as f64],
        &[ex + ex, ey.max(ez)],
    );
    let px = |l: f64| ((l * s).round() as usize).max(1);
    let (wx, hy, hz) = (px(ex), px(ey), px(ez));
    let mut c = Canvas::new(wx + GAP + wx, hy.max(hz), [GAP_GREY; 3]);
    c.blit(&to_grey(kxy.view(), lo, hi), 0, 0, wx, hy);
    c.blit(&to_grey(kxz.view(), lo, hi), wx + GAP, 0, wx, hz);
    c.save(path)
}

/// Writes a 2D array (rows = y) as an 8-bit greyscale PNG, one pixel per sample.
pub fn image2d(plane: ArrayView2<f32>, path: &Path, scaling: Scaling) -> Result<()> {
    let (h, w) = plane.dim();
    if h == 0 || w == 0 {
        return Err(CoreError::invalid(
            "plane",
            format!("{h} x {w}"),
            "must not be empty",
        ));
    }
    let (lo, hi) = scaling.window(plane.iter().copied());
    let px: Vec<u8> = plane.iter().map(|&v| grey(v, lo, hi)).collect();
    save_png(path, &px, w, h, ExtendedColorType::L8)
}

/// Size of [`line_plot_png`] images.
pub const PLOT_SIZE: (usize, usize) = (640, 400);
const MARGIN: usize = 44;
const PALETTE: [[u8; 3]; 6] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
    [255, 127, 14],
    [0, 0, 0],
];

/// 3x5 glyphs for axis labels: digits, '.', '-', 'e', '+'.
fn glyph(ch: char) -> Option<[u8; 5]> {
    Some(match ch {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        'e' => [0, 7, 7, 4, 7],
        // upper case, for legends (other text is drawn upper-cased, see `legend`)
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '_' => [0, 0, 0, 0, 7],
        '=' => [0, 7, 0, 7, 0],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        _ => return None,
    })
}

/// Draws `s` with 3x5 glyphs scaled 2x, top-left at (x, y).
fn text(c: &mut Canvas, s: &str, x: usize, y: usize, colour: [u8; 3]) {
    for (i, ch) in s.chars().enumerate() {
        let Some(g) = glyph(ch) else { continue };
        for (r, bits) in g.iter().enumerate() {
            for b in 0..3 {
                if bits & (4 >> b) != 0 {
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        c.set(x + i * 8 + b * 2 + dx, y + r * 2 + dy, colour);
                    }
                }
            }
        }
    }
}

fn label(v: f64) -> String {
    if v == 0.0 || (1e-2..1e4).contains(&v.abs()) {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.2e}")
    }
}

/// A line plot of one or more series `ys[k][i]` against `x[i]` ([`PLOT_SIZE`] pixels):
/// axes box, min/max labels on both axes, one colour per series. Non-finite points break
/// the line. For profiles and entropy-vs-depth curves.
pub fn line_plot_png(x: &[f64], ys: &[&[f64]], path: &Path) -> Result<()> {
    let named: Vec<(&str, &[f64])> = ys.iter().map(|y| ("", *y)).collect();
    line_plot_png_named(x, &named, path)
}

/// [`line_plot_png`] with a legend: each non-empty name is written, upper-cased, in its
/// series' colour in the top-right corner (letters, digits and `_ = / ( ) . - +`; other
/// characters are left out).
pub fn line_plot_png_named(x: &[f64], series: &[(&str, &[f64])], path: &Path) -> Result<()> {
    let ys: Vec<&[f64]> = series.iter().map(|s| s.1).collect();
    if x.len() < 2 {
        return Err(CoreError::invalid(
            "x",
            x.len(),
            "a line plot needs at least 2 points",
        ));
    }
    if let Some(bad) = ys.iter().find(|y| y.len() != x.len()) {
        return Err(CoreError::ShapeMismatch {
            context: "line_plot_png series".into(),
            expected: vec![x.len()],
            got: vec![bad.len()],
        });
    }
    let range = |it: &mut dyn Iterator<Item = f64>| {
        it.filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            })
    };
    let (x0, x1) = range(&mut x.iter().copied());
    let (mut y0, mut y1) = range(&mut ys.iter().flat_map(|y| y.iter().copied()));
    if !(x0.is_finite() && x1 > x0) {
        return Err(CoreError::invalid(
            "x",
            format!("{x0}..{x1}"),
            "needs at least two distinct finite values",
        ));
    }
    if !y0.is_finite() {
        (y0, y1) = (0.0, 1.0);
    }
    if y1 <= y0 {
        (y0, y1) = (y0 - 0.5, y0 + 0.5);
    }
    let (w, h) = PLOT_SIZE;
    let mut c = Canvas::new(w, h, [255; 3]);
    let (l, r, t, b) = (MARGIN + 16, w - 12, 12, h - MARGIN);
    for xx in l..=r {
        c.set(xx, t, [0; 3]);
        c.set(xx, b, [0; 3]);
    }
    for yy in t..=b {
        c.set(l, yy, [0; 3]);
        c.set(r, yy, [0; 3]);
    }
    text(&mut c, &label(x0), l, b + 6, [0; 3]);
    let xl = label(x1);
    text(&mut c, &xl, r.saturating_sub(xl.len() * 8), b + 6, [0; 3]);
    text(&mut c, &label(y1), 2, t, [0; 3]);
    text(&mut c, &label(y0), 2, b - 10, [0; 3]);
    let to_px = |xv: f64, yv: f64| -> (f64, f64) {
        (
            l as f64 + (xv - x0) / (x1 - x0) * (r - l) as f64,
            b as f64 - (yv - y0) / (y1 - y0) * (b - t) as f64,
        )
    };
    for (k, y) in ys.iter().enumerate() {
        let col = PALETTE[k % PALETTE.len()];
        for i in 1..x.len() {
            let (a, bb) = ((x[i - 1], y[i - 1]), (x[i], y[i]));
            if ![a.0, a.1, bb.0, bb.1].iter().all(|v| v.is_finite()) {
                continue;
            }
            let (p0, p1) = (to_px(a.0, a.1), to_px(bb.0, bb.1));
            let steps = ((p1.0 - p0.0).abs().max((p1.1 - p0.1).abs()).ceil() as usize).max(1);
            for sidx in 0..=steps {
                let f = sidx as f64 / steps as f64;
                let (px, py) = (p0.0 + f * (p1.0 - p0.0), p0.1 + f * (p1.1 - p0.1));
                c.set(px.round() as usize, py.round() as usize, col);
            }
        }
    }
    for (k, (name, _)) in series.iter().enumerate() {
        if name.is_empty() {
            continue;
        }
        let up = name.to_uppercase();
        let px = r.saturating_sub(up.chars().count() * 8 + 4);
        text(&mut c, &up, px, t + 4 + 14 * k, PALETTE[k % PALETTE.len()]);
    }
    c.save(path)
}
