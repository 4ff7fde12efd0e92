//! Figures drawn with `plotters` on an RGB bitmap and written as PNG: line plots with
//! labelled axes, ticks, legends and optional log axes ([`LinePlot`]), and the pieces the
//! volume previews of [`crate::preview`] share (colour bars, scale bars, panel labels).
//!
//! Text is set in DejaVu Sans, embedded from the `dejavu` crate and rasterised by
//! `ab_glyph` in this module's backend, so figures look the same on every machine and need
//! no system fonts (fontconfig, freetype); the font has µ, Δ, Greek and superscript digits.
//!
//! ```
//! use qobm_core::plot::LinePlot;
//! let z: Vec<f64> = (0..32).map(|i| i as f64 * 0.4).collect();
//! let dn: Vec<f64> = z.iter().map(|z| 0.02 * (-(z - 6.0f64).powi(2) / 4.0).exp()).collect();
//! let path = std::env::temp_dir().join(format!("qobm-plot-doc-{}.png", std::process::id()));
//! let frame = LinePlot::new("z (µm)", "Δn").line("truth", &z, &dn).write_png(&path).unwrap();
//! assert!(frame.x_range.0 <= 0.0 && frame.x_range.1 >= 12.4);
//! std::fs::remove_file(&path).unwrap();
//! ```

use std::io::Write;
use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use plotters::prelude::{BitMapBackend, DrawingArea};
use plotters_backend::{
    BackendColor, BackendCoord, BackendTextStyle, DrawingBackend, DrawingErrorKind,
};
use plotters_bitmap::BitMapBackendError;

use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use plotters::coord::ranged1d::{AsRangedCoord, Ranged, ValueFormatter};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::{CoreError, Result};

/// The font family name figures ask for (every text is set in DejaVu Sans whatever the
/// name: see [`Backend`]).
pub const FONT: &str = "sans-serif";

/// DejaVu Sans, parsed once; `None` only if the embedded file failed to parse.
fn font() -> Option<&'static FontRef<'static>> {
    static FONT_REF: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT_REF
        .get_or_init(|| FontRef::try_from_slice(dejavu::sans::regular()).ok())
        .as_ref()
}

/// Glyphs of a text laid out on one line at `size` pixels (top of the line at y = 0),
/// with its advance width and line height.
fn lay_out(text: &str, size: f64) -> Option<(Vec<ab_glyph::Glyph>, f32, f32)> {
    let f = font()?;
    let scale = PxScale::from(size as f32);
    let sf = f.as_scaled(scale);
    let (mut x, mut prev) = (0f32, None);
    let mut glyphs = Vec::with_capacity(text.len());
    for ch in text.chars() {
        let id = sf.glyph_id(ch);
        if let Some(p) = prev {
            x += sf.kern(p, id);
        }
        glyphs.push(id.with_scale_and_position(scale, ab_glyph::point(x, sf.ascent())));
        x += sf.h_advance(id);
        prev = Some(id);
    }
    Some((glyphs, x, sf.ascent() - sf.descent()))
}

/// The bitmap backend with text set by `ab_glyph` from the embedded font: glyphs placed
/// by their own bounds, advances and kerning (plotters' own `ab_glyph` path drops the
/// side bearings, which spaces digits unevenly). Everything else is the bitmap backend's.
pub(crate) struct Backend<'a>(BitMapBackend<'a>);

/// A drawing area on the figure backend.
pub(crate) type Area<'a> = DrawingArea<Backend<'a>, Shift>;

type BackendResult = std::result::Result<(), DrawingErrorKind<BitMapBackendError>>;

impl DrawingBackend for Backend<'_> {
    type ErrorType = BitMapBackendError;
    fn get_size(&self) -> (u32, u32) {
        self.0.get_size()
    }
    fn ensure_prepared(&mut self) -> BackendResult {
        self.0.ensure_prepared()
    }
    fn present(&mut self) -> BackendResult {
        self.0.present()
    }
    fn draw_pixel(&mut self, p: BackendCoord, c: BackendColor) -> BackendResult {
        self.0.draw_pixel(p, c)
    }
    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        a: BackendCoord,
        b: BackendCoord,
        s: &S,
    ) -> BackendResult {
        self.0.draw_line(a, b, s)
    }
    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        a: BackendCoord,
        b: BackendCoord,
        s: &S,
        fill: bool,
    ) -> BackendResult {
        self.0.draw_rect(a, b, s, fill)
    }
    fn blit_bitmap(&mut self, p: BackendCoord, size: (u32, u32), src: &[u8]) -> BackendResult {
        self.0.blit_bitmap(p, size, src)
    }
    fn estimate_text_size<T: BackendTextStyle>(
        &self,
        text: &str,
        style: &T,
    ) -> std::result::Result<(u32, u32), DrawingErrorKind<BitMapBackendError>> {
        let (_, w, h) = lay_out(text, style.size()).ok_or_else(no_font)?;
        Ok((w.ceil() as u32, h.ceil() as u32))
    }
    fn draw_text<T: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &T,
        pos: BackendCoord,
    ) -> BackendResult {
        let colour = style.color();
        if colour.alpha == 0.0 {
            return Ok(());
        }
        let f = font().ok_or_else(no_font)?;
        let (glyphs, w, h) = lay_out(text, style.size()).ok_or_else(no_font)?;
        let (w, h) = (w.ceil() as i32, h.ceil() as i32);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0,
            HPos::Right => -w,
            HPos::Center => -w / 2,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0,
            VPos::Center => -h / 2,
            VPos::Bottom => -h,
        };
        let t = style.transform();
        let (cw, ch) = self.get_size();
        for g in glyphs {
            let Some(og) = f.outline_glyph(g) else {
                continue;
            };
            let b = og.px_bounds();
            let mut px = Vec::new();
            og.draw(|gx, gy, cov| {
                px.push((b.min.x as i32 + gx as i32, b.min.y as i32 + gy as i32, cov))
            });
            for (x, y, cov) in px {
                let (x, y) = t.transform(x + dx, y + dy);
                let (x, y) = (pos.0 + x, pos.1 + y);
                if cov > 0.0 && x >= 0 && y >= 0 && x < cw as i32 && y < ch as i32 {
                    let c = BackendColor {
                        alpha: colour.alpha * cov.min(1.0) as f64,
                        rgb: colour.rgb,
                    };
                    self.0.draw_pixel((x, y), c)?;
                }
            }
        }
        Ok(())
    }
}

fn no_font() -> DrawingErrorKind<BitMapBackendError> {
    DrawingErrorKind::FontError(Box::new(std::io::Error::other(
        "the embedded DejaVu Sans font did not parse",
    )))
}

/// Turns a drawing failure into the crate's error.
pub(crate) fn draw_err(e: impl std::fmt::Display) -> CoreError {
    CoreError::invalid("figure", e, "could not be drawn")
}

/// A rectangle in image pixels: top-left corner `(x, y)`, width and height.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelRect {
    /// Left column.
    pub x: u32,
    /// Top row.
    pub y: u32,
    /// Width in pixels.
    pub w: u32,
    /// Height in pixels.
    pub h: u32,
}

impl PixelRect {
    /// Top-left corner and the corner just past the bottom-right one (what a filled
    /// plotters rectangle covers exactly).
    fn corners(&self) -> [(i32, i32); 2] {
        [
            (self.x as i32, self.y as i32),
            ((self.x + self.w) as i32, (self.y + self.h) as i32),
        ]
    }
}

/// An 8-bit RGB image being composed (row-major, 3 bytes per pixel).
pub(crate) struct Canvas {
    pub(crate) w: u32,
    pub(crate) h: u32,
    pub(crate) px: Vec<u8>,
}

impl Canvas {
    /// A `w × h` canvas filled with `bg`.
    pub(crate) fn new(w: u32, h: u32, bg: [u8; 3]) -> Canvas {
        let px = bg
            .iter()
            .copied()
            .cycle()
            .take(w as usize * h as usize * 3)
            .collect();
        Canvas { w, h, px }
    }

    /// Sets one pixel (ignored outside the canvas).
    pub(crate) fn set(&mut self, x: u32, y: u32, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = (y as usize * self.w as usize + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Fills `r` pixel by pixel with `f(column, row)` (relative to `r`'s corner).
    pub(crate) fn paint(&mut self, r: PixelRect, mut f: impl FnMut(u32, u32) -> [u8; 3]) {
        for oy in 0..r.h {
            for ox in 0..r.w {
                self.set(r.x + ox, r.y + oy, f(ox, oy));
            }
        }
    }

    /// Runs `draw` with a plotters drawing area over the whole canvas.
    pub(crate) fn draw<T>(&mut self, draw: impl FnOnce(&Area<'_>) -> Result<T>) -> Result<T> {
        let (w, h) = (self.w, self.h);
        let root = Backend(BitMapBackend::with_buffer(&mut self.px, (w, h))).into_drawing_area();
        let out = draw(&root)?;
        root.present().map_err(draw_err)?;
        Ok(out)
    }

    /// Encodes the canvas as PNG and writes it atomically.
    pub(crate) fn save(&self, path: &Path) -> Result<()> {
        save_png(path, &self.px, self.w, self.h, ExtendedColorType::Rgb8)
    }
}

/// Encodes `px` (`w × h`, colour type `ct`) as PNG and hands it over through
/// [`crate::atomic::write_with`].
pub(crate) fn save_png(
    path: &Path,
    px: &[u8],
    w: u32,
    h: u32,
    ct: ExtendedColorType,
) -> Result<()> {
    crate::atomic::write_with(path, |out| {
        PngEncoder::new(&mut *out)
            .write_image(px, w, h, ct)
            .map_err(std::io::Error::other)?;
        out.flush()
    })
}

/// A text style in the figure font, `size` pixels, colour `c`, anchored at `pos`.
pub(crate) fn style(size: u32, c: RGBColor, pos: Pos) -> TextStyle<'static> {
    (FONT, size as f64).into_font().color(&c).pos(pos)
}

/// Top-left anchoring.
pub(crate) const TOP_LEFT: Pos = Pos {
    h_pos: HPos::Left,
    v_pos: VPos::Top,
};

/// Draws `s` at `(x, y)` in style `st`.
pub(crate) fn text(root: &Area<'_>, s: &str, (x, y): (i32, i32), st: &TextStyle<'_>) -> Result<()> {
    root.draw(&Text::new(s.to_string(), (x, y), st.clone()))
        .map_err(draw_err)
}

/// Draws a label on an image: white text in a translucent dark box whose top-left corner
/// is `(x, y)`. Returns the box.
pub(crate) fn label_on_image(
    root: &Area<'_>,
    s: &str,
    (x, y): (i32, i32),
    size: u32,
) -> Result<PixelRect> {
    let st = style(size, WHITE, TOP_LEFT);
    let (tw, th) = root.estimate_text_size(s, &st).map_err(draw_err)?;
    let pad = (size / 4).max(2) as i32;
    let bx = PixelRect {
        x: x.max(0) as u32,
        y: y.max(0) as u32,
        w: tw + 2 * pad as u32,
        h: th + 2 * pad as u32,
    };
    root.draw(&Rectangle::new(bx.corners(), BLACK.mix(0.55).filled()))
        .map_err(draw_err)?;
    text(root, s, (x + pad, y + pad), &st)?;
    Ok(bx)
}

/// Renders `s` black on white in the figure font at `size` pixels (its own tight-ish
/// canvas with a margin of `size / 2`), as an RGB buffer `(w, h, pixels)`. For sizing
/// labels and for checking that glyphs exist.
pub fn render_text(s: &str, size: u32) -> Result<(u32, u32, Vec<u8>)> {
    let st = style(size, BLACK, TOP_LEFT);
    let mut probe = Canvas::new(1, 1, [255; 3]);
    let (tw, th) = probe.draw(|root| root.estimate_text_size(s, &st).map_err(draw_err))?;
    let m = size / 2 + 1;
    let mut c = Canvas::new(tw + 2 * m, th + 2 * m, [255; 3]);
    c.draw(|root| text(root, s, (m as i32, m as i32), &st))?;
    Ok((c.w, c.h, c.px))
}

/// The largest of 1, 2, 5 × 10^k that is ≤ `x` (`x` > 0).
pub fn nice_floor(x: f64) -> f64 {
    let p = 10f64.powf(x.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * p)
        .find(|v| *v <= x * (1.0 + 1e-9))
        .unwrap_or(p)
}

/// Ticks at a 1-2-5 step inside `[lo, hi]`, about `n` of them (at least 2 when
/// `hi > lo`): `(values, step)`.
pub fn nice_ticks(lo: f64, hi: f64, n: usize) -> (Vec<f64>, f64) {
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater)
        || !lo.is_finite()
        || !hi.is_finite()
    {
        return (vec![lo], 1.0);
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let p = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|s| *s >= raw * (1.0 - 1e-9))
        .unwrap_or(10.0 * p);
    let step = if (hi - lo) / step < 1.5 {
        step / 2.0
    } else {
        step
    };
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    ((first..=last).map(|k| k as f64 * step).collect(), step)
}

/// `v` with as many decimals as `step` needs (at most 6), `-0` shown as `0`.
pub fn tick_text(v: f64, step: f64) -> String {
    let dec = (-(step.abs().log10()).floor()).clamp(0.0, 6.0) as usize;
    let v = if v.abs() < step.abs() * 1e-6 { 0.0 } else { v };
    format!("{v:.dec$}")
}

/// Superscript digits and minus for exponents (`-3` → `⁻³`).
pub fn superscript(k: i32) -> String {
    k.to_string()
        .chars()
        .map(|c| match c {
            '-' => '⁻',
            '0' => '⁰',
            '1' => '¹',
            '2' => '²',
            '3' => '³',
            '4' => '⁴',
            '5' => '⁵',
            '6' => '⁶',
            '7' => '⁷',
            '8' => '⁸',
            _ => '⁹',
        })
        .collect()
}

/// The power of ten by which tick values in `[lo, hi]` are divided so that they read as
/// plain numbers (0 when the largest magnitude is in 0.01 … 10⁴).
pub fn tick_exponent(lo: f64, hi: f64) -> i32 {
    let m = lo.abs().max(hi.abs());
    if m == 0.0 || !m.is_finite() || (1e-2..1e4).contains(&m) {
        0
    } else {
        m.log10().floor() as i32
    }
}

/// A colour bar: `rect` in pixels, `low` at the bottom (vertical) or left (horizontal)
/// end, `high` at the other, linear in between.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourBar {
    /// The gradient's pixels (without frame, ticks or labels).
    pub rect: PixelRect,
    /// Value at the bottom / left end.
    pub low: f64,
    /// Value at the top / right end.
    pub high: f64,
    /// Horizontal (low at left) or vertical (low at bottom).
    pub horizontal: bool,
}

impl ColourBar {
    /// Pixel position along the bar (column for horizontal, row for vertical bars) of the
    /// value `v`: the centre of the pixel whose colour shows `v`.
    pub fn pixel_of(&self, v: f64) -> f64 {
        let t = if self.high > self.low {
            (v - self.low) / (self.high - self.low)
        } else {
            0.0
        };
        if self.horizontal {
            self.rect.x as f64 + 0.5 + t * (self.rect.w as f64 - 1.0)
        } else {
            self.rect.y as f64 + 0.5 + (1.0 - t) * (self.rect.h as f64 - 1.0)
        }
    }
}

/// Draws a colour bar into `rect` (gradient of `cmap(t)`, t in 0..=1 from `low` to
/// `high`), a black frame, tick marks at 1-2-5 values with their numbers (to the right of
/// a vertical bar, below a horizontal one) and `label` (above a vertical bar, below the
/// numbers of a horizontal one). A common power of ten is moved into the label as
/// `(×10ᵏ)`.
pub(crate) fn colour_bar(
    c: &mut Canvas,
    bar: ColourBar,
    cmap: &dyn Fn(f64) -> [u8; 3],
    label: &str,
    font: u32,
) -> Result<()> {
    let r = bar.rect;
    let n = if bar.horizontal { r.w } else { r.h };
    c.paint(r, |ox, oy| {
        let i = if bar.horizontal { ox } else { r.h - 1 - oy };
        cmap(if n > 1 {
            i as f64 / (n - 1) as f64
        } else {
            0.0
        })
    });
    let k = tick_exponent(bar.low, bar.high);
    let scale = 10f64.powi(-k);
    let label = if k == 0 {
        label.to_string()
    } else if label.is_empty() {
        format!("×10{}", superscript(k))
    } else {
        format!("{label} (×10{})", superscript(k))
    };
    let (ticks, step) = nice_ticks(bar.low * scale, bar.high * scale, 5);
    c.draw(|root| {
        // b: just past the bar, where its frame runs
        let [a, b] = r.corners();
        root.draw(&Rectangle::new(
            [(a.0 - 1, a.1 - 1), b],
            BLACK.stroke_width(1),
        ))
        .map_err(draw_err)?;
        let tick = (font / 3).max(4) as i32;
        for t in &ticks {
            let p = bar.pixel_of(t / scale).round() as i32;
            let s = tick_text(*t, step);
            if bar.horizontal {
                let y = b.1;
                root.draw(&PathElement::new(vec![(p, y), (p, y + tick)], BLACK))
                    .map_err(draw_err)?;
                let st = style(font, BLACK, Pos::new(HPos::Center, VPos::Top));
                text(root, &s, (p, y + tick + 2), &st)?;
            } else {
                let x = b.0;
                root.draw(&PathElement::new(vec![(x, p), (x + tick, p)], BLACK))
                    .map_err(draw_err)?;
                let st = style(font, BLACK, Pos::new(HPos::Left, VPos::Center));
                text(root, &s, (x + tick + 3, p), &st)?;
            }
        }
        if bar.horizontal {
            let st = style(font, BLACK, Pos::new(HPos::Center, VPos::Top));
            let y = b.1 + tick + 2 + font as i32 + 6;
            text(root, &label, ((a.0 + b.0) / 2, y), &st)?;
        } else {
            let st = style(font, BLACK, Pos::new(HPos::Left, VPos::Bottom));
            text(root, &label, (a.0 - 2, a.1 - 8), &st)?;
        }
        Ok(())
    })
}

/// A scale bar: its white bar's pixels and the length it stands for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleBar {
    /// The bar itself (white, without its label).
    pub rect: PixelRect,
    /// Length in µm that `rect.w` pixels stand for.
    pub um: f64,
}

/// Draws a scale bar in the bottom-right corner of `panel` (`px_per_um` pixels per µm):
/// the largest 1-2-5 length ≤ a quarter of the panel's width, a white bar with its length
/// (`5 µm`) above it, on a translucent dark box.
pub(crate) fn scale_bar(
    c: &mut Canvas,
    panel: PixelRect,
    px_per_um: f64,
    font: u32,
) -> Result<ScaleBar> {
    let um = nice_floor(panel.w as f64 / px_per_um / 4.0);
    let len = (um * px_per_um).round().max(1.0) as u32;
    let thick = (font / 3).max(4);
    let m = (font / 2).max(6);
    let label = format!("{} µm", trim_number(um));
    c.draw(|root| {
        let st = style(font, WHITE, Pos::new(HPos::Center, VPos::Bottom));
        let (tw, th) = root.estimate_text_size(&label, &st).map_err(draw_err)?;
        let box_w = len.max(tw) + 2 * (m / 2);
        let box_h = thick + th + 3 * (m / 2);
        let bx = PixelRect {
            x: (panel.x + panel.w).saturating_sub(box_w + m / 2),
            y: (panel.y + panel.h).saturating_sub(box_h + m / 2),
            w: box_w,
            h: box_h,
        };
        root.draw(&Rectangle::new(bx.corners(), BLACK.mix(0.45).filled()))
            .map_err(draw_err)?;
        let cx = (bx.x + bx.w / 2) as i32;
        let bar = PixelRect {
            x: (cx - len as i32 / 2).max(0) as u32,
            y: bx.y + bx.h - m / 2 - thick,
            w: len,
            h: thick,
        };
        root.draw(&Rectangle::new(bar.corners(), WHITE.filled()))
            .map_err(draw_err)?;
        text(root, &label, (cx, bar.y as i32 - 3), &st)?;
        Ok(ScaleBar { rect: bar, um })
    })
}

/// `v` without trailing zeros (`0.5`, `2`, `10`).
pub fn trim_number(v: f64) -> String {
    let s = format!("{v:.6}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// How an axis maps values to pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scale {
    /// Linear.
    #[default]
    Linear,
    /// Base-10 logarithmic (non-positive values are left out).
    Log,
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    /// A line through the points (a non-finite value breaks it).
    Line,
    /// A filled circle at each point.
    Points,
}

/// One named series of a [`LinePlot`].
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry (none when empty).
    pub name: String,
    /// Abscissae.
    pub x: Vec<f64>,
    /// Ordinates, one per abscissa.
    pub y: Vec<f64>,
    /// Line or points.
    pub mark: Mark,
}

/// Series colours (matplotlib's "tab10").
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
    [255, 127, 14],
    [23, 190, 207],
    [140, 86, 75],
    [0, 0, 0],
];

/// Default size of a [`LinePlot`] in pixels.
pub const PLOT_SIZE: (u32, u32) = (760, 480);

/// A line plot: axes with ticks and labels (units in the label, e.g. `z (µm)`), one colour
/// per series ([`PALETTE`]), a legend of the named series, linear or log axes.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePlot {
    /// Caption above the plot (none when empty).
    pub title: String,
    /// X axis label with unit.
    pub x_label: String,
    /// Y axis label with unit.
    pub y_label: String,
    /// X axis scale.
    pub x_scale: Scale,
    /// Y axis scale.
    pub y_scale: Scale,
    /// The series, drawn in order.
    pub series: Vec<Series>,
    /// Image size in pixels.
    pub size: (u32, u32),
}

/// Where a [`LinePlot`]'s data went: the plotting area in pixels and the axis ranges, so
/// that a data point's pixel can be computed ([`PlotFrame::to_px`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotFrame {
    /// The plotting area (inside the axes).
    pub area: PixelRect,
    /// X axis range (left, right).
    pub x_range: (f64, f64),
    /// Y axis range (bottom, top).
    pub y_range: (f64, f64),
    /// X axis scale.
    pub x_scale: Scale,
    /// Y axis scale.
    pub y_scale: Scale,
}

impl PlotFrame {
    /// Pixel `(column, row)` of the data point `(x, y)`.
    pub fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let f = |v: f64, (a, b): (f64, f64), s: Scale| match s {
            Scale::Linear => (v - a) / (b - a),
            Scale::Log => (v.log10() - a.log10()) / (b.log10() - a.log10()),
        };
        let a = self.area;
        (
            a.x as f64 + f(x, self.x_range, self.x_scale) * (a.w as f64 - 1.0),
            a.y as f64 + (1.0 - f(y, self.y_range, self.y_scale)) * (a.h as f64 - 1.0),
        )
    }
}

impl LinePlot {
    /// An empty plot with these axis labels (units included, e.g. `"z (µm)"`, `"Δn"`).
    pub fn new(x_label: impl Into<String>, y_label: impl Into<String>) -> LinePlot {
        LinePlot {
            title: String::new(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            x_scale: Scale::Linear,
            y_scale: Scale::Linear,
            series: Vec::new(),
            size: PLOT_SIZE,
        }
    }

    /// Sets the caption.
    pub fn title(mut self, t: impl Into<String>) -> Self {
        self.title = t.into();
        self
    }

    /// Log-scaled x axis.
    pub fn log_x(mut self) -> Self {
        self.x_scale = Scale::Log;
        self
    }

    /// Log-scaled y axis.
    pub fn log_y(mut self) -> Self {
        self.y_scale = Scale::Log;
        self
    }

    /// Adds a line series (copies the data).
    pub fn line(mut self, name: impl Into<String>, x: &[f64], y: &[f64]) -> Self {
        self.series.push(Series {
            name: name.into(),
            x: x.to_vec(),
            y: y.to_vec(),
            mark: Mark::Line,
        });
        self
    }

    /// Adds a series drawn as points (copies the data).
    pub fn points(mut self, name: impl Into<String>, x: &[f64], y: &[f64]) -> Self {
        self.series.push(Series {
            name: name.into(),
            x: x.to_vec(),
            y: y.to_vec(),
            mark: Mark::Points,
        });
        self
    }

    /// The points a series contributes: finite, and positive on log axes.
    fn usable(&self, x: f64, y: f64) -> bool {
        let ok = |v: f64, s: Scale| v.is_finite() && (s == Scale::Linear || v > 0.0);
        ok(x, self.x_scale) && ok(y, self.y_scale)
    }

    /// Checks the series and returns the axis ranges (data range plus a margin).
    fn ranges(&self) -> Result<((f64, f64), (f64, f64))> {
        if self.series.is_empty() {
            return Err(CoreError::invalid(
                "series",
                0,
                "a plot needs at least one series",
            ));
        }
        if let Some(s) = self.series.iter().find(|s| s.x.len() != s.y.len()) {
            return Err(CoreError::ShapeMismatch {
                context: format!("line plot series {:?} (y against x)", s.name),
                expected: vec![s.x.len()],
                got: vec![s.y.len()],
            });
        }
        let mut xr = (f64::INFINITY, f64::NEG_INFINITY);
        let mut yr = xr;
        for s in &self.series {
            for (&x, &y) in s.x.iter().zip(&s.y) {
                if self.usable(x, y) {
                    xr = (xr.0.min(x), xr.1.max(x));
                    yr = (yr.0.min(y), yr.1.max(y));
                }
            }
        }
        if !xr.0.is_finite() {
            let what = if self.x_scale == Scale::Log || self.y_scale == Scale::Log {
                "has no finite point (positive on log axes)"
            } else {
                "has no finite point"
            };
            return Err(CoreError::invalid(
                "series",
                format!("{:?}", self.series[0].name),
                what,
            ));
        }
        let lines_only = self.series.iter().all(|s| s.mark == Mark::Line);
        let pad = |(a, b): (f64, f64), s: Scale, frac: f64| -> (f64, f64) {
            match s {
                Scale::Linear => {
                    let (a, b) = if b > a {
                        (a, b)
                    } else {
                        (a - 0.5 * a.abs().max(1e-12), b + 0.5 * b.abs().max(1e-12))
                    };
                    let m = (b - a) * frac;
                    (a - m, b + m)
                }
                Scale::Log => {
                    let (la, lb) = (a.log10(), b.log10());
                    let (la, lb) = if lb > la {
                        (la, lb)
                    } else {
                        (la - 0.5, lb + 0.5)
                    };
                    let m = ((lb - la) * frac).max(0.05);
                    let (la, lb) = (la - m, lb + m);
                    // Less than a decade shows no power of ten: widen to whole decades.
                    if la.ceil() > lb {
                        // (a hair wider, so that rounding keeps the end decades as ticks)
                        (
                            10f64.powf(la.floor()) * (1.0 - 1e-9),
                            10f64.powf(lb.ceil()) * (1.0 + 1e-9),
                        )
                    } else {
                        (10f64.powf(la), 10f64.powf(lb))
                    }
                }
            }
        };
        let x = pad(
            xr,
            self.x_scale,
            if lines_only && xr.1 > xr.0 { 0.0 } else { 0.05 },
        );
        Ok((x, pad(yr, self.y_scale, 0.06)))
    }

    /// Draws the plot on a canvas and returns it with its frame.
    fn render(&self) -> Result<(Canvas, PlotFrame)> {
        let (xr, yr) = self.ranges()?;
        let (w, h) = self.size;
        let mut c = Canvas::new(w, h, [255; 3]);
        let frame = c.draw(|root| match (self.x_scale, self.y_scale) {
            (Scale::Linear, Scale::Linear) => self.chart(root, xr.0..xr.1, yr.0..yr.1),
            (Scale::Log, Scale::Linear) => self.chart(root, (xr.0..xr.1).log_scale(), yr.0..yr.1),
            (Scale::Linear, Scale::Log) => self.chart(root, xr.0..xr.1, (yr.0..yr.1).log_scale()),
            (Scale::Log, Scale::Log) => {
                self.chart(root, (xr.0..xr.1).log_scale(), (yr.0..yr.1).log_scale())
            }
        })?;
        Ok((c, frame))
    }

    fn chart<X, Y>(&self, root: &Area<'_>, xs: X, ys: Y) -> Result<PlotFrame>
    where
        X: AsRangedCoord<Value = f64>,
        Y: AsRangedCoord<Value = f64>,
        X::CoordDescType: Ranged<ValueType = f64> + ValueFormatter<f64>,
        Y::CoordDescType: Ranged<ValueType = f64> + ValueFormatter<f64>,
    {
        root.fill(&WHITE).map_err(draw_err)?;
        let mut b = ChartBuilder::on(root);
        b.margin(18).x_label_area_size(58).y_label_area_size(84);
        if !self.title.is_empty() {
            b.caption(&self.title, (FONT, 22));
        }
        let mut chart = b.build_cartesian_2d(xs, ys).map_err(draw_err)?;
        let (xr, yr) = (chart.x_range(), chart.y_range());
        let n_labels = |s: Scale, lin: usize| if s == Scale::Log { 10 } else { lin };
        let (nx, ny) = (n_labels(self.x_scale, 8), n_labels(self.y_scale, 7));
        let fmt_x = axis_formatter(self.x_scale, (xr.start, xr.end), nx);
        let fmt_y = axis_formatter(self.y_scale, (yr.start, yr.end), ny);
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .x_labels(nx)
            .y_labels(ny)
            .x_label_formatter(&fmt_x)
            .y_label_formatter(&fmt_y)
            .label_style((FONT, 16))
            .axis_desc_style((FONT, 19))
            .bold_line_style(BLACK.mix(0.12))
            .light_line_style(TRANSPARENT)
            .axis_style(BLACK)
            .draw()
            .map_err(draw_err)?;
        for (k, s) in self.series.iter().enumerate() {
            let [r, g, bl] = PALETTE[k % PALETTE.len()];
            let col = RGBColor(r, g, bl);
            let pts: Vec<(f64, f64)> = s.x.iter().copied().zip(s.y.iter().copied()).collect();
            let anno = match s.mark {
                Mark::Line => {
                    // A non-usable point breaks the line into runs.
                    let runs = pts.split(|&(x, y)| !self.usable(x, y));
                    let mut last = None;
                    for run in runs.filter(|r| !r.is_empty()) {
                        last = Some(
                            chart
                                .draw_series(LineSeries::new(
                                    run.iter().copied(),
                                    col.stroke_width(2),
                                ))
                                .map_err(draw_err)?,
                        );
                    }
                    last.map(|a| {
                        a.legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 24, y)], col.stroke_width(2))
                        })
                    })
                }
                Mark::Points => {
                    let ok = pts.into_iter().filter(|&(x, y)| self.usable(x, y));
                    let a = chart
                        .draw_series(ok.map(|p| Circle::new(p, 5, col.filled())))
                        .map_err(draw_err)?;
                    Some(a.legend(move |(x, y)| Circle::new((x + 12, y), 5, col.filled())))
                }
            };
            if let (Some(a), false) = (anno, s.name.is_empty()) {
                a.label(s.name.clone());
            }
        }
        if self.series.iter().any(|s| !s.name.is_empty()) {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.5))
                .label_font((FONT, 16))
                .draw()
                .map_err(draw_err)?;
        }
        let (px, py) = chart.plotting_area().get_pixel_range();
        Ok(PlotFrame {
            area: PixelRect {
                x: px.start.max(0) as u32,
                y: py.start.max(0) as u32,
                w: (px.end - px.start).max(1) as u32,
                h: (py.end - py.start).max(1) as u32,
            },
            x_range: (xr.start, xr.end),
            y_range: (yr.start, yr.end),
            x_scale: self.x_scale,
            y_scale: self.y_scale,
        })
    }

    /// Draws the plot and writes it as PNG (atomically); returns where the data went.
    /// Errors: no series, a series whose x and y lengths differ, no usable point.
    pub fn write_png(&self, path: &Path) -> Result<PlotFrame> {
        let (c, frame) = self.render()?;
        c.save(path)?;
        Ok(frame)
    }
}

/// The tick step plotters uses for a linear axis over `[a, b]` with at most `max` ticks:
/// the smallest 1-2-5 step that gives no more than `max` multiples inside the range.
fn linear_step(a: f64, b: f64, max: usize) -> f64 {
    let (a, b) = (a.min(b), a.max(b));
    let count = |s: f64| ((b / s + 1e-9).floor() - (a / s - 1e-9).ceil() + 1.0).max(0.0) as usize;
    if b.partial_cmp(&a) != Some(std::cmp::Ordering::Greater) {
        return 1.0;
    }
    // 10^k, 5·10^(k-1), 2·10^(k-1), 10^(k-1), … from a step wider than the range.
    let mut step = 10f64.powf((b - a).log10().ceil());
    for _ in 0..64 {
        let mantissa = (step / 10f64.powf(step.log10().floor()) + 0.5) as u32;
        let next = step
            * if mantissa == 2 {
                0.5
            } else if mantissa == 5 {
                0.4
            } else {
                0.5
            };
        if count(next) > max {
            return step;
        }
        step = next;
    }
    step
}

/// Tick text for an axis: one number of decimals for all ticks of a linear axis (from its
/// tick step); on log axes 1, 2 and 5 × 10ᵏ are written and the ticks between left blank.
fn axis_formatter(scale: Scale, (a, b): (f64, f64), max: usize) -> impl Fn(&f64) -> String {
    let step = linear_step(a, b, max);
    move |v: &f64| match scale {
        Scale::Linear => tick_text(*v, step),
        Scale::Log => {
            let k = v.log10().floor();
            let m = v / 10f64.powf(k);
            let is = |t: f64| (m - t).abs() < 1e-6 * t || (m - 10.0 * t).abs() < 1e-5 * t;
            if !(is(1.0) || is(2.0) || is(5.0)) {
                String::new()
            } else if (1e-3..1e4).contains(v) {
                trim_number((v * 1e4).round() / 1e4)
            } else if is(1.0) {
                format!("10{}", superscript(v.log10().round() as i32))
            } else {
                format!("{v:.0e}")
            }
        }
    }
}

/// One image of an [`image_grid`]: samples `[row, column]` and the physical size of one
/// sample `(height, width)` (µm, or any unit shared by the row), so that panels are drawn
/// aspect-true.
#[derive(Debug, Clone)]
pub struct ImagePanel<'a> {
    /// The samples, `[row, column]` (row 0 at the top).
    pub image: ndarray::ArrayView2<'a, f32>,
    /// Size of one sample, `(height, width)`.
    pub sample: (f64, f64),
}

/// Where the parts of an [`image_grid`] went.
#[derive(Debug, Clone, PartialEq)]
pub struct GridFigure {
    /// Image size (width, height) in pixels.
    pub size: (u32, u32),
    /// `panels[row][column]`: where each image went.
    pub panels: Vec<Vec<PixelRect>>,
    /// Grey window `(black, white)` of each column (its panels' finite min and max).
    pub windows: Vec<(f32, f32)>,
}

/// Width in pixels of one [`image_grid`] column.
pub const GRID_PANEL_W: u32 = 220;

/// A multi-panel figure (the seed's Fig. 2a–b layout): `panels[row][column]` as grey
/// images, one grey window per column (its panels' finite min..max, printed under the column
/// title), column titles on top, row titles on the left; every panel [`GRID_PANEL_W`] pixels
/// wide, its height from its aspect. Nearest-sample rendering (each sample a block of
/// pixels). Errors if the rows are ragged or a panel is empty.
pub fn image_grid(
    path: &Path,
    columns: &[&str],
    rows: &[&str],
    panels: &[Vec<ImagePanel<'_>>],
) -> Result<GridFigure> {
    let nc = columns.len();
    if panels.len() != rows.len() || panels.iter().any(|r| r.len() != nc) || nc == 0 {
        return Err(CoreError::invalid(
            "panels",
            format!("{} rows", panels.len()),
            format!(
                "need {} rows of {nc} panels (one per column title)",
                rows.len()
            ),
        ));
    }
    if let Some(p) = panels.iter().flatten().find(|p| p.image.is_empty()) {
        return Err(CoreError::invalid(
            "panels",
            format!("{:?}", p.image.dim()),
            "a panel has no samples",
        ));
    }
    let windows: Vec<(f32, f32)> = (0..nc)
        .map(|c| {
            let (lo, hi) = panels
                .iter()
                .flat_map(|r| r[c].image.iter())
                .filter(|v| v.is_finite())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                });
            if lo.is_finite() && hi > lo {
                (lo, hi)
            } else {
                (lo.min(0.0), lo.max(0.0) + 1.0)
            }
        })
        .collect();
    // the left margin fits the widest row title
    let mut left = 24u32;
    for t in rows {
        left = left.max(render_text(t, 16)?.0 + 4);
    }
    let (top, gap) = (58u32, 8u32);
    // each row as tall as its tallest panel
    let heights: Vec<u32> = panels
        .iter()
        .map(|r| {
            r.iter()
                .map(|p| {
                    let (h, w) = p.image.dim();
                    let phys = (h as f64 * p.sample.0) / (w as f64 * p.sample.1);
                    ((GRID_PANEL_W as f64 * phys).round() as u32).clamp(8, 4 * GRID_PANEL_W)
                })
                .max()
                .unwrap_or(8)
        })
        .collect();
    let width = left + nc as u32 * (GRID_PANEL_W + gap) + gap;
    let height = top + heights.iter().map(|h| h + gap).sum::<u32>() + gap;
    let mut c = Canvas::new(width, height, [255; 3]);
    let mut rects = Vec::with_capacity(rows.len());
    let mut y = top;
    for (r, row) in panels.iter().enumerate() {
        let mut rr = Vec::with_capacity(nc);
        for (k, p) in row.iter().enumerate() {
            let (ih, iw) = p.image.dim();
            let phys = (ih as f64 * p.sample.0) / (iw as f64 * p.sample.1);
            let h = ((GRID_PANEL_W as f64 * phys).round() as u32).clamp(8, 4 * GRID_PANEL_W);
            let rect = PixelRect {
                x: left + k as u32 * (GRID_PANEL_W + gap),
                y,
                w: GRID_PANEL_W,
                h,
            };
            let (lo, hi) = windows[k];
            c.paint(rect, |ox, oy| {
                let i = ((oy as usize * ih) / h as usize).min(ih - 1);
                let j = ((ox as usize * iw) / GRID_PANEL_W as usize).min(iw - 1);
                let v = p.image[[i, j]];
                let t = if v.is_finite() {
                    ((v - lo) / (hi - lo)).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let g = (t * 255.0).round() as u8;
                [g, g, g]
            });
            rr.push(rect);
        }
        y += heights[r] + gap;
        rects.push(rr);
    }
    c.draw(|root| {
        let st = style(16, BLACK, TOP_LEFT);
        let small = style(12, BLACK, TOP_LEFT);
        for (k, t) in columns.iter().enumerate() {
            let x = (left + k as u32 * (GRID_PANEL_W + gap)) as i32;
            text(root, t, (x, 6), &st)?;
            let (lo, hi) = windows[k];
            let w = format!("{:.3e} … {:.3e}", lo, hi);
            text(root, &w, (x, 30), &small)?;
        }
        for (r, t) in rows.iter().enumerate() {
            text(root, t, (8, rects[r][0].y as i32 + 4), &st)?;
        }
        Ok(())
    })?;
    c.save(path)?;
    Ok(GridFigure {
        size: (width, height),
        panels: rects,
        windows,
    })
}

#[cfg(test)]
mod image_grid_tests {
    use super::*;

    #[test]
    fn panels_land_where_reported_with_their_column_window() {
        // column 0: a left-to-right ramp 0..1; column 1: a constant 5 with one bright sample
        let ramp = ndarray::Array2::from_shape_fn((4, 8), |(_, j)| j as f32 / 7.0);
        let mut spot = ndarray::Array2::from_elem((4, 8), 5.0f32);
        spot[[0, 0]] = 6.0;
        let tall = ndarray::Array2::from_shape_fn((8, 8), |(i, _)| i as f32);
        fn p(a: &ndarray::Array2<f32>, s: (f64, f64)) -> ImagePanel<'_> {
            ImagePanel {
                image: a.view(),
                sample: s,
            }
        }
        let panels = vec![
            vec![p(&ramp, (1.0, 1.0)), p(&spot, (1.0, 1.0))],
            vec![p(&tall, (2.0, 1.0)), p(&tall, (2.0, 1.0))],
        ];
        let path = std::env::temp_dir().join(format!("qobm-grid-{}.png", std::process::id()));
        let f = image_grid(&path, &["ramp", "spot"], &["xy", "xz"], &panels).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(img.dimensions(), f.size);
        // aspect: 4 samples of 1 over 8 of 1 → half as tall as wide; 8 of 2 over 8 → 2× as tall
        assert_eq!(f.panels[0][0].h, GRID_PANEL_W / 2);
        assert_eq!(f.panels[1][0].h, 2 * GRID_PANEL_W);
        // per-column windows from the data (row 1 adds 0..7 to both columns)
        assert_eq!(f.windows[0], (0.0, 7.0));
        assert_eq!(f.windows[1], (0.0, 7.0));
        let at = |r: PixelRect, fx: f64, fy: f64| {
            let (x, y) = (
                r.x + (fx * r.w as f64) as u32,
                r.y + (fy * r.h as f64) as u32,
            );
            img.get_pixel(x, y)[0]
        };
        let r = f.panels[0][0];
        assert!(
            at(r, 0.02, 0.5) < at(r, 0.98, 0.5),
            "the ramp gets brighter to the right"
        );
        // the tall panel: row index i → grey i/7·255, top black, bottom white
        let t = f.panels[1][1];
        assert_eq!(at(t, 0.5, 0.01), 0);
        assert_eq!(at(t, 0.5, 0.99), 255);
        // ragged rows are an error
        let bad = vec![vec![p(&ramp, (1.0, 1.0))]];
        assert!(image_grid(&path, &["a", "b"], &["xy"], &bad).is_err());
    }
}
