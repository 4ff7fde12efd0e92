//! The 2D (seed Eq. 9) and the non-paraxial 3D (DESIGN.md "3D OTF", seed Eq. 13) optical
//! transfer functions of epi-mode qOBM, and the first-Born forward model [`Otf::apply`].
//!
//! ## Formula and normalisation (DESIGN.md)
//!
//! For light travelling toward +z the first-Born TF of the intensity with respect to the
//! scattering potential V is
//!
//! ```text
//! H_V(q, q_z) = −(i/4π) ∫ S(u) P(u) [ P(u+q)/η(u+q) · δ(q_z − η(u+q) + η(u))
//!                                    − P(u−q)/η(u−q) · δ(q_z − η(u) + η(u−q)) ] d²u
//! ```
//!
//! In epi-mode the light reaching the objective travels toward −z, so the single-source TF
//! is H_V(q, −q_z). With I0 = ∫ S P² d²u the returned [`Otf`] holds, on the padded grid,
//!
//! * [`Illumination::Single`]: T = H_V(q, −q_z)/I0 (target V) — the TF of I/I0 − 1;
//! * [`Illumination::Pair`]: T = (H_V[S1] − H_V[S2])(q, −q_z)/(I0[S1] + I0[S2]) — the TF
//!   of (I1 − I2)/(I1 + I2);
//! * target Δn: the same times −2 k0² n0 (V ≈ −2 k0² n0 Δn).
//!
//! Discretely `ifftn(T · fftn(x))` predicts the image voxel for voxel (forward FFT
//! unnormalised, inverse 1/N): the δ in q_z becomes a Kronecker δ divided by Δq_z.
//!
//! ## The two evaluations
//!
//! * [`Method::Reference`] — the seed's §3C: for every support frequency q and every source
//!   point u, the δ is binned into the q_z grid (split linearly between the two nearest
//!   bins, which keeps the q_z-projection and centroid exact), wrapped modulo 1/Δz. f64.
//! * [`Method::Fast`] — the inverse transform of the formula along q_z is, per focus plane,
//!   H(q, z) = −(i/4π)[C(q, z) − conj C(−q, z)] with the cross-correlation
//!   C(q, z) = Σ_u S P(u) e^{−2πiη(u)z} · P(u+q) e^{2πiη(u+q)z}/η(u+q). Because S, P and
//!   η are real, C(q, −z) = conj C(q, z): one correlation gives the planes ±z. Each
//!   correlation is three 2D FFTs on a small *box* of the frequency lattice, just wide
//!   enough (≥ 4·NA/λ0, 2·3·5-smooth) that the circular correlation of two pupil-sized
//!   arrays does not wrap — smaller than the grid for fine sampling, larger (u-domain
//!   padding) when 1/dx < 4·NA/λ0. Only the |q| ≤ 2NA/λ0 support is kept, transformed
//!   along z (one FFT per support column, times Δz) and scattered into the full grid.
//!   Planes are sampled at signed z_j (FFT order); for even Nz the unpaired plane
//!   −Nz·dz/2 holds the average of H(±Nz·dz/2), and likewise on even lateral axes the
//!   Nyquist row/column holds the average of the ±N/2 frequencies, so T is exactly
//!   Hermitian.

use std::f64::consts::PI;
use std::sync::Arc;

use ndarray::{Array2, Array3, ArrayView3, Axis};
use num_complex::Complex64;
use qobm_core::fft::{self, Direction};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use rayon::prelude::*;
use rustfft::Fft;

use crate::{Illumination, OpticsError, Pupil, Result, Source};

/// What the OTF maps from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Target {
    /// Refractive-index contrast Δn = n − n0 (dimensionless).
    #[default]
    Dn,
    /// Scattering potential V = k0²(n0² − n²) in rad²/µm².
    V,
}

/// How the 3D OTF is evaluated (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Method {
    /// Per-plane 2D cross-correlations on the band-limited box, then one FFT along z.
    #[default]
    Fast,
    /// Loop over support frequencies and source points, Kronecker δ in q_z (slow; tests).
    Reference,
}

/// Options of [`otf3d`].
///
/// Padding: `None` picks a default so that the PSF does not wrap around (see
/// [`padded_shape`]); `Some(n)` adds exactly `n` samples (so `Some(0)` gives exactly the
/// requested grid).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OtfOptions {
    /// Δn or V.
    pub target: Target,
    /// Fast (default) or reference evaluation.
    pub method: Method,
    /// Planes added along z (`None` = default).
    pub pad_z: Option<usize>,
    /// Pixels added along y and x (`None` = default).
    pub pad_xy: Option<usize>,
}

/// A 3D OTF on the padded grid it is applied on.
#[derive(Debug, Clone)]
pub struct Otf {
    /// The padded grid (same voxel size as the requested grid).
    pub grid: Grid,
    /// T(q_z, q_y, q_x), FFT order, shape `pad`.
    pub data: Array3<C32>,
    /// What the OTF maps from.
    pub target: Target,
    /// The padded shape `[nz, ny, nx]`.
    pub pad: [usize; 3],
    /// The requested (unpadded) shape.
    pub input_shape: [usize; 3],
    /// How it was evaluated.
    pub method: Method,
    /// Whether it is the TF of a normalised pair difference.
    pub pair: bool,
    /// The background I0 (Single) or I0[S1] + I0[S2] (Pair), in source-weight units.
    pub i0: f64,
}

impl Otf {
    /// The first-Born forward model: zero-pads `x` (Δn or V per [`Otf::target`], any shape
    /// ≤ the padded shape, data at the origin) to the OTF grid, FFT, multiply by T, inverse
    /// FFT, and crops back to `x`'s shape. For a Single source the result is I/I0 − 1, for
    /// a Pair (I1 − I2)/(I1 + I2). Allocates one complex padded volume.
    pub fn apply(&self, x: ArrayView3<f32>) -> Result<Array3<f32>> {
        let (nz, ny, nx) = x.dim();
        if nz > self.pad[0] || ny > self.pad[1] || nx > self.pad[2] {
            return Err(OpticsError::invalid(
                "Otf::apply input shape",
                format!("[{nz}, {ny}, {nx}]"),
                format!("must fit in the OTF's padded shape {:?}", self.pad),
            ));
        }
        let mut c = Array3::<C32>::zeros((self.pad[0], self.pad[1], self.pad[2]));
        c.slice_mut(ndarray::s![..nz, ..ny, ..nx])
            .zip_mut_with(&x, |d, &v| *d = C32::new(v, 0.0));
        fft::fft3(&mut c, Direction::Forward);
        c.zip_mut_with(&self.data, |a, &t| *a *= t);
        fft::fft3(&mut c, Direction::Inverse);
        Ok(c.slice(ndarray::s![..nz, ..ny, ..nx]).map(|v| v.re))
    }
}

/// Depth of field λ0/(n0 − √(n0² − NA²)) in µm: the axial period of the pupil's edge
/// defocus phase, a measure of the axial extent of the partially coherent PSF.
pub fn depth_of_field_um(optics: &Optics) -> f64 {
    let (n0, na) = (optics.n0(), optics.na());
    optics.wavelength_um() / (n0 - (n0 * n0 - na * na).sqrt())
}

/// The padded shape [`otf3d`] uses.
///
/// Default padding (a `None` option): the partially coherent PSF reaches about
/// h_z = 2·DOF axially ([`depth_of_field_um`]) and h_xy = 2·DOF·tan θ_max + 2·λ0/NA
/// laterally (the defocused cone plus two Airy radii). A circular convolution of an object
/// occupying the unpadded grid does not wrap into it when each axis is longer by the PSF's
/// half-extent, and the PSF itself is not truncated when the padded length is ≥ twice the
/// half-extent; the result is rounded up to a 2·3·5-smooth size. Axes of length 1 are not
/// padded laterally.
pub fn padded_shape(grid: &Grid, optics: &Optics, opts: &OtfOptions) -> [usize; 3] {
    let s = grid.shape();
    let v = grid.voxel_um();
    let dof = depth_of_field_um(optics);
    let (n0, na) = (optics.n0(), optics.na());
    let tan = na / (n0 * n0 - na * na).sqrt();
    let hz = 2.0 * dof;
    let hxy = 2.0 * dof * tan + 2.0 * optics.wavelength_um() / na;
    let auto = |n: usize, d: f64, h: f64| -> usize {
        let add = (h / d).ceil() as usize;
        let need = (n + add).max((2.0 * h / d).ceil() as usize);
        fft::next_smooth(need)
    };
    let z = match opts.pad_z {
        Some(p) => s[0] + p,
        None => auto(s[0], v[0], hz),
    };
    let lat = |n: usize, d: f64| match opts.pad_xy {
        Some(p) => n + p,
        None if n == 1 => 1,
        None => auto(n, d, hxy),
    };
    [z, lat(s[1], v[1]), lat(s[2], v[2])]
}

/// Lattice frequency k/(n·d) (same expression as `fftfreq`).
fn freq(k: i64, n: usize, d: f64) -> f64 {
    k as f64 / (n as f64 * d)
}

/// Signed frequency index of FFT-order index `i`.
pub(crate) fn signed(i: usize, n: usize) -> i64 {
    if i < n.div_ceil(2) {
        i as i64
    } else {
        i as i64 - n as i64
    }
}

/// Grid index and weight of signed lateral frequency index k on an axis of length n:
/// weight 1 inside the FFT range, ½ for ±n/2 on an even axis (both alias to n/2).
fn lateral_slot(k: i64, n: usize) -> Option<(usize, f64)> {
    let ni = n as i64;
    if n.is_multiple_of(2) && k.abs() == ni / 2 {
        return Some(((ni / 2) as usize, if n == 1 { 1.0 } else { 0.5 }));
    }
    let lo = -(ni / 2);
    let hi = (ni - 1) / 2;
    (k >= lo && k <= hi).then(|| (k.rem_euclid(ni) as usize, 1.0))
}

#[derive(Debug, Clone, Copy)]
struct LatPt {
    ky: i64,
    kx: i64,
    /// η − n0/λ0 (cycles/µm): the common phase e^{2πi n0 z/λ0} cancels in C.
    eta_rel: f64,
    eta: f64,
    /// Linear index in the box (natural layout).
    b: usize,
}

#[derive(Debug, Clone, Copy)]
struct SupPt {
    ky: i64,
    kx: i64,
    b: usize,
    nb: usize,
    iy: usize,
    ix: usize,
    w: f64,
}

/// The frequency lattice of a (padded) grid restricted to what the band limit needs.
struct Lattice {
    ny: usize,
    nx: usize,
    dy: f64,
    dx: f64,
    my: usize,
    mx: usize,
    ry: i64,
    pupil: Pupil,
    ewald: f64,
    pupil_pts: Vec<LatPt>,
    support: Vec<SupPt>,
}

impl Lattice {
    fn new(grid: &Grid, optics: &Optics) -> Lattice {
        let s = grid.shape();
        let v = grid.voxel_um();
        let (ny, nx, dy, dx) = (s[1], s[2], v[1], v[2]);
        let pupil = Pupil::binary(optics);
        let fc = pupil.cutoff;
        let ry = (fc * ny as f64 * dy).floor() as i64;
        let rx = (fc * nx as f64 * dx).floor() as i64;
        let my = fft::next_smooth((4 * ry + 1) as usize);
        let mx = fft::next_smooth((4 * rx + 1) as usize);
        let ewald = optics.ewald_radius();
        let bidx = |ky: i64, kx: i64| {
            ky.rem_euclid(my as i64) as usize * mx + kx.rem_euclid(mx as i64) as usize
        };
        let mut pupil_pts = Vec::new();
        for ky in -ry..=ry {
            for kx in -rx..=rx {
                let (fy, fx) = (freq(ky, ny, dy), freq(kx, nx, dx));
                if pupil.contains(fy, fx) {
                    let eta = optics.eta(fx, fy);
                    pupil_pts.push(LatPt {
                        ky,
                        kx,
                        eta,
                        eta_rel: eta - ewald,
                        b: bidx(ky, kx),
                    });
                }
            }
        }
        let mut support = Vec::new();
        let q2 = 4.0 * fc * fc * (1.0 + 1e-12);
        for ky in -2 * ry..=2 * ry {
            let Some((iy, wy)) = lateral_slot(ky, ny) else {
                continue;
            };
            for kx in -2 * rx..=2 * rx {
                let Some((ix, wx)) = lateral_slot(kx, nx) else {
                    continue;
                };
                let (fy, fx) = (freq(ky, ny, dy), freq(kx, nx, dx));
                if fy * fy + fx * fx <= q2 {
                    support.push(SupPt {
                        ky,
                        kx,
                        b: bidx(ky, kx),
                        nb: bidx(-ky, -kx),
                        iy,
                        ix,
                        w: wy * wx,
                    });
                }
            }
        }
        Lattice {
            ny,
            nx,
            dy,
            dx,
            my,
            mx,
            ry,
            pupil,
            ewald,
            pupil_pts,
            support,
        }
    }

    fn fy(&self, ky: i64) -> f64 {
        freq(ky, self.ny, self.dy)
    }
    fn fx(&self, kx: i64) -> f64 {
        freq(kx, self.nx, self.dx)
    }
}

/// Source weights inside the pupil on the lattice: (point, weight) with weight S (Single)
/// or S1 − S2 (Pair), and the normalising I0.
fn source_on_lattice(
    lat: &Lattice,
    illum: &Illumination,
    grid: &Grid,
) -> Result<(Vec<(LatPt, f64)>, f64)> {
    let resample = |s: &Source| -> Result<Source> { s.resampled(grid) };
    let (s1, s2) = match illum {
        Illumination::Single(s) => (resample(s)?, None),
        Illumination::Pair(a, b) => (resample(a)?, Some(resample(b)?)),
    };
    let mut pts = Vec::new();
    let mut i0 = 0.0;
    let [ny, nx] = s1.shape();
    for p in &lat.pupil_pts {
        let (Some((iy, _)), Some((ix, _))) = (lateral_slot(p.ky, ny), lateral_slot(p.kx, nx))
        else {
            continue;
        };
        // Points past the grid's Nyquist (u-domain padding) carry no source weight.
        if signed(iy, ny) != p.ky || signed(ix, nx) != p.kx {
            continue;
        }
        let w1 = s1.weights()[[iy, ix]];
        let (w, i) = match &s2 {
            None => (w1, w1),
            Some(s2) => {
                let w2 = s2.weights()[[iy, ix]];
                (w1 - w2, w1 + w2)
            }
        };
        i0 += i;
        if w != 0.0 {
            pts.push((*p, w));
        }
    }
    Ok((pts, i0))
}

/// Warns about each source of `illum` on neither `grid` nor `padded` (the grid the OTF is
/// computed on): a source on the data grid reaching the padded lattice is the documented
/// path, one on the padded grid is used as it is.
fn check_sources(grid: &Grid, padded: &Grid, illum: &Illumination) {
    for s in illum.sources() {
        if !s.matches(grid) && !s.matches(padded) {
            tracing::warn!(
                source_shape = ?s.shape(), source_voxel_yx_um = ?s.voxel_yx_um(), grid = ?grid,
                "source is not on the grid's lateral frequency grid: resampling it bilinearly"
            );
        }
    }
}

/// The 3D OTF of `illum` on `grid` (see the module docs for formula, normalisation and
/// methods). The result lives on the padded grid [`padded_shape`]; a source entirely
/// outside the pupil gives a zero OTF and a warning. Reports progress on `job` and stops
/// with [`qobm_core::CoreError::Cancelled`] when it is cancelled. Deterministic for any
/// thread count. Allocates the padded complex volume plus O(Nz·(4·NA/λ0)²/Δf²).
///
/// ```
/// use qobm_core::{progress::Job, Grid, Optics};
/// use qobm_optics::{otf3d, pair, OtfOptions, Source};
/// let g = Grid::new([8, 32, 32], [0.4, 0.15, 0.15]).unwrap();
/// let o = Optics::new(0.72, 1.4, 0.7).unwrap();
/// let s = Source::lobe(&g, &o, 0.6, 0.0, 0.2).unwrap();
/// let opts = OtfOptions { pad_z: Some(0), pad_xy: Some(0), ..Default::default() };
/// let otf = otf3d(&g, &o, &pair(&s, 0.0), &opts, &Job::silent()).unwrap();
/// assert_eq!(otf.pad, [8, 32, 32]);
/// assert!(otf.data.iter().any(|v| v.norm() > 0.0));
/// ```
pub fn otf3d(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    job: &Job,
) -> Result<Otf> {
    let (data, head) = otf3d_columns(grid, optics, illum, opts, None, job)?;
    Ok(head.with_data(data))
}

/// The half spectrum of a 3D OTF: T on the columns `q_x` index `0..px/2 + 1` of the padded
/// grid (the rest follows by Hermitian symmetry, T(−q) = conj T(q)), as real-to-complex
/// transforms use it.
#[derive(Debug, Clone)]
pub struct HalfOtf {
    /// T(q_z, q_y, q_x) for q_x index `..px/2 + 1`, FFT order, shape `[pz, py, px/2 + 1]`.
    pub data: Array3<C32>,
    /// The padded (full) shape `[pz, py, px]`.
    pub pad: [usize; 3],
    /// The rest of the OTF's description; its `data` is empty (shape `[0, 0, 0]`).
    pub head: Otf,
}

impl HalfOtf {
    /// The half spectrum of a full OTF (a copy of its columns `..px/2 + 1`).
    pub fn from_full(otf: &Otf) -> HalfOtf {
        let ph = otf.pad[2] / 2 + 1;
        HalfOtf {
            data: otf
                .data
                .slice(ndarray::s![.., .., ..ph])
                .as_standard_layout()
                .into_owned(),
            pad: otf.pad,
            head: otf.head(),
        }
    }
}

/// As [`otf3d`], but builds only the half spectrum ([`HalfOtf`]): bit for bit the columns
/// `..px/2 + 1` of [`otf3d`]'s result, while the full padded OTF (8 bytes per padded voxel)
/// is never allocated and only the support columns inside the half are transformed along
/// z. Allocates the half spectrum plus O(Nz · support / 2).
pub fn otf3d_half(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    job: &Job,
) -> Result<HalfOtf> {
    let pad = padded_shape(grid, optics, opts);
    let (data, head) = otf3d_columns(grid, optics, illum, opts, Some(pad[2] / 2 + 1), job)?;
    Ok(HalfOtf { data, pad, head })
}

impl Otf {
    /// This OTF's description with empty data.
    fn head(&self) -> Otf {
        Otf {
            grid: self.grid,
            data: Array3::zeros((0, 0, 0)),
            target: self.target,
            pad: self.pad,
            input_shape: self.input_shape,
            method: self.method,
            pair: self.pair,
            i0: self.i0,
        }
    }

    fn with_data(self, data: Array3<C32>) -> Otf {
        Otf { data, ..self }
    }
}

/// [`otf3d`] on the q_x columns `..width` of the padded grid (`None`: all): the support is
/// restricted to those columns before anything is evaluated, and every kept value is
/// computed with the same operations in the same order as for the full grid. Returns the
/// data and the OTF's description (empty data).
fn otf3d_columns(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    width: Option<usize>,
    job: &Job,
) -> Result<(Array3<C32>, Otf)> {
    let ev = evaluate(grid, optics, illum, opts, width, job)?;
    let pad = ev.head.pad;
    let nxw = width.unwrap_or(pad[2]).min(pad[2]);
    let mut data = Array3::<C32>::zeros((pad[0], pad[1], nxw));
    if let Some((cols, scale)) = &ev.cols {
        scatter(&ev.lat, cols, pad[0], *scale, &mut data);
    }
    Ok((data, ev.head))
}

/// The support columns of an OTF before they are placed on a grid: the lattice (support
/// restricted to the requested q_x columns), the columns `[support][q_z]` with their common
/// scale (`None` when no source weight is inside the pupil), and the OTF's description.
struct Evaluated {
    lat: Lattice,
    cols: Option<(Vec<C32>, f64)>,
    head: Otf,
}

/// What every evaluation starts from: the padded grid, its lattice, the source on it, and
/// the factor giving T from the correlation sums (`None`, with a warning, when no source
/// weight is inside the pupil: the OTF is zero).
struct Setup {
    pad: [usize; 3],
    pgrid: Grid,
    lat: Lattice,
    src: Vec<(LatPt, f64)>,
    i0: f64,
    factor: Option<f64>,
}

fn setup(grid: &Grid, optics: &Optics, illum: &Illumination, opts: &OtfOptions) -> Result<Setup> {
    let pad = padded_shape(grid, optics, opts);
    let pgrid = grid.with_shape(pad)?;
    check_sources(grid, &pgrid, illum);
    let lat = Lattice::new(&pgrid, optics);
    let (src, i0) = source_on_lattice(&lat, illum, &pgrid)?;
    let factor = if i0 <= 0.0 {
        tracing::warn!(
            "otf3d: no source weight inside the pupil (NA {}): the OTF is zero",
            optics.na()
        );
        None
    } else {
        let target_factor = match opts.target {
            Target::V => 1.0,
            // V ≈ −2 k0² n0 Δn (DESIGN.md units, seed Eq. 12 unscaled)
            Target::Dn => -2.0 * optics.k0().powi(2) * optics.n0(),
        };
        Some(target_factor / i0)
    };
    Ok(Setup {
        pad,
        pgrid,
        lat,
        src,
        i0,
        factor,
    })
}

impl Setup {
    /// The OTF's description (empty data) on `grid` (the padded or a folded grid) of an
    /// evaluation of `input` with `opts`.
    fn head(&self, grid: Grid, input: &Grid, illum: &Illumination, opts: &OtfOptions) -> Otf {
        Otf {
            grid,
            data: Array3::zeros((0, 0, 0)),
            target: opts.target,
            pad: grid.shape(),
            input_shape: input.shape(),
            method: opts.method,
            pair: matches!(illum, Illumination::Pair(..)),
            i0: self.i0,
        }
    }
}

/// Whether focus plane `j` of `nz` has no partner −j (the plane 0 and, for even `nz`, the
/// plane nz/2): it holds the average of H(±z_j).
fn unpaired(j: usize, nz: usize) -> bool {
    j == 0 || (nz.is_multiple_of(2) && j == nz / 2)
}

fn evaluate(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    width: Option<usize>,
    job: &Job,
) -> Result<Evaluated> {
    let mut st = setup(grid, optics, illum, opts)?;
    let pad = st.pad;
    let nxw = width.unwrap_or(pad[2]).min(pad[2]);
    st.lat.support.retain(|s| s.ix < nxw);
    let cols = match st.factor {
        None => None,
        Some(factor) => {
            let dz = st.pgrid.voxel_um()[0];
            Some(match opts.method {
                Method::Fast => fast(&st.lat, &st.src, pad[0], dz, factor, job)?,
                Method::Reference => reference(&st.lat, &st.src, pad[0], dz, factor, job)?,
            })
        }
    };
    let head = st.head(st.pgrid, grid, illum, opts);
    Ok(Evaluated {
        lat: st.lat,
        cols,
        head,
    })
}

/// A 3D OTF on its lateral support only: the half-spectrum columns (q_y, q_x) with
/// |q⊥| ≤ 2·NA/λ0 and q_x index `< px/2 + 1`, each along all of q_z. Everywhere else in the
/// half spectrum the OTF is exactly 0. For band-limited solvers that keep only these
/// columns of their data's spectra.
#[derive(Debug, Clone)]
pub struct SupportOtf {
    /// Half-spectrum slot `iy · (px/2 + 1) + ix` of each column, strictly ascending.
    pub slots: Vec<usize>,
    /// T along q_z (FFT order) of each column: column `c` is `data[c·pz .. (c + 1)·pz]`.
    pub data: Vec<C32>,
    /// The padded (full) shape `[pz, py, px]`.
    pub pad: [usize; 3],
    /// The rest of the OTF's description; its `data` is empty.
    pub head: Otf,
}

/// As [`otf3d_half`], but keeps only the support columns ([`SupportOtf`]): bit for bit the
/// values of [`otf3d_half`]'s result at [`SupportOtf::slots`] (which is 0 elsewhere), while
/// no array of the padded size is allocated. Allocates O(Nz · support / 2).
pub fn otf3d_support(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    job: &Job,
) -> Result<SupportOtf> {
    let pad = padded_shape(grid, optics, opts);
    let ph = pad[2] / 2 + 1;
    let ev = evaluate(grid, optics, illum, opts, Some(ph), job)?;
    let nz = pad[0];
    let lat = &ev.lat;
    // Support points in slot order (stable: points aliasing to one Nyquist slot keep the
    // order in which `scatter` adds them).
    let mut order: Vec<usize> = (0..lat.support.len()).collect();
    let slot_of = |i: usize| lat.support[i].iy * ph + lat.support[i].ix;
    order.sort_by_key(|&i| (slot_of(i), i));
    let mut slots: Vec<usize> = order.iter().map(|&i| slot_of(i)).collect();
    slots.dedup();
    let mut starts = Vec::with_capacity(slots.len() + 1);
    for (k, &i) in order.iter().enumerate() {
        if k == 0 || slot_of(i) != slot_of(order[k - 1]) {
            starts.push(k);
        }
    }
    starts.push(order.len());
    let mut data = vec![C32::default(); slots.len() * nz];
    if let Some((cols, scale)) = &ev.cols {
        data.par_chunks_mut(nz.max(1))
            .enumerate()
            .for_each(|(u, out)| {
                for &s in &order[starts[u]..starts[u + 1]] {
                    let w = (scale * lat.support[s].w) as f32;
                    for (o, v) in out.iter_mut().zip(&cols[s * nz..(s + 1) * nz]) {
                        *o += *v * w;
                    }
                }
            });
    }
    Ok(SupportOtf {
        slots,
        data,
        pad,
        head: ev.head,
    })
}

/// One plane `t` (`[1, py, px]`, FFT order) of a lateral transfer function carried to the
/// lateral grid `yx` by folding its point-spread function: inverse 2D FFT, each PSF sample
/// placed by its signed coordinate modulo `yx` (summed where an axis shrinks, zero-extended
/// where it grows), forward 2D FFT. Returns the plane and (PSF energy, PSF energy outside
/// the window carried without ambiguity: the new grid's central `yx` on an axis that
/// shrinks, the middle half of the old grid on one that grows).
pub fn fold_plane(mut t: Array3<C32>, yx: [usize; 2]) -> (Array3<C32>, [f64; 2]) {
    let (_, py, px) = t.dim();
    let inside = |s: i64, n: usize| {
        let n = n as i64;
        s >= -(n / 2) && s < n - n / 2
    };
    let win = [
        if yx[0] < py { yx[0] } else { py / 2 },
        if yx[1] < px { yx[1] } else { px / 2 },
    ];
    fft::fft2_planes(&mut t, Direction::Inverse);
    let mut f = Array3::<C32>::zeros((1, yx[0], yx[1]));
    let (mut total, mut outside) = (0.0f64, 0.0f64);
    for ((_, y, x), v) in t.indexed_iter() {
        let (sy, sx) = (signed(y, py), signed(x, px));
        let e = v.norm_sqr() as f64;
        total += e;
        if !(inside(sy, win[0]) && inside(sx, win[1])) {
            outside += e;
        }
        let (ty, tx) = (sy.rem_euclid(yx[0] as i64), sx.rem_euclid(yx[1] as i64));
        f[[0, ty as usize, tx as usize]] += *v;
    }
    fft::fft2_planes(&mut f, Direction::Forward);
    (f, [total, outside])
}

/// The 3D OTF of `illum` on `grid` padded by `opts` (as [`otf3d`]), carried to a grid of
/// the same planes and lateral size `yx` by folding its point-spread function one focus
/// plane at a time ([`fold_plane`]), as the half spectrum `[pz, yx[0], yx[1]/2 + 1]`: the
/// transfer function, on a smaller (or larger) grid, of the same PSF — e.g. a tile's solve
/// sharing the whole field's forward model, where an OTF computed on the tile's own
/// lattice would be another quadrature of the pupil. Fast evaluation only. Memory is one
/// plane of `grid`'s padded lateral size per thread plus the result. Returns it and the
/// fold's leak, √(PSF energy outside the unambiguous window / total), summed over all
/// planes.
pub fn otf3d_folded(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    opts: &OtfOptions,
    yx: [usize; 2],
    job: &Job,
) -> Result<(HalfOtf, f64)> {
    if opts.method != Method::Fast {
        return Err(OpticsError::invalid(
            "otf3d_folded method",
            format!("{:?}", opts.method),
            "only the fast evaluation is folded",
        ));
    }
    let pad = padded_shape(grid, optics, opts);
    let [nz, py, px] = pad;
    if yx[0] == 0 || yx[1] == 0 || yx[0] > 2 * py || yx[1] > 2 * px {
        return Err(OpticsError::invalid(
            "otf3d_folded grid",
            format!("{yx:?}"),
            format!("must be non-empty and at most twice the OTF's lateral grid [{py}, {px}]"),
        ));
    }
    let st = setup(grid, optics, illum, opts)?;
    let (lat, src) = (&st.lat, &st.src);
    let th = yx[1] / 2 + 1;
    let mut data = Array3::<C32>::zeros((nz, yx[0], th));
    let mut sums = [0f64; 2];
    let head = st.head(grid.with_shape([nz, yx[0], yx[1]])?, grid, illum, opts);
    let Some(factor) = st.factor else {
        let h = HalfOtf {
            data,
            pad: head.pad,
            head,
        };
        return Ok((h, 0.0));
    };
    let dz = st.pgrid.voxel_um()[0];
    let scale = dz * factor / (lat.my * lat.mx) as f64;
    let bf = BoxFft::new(lat.my, lat.mx);
    let nsup = lat.support.len();
    let nplanes = nz / 2 + 1;
    job.start("otf3d (fast, folded)", nplanes as u64);
    // Field plane of support values (lateral Nyquist weights as `scatter`), folded.
    let fold = |vals: &mut dyn Iterator<Item = C32>| {
        let mut f = Array3::<C32>::zeros((1, py, px));
        for (sp, v) in lat.support.iter().zip(vals) {
            f[[0, sp.iy, sp.ix]] += v * (sp.w as f32);
        }
        let (t, e) = fold_plane(f, yx);
        (t.slice(ndarray::s![0, .., ..th]).to_owned(), e)
    };
    type Planes = Vec<(usize, Array2<C32>, [f64; 2])>;
    // In batches of planes, each batch placed into the result before the next: the folded
    // planes in flight are one batch, not the whole OTF.
    let batch = 2 * rayon::current_num_threads().max(1);
    for j0 in (0..nplanes).step_by(batch) {
        let parts: Vec<Result<Planes>> = (j0..(j0 + batch).min(nplanes))
            .into_par_iter()
            .map_init(
                || bf.work(),
                |w, j| -> Result<Planes> {
                    job.check()?;
                    let out = plane_pair(&bf, w, lat, src, j as f64 * dz);
                    let (hp, hm) = (&out[..nsup], &out[nsup..]);
                    // epi-mode: plane +z_j holds H(q, −z_j), −z_j holds H(q, +z_j); the
                    // unpaired planes their average (as `fast`)
                    let r = if unpaired(j, nz) {
                        let (t, e) = fold(&mut hp.iter().zip(hm).map(|(a, b)| (*a + *b) * 0.5));
                        vec![(j, t, e)]
                    } else {
                        let (tm, em) = fold(&mut hm.iter().copied());
                        let (tp, ep) = fold(&mut hp.iter().copied());
                        vec![(j, tm, em), (nz - j, tp, ep)]
                    };
                    job.inc(1);
                    Ok(r)
                },
            )
            .collect();
        for part in parts {
            for (z, t, e) in part? {
                data.slice_mut(ndarray::s![z, .., ..]).assign(&t);
                sums[0] += e[0];
                sums[1] += e[1];
            }
        }
    }
    let buf = data.as_slice_mut().ok_or_else(|| {
        OpticsError::invalid("otf3d_folded", "layout", "the result is not contiguous")
    })?;
    if nz > 1 {
        fft::fft_axis_raw(buf, [nz, yx[0], th], 0, Direction::Forward);
    }
    let sc = scale as f32;
    buf.par_iter_mut().for_each(|v| *v *= sc);
    job.finish();
    let leak = if sums[0] > 0.0 {
        (sums[1] / sums[0]).sqrt()
    } else {
        0.0
    };
    let h = HalfOtf {
        data,
        pad: head.pad,
        head,
    };
    Ok((h, leak))
}

/// Plans and buffers of the serial 2D box FFTs (one per rayon task).
struct BoxFft {
    my: usize,
    mx: usize,
    fwd_x: Arc<dyn Fft<f32>>,
    fwd_y: Arc<dyn Fft<f32>>,
    inv_x: Arc<dyn Fft<f32>>,
    inv_y: Arc<dyn Fft<f32>>,
}

struct Work {
    a: Vec<C32>,
    b: Vec<C32>,
    ta: Vec<C32>,
    tb: Vec<C32>,
    scratch: Vec<C32>,
}

impl BoxFft {
    fn new(my: usize, mx: usize) -> BoxFft {
        let p = fft::planner();
        BoxFft {
            my,
            mx,
            fwd_x: p.plan(mx, Direction::Forward),
            fwd_y: p.plan(my, Direction::Forward),
            inv_x: p.plan(mx, Direction::Inverse),
            inv_y: p.plan(my, Direction::Inverse),
        }
    }

    fn work(&self) -> Work {
        let n = self.my * self.mx;
        let s = [&self.fwd_x, &self.fwd_y, &self.inv_x, &self.inv_y]
            .iter()
            .map(|p| p.get_inplace_scratch_len())
            .max()
            .unwrap_or(0);
        Work {
            a: vec![C32::default(); n],
            b: vec![C32::default(); n],
            ta: vec![C32::default(); n],
            tb: vec![C32::default(); n],
            scratch: vec![C32::default(); s],
        }
    }

    /// Transforms the rows |k| ≤ r of `src` (natural [my][mx]; other rows must be zero)
    /// along x, transposes into `dst` ([mx][my]) and transforms along y. Unnormalised.
    #[allow(clippy::too_many_arguments)]
    fn rows_then_cols(
        &self,
        src: &mut [C32],
        r: i64,
        dst: &mut [C32],
        px: &Arc<dyn Fft<f32>>,
        py: &Arc<dyn Fft<f32>>,
        scratch: &mut [C32],
    ) {
        let (my, mx) = (self.my, self.mx);
        let r = (r.max(0) as usize).min(my - 1);
        let head = (r + 1).min(my);
        px.process_with_scratch(&mut src[..head * mx], scratch);
        let tail_start = (my - r).max(head);
        if tail_start < my {
            px.process_with_scratch(&mut src[tail_start * mx..], scratch);
        }
        transpose(src, dst, my, mx);
        py.process_with_scratch(dst, scratch);
    }

    /// Circular cross-correlation on the box with unnormalised transforms: leaves
    /// G2(F2(b)·G2(a)) = M·c in `w.a` (M = box size), c(q) = Σ_u a(u) b(u+q), from `w.a`
    /// and `w.b` (only rows |k| ≤ `r` nonzero); `w.b`, `w.ta`, `w.tb` are overwritten.
    fn correlate(&self, w: &mut Work, r: i64) {
        self.rows_then_cols(
            &mut w.a,
            r,
            &mut w.ta,
            &self.inv_x,
            &self.inv_y,
            &mut w.scratch,
        );
        self.rows_then_cols(
            &mut w.b,
            r,
            &mut w.tb,
            &self.fwd_x,
            &self.fwd_y,
            &mut w.scratch,
        );
        for (x, y) in w.tb.iter_mut().zip(w.ta.iter()) {
            *x *= *y;
        }
        self.cols_then_rows(
            &mut w.tb,
            &mut w.a,
            &self.inv_x,
            &self.inv_y,
            &mut w.scratch,
        );
    }

    /// Inverse of the layout change: transforms `src` ([mx][my]) along y, transposes into
    /// `dst` ([my][mx]) and transforms along x. Unnormalised.
    fn cols_then_rows(
        &self,
        src: &mut [C32],
        dst: &mut [C32],
        px: &Arc<dyn Fft<f32>>,
        py: &Arc<dyn Fft<f32>>,
        scratch: &mut [C32],
    ) {
        py.process_with_scratch(src, scratch);
        transpose(src, dst, self.mx, self.my);
        px.process_with_scratch(dst, scratch);
    }
}

/// `dst[c][r] = src[r][c]` for a `rows × cols` `src`, in cache blocks.
fn transpose(src: &[C32], dst: &mut [C32], rows: usize, cols: usize) {
    const B: usize = 16;
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    dst[c * rows + r] = src[r * cols + c];
                }
            }
        }
    }
}

/// e^{2πiφ} as C32 from a phase in cycles (f64).
fn cis(cycles: f64) -> C32 {
    let (s, c) = (2.0 * PI * cycles.rem_euclid(1.0)).sin_cos();
    C32::new(c as f32, s as f32)
}

/// H on the support at the planes ±`z` (fast evaluation, before the common scale):
/// `[H(q, +z) for each support point, then H(q, −z)]`.
fn plane_pair(bf: &BoxFft, w: &mut Work, lat: &Lattice, src: &[(LatPt, f64)], z: f64) -> Vec<C32> {
    let minus_i_4pi = C32::new(0.0, -(1.0 / (4.0 * PI)) as f32);
    w.a.fill(C32::default());
    w.b.fill(C32::default());
    // a(u) = S P e^{−2πiη(u)z}, b(f) = P e^{2πiη(f)z}/η(f) (common phase removed)
    for (p, s) in src {
        w.a[p.b] = cis(-p.eta_rel * z) * (*s as f32);
    }
    for p in &lat.pupil_pts {
        w.b[p.b] = cis(p.eta_rel * z) * ((1.0 / p.eta) as f32);
    }
    // c = (1/M) G2(F2(b) · G2(a)), G = unnormalised inverse: c(q) = Σ a(u) b(u+q)
    bf.correlate(w, lat.ry);
    let c = &w.a;
    let mut out = Vec::with_capacity(2 * lat.support.len());
    // H(q, +z) = −(i/4π)[C(q,z) − conj C(−q,z)], H(q, −z) = −(i/4π)[conj C(q,z) − C(−q,z)]
    for s in &lat.support {
        out.push(minus_i_4pi * (c[s.b] - c[s.nb].conj()));
    }
    for s in &lat.support {
        out.push(minus_i_4pi * (c[s.b].conj() - c[s.nb]));
    }
    out
}

/// The fast evaluation (module docs): the support columns `[support][q_z]` of T before
/// their lateral weights, and the scale that gives factor·T.
fn fast(
    lat: &Lattice,
    src: &[(LatPt, f64)],
    nz: usize,
    dz: f64,
    factor: f64,
    job: &Job,
) -> Result<(Vec<C32>, f64)> {
    let bf = BoxFft::new(lat.my, lat.mx);
    let nsup = lat.support.len();
    let nplanes = nz / 2 + 1;
    job.start("otf3d (fast)", nplanes as u64);
    let planes: Vec<Result<Vec<C32>>> = (0..nplanes)
        .into_par_iter()
        .map_init(
            || bf.work(),
            |w, j| -> Result<Vec<C32>> {
                job.check()?;
                let out = plane_pair(&bf, w, lat, src, j as f64 * dz);
                job.inc(1);
                Ok(out)
            },
        )
        .collect();
    // Columns [support][z]; epi-mode: plane +z_j holds H(q, −z_j) and −z_j holds H(q, +z_j).
    let planes = planes.into_iter().collect::<Result<Vec<_>>>()?;
    let mut cols = vec![C32::default(); nsup * nz];
    cols.par_chunks_mut(nz).enumerate().for_each(|(s, col)| {
        for (j, pl) in planes.iter().enumerate() {
            let (hp, hm) = (pl[s], pl[nsup + s]);
            if unpaired(j, nz) {
                col[j] = (hp + hm) * 0.5;
            } else {
                col[j] = hm;
                col[nz - j] = hp;
            }
        }
    });
    drop(planes);
    if nz > 1 {
        let plan = fft::planner().plan(nz, Direction::Forward);
        let sl = plan.get_inplace_scratch_len();
        let per = (1 << 14) / nz + 1;
        cols.par_chunks_mut(nz * per).for_each_init(
            || vec![C32::default(); sl],
            |scr, ch| plan.process_with_scratch(ch, scr),
        );
    }
    // T = Δz · FFT_z, the correlation's 1/(My·Mx), the target factor, Nyquist weights.
    let scale = dz * factor / (lat.my * lat.mx) as f64;
    job.finish();
    Ok((cols, scale))
}

fn scatter(lat: &Lattice, cols: &[C32], nz: usize, scale: f64, data: &mut Array3<C32>) {
    data.axis_iter_mut(Axis(0))
        .into_par_iter()
        .enumerate()
        .for_each(|(kz, mut plane)| {
            for (s, sp) in lat.support.iter().enumerate() {
                let v = cols[s * nz + kz];
                plane[[sp.iy, sp.ix]] += v * ((scale * sp.w) as f32);
            }
        });
}

/// The reference evaluation (seed §3C): per support frequency, a loop over source points,
/// δ(q_z − …) binned linearly into the q_z grid (divided by Δq_z).
fn reference(
    lat: &Lattice,
    src: &[(LatPt, f64)],
    nz: usize,
    dz: f64,
    factor: f64,
    job: &Job,
) -> Result<(Vec<C32>, f64)> {
    let dqz = 1.0 / (nz as f64 * dz);
    let c = 1.0 / (4.0 * PI);
    job.start("otf3d (reference)", lat.support.len() as u64);
    let eta_at = |ky: i64, kx: i64| -> Option<f64> {
        let (fy, fx) = (lat.fy(ky), lat.fx(kx));
        lat.pupil
            .contains(fy, fx)
            .then(|| (lat.ewald * lat.ewald - fy * fy - fx * fx).max(0.0).sqrt())
    };
    let columns: Vec<Result<Vec<Complex64>>> = lat
        .support
        .par_iter()
        .map(|sp| -> Result<Vec<Complex64>> {
            job.check()?;
            let mut col = vec![Complex64::default(); nz];
            let mut bin = |qz: f64, v: f64| {
                // v is the coefficient of i; Kronecker δ / Δq_z split over two bins.
                let t = qz / dqz;
                let k0 = t.floor();
                let fr = t - k0;
                let k0 = (k0 as i64).rem_euclid(nz as i64) as usize;
                let k1 = (k0 + 1) % nz;
                col[k0] += Complex64::new(0.0, v * (1.0 - fr) / dqz);
                col[k1] += Complex64::new(0.0, v * fr / dqz);
            };
            for (u, w) in src {
                // term 1: f = u + q, −(i/4π) w/η(f) at q_z = η(f) − η(u); epi: q_z → −q_z
                if let Some(ef) = eta_at(u.ky + sp.ky, u.kx + sp.kx) {
                    bin(-(ef - u.eta), -c * w / ef);
                }
                // term 2: f = u − q, +(i/4π) w/η(f) at q_z = η(u) − η(f); epi: q_z → −q_z
                if let Some(ef) = eta_at(u.ky - sp.ky, u.kx - sp.kx) {
                    bin(-(u.eta - ef), c * w / ef);
                }
            }
            job.inc(1);
            Ok(col)
        })
        .collect();
    let mut cols = vec![C32::default(); lat.support.len() * nz];
    for (s, col) in columns.into_iter().enumerate() {
        for (k, v) in col?.into_iter().enumerate() {
            cols[s * nz + k] = C32::new(v.re as f32, v.im as f32);
        }
    }
    job.finish();
    Ok((cols, factor))
}

/// Which thin-object model a 2D OTF uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Thin {
    /// Seed Eq. 9: an infinitely thin phase screen o = 1 + iφ.
    Screen,
    /// The z-projection of the 3D first-Born TF: a thin slab, obliquity n0/(λ0 η).
    Born,
}

fn otf2d_impl(
    grid: &Grid,
    optics: &Optics,
    illum: &Illumination,
    thin: Thin,
) -> Result<Array2<C32>> {
    check_sources(grid, grid, illum);
    let lat = Lattice::new(grid, optics);
    let (src, i0) = source_on_lattice(&lat, illum, grid)?;
    let s = grid.shape();
    let mut out = Array2::<C32>::zeros((s[1], s[2]));
    if i0 <= 0.0 {
        tracing::warn!(
            "otf2d: no source weight inside the pupil (NA {}): the OTF is zero",
            optics.na()
        );
        return Ok(out);
    }
    let bf = BoxFft::new(lat.my, lat.mx);
    let mut w = bf.work();
    for (p, sw) in &src {
        w.a[p.b] = C32::new(*sw as f32, 0.0);
    }
    for p in &lat.pupil_pts {
        let v = match thin {
            Thin::Screen => 1.0,
            Thin::Born => optics.ewald_radius() / p.eta,
        };
        w.b[p.b] = C32::new(v as f32, 0.0);
    }
    bf.correlate(&mut w, lat.ry);
    // seed Eq. 9 after u = u' ∓ q/2: T_φ(q) = i Σ_u S P(u) [P(u+q) − P(u−q)] / I0
    let scale = (1.0 / (i0 * (lat.my * lat.mx) as f64)) as f32;
    for sp in &lat.support {
        let d = w.a[sp.b] - w.a[sp.nb];
        out[[sp.iy, sp.ix]] += C32::new(0.0, 1.0) * d * (scale * sp.w as f32);
    }
    Ok(out)
}

/// The 2D weak-phase transfer function of seed Eq. 9 on `grid`'s lateral frequency grid
/// (FFT order, `[ny, nx]`), with the OTF normalisation: for a thin phase screen φ (rad)
/// `ifft2(T · fft2(φ))` predicts I/I0 − 1 (Single) or (I1 − I2)/(I1 + I2) (Pair).
/// Δn of a slice of thickness Δz enters as φ = k0·Δn·Δz. No padding.
///
/// ```
/// use qobm_core::{Grid, Optics};
/// use qobm_optics::{otf2d, pair, Source};
/// let g = Grid::new([1, 32, 32], [1.0, 0.15, 0.15]).unwrap();
/// let o = Optics::new(0.72, 1.4, 0.7).unwrap();
/// let t = otf2d(&g, &o, &pair(&Source::disc(&g, &o, 0.7).unwrap(), 0.0)).unwrap();
/// assert!(t.iter().all(|v| v.norm() < 1e-6)); // a symmetric source has no phase contrast
/// ```
pub fn otf2d(grid: &Grid, optics: &Optics, illum: &Illumination) -> Result<Array2<C32>> {
    otf2d_impl(grid, optics, illum, Thin::Screen)
}

/// The non-paraxial thin-slab 2D TF with respect to φ = k0·Δn·Δz: seed Eq. 9 with the
/// first-Born obliquity n0/(λ0·η(u+q)) on the scattered wave, i.e. the q_z-projection of
/// the 3D OTF ([`otf3d`]'s z = 0 plane divided by k0·Δz for target Δn).
pub fn otf2d_born(grid: &Grid, optics: &Optics, illum: &Illumination) -> Result<Array2<C32>> {
    otf2d_impl(grid, optics, illum, Thin::Born)
}
