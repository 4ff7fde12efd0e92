//! The illumination source S(u): an angular intensity distribution on a volume's lateral
//! frequency grid (DESIGN.md, "Source").
//!
//! **What a [`Source`] holds: intensity weights.** `w[iy, ix]` is the intensity carried by
//! the incident plane waves of transverse frequency `u = (fy[iy], fx[ix])` (cycles/µm,
//! `fy = fftfreq(ny, dy)`, `fx = fftfreq(nx, dx)`, FFT order). A histogram of photons
//! *crossing* the focal plane (Monte Carlo) counts flux = intensity × |cos θ|, with
//! cos θ = λ0·η(u)/n0; [`Source::from_flux`] and [`Source::to_flux`] are the one place
//! where the two are converted. Only the shape of S matters to the normalised OTFs, not its
//! total.

use std::f64::consts::PI;

use std::path::Path;

use ndarray::{Array2, ArrayView2};
use qobm_core::tiff::{self, WriteOptions};
use qobm_core::{fftfreq, Grid, Optics, Volume};
use sha2::{Digest, Sha256};

use crate::{OpticsError, Result};

/// A tilted Gaussian lobe's shape in units of the detection NA (see [`Source::lobe`]):
/// centre `centre_frac·NA` off-axis, Gaussian σ = `width_frac·NA`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LobeShape {
    /// Centre off-axis, in units of the detection NA.
    pub centre_frac: f64,
    /// Gaussian σ, in units of the detection NA.
    pub width_frac: f64,
}

/// The one default lobe of qobm (reconstruction without a source, simulation without
/// one): centre 0.786·NA, σ 0.357·NA (0.55 and 0.25 at NA 0.7). A stand-in for the real
/// illumination: when the tissue and fibre are known, a manifest's `[source] model` has the
/// source computed by Monte Carlo instead (DESIGN.md).
pub const DEFAULT_LOBE: LobeShape = LobeShape {
    centre_frac: 0.786,
    width_frac: 0.357,
};

/// One nonzero point of a [`Source`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourcePoint {
    /// Transverse frequency along y (cycles/µm).
    pub fy: f64,
    /// Transverse frequency along x (cycles/µm).
    pub fx: f64,
    /// Row index in FFT order.
    pub iy: usize,
    /// Column index in FFT order.
    pub ix: usize,
    /// Intensity weight (arbitrary units, ≥ 0).
    pub w: f64,
}

/// The illumination of one OTF: one source, or an opposed pair whose normalised difference
/// (I1 − I2)/(I1 + I2) is imaged.
#[derive(Debug, Clone, PartialEq)]
pub enum Illumination {
    /// One LED: the OTF predicts I/I0 − 1.
    Single(Source),
    /// Two LEDs (S1, S2): the OTF predicts (I1 − I2)/(I1 + I2).
    Pair(Source, Source),
}

impl Illumination {
    /// The sources involved (one or two).
    pub fn sources(&self) -> Vec<&Source> {
        match self {
            Illumination::Single(s) => vec![s],
            Illumination::Pair(a, b) => vec![a, b],
        }
    }
}

/// An opposed pair: `s` rotated by `azimuth_deg` and by `azimuth_deg + 180°`.
///
/// ```
/// use qobm_core::{Grid, Optics};
/// use qobm_optics::{pair, Illumination, Source};
/// let g = Grid::new([1, 32, 32], [0.5, 0.1, 0.1]).unwrap();
/// let o = Optics::new(0.72, 1.4, 0.7).unwrap();
/// let s = Source::half_disc(&g, &o, 0.7, 0.0).unwrap();
/// let Illumination::Pair(a, b) = pair(&s, 90.0) else { unreachable!() };
/// assert!(a.centroid()[0] > 0.0 && b.centroid()[0] < 0.0); // +y and −y
/// ```
pub fn pair(s: &Source, azimuth_deg: f64) -> Illumination {
    Illumination::Pair(s.rotated(azimuth_deg), s.rotated(azimuth_deg + 180.0))
}

/// S(u) as intensity weights on a lateral frequency grid (see the module docs).
///
/// ```
/// use qobm_core::{Grid, Optics};
/// use qobm_optics::Source;
/// let g = Grid::new([4, 64, 64], [0.5, 0.1, 0.1]).unwrap();
/// let o = Optics::new(0.72, 1.4, 0.7).unwrap();
/// let s = Source::lobe(&g, &o, 0.6, 0.0, 0.2).unwrap();
/// let r = s.rotated(90.0); // exact index permutation on a square grid
/// assert!((r.total() - s.total()).abs() < 1e-12);
/// let c = r.centroid();
/// assert!(c[0] > 0.5 && c[1].abs() < 1e-9); // the lobe now points along +y
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Source {
    /// `[dy, dx]` in µm of the spatial grid whose frequency grid this is.
    voxel_yx_um: [f64; 2],
    w: Array2<f64>,
}

/// FFT-order index of signed frequency index `k`, if representable on an axis of length `n`.
fn unsigned(k: i64, n: usize) -> Option<usize> {
    let n_i = n as i64;
    let lo = -(n_i / 2);
    let hi = (n_i - 1) / 2;
    if k < lo || k > hi {
        None
    } else {
        Some(k.rem_euclid(n_i) as usize)
    }
}

/// Index of the negated frequency (a permutation of 0..n).
fn neg(i: usize, n: usize) -> usize {
    (n - i) % n
}

impl Source {
    /// Wraps intensity weights `w` (shape `[ny, nx]` of `grid`, FFT order, finite, ≥ 0).
    pub fn from_weights(grid: &Grid, w: Array2<f64>) -> Result<Source> {
        let s = grid.shape();
        if w.dim() != (s[1], s[2]) {
            return Err(OpticsError::invalid(
                "source weights",
                format!("shape {:?}", w.dim()),
                format!("must be [ny, nx] = [{}, {}] of the grid", s[1], s[2]),
            ));
        }
        if let Some(((iy, ix), v)) = w
            .indexed_iter()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(OpticsError::invalid(
                "source weight",
                v,
                format!("at [{iy}, {ix}]: weights must be finite and >= 0"),
            ));
        }
        let v = grid.voxel_um();
        Ok(Source {
            voxel_yx_um: [v[1], v[2]],
            w,
        })
    }

    fn from_fn(grid: &Grid, optics: &Optics, f: impl Fn(f64, f64) -> f64) -> Result<Source> {
        let fy = grid.freq_y();
        let fx = grid.freq_x();
        let r = optics.ewald_radius();
        let w = Array2::from_shape_fn((fy.len(), fx.len()), |(iy, ix)| {
            let (y, x) = (fy[iy], fx[ix]);
            // Only propagating plane waves illuminate: zero past the Ewald radius.
            if y * y + x * x >= r * r {
                0.0
            } else {
                f(y, x)
            }
        });
        Source::from_weights(grid, w)
    }

    /// Uniform disc |u| ≤ `na_ill`/λ0 (illumination NA `na_ill` in (0, n0]).
    pub fn disc(grid: &Grid, optics: &Optics, na_ill: f64) -> Result<Source> {
        Source::annulus(grid, optics, 0.0, na_ill)
    }

    /// Uniform annulus `na_in`/λ0 ≤ |u| ≤ `na_out`/λ0 (0 ≤ na_in < na_out ≤ n0).
    pub fn annulus(grid: &Grid, optics: &Optics, na_in: f64, na_out: f64) -> Result<Source> {
        check_na("na_out", na_out, optics)?;
        if !(na_in.is_finite() && na_in >= 0.0 && na_in < na_out) {
            return Err(OpticsError::invalid(
                "na_in",
                na_in,
                format!("must be in [0, na_out = {na_out})"),
            ));
        }
        let l = optics.wavelength_um();
        Source::from_fn(grid, optics, |y, x| {
            let na = l * (y * y + x * x).sqrt();
            if na <= na_out && na >= na_in {
                1.0
            } else {
                0.0
            }
        })
    }

    /// Half of the disc of `na_ill` on the side of azimuth `azimuth_deg` (direction
    /// (cos φ, sin φ) in (u_x, u_y)); points on the dividing line get weight ½, so the two
    /// opposed halves add up to the disc exactly.
    pub fn half_disc(
        grid: &Grid,
        optics: &Optics,
        na_ill: f64,
        azimuth_deg: f64,
    ) -> Result<Source> {
        check_na("na_ill", na_ill, optics)?;
        let (s, c) = check_azimuth(azimuth_deg)?.sin_cos();
        let l = optics.wavelength_um();
        let eps = 1e-9 * optics.cutoff_freq();
        Source::from_fn(grid, optics, |y, x| {
            if l * (y * y + x * x).sqrt() > na_ill {
                return 0.0;
            }
            let p = x * c + y * s;
            if p > eps {
                1.0
            } else if p >= -eps {
                0.5
            } else {
                0.0
            }
        })
    }

    /// Tilted Gaussian lobe: exp(−|λ0·u − c|²/(2σ²)) with centre c = `centre_na`·(cos φ,
    /// sin φ) and width σ = `width_na`, both in NA units (sin θ × n); zero past the Ewald
    /// radius.
    pub fn lobe(
        grid: &Grid,
        optics: &Optics,
        centre_na: f64,
        azimuth_deg: f64,
        width_na: f64,
    ) -> Result<Source> {
        if !(centre_na.is_finite() && centre_na >= 0.0 && centre_na <= optics.n0()) {
            return Err(OpticsError::invalid(
                "centre_na",
                centre_na,
                format!("must be in [0, n0 = {}]", optics.n0()),
            ));
        }
        if !(width_na.is_finite() && width_na > 0.0) {
            return Err(OpticsError::invalid(
                "width_na",
                width_na,
                "must be finite and > 0",
            ));
        }
        let (s, c) = check_azimuth(azimuth_deg)?.sin_cos();
        let (cx, cy) = (centre_na * c, centre_na * s);
        let l = optics.wavelength_um();
        Source::from_fn(grid, optics, |y, x| {
            let dx = l * x - cx;
            let dy = l * y - cy;
            (-(dx * dx + dy * dy) / (2.0 * width_na * width_na)).exp()
        })
    }

    /// A [`LobeShape`] (centre and width in units of the detection NA) toward azimuth 0,
    /// truncated to the detection pupil |u| ≤ NA/λ0 and normalised to sum 1. The OTF only
    /// sees S inside the pupil; the forward models see exactly that light too.
    pub fn lobe_in_pupil(grid: &Grid, optics: &Optics, shape: LobeShape) -> Result<Source> {
        let na = optics.na();
        let lobe = Source::lobe(
            grid,
            optics,
            shape.centre_frac * na,
            0.0,
            shape.width_frac * na,
        )?;
        let (fy, fx) = (grid.freq_y(), grid.freq_x());
        let c2 = optics.cutoff_freq().powi(2);
        let mut w = lobe.weights().to_owned();
        for ((iy, ix), v) in w.indexed_iter_mut() {
            if fy[iy] * fy[iy] + fx[ix] * fx[ix] > c2 {
                *v = 0.0;
            }
        }
        Ok(Source::from_weights(grid, w)?.normalized())
    }

    /// qobm's default source for an acquisition that names none: [`DEFAULT_LOBE`] through
    /// [`Source::lobe_in_pupil`]. Callers say so loudly (a warning and the provenance).
    ///
    /// ```
    /// use qobm_core::{Grid, Optics};
    /// use qobm_optics::{Source, DEFAULT_LOBE};
    /// let g = Grid::new([1, 32, 32], [1.0, 0.1, 0.1]).unwrap();
    /// let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    /// let s = Source::default_lobe(&g, &o).unwrap();
    /// let c = s.centroid(); // [u_y, u_x] in cycles/µm, toward +x (azimuth 0)
    /// assert!(c[1] > 0.5 * DEFAULT_LOBE.centre_frac * o.cutoff_freq() && c[0].abs() < 1e-9);
    /// ```
    pub fn default_lobe(grid: &Grid, optics: &Optics) -> Result<Source> {
        Source::lobe_in_pupil(grid, optics, DEFAULT_LOBE)
    }

    /// Linear ramp over the disc of `na_ill`: weight ½(1 + λ0·u·e/na_ill) with e = (cos φ,
    /// sin φ), i.e. 0 at the far edge, 1 at the near edge of azimuth φ.
    pub fn ramp(grid: &Grid, optics: &Optics, na_ill: f64, azimuth_deg: f64) -> Result<Source> {
        check_na("na_ill", na_ill, optics)?;
        let (s, c) = check_azimuth(azimuth_deg)?.sin_cos();
        let l = optics.wavelength_um();
        Source::from_fn(grid, optics, |y, x| {
            if l * (y * y + x * x).sqrt() > na_ill {
                0.0
            } else {
                (0.5 * (1.0 + l * (x * c + y * s) / na_ill)).clamp(0.0, 1.0)
            }
        })
    }

    /// The one flux → intensity conversion: `flux[iy, ix]` counts photons *crossing* the
    /// focal plane per frequency cell (∝ intensity × |cos θ|, cos θ = λ0·η(u)/n0), the
    /// result holds intensity = flux / cos θ. Cells with cos θ < 1e-6 (grazing or
    /// evanescent) are dropped with a warning naming their total flux.
    pub fn from_flux(grid: &Grid, optics: &Optics, flux: Array2<f64>) -> Result<Source> {
        let mut src = Source::from_weights(grid, flux)?;
        let (fy, fx) = (grid.freq_y(), grid.freq_x());
        let mut dropped = 0.0;
        for ((iy, ix), v) in src.w.indexed_iter_mut() {
            let c = cos_theta(optics, fy[iy], fx[ix]);
            if c < 1e-6 {
                dropped += *v;
                *v = 0.0;
            } else {
                *v /= c;
            }
        }
        if dropped > 0.0 {
            tracing::warn!(
                dropped_flux = dropped,
                "Source::from_flux: flux at grazing/evanescent frequencies dropped"
            );
        }
        Ok(src)
    }

    /// The inverse of [`Source::from_flux`]: flux = intensity × cos θ per cell.
    pub fn to_flux(&self, optics: &Optics) -> Array2<f64> {
        let (fy, fx) = self.freqs();
        Array2::from_shape_fn(self.w.dim(), |(iy, ix)| {
            self.w[[iy, ix]] * cos_theta(optics, fy[iy], fx[ix])
        })
    }

    /// The intensity weights, FFT order, `[ny, nx]`.
    pub fn weights(&self) -> ArrayView2<'_, f64> {
        self.w.view()
    }

    /// `[ny, nx]`.
    pub fn shape(&self) -> [usize; 2] {
        let (ny, nx) = self.w.dim();
        [ny, nx]
    }

    /// `[dy, dx]` (µm) of the spatial grid this frequency grid belongs to.
    pub fn voxel_yx_um(&self) -> [f64; 2] {
        self.voxel_yx_um
    }

    /// Frequency pitch `[1/(ny·dy), 1/(nx·dx)]` in cycles/µm.
    pub fn pitch(&self) -> [f64; 2] {
        let [ny, nx] = self.shape();
        [
            1.0 / (ny as f64 * self.voxel_yx_um[0]),
            1.0 / (nx as f64 * self.voxel_yx_um[1]),
        ]
    }

    /// The frequency axes (fy, fx), FFT order, cycles/µm.
    pub fn freqs(&self) -> (Vec<f64>, Vec<f64>) {
        let [ny, nx] = self.shape();
        (
            fftfreq(ny, self.voxel_yx_um[0]),
            fftfreq(nx, self.voxel_yx_um[1]),
        )
    }

    /// Whether this source lives on `grid`'s lateral frequency grid (shape and pitch).
    pub fn matches(&self, grid: &Grid) -> bool {
        let s = grid.shape();
        let v = grid.voxel_um();
        self.shape() == [s[1], s[2]]
            && (self.voxel_yx_um[0] - v[1]).abs() <= 1e-9 * v[1]
            && (self.voxel_yx_um[1] - v[2]).abs() <= 1e-9 * v[2]
    }

    /// The nonzero points, row-major in FFT order.
    pub fn points(&self) -> Vec<SourcePoint> {
        let (fy, fx) = self.freqs();
        self.w
            .indexed_iter()
            .filter(|(_, w)| **w > 0.0)
            .map(|((iy, ix), &w)| SourcePoint {
                fy: fy[iy],
                fx: fx[ix],
                iy,
                ix,
                w,
            })
            .collect()
    }

    /// Sum of the weights.
    pub fn total(&self) -> f64 {
        self.w.sum()
    }

    /// The weighted mean frequency `[fy, fx]` (cycles/µm); `[0, 0]` for an all-zero source.
    pub fn centroid(&self) -> [f64; 2] {
        let t = self.total();
        if t <= 0.0 {
            return [0.0, 0.0];
        }
        let (mut y, mut x) = (0.0, 0.0);
        for p in self.points() {
            y += p.w * p.fy;
            x += p.w * p.fx;
        }
        [y / t, x / t]
    }

    /// Scaled to total 1 (unchanged if the total is 0).
    pub fn normalized(&self) -> Source {
        let t = self.total();
        let mut s = self.clone();
        if t > 0.0 {
            s.w.mapv_inplace(|v| v / t);
        }
        s
    }

    /// S(−u_x, u_y): mirrored about the u_y axis (exact index permutation).
    pub fn mirrored_x(&self) -> Source {
        let [_, nx] = self.shape();
        let w = Array2::from_shape_fn(self.w.dim(), |(iy, ix)| self.w[[iy, neg(ix, nx)]]);
        Source {
            voxel_yx_um: self.voxel_yx_um,
            w,
        }
    }

    /// S(u_x, −u_y): mirrored about the u_x axis (exact index permutation).
    pub fn mirrored_y(&self) -> Source {
        let [ny, _] = self.shape();
        let w = Array2::from_shape_fn(self.w.dim(), |(iy, ix)| self.w[[neg(iy, ny), ix]]);
        Source {
            voxel_yx_um: self.voxel_yx_um,
            w,
        }
    }

    /// Rotated counter-clockwise in (u_x, u_y) by `azimuth_deg` (a lobe at azimuth α moves
    /// to α + φ): S'(u) = S(R(−φ)u).
    ///
    /// Multiples of 180° are exact index permutations on any grid, multiples of 90° on a
    /// square grid with equal pitch. Other angles interpolate bilinearly in frequency and
    /// rescale to keep the total weight. On even-sized axes the Nyquist row/column has no
    /// mirror partner and maps to itself.
    pub fn rotated(&self, azimuth_deg: f64) -> Source {
        let [ny, nx] = self.shape();
        let q = (azimuth_deg / 90.0).round();
        let quarter = (azimuth_deg / 90.0 - q).abs() < 1e-12;
        let square = ny == nx
            && (self.voxel_yx_um[0] - self.voxel_yx_um[1]).abs() <= 1e-12 * self.voxel_yx_um[0];
        if quarter {
            let k = (q as i64).rem_euclid(4);
            let w = &self.w;
            let out = match k {
                0 => Some(w.clone()),
                2 => Some(Array2::from_shape_fn((ny, nx), |(iy, ix)| {
                    w[[neg(iy, ny), neg(ix, nx)]]
                })),
                // S'(ux, uy) = S(uy, −ux): source row = −ux, column = uy.
                1 if square => Some(Array2::from_shape_fn((ny, nx), |(iy, ix)| {
                    w[[neg(ix, nx), iy]]
                })),
                // S'(ux, uy) = S(−uy, ux).
                3 if square => Some(Array2::from_shape_fn((ny, nx), |(iy, ix)| {
                    w[[ix, neg(iy, ny)]]
                })),
                _ => None,
            };
            if let Some(w) = out {
                return Source {
                    voxel_yx_um: self.voxel_yx_um,
                    w,
                };
            }
        }
        let phi = azimuth_deg.to_radians();
        let (s, c) = phi.sin_cos();
        let (fy, fx) = self.freqs();
        let [py, px] = self.pitch();
        let out = Array2::from_shape_fn((ny, nx), |(iy, ix)| {
            let (y, x) = (fy[iy], fx[ix]);
            // R(−φ)u
            let xs = c * x + s * y;
            let ys = -s * x + c * y;
            self.sample_bilinear(ys / py, xs / px)
        });
        let mut r = Source {
            voxel_yx_um: self.voxel_yx_um,
            w: out,
        };
        let (t0, t1) = (self.total(), r.total());
        if t1 > 0.0 {
            r.w.mapv_inplace(|v| v * t0 / t1);
        }
        r
    }

    /// Bilinear sample at fractional signed indices (ky, kx); zero outside the grid.
    fn sample_bilinear(&self, ky: f64, kx: f64) -> f64 {
        let [ny, nx] = self.shape();
        let (y0, x0) = (ky.floor(), kx.floor());
        let (ty, tx) = (ky - y0, kx - x0);
        let mut acc = 0.0;
        for (dy, wy) in [(0i64, 1.0 - ty), (1, ty)] {
            for (dx, wx) in [(0i64, 1.0 - tx), (1, tx)] {
                let wgt = wy * wx;
                if wgt <= 0.0 {
                    continue;
                }
                if let (Some(iy), Some(ix)) =
                    (unsigned(y0 as i64 + dy, ny), unsigned(x0 as i64 + dx, nx))
                {
                    acc += wgt * self.w[[iy, ix]];
                }
            }
        }
        acc
    }

    /// This source resampled (bilinear in frequency, total weight kept) onto `grid`'s
    /// lateral frequency grid; a clone when it already matches.
    pub fn resampled(&self, grid: &Grid) -> Result<Source> {
        if self.matches(grid) {
            return Ok(self.clone());
        }
        let [py, px] = self.pitch();
        let (fy, fx) = (grid.freq_y(), grid.freq_x());
        let w = Array2::from_shape_fn((fy.len(), fx.len()), |(iy, ix)| {
            self.sample_bilinear(fy[iy] / py, fx[ix] / px)
        });
        let mut r = Source::from_weights(grid, w)?;
        let (t0, t1) = (self.total(), r.total());
        if t1 > 0.0 {
            r.w.mapv_inplace(|v| v * t0 / t1);
        }
        Ok(r)
    }

    /// The weights in fftshift order (DC at `[ny/2, nx/2]`), as stored in `source.tif`.
    pub fn shifted(&self) -> Array2<f64> {
        let [ny, nx] = self.shape();
        Array2::from_shape_fn((ny, nx), |(y, x)| {
            self.w[[(y + ny - ny / 2) % ny, (x + nx - nx / 2) % nx]]
        })
    }

    /// Writes `source.tif` (DESIGN.md): a 1-page 32-bit image in fftshift order (DC at
    /// `[ny/2, nx/2]`). The pixel size is set to the frequency pitch (cycles/µm per
    /// pixel) and the spatial grid's `dy`, `dx` are stored as `source_dy_um`/`source_dx_um`
    /// in the ImageJ description so [`Source::read`] can resample exactly. Weights are
    /// stored as f32.
    pub fn write(&self, path: &Path) -> Result<()> {
        let [ny, nx] = self.shape();
        let [py, px] = self.pitch();
        let g = Grid::new([1, ny, nx], [1.0, py, px])?;
        let sh = self.shifted();
        let vol = Volume::from_vec(g, sh.iter().map(|&v| v as f32).collect())?;
        let mut opts = WriteOptions::default();
        opts.extra.insert(
            "qobm_kind".into(),
            "source intensity weights S(u), fftshift order".into(),
        );
        opts.extra
            .insert("source_dy_um".into(), format!("{:e}", self.voxel_yx_um[0]));
        opts.extra
            .insert("source_dx_um".into(), format!("{:e}", self.voxel_yx_um[1]));
        tiff::write(path, &[&vol], &opts)?;
        Ok(())
    }

    /// Reads `source.tif` (DESIGN.md: 2D, fftshift order, pitch 1/(N·dx)) for `grid`.
    ///
    /// The file's spatial pitch comes from `source_dy_um`/`source_dx_um` in its ImageJ
    /// description when present (files written by [`Source::write`]), otherwise it is taken
    /// to be `grid`'s. A file on another frequency grid is resampled with a warning. NaN,
    /// ±Inf or negative pixels, more than one page or an all-zero image are errors naming
    /// the file.
    pub fn read(path: &Path, grid: &Grid) -> Result<Source> {
        let bad = |reason: String| OpticsError::BadSource {
            path: path.to_path_buf(),
            reason,
        };
        let stack = tiff::read(path)?;
        if stack.channels.len() != 1 {
            return Err(bad(format!(
                "{} channels, a source image has one",
                stack.channels.len()
            )));
        }
        let vol = &stack.channels[0];
        let [nz, ny, nx] = vol.shape();
        if nz != 1 {
            return Err(bad(format!("{nz} pages, a source image has one")));
        }
        let data = vol.view();
        if let Some(((_, y, x), v)) = data
            .indexed_iter()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(bad(format!(
                "pixel [{y}, {x}] (fftshift order) is {v}: source weights must be finite and >= 0"
            )));
        }
        if data.iter().all(|v| *v == 0.0) {
            return Err(bad("all pixels are zero".into()));
        }
        let meta = stack
            .description
            .as_deref()
            .and_then(tiff::ImageJMeta::parse);
        let key = |k: &str| -> Result<Option<f64>> {
            match meta.as_ref().and_then(|m| m.extra.get(k)) {
                None => Ok(None),
                Some(s) => s
                    .trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && *v > 0.0)
                    .map(Some)
                    .ok_or_else(|| bad(format!("{k} = {s:?} is not a positive number"))),
            }
        };
        let v = grid.voxel_um();
        let dy = key("source_dy_um")?.unwrap_or(v[1]);
        let dx = key("source_dx_um")?.unwrap_or(v[2]);
        // ifftshift: FFT-order index i holds shifted pixel (i + n/2) mod n
        let w = Array2::from_shape_fn((ny, nx), |(iy, ix)| {
            data[[0, (iy + ny / 2) % ny, (ix + nx / 2) % nx]] as f64
        });
        let src = Source {
            voxel_yx_um: [dy, dx],
            w,
        };
        if src.matches(grid) {
            return Ok(src);
        }
        tracing::warn!(
            file = %path.display(), file_shape = ?[ny, nx], file_voxel_yx_um = ?[dy, dx],
            grid_shape = ?grid.shape(), grid_voxel_um = ?v,
            "source file is on another frequency grid: resampling it bilinearly"
        );
        src.resampled(grid)
    }

    /// A SHA-256 of shape, pitch and weights (bit patterns): the source's identity in the
    /// OTF cache.
    pub fn content_hash(&self) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update(b"qobm-source/1");
        for n in self.shape() {
            h.update((n as u64).to_le_bytes());
        }
        for d in self.voxel_yx_um {
            h.update(d.to_bits().to_le_bytes());
        }
        for v in self.w.iter() {
            h.update(v.to_bits().to_le_bytes());
        }
        h.finalize().into()
    }
}

/// cos θ = λ0·η(u)/n0 of the plane wave with transverse frequency (fy, fx) in the medium.
fn cos_theta(optics: &Optics, fy: f64, fx: f64) -> f64 {
    optics.eta(fx, fy) / optics.ewald_radius()
}

fn check_na(field: &'static str, na: f64, optics: &Optics) -> Result<()> {
    if !(na.is_finite() && na > 0.0 && na <= optics.n0()) {
        return Err(OpticsError::invalid(
            field,
            na,
            format!("must be in (0, n0 = {}]", optics.n0()),
        ));
    }
    Ok(())
}

fn check_azimuth(azimuth_deg: f64) -> Result<f64> {
    if !azimuth_deg.is_finite() {
        return Err(OpticsError::invalid(
            "azimuth_deg",
            azimuth_deg,
            "must be finite",
        ));
    }
    Ok(azimuth_deg * PI / 180.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (Grid, Optics) {
        (
            Grid::new([1, 48, 48], [0.5, 0.1, 0.1]).unwrap(),
            Optics::new(0.72, 1.4, 0.7).unwrap(),
        )
    }

    #[test]
    fn rotation_quarter_turns_are_permutations_and_compose() {
        let (g, o) = setup();
        let s = Source::lobe(&g, &o, 0.5, 20.0, 0.15).unwrap();
        let r4 = s.rotated(90.0).rotated(90.0).rotated(90.0).rotated(90.0);
        assert_eq!(r4, s);
        assert_eq!(s.rotated(180.0), s.rotated(90.0).rotated(90.0));
        assert_eq!(s.rotated(-90.0), s.rotated(270.0));
        // centroid rotates by +90°: (x, y) -> (−y, x)
        let [cy, cx] = s.centroid();
        let [ry, rx] = s.rotated(90.0).centroid();
        assert!(
            (rx + cy).abs() < 1e-9 && (ry - cx).abs() < 1e-9,
            "{cy} {cx} -> {ry} {rx}"
        );
    }

    #[test]
    fn interpolated_rotation_moves_centroid() {
        let (g, o) = setup();
        let s = Source::lobe(&g, &o, 0.5, 0.0, 0.15).unwrap();
        let r = s.rotated(30.0);
        let [y, x] = r.centroid();
        let az = y.atan2(x).to_degrees();
        assert!((az - 30.0).abs() < 0.5, "azimuth {az}");
        assert!((r.total() - s.total()).abs() < 1e-9 * s.total());
    }

    #[test]
    fn half_discs_add_to_disc_and_flux_roundtrips() {
        let (g, o) = setup();
        let a = Source::half_disc(&g, &o, 0.6, 37.0).unwrap();
        let b = Source::half_disc(&g, &o, 0.6, 217.0).unwrap();
        let d = Source::disc(&g, &o, 0.6).unwrap();
        let sum = &a.weights() + &b.weights();
        assert!(sum
            .iter()
            .zip(d.weights().iter())
            .all(|(p, q)| (p - q).abs() < 1e-12));
        let f = d.to_flux(&o);
        let back = Source::from_flux(&g, &o, f).unwrap();
        assert!(back
            .weights()
            .iter()
            .zip(d.weights().iter())
            .all(|(p, q)| (p - q).abs() < 1e-12));
        // flux < intensity off axis
        let p = d.points().into_iter().find(|p| p.fx > 0.7).unwrap();
        assert!(d.to_flux(&o)[[p.iy, p.ix]] < p.w);
    }

    #[test]
    fn rejects_bad_weights() {
        let (g, _) = setup();
        let mut w = Array2::zeros((48, 48));
        w[[3, 4]] = f64::NAN;
        let e = Source::from_weights(&g, w).unwrap_err().to_string();
        assert!(e.contains("[3, 4]"), "{e}");
        assert!(Source::from_weights(&g, Array2::zeros((4, 4))).is_err());
    }

    #[test]
    fn mirror_and_resample() {
        let (g, o) = setup();
        let s = Source::lobe(&g, &o, 0.5, 30.0, 0.1).unwrap();
        let [cy, cx] = s.centroid();
        let [my, mx] = s.mirrored_x().centroid();
        assert!((mx + cx).abs() < 1e-12 && (my - cy).abs() < 1e-12);
        let g2 = Grid::new([1, 64, 40], [0.5, 0.1, 0.12]).unwrap();
        let r = s.resampled(&g2).unwrap();
        let [ry, rx] = r.centroid();
        assert!(
            (ry - cy).abs() < 0.02 && (rx - cx).abs() < 0.02,
            "{ry} {rx} vs {cy} {cx}"
        );
    }
}
