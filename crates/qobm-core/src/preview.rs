//! PNG figures of volumes: orthogonal slices, depth-coded maximum-intensity projections,
//! log-magnitude Fourier views, plain 2D images, and line plots (through [`crate::plot`]).
//!
//! * Values map to grey levels through a [`Scaling`]; the default maps the 0.5th–99.5th
//!   percentile of the finite values shown to black–white.
//! * Panels are **aspect-true** and readable: one pixel is the same physical length (µm,
//!   or cycles/µm for Fourier views) along every axis, upscaled so that the main panel's
//!   longer side is at least [`MIN_PANEL`] pixels, the image area capped at [`MAX_SIDE`].
//! * Each figure carries what a reader needs: panel labels (`xy`, `xz`, `yz` with the
//!   slice position), a scale bar in µm, a colour bar with tick values in the volume's
//!   quantity ([`value_label`]), a depth key (colour → z in µm) for the MIP, axes in
//!   cycles/µm for Fourier views. The `*_figure` functions return where each part went.
//! * Files are handed over through [`crate::atomic`].
//!
//! ```
//! use qobm_core::{preview, Grid, Volume};
//! let g = Grid::new([8, 16, 16], [0.5, 0.25, 0.25]).unwrap();
//! let v = Volume::from_vec(g, (0..8 * 16 * 16).map(|i| (i % 7) as f32).collect()).unwrap();
//! let path = std::env::temp_dir().join(format!("qobm-preview-doc-{}.png", std::process::id()));
//! let fig = preview::orthoslices_figure(&v, &path, &Default::default()).unwrap();
//! assert!(fig.xy.w >= preview::MIN_PANEL as u32);
//! std::fs::remove_file(&path).unwrap();
//! ```

use std::path::Path;

use image::ExtendedColorType;
use ndarray::{Array2, Array3, ArrayView2, Axis};
use plotters::element::BitMapElement;
use plotters::prelude::*;

use crate::fft::{self, Direction};
use crate::plot::{self, Canvas, LinePlot};
pub use crate::plot::{ColourBar, PixelRect, ScaleBar};
use crate::{CoreError, Result, Volume, C32};

/// Longest side in pixels of a figure's image area (larger volumes are shown coarser).
pub const MAX_SIDE: usize = 1024;
/// The main panel's longer side in pixels, at least (unless [`MAX_SIDE`] caps it).
pub const MIN_PANEL: usize = 480;
/// Outer margin of figures in pixels.
const MARGIN: u32 = 20;
/// Gap between panels in pixels.
const GAP: u32 = 10;
/// Text size of panel labels and scale bars, in pixels.
const LABEL_FONT: u32 = 18;
/// Text size of tick numbers, in pixels.
const TICK_FONT: u32 = 16;
/// Width of a vertical colour bar (height of a horizontal one) in pixels.
const BAR: u32 = 22;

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

/// What a figure's colour bar is labelled with, for `vol`: its `quantity` metadata —
/// `dn` → `Δn`, `n` → `n`, `dpc` → `(a − b)/(a + b)` — or the quantity itself, or nothing.
pub fn value_label(vol: &Volume<f32>) -> String {
    match vol.meta().get("quantity").map(String::as_str) {
        Some("dn") => "Δn".into(),
        Some("n") | Some("ri") => "n".into(),
        Some("dpc") => "(a − b)/(a + b)".into(),
        Some(q) => q.into(),
        None => String::new(),
    }
}

/// Options of the volume figures.
#[derive(Debug, Clone, PartialEq, Default)]
#[non_exhaustive]
pub struct FigureOptions {
    /// Grey-level window.
    pub scaling: Scaling,
    /// Colour-bar label (with unit); `None` takes [`value_label`] of the volume.
    pub value_label: Option<String>,
}

impl FigureOptions {
    /// Options with this scaling and the volume's own label.
    pub fn scaled(scaling: Scaling) -> FigureOptions {
        FigureOptions {
            scaling,
            value_label: None,
        }
    }
    /// Options with this colour-bar label (e.g. `"Δn"`) and the default scaling.
    pub fn labelled(label: impl Into<String>) -> FigureOptions {
        FigureOptions {
            scaling: Scaling::default(),
            value_label: Some(label.into()),
        }
    }
}

/// Pixels per physical unit: at least one pixel per sample along the finest axis, at
/// least [`MIN_PANEL`] pixels along `main_um` (the main panel's longer side), and the
/// figure's image area `area_um` (width, height) no more than [`MAX_SIDE`].
fn pixels_per_unit(finest: f64, main_um: f64, area_um: [f64; 2]) -> f64 {
    let longest = area_um[0].max(area_um[1]);
    (1.0 / finest)
        .max(MIN_PANEL as f64 / main_um)
        .min(MAX_SIDE as f64 / longest)
}

/// Samples `img` (rows × cols) at output pixel `(ox, oy)` of an `out_w × out_h` panel that
/// covers it exactly: nearest sample, or bilinear between sample centres (falling back to
/// the nearest sample next to a non-finite value).
fn sample(img: ArrayView2<f32>, out: (u32, u32), (ox, oy): (u32, u32), bilinear: bool) -> f32 {
    let (rows, cols) = img.dim();
    let u = (ox as f64 + 0.5) * cols as f64 / out.0 as f64 - 0.5;
    let v = (oy as f64 + 0.5) * rows as f64 / out.1 as f64 - 0.5;
    let near = |t: f64, n: usize| (t.round().max(0.0) as usize).min(n - 1);
    let nearest = img[[near(v, rows), near(u, cols)]];
    if !bilinear {
        return nearest;
    }
    let (u, v) = (
        u.clamp(0.0, (cols - 1) as f64),
        v.clamp(0.0, (rows - 1) as f64),
    );
    let (c0, r0) = (u.floor() as usize, v.floor() as usize);
    let (c1, r1) = ((c0 + 1).min(cols - 1), (r0 + 1).min(rows - 1));
    let (fu, fv) = ((u - c0 as f64) as f32, (v - r0 as f64) as f32);
    let top = img[[r0, c0]] * (1.0 - fu) + img[[r0, c1]] * fu;
    let bottom = img[[r1, c0]] * (1.0 - fu) + img[[r1, c1]] * fu;
    let x = top * (1.0 - fv) + bottom * fv;
    if x.is_finite() {
        x
    } else {
        nearest
    }
}

/// Paints `img` as grey levels in window `(lo, hi)` into `r`, framed in black.
fn grey_panel(c: &mut Canvas, r: PixelRect, img: ArrayView2<f32>, (lo, hi): (f32, f32)) {
    c.paint(r, |ox, oy| {
        let g = grey(sample(img, (r.w, r.h), (ox, oy), true), lo, hi);
        [g, g, g]
    });
    frame(c, r);
}

/// A 1-pixel black frame just outside `r`.
fn frame(c: &mut Canvas, r: PixelRect) {
    let (x0, y0) = (r.x as i64 - 1, r.y as i64 - 1);
    let (x1, y1) = ((r.x + r.w) as i64, (r.y + r.h) as i64);
    for x in x0..=x1 {
        for y in [y0, y1] {
            if x >= 0 && y >= 0 {
                c.set(x as u32, y as u32, [0; 3]);
            }
        }
    }
    for y in y0..=y1 {
        for x in [x0, x1] {
            if x >= 0 && y >= 0 {
                c.set(x as u32, y as u32, [0; 3]);
            }
        }
    }
}

fn grey_map(t: f64) -> [u8; 3] {
    let g = (t.clamp(0.0, 1.0) * 255.0).round() as u8;
    [g, g, g]
}

/// A grey colour bar spanning the figure's image rows at column `x`.
fn side_bar(x: u32, top: u32, bottom: u32, (lo, hi): (f32, f32)) -> ColourBar {
    let y = top + 34;
    ColourBar {
        rect: PixelRect {
            x,
            y,
            w: BAR,
            h: bottom.saturating_sub(y).max(40),
        },
        low: lo as f64,
        high: hi as f64,
        horizontal: false,
    }
}

/// Where the parts of an [`orthoslices_figure`] went.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrthoFigure {
    /// Image size (width, height) in pixels.
    pub size: (u32, u32),
    /// The xy slice (x to the right, y down).
    pub xy: PixelRect,
    /// The xz slice, below xy (x to the right, z down).
    pub xz: PixelRect,
    /// The yz slice, right of xy (z to the right, y down).
    pub yz: PixelRect,
    /// Pixels per µm, the same along every axis.
    pub px_per_um: f64,
    /// The scale bar (in the xy panel).
    pub scale_bar: ScaleBar,
    /// The colour bar (grey, in the volume's quantity).
    pub colour_bar: ColourBar,
}

/// Writes xy, xz and yz slices through the centre (index `n/2` on each axis) as one PNG
/// figure with the default [`Scaling`] and the volume's own colour-bar label.
pub fn orthoslices(vol: &Volume<f32>, path: &Path) -> Result<()> {
    orthoslices_figure(vol, path, &FigureOptions::default()).map(|_| ())
}

/// [`orthoslices`] with an explicit scaling (computed over the three slices together).
pub fn orthoslices_scaled(vol: &Volume<f32>, path: &Path, scaling: Scaling) -> Result<()> {
    orthoslices_figure(vol, path, &FigureOptions::scaled(scaling)).map(|_| ())
}

/// The orthoslice figure: xy top-left, xz below it (z down), yz to its right (z to the
/// right), as in Fiji's orthogonal views; aspect-true, bilinear upscaling, each panel
/// labelled with its plane and slice position, a scale bar in the xy panel and a grey
/// colour bar with tick values on the right. Returns where each part went.
pub fn orthoslices_figure(
    vol: &Volume<f32>,
    path: &Path,
    opts: &FigureOptions,
) -> Result<OrthoFigure> {
    let [nz, ny, nx] = vol.shape();
    let [dz, dy, dx] = vol.grid().voxel_um();
    let v = vol.view();
    let xy = v.index_axis(Axis(0), nz / 2);
    let xz = v.index_axis(Axis(1), ny / 2);
    let yz = v.index_axis(Axis(2), nx / 2).reversed_axes(); // [y, z]
    let (lo, hi) = opts
        .scaling
        .window(xy.iter().chain(xz.iter()).chain(yz.iter()).copied());
    let [lz, ly, lx] = [nz as f64 * dz, ny as f64 * dy, nx as f64 * dx];
    let s = pixels_per_unit(dz.min(dy).min(dx), lx.max(ly), [lx + lz, ly + lz]);
    let px = |l: f64| ((l * s).round() as u32).max(1);
    let (wx, hy, dzp) = (px(lx), px(ly), px(lz));
    let (x0, y0) = (MARGIN, MARGIN);
    let r_xy = PixelRect {
        x: x0,
        y: y0,
        w: wx,
        h: hy,
    };
    let r_xz = PixelRect {
        x: x0,
        y: y0 + hy + GAP,
        w: wx,
        h: dzp,
    };
    let r_yz = PixelRect {
        x: x0 + wx + GAP,
        y: y0,
        w: dzp,
        h: hy,
    };
    let bottom = r_xz.y + r_xz.h;
    let bar = side_bar(r_yz.x + r_yz.w + 36, y0, bottom, (lo, hi));
    let mut c = Canvas::new(bar.rect.x + BAR + 100, bottom + MARGIN, [255; 3]);
    grey_panel(&mut c, r_xy, xy, (lo, hi));
    grey_panel(&mut c, r_xz, xz, (lo, hi));
    grey_panel(&mut c, r_yz, yz, (lo, hi));
    let at = |axis: &str, i: usize, d: f64| {
        let um = plot::trim_number((i as f64 * d * 100.0).round() / 100.0);
        format!("   {axis} = {um} µm")
    };
    c.draw(|root| {
        let pad = 6;
        for (r, name, pos) in [
            (r_xy, "xy", at("z", nz / 2, dz)),
            (r_xz, "xz", at("y", ny / 2, dy)),
            (r_yz, "yz", at("x", nx / 2, dx)),
        ] {
            // On a narrow panel, the plane's name alone.
            let full = format!("{name}{pos}");
            let fits = (full.chars().count() as u32) * LABEL_FONT * 6 / 10 + 2 * pad < r.w;
            let t = if fits { full } else { name.to_string() };
            plot::label_on_image(
                root,
                &t,
                ((r.x + pad) as i32, (r.y + pad) as i32),
                LABEL_FONT,
            )?;
        }
        Ok(())
    })?;
    let scale_bar = plot::scale_bar(&mut c, r_xy, s, LABEL_FONT)?;
    let label = opts.value_label.clone().unwrap_or_else(|| value_label(vol));
    plot::colour_bar(&mut c, bar, &grey_map, &label, TICK_FONT)?;
    c.save(path)?;
    Ok(OrthoFigure {
        size: (c.w, c.h),
        xy: r_xy,
        xz: r_xz,
        yz: r_yz,
        px_per_um: s,
        scale_bar,
        colour_bar: bar,
    })
}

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

/// Where the parts of a [`depth_mip_figure`] went.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MipFigure {
    /// Image size (width, height) in pixels.
    pub size: (u32, u32),
    /// The projection (x to the right, y down).
    pub image: PixelRect,
    /// Pixels per µm (x and y).
    pub px_per_um: f64,
    /// The scale bar (in the projection).
    pub scale_bar: ScaleBar,
    /// The depth key: hue against z in µm (`low` = 0 at the left, `high` = `(nz − 1) dz`).
    pub depth_key: ColourBar,
}

/// Depth-coded maximum-intensity projection (as the seed's Fig. 4): brightness is the
/// percentile-scaled maximum along z, hue the depth where it occurs ([`depth_hue`]).
/// See [`depth_mip_figure`].
pub fn depth_mip(vol: &Volume<f32>, path: &Path) -> Result<()> {
    depth_mip_figure(vol, path).map(|_| ())
}

/// The depth-coded MIP figure: the projection aspect-true and upscaled (nearest sample, so
/// that each pixel's hue is one plane's), a label, a scale bar, and below it the depth key
/// — the hue bar from the first plane (left) to the last (right) with ticks in µm.
pub fn depth_mip_figure(vol: &Volume<f32>, path: &Path) -> Result<MipFigure> {
    let [nz, ny, nx] = vol.shape();
    let [dz, dy, dx] = vol.grid().voxel_um();
    let (m, d) = mip_with_depth(vol);
    let (lo, hi) = Scaling::default().window(m.iter().copied());
    let (lx, ly) = (nx as f64 * dx, ny as f64 * dy);
    let s = pixels_per_unit(dy.min(dx), lx.max(ly), [lx, ly]);
    let (w, h) = (
        ((lx * s).round() as u32).max(1),
        ((ly * s).round() as u32).max(1),
    );
    let image = PixelRect {
        x: MARGIN,
        y: MARGIN,
        w,
        h,
    };
    let key = ColourBar {
        rect: PixelRect {
            x: MARGIN,
            y: MARGIN + h + 18,
            w,
            h: BAR - 4,
        },
        low: 0.0,
        high: nz.saturating_sub(1) as f64 * dz,
        horizontal: true,
    };
    let height = key.rect.y + key.rect.h + 2 * TICK_FONT + 34 + MARGIN;
    let mut c = Canvas::new(w + 2 * MARGIN + 30, height, [255; 3]);
    let depth = d.mapv(|z| z as f32);
    c.paint(image, |ox, oy| {
        let val = grey(sample(m.view(), (w, h), (ox, oy), false), lo, hi) as f64 / 255.0;
        let z = sample(depth.view(), (w, h), (ox, oy), false) as usize;
        hsv(depth_hue(z, nz), 1.0, val)
    });
    frame(&mut c, image);
    c.draw(|root| {
        plot::label_on_image(
            root,
            "depth-coded MIP",
            ((MARGIN + 6) as i32, (MARGIN + 6) as i32),
            LABEL_FONT,
        )
        .map(|_| ())
    })?;
    let scale_bar = plot::scale_bar(&mut c, image, s, LABEL_FONT)?;
    let hue_map = |t: f64| hsv(270.0 * t, 1.0, 1.0);
    plot::colour_bar(&mut c, key, &hue_map, "depth z (µm)", TICK_FONT)?;
    c.save(path)?;
    Ok(MipFigure {
        size: (c.w, c.h),
        image,
        px_per_um: s,
        scale_bar,
        depth_key: key,
    })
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

/// Where the parts of a [`fourier_figure`] went.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FourierFigure {
    /// Image size (width, height) in pixels.
    pub size: (u32, u32),
    /// The kx–ky plane at kz = 0 (kx to the right, ky up) and the kx–kz plane at ky = 0
    /// (kx to the right, kz up), inside their axes.
    pub panels: [PixelRect; 2],
    /// Pixels per cycle/µm, the same along every axis.
    pub px_per_cycle_um: f64,
    /// The colour bar (grey, `log10(1 + |F|)`).
    pub colour_bar: ColourBar,
}

/// Log-magnitude Fourier views (as the seed's Fig. 5 insets). See [`fourier_figure`].
pub fn fourier_views(vol: &Volume<f32>, path: &Path) -> Result<()> {
    fourier_figure(vol, path).map(|_| ())
}

/// The Fourier figure: kx–ky at kz = 0 on the left, kx–kz at ky = 0 on the right (see
/// [`fourier_planes`]), aspect-true in cycles/µm with axes, ticks and labels in cycles/µm,
/// nearest-sample upscaling, and a grey colour bar of `log10(1 + |F|)` spanning the 1st–
/// 99.9th percentile over both planes (the DC peak would otherwise swamp the rest).
pub fn fourier_figure(vol: &Volume<f32>, path: &Path) -> Result<FourierFigure> {
    let [nz, ny, nx] = vol.shape();
    let [dz, dy, dx] = vol.grid().voxel_um();
    let (kxy, kxz) = fourier_planes(vol);
    let (lo, hi) = Scaling::Percentile {
        low: 1.0,
        high: 99.9,
    }
    .window(kxy.iter().chain(kxz.iter()).copied());
    // Extents 1/d (cycles/µm), pitches 1/(n d); fftshifted index i is k = (i − n/2)/(n d).
    let (ex, ey, ez) = (1.0 / dx, 1.0 / dy, 1.0 / dz);
    let pitch = (ex / nx as f64).min(ey / ny as f64).min(ez / nz as f64);
    let s = pixels_per_unit(pitch, ex.max(ey), [ex + ex, ey.max(ez)]) * 0.75;
    let px = |l: f64| ((l * s).round() as u32).max(1);
    let (wx, hy, hz) = (px(ex), px(ey), px(ez));
    let range = |n: usize, d: f64| {
        let k = |i: f64| (i - (n / 2) as f64) / (n as f64 * d);
        k(-0.5)..k(n as f64 - 0.5)
    };
    // Per panel: label areas left 70, bottom 56, caption 34 on top, 14 right.
    let (left, bottom, top, right) = (70u32, 56u32, 34u32, 14u32);
    let chart_h = top + hy.max(hz) + bottom;
    let chart_w = left + wx + right;
    let bar = side_bar(
        MARGIN + 2 * chart_w + GAP + 24,
        MARGIN,
        MARGIN + top + hy.max(hz),
        (lo, hi),
    );
    let mut c = Canvas::new(bar.rect.x + BAR + 90, MARGIN + chart_h + MARGIN, [255; 3]);
    let planes = [
        (
            kxy.view(),
            hy,
            range(ny, dy),
            "kx–ky  (kz = 0)",
            "ky (cycles/µm)",
        ),
        (
            kxz.view(),
            hz,
            range(nz, dz),
            "kx–kz  (ky = 0)",
            "kz (cycles/µm)",
        ),
    ];
    let panels = c.draw(|root| {
        let mut panels = [PixelRect {
            x: 0,
            y: 0,
            w: 0,
            h: 0,
        }; 2];
        for (i, (img, ph, yr, caption, ydesc)) in planes.into_iter().enumerate() {
            let x = MARGIN + i as u32 * (chart_w + GAP);
            let y = MARGIN + (hy.max(hz) - ph); // bottoms aligned
            let area = root.clone().shrink((x, y), (chart_w, top + ph + bottom));
            let cap = plot::style(
                LABEL_FONT,
                BLACK,
                plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Bottom,
                ),
            );
            let cx = (x + left + wx / 2) as i32;
            plot::text(root, caption, (cx, (y + top) as i32 - 8), &cap)?;
            let mut chart = ChartBuilder::on(&area)
                .margin_right(right)
                .margin_top(top)
                .x_label_area_size(bottom)
                .y_label_area_size(left)
                .build_cartesian_2d(range(nx, dx), yr)
                .map_err(plot::draw_err)?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_desc("kx (cycles/µm)")
                .y_desc(ydesc)
                .x_labels(7)
                .y_labels(5)
                .label_style((plot::FONT, TICK_FONT as f64))
                .axis_desc_style((plot::FONT, TICK_FONT as f64 + 1.0))
                .draw()
                .map_err(plot::draw_err)?;
            let (xs, ys) = chart.plotting_area().get_pixel_range();
            let r = PixelRect {
                x: xs.start as u32,
                y: ys.start as u32,
                w: (xs.end - xs.start) as u32,
                h: (ys.end - ys.start) as u32,
            };
            // Rows of the panel run from the highest k (top) to the lowest.
            let mut buf = Vec::with_capacity(r.w as usize * r.h as usize * 3);
            for oy in 0..r.h {
                for ox in 0..r.w {
                    let v = sample(img, (r.w, r.h), (ox, r.h - 1 - oy), false);
                    buf.extend(grey_map(grey(v, lo, hi) as f64 / 255.0));
                }
            }
            let el = BitMapElement::with_owned_buffer((r.x as i32, r.y as i32), (r.w, r.h), buf)
                .ok_or_else(|| plot::draw_err("Fourier panel buffer size"))?;
            root.draw(&el).map_err(plot::draw_err)?;
            panels[i] = r;
        }
        Ok(panels)
    })?;
    plot::colour_bar(&mut c, bar, &grey_map, "log₁₀(1 + |F|)", TICK_FONT)?;
    c.save(path)?;
    Ok(FourierFigure {
        size: (c.w, c.h),
        panels,
        px_per_cycle_um: panels[0].w as f64 / ex,
        colour_bar: bar,
    })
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
    let size = |n: usize, f: &'static str| {
        u32::try_from(n).map_err(|_| CoreError::invalid(f, n, "too large for PNG"))
    };
    plot::save_png(
        path,
        &px,
        size(w, "width")?,
        size(h, "height")?,
        ExtendedColorType::L8,
    )
}

/// Size of [`line_plot_png`] images (width, height) in pixels.
pub const PLOT_SIZE: (usize, usize) = (plot::PLOT_SIZE.0 as usize, plot::PLOT_SIZE.1 as usize);

/// A line plot of one or more unnamed series `ys[k][i]` against `x[i]` without axis
/// labels; prefer [`plot::LinePlot`], which takes axis labels with units. Non-finite
/// points break the line.
pub fn line_plot_png(x: &[f64], ys: &[&[f64]], path: &Path) -> Result<()> {
    let named: Vec<(&str, &[f64])> = ys.iter().map(|y| ("", *y)).collect();
    line_plot_png_named(x, &named, path)
}

/// [`line_plot_png`] with a legend of the non-empty names.
pub fn line_plot_png_named(x: &[f64], series: &[(&str, &[f64])], path: &Path) -> Result<()> {
    line_plot_labelled(x, series, ("", ""), path).map(|_| ())
}

/// Series `(name, y)` against `x` with axis labels `(x_label, y_label)` (units included,
/// e.g. `("z (µm)", "Δn")`): a [`plot::LinePlot`] of lines, written to `path`. Errors: fewer
/// than 2 positions, a series of another length.
pub fn line_plot_labelled(
    x: &[f64],
    series: &[(&str, &[f64])],
    (x_label, y_label): (&str, &str),
    path: &Path,
) -> Result<plot::PlotFrame> {
    if x.len() < 2 {
        return Err(CoreError::invalid(
            "x",
            x.len(),
            "a line plot needs at least 2 points",
        ));
    }
    series
        .iter()
        .fold(LinePlot::new(x_label, y_label), |p, (name, y)| {
            p.line(*name, x, y)
        })
        .write_png(path)
}
