//! Illumination azimuth of an opposed pair from its normalised difference (what the seed
//! authors' processing calls the shear angle).
//!
//! **Convention.** The azimuth φ is the one of the manifest's `azimuth_deg` and of
//! [`qobm_optics::pair`]: degrees, counter-clockwise in (u_x, u_y) with x = column and
//! y = row, the direction of the source centroid of LED `a` of the pair, so that
//! d = (a − b)/(a + b). φ and φ + 180° are the same pair with a and b swapped (d → −d).
//!
//! **Axis (φ mod 180°).** For a source symmetric about its azimuth axis, the difference
//! transfer function vanishes exactly along q ⊥ (cos φ, sin φ), at every focus plane
//! (swapping the pair is the mirror image across that line). The power spectrum |D(q)|²
//! summed over planes is whitened ring by ring, binned in angle, and the null is located
//! by a least-squares fit of p(θ) = c0 + c1 cos 2t + c2 sin 2t to the bins within
//! ±`window_deg` of it (t = θ − null, iterated). A null is insensitive to the object's
//! own anisotropy to first order (the power is zero there whatever the object), which a
//! global second moment of the spectrum is not; isotropic noise only raises the floor.
//! Given the pair's sum a + b, each bin is divided by the sum's power in that bin, which
//! removes the object's spectrum to first order (see [`estimate_azimuth`]).
//!
//! **Sign (the 180° ambiguity).** For a weak object the in-focus difference is
//! d ≈ [`DPC_SIGN`]·κ·∂Δn/∂e with κ > 0 and e the azimuth's unit vector. The difference is
//! integrated along the estimated axis in Fourier space (Ψ = D·(−i q_e)/(q_e² + ε²)) and
//! the sign is chosen so that the integrated image has a positive skewness: the prior is
//! a sample whose structures are denser than their surroundings (beads, nuclei, cells,
//! myelinated fibres: Δn > 0 on a background). A sample of mostly negative contrast gets
//! φ + 180°; a skewness near zero is reported (`sign_skewness`) so the caller can see that
//! the sign is not determined.
//!
//! **Uncertainty.** The null is fitted separately in [`AzimuthOptions::bands`] annular
//! frequency bands, each with its standard error from the fit (residual variance of the
//! angular bins through the fit's covariance, delta method), and the bands are combined
//! by inverse variance. `sigma_deg` is the larger of that combined error and the same
//! error scaled by the bands' scatter about the mean (Birge ratio). It covers noise and
//! the object's angular texture, not a source that is asymmetric about its own azimuth.

use ndarray::{Array2, ArrayView3};
use rayon::prelude::*;

use crate::util::check_finite;
use crate::{ReconError, Result};
use qobm_core::fft::Direction;
use qobm_core::progress::Job;
use qobm_core::{Volume, C32};

/// Sign of the in-focus difference (a − b)/(a + b) of a pair at azimuth φ relative to the
/// gradient of Δn along (cos φ, sin φ): d ≈ `DPC_SIGN`·κ·∂Δn/∂e with κ > 0 (the sign of
/// Im T(q) of the pair's transfer function for small q along +e; pinned by tests against
/// `qobm_optics::otf2d` and multi-slice data).
pub const DPC_SIGN: f64 = -1.0;

/// How far (degrees) the manifest's azimuth may be from the estimate before the pipeline
/// warns (a few times the typical uncertainty on a noisy stack, well below the
/// pair-to-pair spacing of 90°).
pub const AZIMUTH_WARN_DEG: f64 = 5.0;

/// Upper edge of the default band of [`AzimuthOptions::for_optics`], in units of NA/λ0.
/// The difference TF reaches 2·NA/λ0 but falls toward that edge, where camera noise
/// dominates the bands' fits; simulated noisy stacks (bead and tissue, first-Born and
/// multi-slice) gave errors within the reported uncertainty with 1.2 and outliers with 2.
pub const BAND_NA_FACTOR: f64 = 1.2;

/// Options of [`estimate_azimuth`].
#[derive(Debug, Clone)]
pub struct AzimuthOptions {
    /// Lowest lateral spatial frequency used (cycles/µm). `None`: 3 steps of the coarser
    /// frequency grid.
    pub q_min_cpum: Option<f64>,
    /// Highest lateral spatial frequency used (cycles/µm), e.g. [`BAND_NA_FACTOR`]·NA/λ0
    /// ([`AzimuthOptions::for_optics`]). `None` (or above it): 0.9 × the lower Nyquist
    /// frequency.
    pub q_max_cpum: Option<f64>,
    /// Number of annular frequency bands (equal area) whose separate fits give the spread
    /// part of the uncertainty (≥ 2).
    pub bands: usize,
    /// Width of the angular bins (degrees, in (0, 15]).
    pub bin_deg: f64,
    /// Half-width of the fitted window around the null (degrees, in [10, 60]).
    pub window_deg: f64,
}

impl Default for AzimuthOptions {
    fn default() -> Self {
        AzimuthOptions {
            q_min_cpum: None,
            q_max_cpum: None,
            bands: 6,
            bin_deg: 3.0,
            window_deg: 30.0,
        }
    }
}

impl AzimuthOptions {
    /// The defaults with the band capped at [`BAND_NA_FACTOR`]·NA/λ0 cycles/µm.
    pub fn for_optics(optics: &qobm_core::Optics) -> Self {
        AzimuthOptions {
            q_max_cpum: Some(BAND_NA_FACTOR * optics.na() / optics.wavelength_um()),
            ..Default::default()
        }
    }
}

/// What [`estimate_azimuth`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct AzimuthEstimate {
    /// The pair's azimuth φ in degrees, [0, 360) (the axis with the sign resolved).
    pub azimuth_deg: f64,
    /// One-standard-deviation uncertainty of φ (degrees): the larger of `sigma_fit_deg`
    /// and `sigma_bands_deg`.
    pub sigma_deg: f64,
    /// Standard error of the null from the fit's curvature and residuals (degrees).
    pub sigma_fit_deg: f64,
    /// The same error scaled by the scatter of the per-band nulls about their mean (Birge
    /// ratio √(χ²/(bands − 1))); infinite when fewer than two bands gave a fit (degrees).
    pub sigma_bands_deg: f64,
    /// φ mod 180°, in [0, 180) (what the spectrum alone determines).
    pub axis_deg: f64,
    /// The axis fitted in each frequency band (degrees, [0, 180)), low to high frequency.
    pub band_axis_deg: Vec<f64>,
    /// Skewness of the difference integrated along the axis (times [`DPC_SIGN`]); its sign
    /// picked φ over φ ± 180° (positive-contrast prior). Near 0: the sign is undetermined.
    pub sign_skewness: f64,
    /// Depth of the angular modulation of the whitened power, (max − min)/(max + min) of the
    /// fitted sinusoid, in [0, 1]: near 0 the spectrum carries no direction.
    pub modulation: f64,
    /// The frequency band used, cycles/µm.
    pub band_cpum: [f64; 2],
}

/// Wraps an angle difference to (−180°, 180°].
pub fn wrap_deg(d: f64) -> f64 {
    let r = d.rem_euclid(360.0);
    if r > 180.0 {
        r - 360.0
    } else {
        r
    }
}

/// The whitened, angle-binned power of one frequency band: mean normalised power and
/// number of frequency points per bin over [0°, 180°).
struct Profile {
    /// Σ of the difference's whitened power per bin.
    sum: Vec<f64>,
    /// Σ of the reference per bin: the sum image's whitened power, or the point count.
    count: Vec<f64>,
}

impl Profile {
    fn new(nbins: usize) -> Self {
        Profile {
            sum: vec![0.0; nbins],
            count: vec![0.0; nbins],
        }
    }
    fn mean(&self, b: usize) -> Option<f64> {
        (self.count[b] > 0.0).then(|| self.sum[b] / self.count[b])
    }
}

/// How a plane is prepared before its 2D FFT.
#[derive(Clone, Copy)]
enum Prep {
    /// v − mean(v) (f64 mean).
    Centre,
    /// w = v / mean(v) (1 when the mean is 0) rounded to f32, then w − mean(w): the sum
    /// image normalised to its mean intensity.
    Normalise,
}

/// Planes whose power is summed by one task before the partial sums are added in order:
/// fixed, so the sums do not depend on the thread count.
const PLANES_PER_TASK: usize = 8;

/// Real-input 2D transforms of `ny × nx` planes: the half spectrum `[ny, nx/2 + 1]` (rfft
/// of each row, then the complex FFT along y), and back. The half spectrum holds every
/// frequency of a real plane once, up to the mirror q → −q (|F(−q)| = |F(q)|). The real
/// plans come from the process-wide cache ([`qobm_core::fft::planner`]) at each use.
struct HalfPlane {
    ny: usize,
    nx: usize,
    ph: usize,
}

/// One task's buffers for [`HalfPlane`]: a real row, the half spectrum, rustfft scratch.
struct PlaneWork {
    row: Vec<f32>,
    half: Vec<C32>,
    scratch: Vec<C32>,
}

impl HalfPlane {
    fn new(ny: usize, nx: usize) -> HalfPlane {
        HalfPlane {
            ny,
            nx,
            ph: nx / 2 + 1,
        }
    }

    fn work(&self) -> PlaneWork {
        let (r2c, c2r) = qobm_core::fft::planner().plan_real(self.nx);
        let s = r2c.get_scratch_len().max(c2r.get_scratch_len());
        PlaneWork {
            row: vec![0f32; self.nx],
            half: vec![C32::default(); self.ny * self.ph],
            scratch: vec![C32::default(); s],
        }
    }

    /// Weight of half-spectrum column `i` in a sum over the full spectrum: 1 for the
    /// columns that are their own mirror (0, and nx/2 for even nx), 2 for the others.
    fn weight(&self, i: usize) -> f64 {
        if i == 0 || (self.nx.is_multiple_of(2) && i == self.nx / 2) {
            1.0
        } else {
            2.0
        }
    }

    /// The half spectrum of plane `p` prepared by `prep`, into `w.half` (unnormalised).
    fn forward(&self, p: ndarray::ArrayView2<f32>, prep: Prep, w: &mut PlaneWork) {
        let n = (self.ny * self.nx) as f64;
        let mean = |f: &dyn Fn(f32) -> f64| p.iter().map(|&v| f(v)).sum::<f64>() / n;
        let (scale, shift) = match prep {
            Prep::Centre => (None, mean(&|v| v as f64)),
            Prep::Normalise => {
                let m = mean(&|v| v as f64);
                let m = if m.abs() > 0.0 { m } else { 1.0 };
                (Some(m), mean(&|v| ((v as f64 / m) as f32) as f64))
            }
        };
        let (r2c, _) = qobm_core::fft::planner().plan_real(self.nx);
        for (line, out) in p.outer_iter().zip(w.half.chunks_exact_mut(self.ph)) {
            for (r, &v) in w.row.iter_mut().zip(line.iter()) {
                let v = match scale {
                    Some(m) => ((v as f64 / m) as f32) as f64,
                    None => v as f64,
                };
                *r = (v - shift) as f32;
            }
            // Lengths match the plan by construction, so this cannot fail.
            let _ = r2c.process_with_scratch(&mut w.row, out, &mut w.scratch);
        }
        qobm_core::fft::fft_axis_raw(&mut w.half, [1, self.ny, self.ph], 1, Direction::Forward);
    }

    /// The real plane of the half spectrum in `w.half` (consumed), scaled by 1/(ny·nx) as
    /// an inverse FFT is, handed row by row to `f`.
    fn inverse(&self, w: &mut PlaneWork, mut f: impl FnMut(&[f32])) {
        qobm_core::fft::fft_axis_raw(&mut w.half, [1, self.ny, self.ph], 1, Direction::Inverse);
        let scale = 1.0 / (self.ny * self.nx) as f32;
        let (_, c2r) = qobm_core::fft::planner().plan_real(self.nx);
        for r in w.half.chunks_exact_mut(self.ph) {
            // c2r needs a real DC (and Nyquist for even nx).
            r[0].im = 0.0;
            if self.nx.is_multiple_of(2) {
                r[self.ph - 1].im = 0.0;
            }
            // Lengths match the plan by construction, so this cannot fail.
            let _ = c2r.process_with_scratch(r, &mut w.row, &mut w.scratch);
            w.row.iter_mut().for_each(|v| *v *= scale);
            f(&w.row);
        }
    }
}

/// Σ over planes of |F₂{prep(v_z)}|² on the half spectrum (f64, `[ny, nx/2 + 1]`; the
/// full spectrum is its mirror image). Planes are transformed by real-input FFTs and
/// summed in parallel, [`PLANES_PER_TASK`] per task in plane order, the tasks' sums then
/// added in order (deterministic for any thread count). Allocates one half plane and one
/// f64 power plane per task, never a volume.
fn plane_power(v: ArrayView3<f32>, prep: Prep) -> Array2<f64> {
    let (nz, ny, nx) = v.dim();
    let hp = HalfPlane::new(ny, nx);
    let parts: Vec<Array2<f64>> = (0..nz.div_ceil(PLANES_PER_TASK))
        .into_par_iter()
        .map(|t| {
            let mut w = hp.work();
            let mut power = Array2::<f64>::zeros((ny, hp.ph));
            let z0 = t * PLANES_PER_TASK;
            for z in z0..(z0 + PLANES_PER_TASK).min(nz) {
                hp.forward(v.index_axis(ndarray::Axis(0), z), prep, &mut w);
                power
                    .iter_mut()
                    .zip(&w.half)
                    .for_each(|(o, c)| *o += c.norm_sqr() as f64);
            }
            power
        })
        .collect();
    let mut parts = parts.into_iter();
    let mut power = parts.next().unwrap_or_else(|| Array2::zeros((ny, hp.ph)));
    for p in parts {
        power += &p;
    }
    power
}

/// One window fit: the null (degrees, [0, 180)), its standard error and the modulation.
#[derive(Debug, Clone, Copy)]
struct NullFit {
    null_deg: f64,
    sigma_deg: f64,
    modulation: f64,
}

/// Inverse of a symmetric positive-definite 3×3 matrix (cofactors); `None` if singular.
fn inv3(m: [[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c = |i: usize, j: usize| {
        let (r0, r1) = ((i + 1) % 3, (i + 2) % 3);
        let (c0, c1) = ((j + 1) % 3, (j + 2) % 3);
        m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    if det.abs() <= 1e-300 || !det.is_finite() {
        return None;
    }
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = c(j, i) / det;
        }
    }
    Some(out)
}

/// Fits p = c0 + c1 cos 2t + c2 sin 2t to the bins within `window_deg` of `null_deg`,
/// recentring (at most 8 times) until the null moves by less than 0.01°. `None` when the
/// window holds too few bins or the fitted curve has no minimum (c1, c2 ≈ 0).
#[allow(clippy::needless_range_loop)] // 3×3 normal equations
fn fit_null(p: &Profile, bin_deg: f64, null_deg: f64, window_deg: f64) -> Option<NullFit> {
    let nb = p.sum.len();
    let mut null = null_deg;
    let mut last = None;
    for _ in 0..8 {
        let mut xtx = [[0.0; 3]; 3];
        let mut xty = [0.0; 3];
        let mut rows = Vec::new();
        for b in 0..nb {
            let Some(y) = p.mean(b) else { continue };
            let th = (b as f64 + 0.5) * bin_deg;
            let t = wrap_deg(2.0 * (th - null)) / 2.0; // in (−90, 90]
            if t.abs() > window_deg {
                continue;
            }
            let t2 = (2.0 * t).to_radians();
            let x = [1.0, t2.cos(), t2.sin()];
            for i in 0..3 {
                for j in 0..3 {
                    xtx[i][j] += x[i] * x[j];
                }
                xty[i] += x[i] * y;
            }
            rows.push((x, y));
        }
        if rows.len() < 6 {
            return None;
        }
        let inv = inv3(xtx)?;
        let c: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| inv[i][j] * xty[j]).sum())
            .collect();
        // p = α + β sin²(t − δ) ⇔ c1 = −(β/2) cos 2δ, c2 = −(β/2) sin 2δ
        let r2 = c[1] * c[1] + c[2] * c[2];
        if r2 <= 0.0 || !r2.is_finite() {
            return None;
        }
        let delta = 0.5 * (-c[2]).atan2(-c[1]).to_degrees();
        let rss: f64 = rows
            .iter()
            .map(|(x, y)| {
                let f: f64 = (0..3).map(|i| x[i] * c[i]).sum();
                (y - f).powi(2)
            })
            .sum();
        let s2 = rss / (rows.len() - 3) as f64;
        // δ = ½ atan2(−c2, −c1): ∂δ/∂c1 = −c2/(2r²), ∂δ/∂c2 = c1/(2r²) (radians)
        let g = [0.0, -c[2] / (2.0 * r2), c[1] / (2.0 * r2)];
        let var: f64 = (0..3)
            .map(|i| (0..3).map(|j| g[i] * inv[i][j] * g[j]).sum::<f64>())
            .sum::<f64>()
            * s2;
        let amp = r2.sqrt();
        let modulation = if c[0] > 0.0 {
            (amp / c[0]).min(1.0)
        } else {
            1.0
        };
        null += delta;
        last = Some(NullFit {
            null_deg: null.rem_euclid(180.0),
            sigma_deg: var.max(0.0).sqrt().to_degrees(),
            modulation,
        });
        // the window's bins change only when the centre crosses a bin edge: a few
        // recentrings settle it (or leave it alternating between neighbours)
        if delta.abs() < 0.01 {
            break;
        }
    }
    last
}

/// The bin of the minimum of the profile smoothed over ±`half_deg` (circular in 180°).
fn coarse_null(p: &Profile, bin_deg: f64, half_deg: f64) -> Option<f64> {
    let nb = p.sum.len();
    let h = (half_deg / bin_deg).round() as isize;
    let mut best: Option<(f64, usize)> = None;
    for b in 0..nb {
        let (mut s, mut n) = (0.0, 0.0);
        for k in -h..=h {
            let j = (b as isize + k).rem_euclid(nb as isize) as usize;
            s += p.sum[j];
            n += p.count[j];
        }
        if n > 0.0 {
            let m = s / n;
            if best.is_none_or(|(v, _)| m < v) {
                best = Some((m, b));
            }
        }
    }
    best.map(|(_, b)| (b as f64 + 0.5) * bin_deg)
}

/// Estimates the illumination azimuth of the pair whose normalised difference
/// d = (a − b)/(a + b) is `dpc` (a stack `[z, y, x]`; one plane will do), with its
/// uncertainty. See the module docs for the method, the convention and the sign rule.
///
/// `pair_sum` (optional, same shape): a + b after the camera offset. Its power spectrum
/// shares the object's spectrum but not the difference's null (the sum's transfer function
/// is symmetric about both axes), so dividing by it, bin by bin, removes most of the
/// object's anisotropy (fibres, edges) from the angular profile; without it the profile is
/// whitened ring by ring only, which suffices for isotropic scenes (beads).
///
/// Works plane by plane with real-input FFTs: allocates a few half-spectrum planes per
/// thread, never a copy of the stack. Errors: a NaN/Inf sample
/// (naming the plane), a stack smaller than 8 × 8 laterally, bad options, or a difference
/// without power in the band (e.g. all zeros).
///
/// ```
/// use qobm_core::{progress::Job, Grid, Volume};
/// use qobm_recon::azimuth::{estimate_azimuth, AzimuthOptions};
/// // A positive Gaussian blob seen through d = −∂Δn/∂e along e at 30° (DPC_SIGN = −1).
/// let g = Grid::new([1, 64, 64], [1.0, 0.1, 0.1]).unwrap();
/// let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
/// let d = ndarray::Array3::from_shape_fn((1, 64, 64), |(_, y, x)| {
///     let mut v = 0.0;
///     for (cx, cy) in [(20.0, 20.0), (40.0, 30.0), (25.0, 45.0), (50.0, 50.0)] {
///         let (dx, dy) = ((x as f64 - cx) * 0.1, (y as f64 - cy) * 0.1);
///         v += (dx * c + dy * s) * (-(dx * dx + dy * dy) / 0.08).exp();
///     }
///     v as f32
/// });
/// let est = estimate_azimuth(&Volume::new(g, d).unwrap(), None, &AzimuthOptions::default(), &Job::silent()).unwrap();
/// assert!((est.azimuth_deg - 30.0).abs() < 3.0, "{est:?}");
/// ```
pub fn estimate_azimuth(
    dpc: &Volume<f32>,
    pair_sum: Option<&Volume<f32>>,
    opts: &AzimuthOptions,
    job: &Job,
) -> Result<AzimuthEstimate> {
    let name = crate::source_name(dpc.meta(), "difference stack");
    let [nz, ny, nx] = dpc.shape();
    if ny < 8 || nx < 8 {
        return Err(ReconError::ShapeMismatch {
            context: format!("estimate_azimuth: {name} needs at least 8 × 8 pixels per plane"),
            expected: vec![nz, 8, 8],
            got: vec![nz, ny, nx],
        });
    }
    if opts.bands < 2 {
        return Err(ReconError::invalid("bands", opts.bands, "must be ≥ 2"));
    }
    if !(opts.bin_deg > 0.0 && opts.bin_deg <= 15.0) {
        return Err(ReconError::invalid(
            "bin_deg",
            opts.bin_deg,
            "must be in (0, 15] degrees",
        ));
    }
    if !(10.0..=60.0).contains(&opts.window_deg) {
        return Err(ReconError::invalid(
            "window_deg",
            opts.window_deg,
            "must be in [10, 60] degrees",
        ));
    }
    check_finite(dpc.view(), &name)?;
    let sum_name = pair_sum.map(|v| crate::source_name(v.meta(), "pair sum"));
    if let (Some(v), Some(n)) = (pair_sum, &sum_name) {
        if v.shape() != dpc.shape() {
            return Err(ReconError::ShapeMismatch {
                context: format!("estimate_azimuth: pair sum {n} vs {name}"),
                expected: dpc.shape().to_vec(),
                got: v.shape().to_vec(),
            });
        }
        check_finite(v.view(), n)?;
    }
    let grid = dpc.grid();
    let [_, dy, dx] = grid.voxel_um();
    let (fy, fx) = (grid.freq_y(), grid.freq_x());
    let nyq = (0.5 / dy).min(0.5 / dx);
    let step = (1.0 / (ny as f64 * dy)).max(1.0 / (nx as f64 * dx));
    let band = [
        opts.q_min_cpum.unwrap_or(3.0 * step),
        opts.q_max_cpum.unwrap_or(f64::INFINITY).min(0.9 * nyq),
    ];
    if !(band[0].is_finite() && band[0] >= 0.0 && band[1] > band[0]) {
        return Err(ReconError::invalid(
            "q_min_cpum",
            format!("{}", band[0]),
            format!(
                "must be ≥ 0 and below the band's upper edge {:.3} cycles/µm (q_max_cpum or 0.9 × Nyquist)",
                band[1]
            ),
        ));
    }
    job.check()?;
    // Power of every plane's 2D spectrum, plane means removed (the difference TF has no
    // DC), on the half spectrum: q and −q have the same power, |q| and angle mod 180°.
    let hp = HalfPlane::new(ny, nx);
    let power = plane_power(dpc.view(), Prep::Centre);
    job.check()?;
    // The sum image's power, plane by plane normalised to its mean (a + b carries the
    // offset-free intensity): the reference that divides the object's spectrum out.
    let ref_power = pair_sum.map(|v| plane_power(v.view(), Prep::Normalise));
    job.check()?;
    // annular bands of equal area between band[0] and band[1]
    let nbands = opts.bands;
    let edge = |k: usize| {
        (band[0] * band[0] + (band[1] * band[1] - band[0] * band[0]) * k as f64 / nbands as f64)
            .sqrt()
    };
    let edges: Vec<f64> = (0..=nbands).map(edge).collect();
    let nbins = (180.0 / opts.bin_deg).round().max(6.0) as usize;
    let bin_deg = 180.0 / nbins as f64;
    let mut ring_sum = vec![0.0; nbands];
    let mut ring_ref = vec![0.0; nbands];
    let mut ring_n = vec![0.0; nbands];
    let ring_of = |q: f64| -> Option<usize> {
        if q < band[0] || q >= band[1] {
            return None;
        }
        Some(
            edges
                .partition_point(|&e| e <= q)
                .saturating_sub(1)
                .min(nbands - 1),
        )
    };
    // Each half-spectrum sample stands for itself and its mirror (hp.weight): the Nyquist
    // row and column, whose mirrors bin elsewhere, lie beyond the band (≤ 0.9 × Nyquist).
    for ((j, i), &p) in power.indexed_iter() {
        let q = fy[j].hypot(fx[i]);
        if let Some(k) = ring_of(q) {
            let w = hp.weight(i);
            ring_sum[k] += w * p;
            ring_ref[k] += w * ref_power.as_ref().map_or(1.0, |r| r[[j, i]]);
            ring_n[k] += w;
        }
    }
    let mut profiles: Vec<Profile> = (0..nbands).map(|_| Profile::new(nbins)).collect();
    let mut all = Profile::new(nbins);
    for ((j, i), &p) in power.indexed_iter() {
        let q = fy[j].hypot(fx[i]);
        let Some(k) = ring_of(q) else { continue };
        let (mean, mref) = (ring_sum[k] / ring_n[k], ring_ref[k] / ring_n[k]);
        if !(mean > 0.0 && mref > 0.0) {
            continue;
        }
        let w = hp.weight(i);
        let r = w * ref_power.as_ref().map_or(1.0, |r| r[[j, i]]) / mref;
        let th = fy[j].atan2(fx[i]).to_degrees().rem_euclid(180.0);
        let b = ((th / bin_deg) as usize).min(nbins - 1);
        profiles[k].sum[b] += w * p / mean;
        profiles[k].count[b] += r;
        all.sum[b] += w * p / mean;
        all.count[b] += r;
    }
    let no_power = || {
        ReconError::invalid(
            "dpc",
            &name,
            format!(
                "no angular structure in the band {:.3}–{:.3} cycles/µm to estimate an azimuth from (all zero, or too few frequencies)",
                band[0], band[1]
            ),
        )
    };
    let coarse = coarse_null(&all, bin_deg, opts.window_deg / 2.0).ok_or_else(no_power)?;
    let start = fit_null(&all, bin_deg, coarse, opts.window_deg).ok_or_else(no_power)?;
    // Each band's null with its own standard error, combined by inverse variance; the
    // scatter of the bands about the mean (χ² per degree of freedom) inflates the error
    // when it exceeds what the fits' errors explain.
    let band_fits: Vec<NullFit> = profiles
        .iter()
        .filter_map(|p| fit_null(p, bin_deg, start.null_deg, opts.window_deg))
        .filter(|f| f.sigma_deg.is_finite() && f.sigma_deg > 0.0)
        .collect();
    let dev = |f: &NullFit| wrap_deg(2.0 * (f.null_deg - start.null_deg)) / 2.0;
    let (null_deg, sigma_fit, sigma_bands) = if band_fits.len() >= 2 {
        let w: Vec<f64> = band_fits.iter().map(|f| f.sigma_deg.powi(-2)).collect();
        let sw: f64 = w.iter().sum();
        let m = band_fits
            .iter()
            .zip(&w)
            .map(|(f, w)| w * dev(f))
            .sum::<f64>()
            / sw;
        let chi2: f64 = band_fits
            .iter()
            .zip(&w)
            .map(|(f, w)| w * (dev(f) - m).powi(2))
            .sum();
        let sf = sw.sqrt().recip();
        let birge = (chi2 / (band_fits.len() - 1) as f64).sqrt();
        ((start.null_deg + m).rem_euclid(180.0), sf, sf * birge)
    } else {
        (start.null_deg, start.sigma_deg, f64::INFINITY)
    };
    let fit = NullFit {
        null_deg,
        sigma_deg: sigma_fit,
        modulation: start.modulation,
    };
    let band_nulls: Vec<f64> = band_fits.iter().map(|f| f.null_deg).collect();
    let axis = (fit.null_deg + 90.0).rem_euclid(180.0);
    job.check()?;
    let skew = integrated_skewness(&hp, dpc.view(), &fy, &fx, axis, step) * DPC_SIGN;
    let azimuth = if skew >= 0.0 { axis } else { axis + 180.0 };
    let est = AzimuthEstimate {
        azimuth_deg: azimuth.rem_euclid(360.0),
        sigma_deg: fit.sigma_deg.max(sigma_bands),
        sigma_fit_deg: fit.sigma_deg,
        sigma_bands_deg: sigma_bands,
        axis_deg: axis,
        band_axis_deg: band_nulls
            .iter()
            .map(|b| (b + 90.0).rem_euclid(180.0))
            .collect(),
        sign_skewness: skew,
        modulation: fit.modulation,
        band_cpum: band,
    };
    tracing::debug!(
        azimuth_deg = est.azimuth_deg,
        sigma_deg = est.sigma_deg,
        skewness = est.sign_skewness,
        modulation = est.modulation,
        "estimate_azimuth ({name})"
    );
    Ok(est)
}

/// a + b of an opposed pair (after the camera offset), the reference [`estimate_azimuth`]
/// divides the difference's spectrum by. Allocates the result.
pub fn pair_sum(a: &Volume<f32>, b: &Volume<f32>) -> Result<Volume<f32>> {
    if a.shape() != b.shape() {
        return Err(ReconError::ShapeMismatch {
            context: format!(
                "pair_sum: {} vs {}",
                crate::source_name(b.meta(), "stack b"),
                crate::source_name(a.meta(), "stack a")
            ),
            expected: a.shape().to_vec(),
            got: b.shape().to_vec(),
        });
    }
    Ok(Volume::new(*a.grid(), &a.view() + &b.view())?)
}

/// [`estimate_azimuth`] of the pair (a, b) (offset already removed): the normalised
/// difference by [`crate::subtract`] with default options and the sum by [`pair_sum`].
pub fn estimate_pair_azimuth(
    a: &Volume<f32>,
    b: &Volume<f32>,
    opts: &AzimuthOptions,
    job: &Job,
) -> Result<AzimuthEstimate> {
    let d = crate::subtract(a, b, &crate::SubtractOptions::default())?;
    let s = pair_sum(a, b)?;
    estimate_azimuth(&d, Some(&s), opts, job)
}

/// Skewness of the difference `v` integrated along the axis at `axis_deg`:
/// ψ = F⁻¹{D · (−i q_e)/(q_e² + ε²)}, ε = `eps` cycles/µm, over every plane (D: the plane's
/// spectrum, mean removed). Each plane is transformed forward and back by real-input FFTs
/// (the filter is odd and imaginary, so ψ is real); the raw moments Σψ, Σψ², Σψ³ are
/// summed per plane in parallel, then over planes in order (deterministic), and ψ's mean is
/// 0 up to rounding (the filter vanishes at q = 0), so the central moments follow from them
/// without cancellation. Allocates one half plane per task.
fn integrated_skewness(
    hp: &HalfPlane,
    v: ArrayView3<f32>,
    fy: &[f64],
    fx: &[f64],
    axis_deg: f64,
    eps: f64,
) -> f64 {
    let (s, c) = axis_deg.to_radians().sin_cos();
    let eps2 = eps * eps;
    let ph = hp.ph;
    let per: Vec<[f64; 3]> = v
        .outer_iter()
        .into_par_iter()
        .map_init(
            || hp.work(),
            |w, p| {
                hp.forward(p, Prep::Centre, w);
                for (j, row) in w.half.chunks_exact_mut(ph).enumerate() {
                    for (i, v) in row.iter_mut().enumerate() {
                        let qe = fx[i] * c + fy[j] * s;
                        let f = (qe / (qe * qe + eps2)) as f32;
                        *v = C32::new(v.im * f, -v.re * f); // D · (−i f)
                    }
                }
                let mut m = [0f64; 3];
                hp.inverse(w, |row| {
                    for &x in row {
                        let x = x as f64;
                        m[0] += x;
                        m[1] += x * x;
                        m[2] += x * x * x;
                    }
                });
                m
            },
        )
        .collect();
    let n = v.len() as f64;
    let [s1, s2, s3] = per
        .iter()
        .fold([0.0; 3], |a, t| [a[0] + t[0], a[1] + t[1], a[2] + t[2]]);
    let mean = s1 / n;
    let m2 = s2 / n - mean * mean;
    let m3 = s3 / n - 3.0 * mean * (s2 / n) + 2.0 * mean.powi(3);
    if m2 > 0.0 {
        m3 / m2.powf(1.5)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    #[test]
    fn wrap_is_in_half_open_interval() {
        assert_eq!(wrap_deg(190.0), -170.0);
        assert_eq!(wrap_deg(-180.0), 180.0);
        assert_eq!(wrap_deg(360.0), 0.0);
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn inverse_3x3_times_matrix_is_identity() {
        let m = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]];
        let inv = inv3(m).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let v: f64 = (0..3).map(|k| m[i][k] * inv[k][j]).sum();
                assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn all_zero_difference_is_a_named_error() {
        let g = qobm_core::Grid::new([2, 16, 16], [1.0, 0.1, 0.1]).unwrap();
        let mut v = Volume::new(g, Array3::zeros((2, 16, 16))).unwrap();
        v.set_meta("file", "pair_a_b.tif");
        let e = estimate_azimuth(&v, None, &AzimuthOptions::default(), &Job::silent()).unwrap_err();
        assert!(e.to_string().contains("pair_a_b.tif"), "{e}");
    }

    /// A reproducible non-trivial volume (a sum of incommensurate sinusoids and an offset).
    fn wavy(nz: usize, ny: usize, nx: usize) -> Array3<f32> {
        Array3::from_shape_fn((nz, ny, nx), |(z, y, x)| {
            let (z, y, x) = (z as f32, y as f32, x as f32);
            3.0 + (0.7 * x + 0.3 * y + z).sin()
                + 0.5 * (1.3 * y - 0.4 * x).cos() * (0.2 * z).sin()
                + 0.25 * (2.1 * x * y / 7.0).sin()
        })
    }

    /// The complex 2D spectra of every plane of `v` after `prep`, by fft2_planes.
    fn full_spectra(v: &Array3<f32>, prep: Prep) -> Array3<C32> {
        let mut out = Array3::<C32>::zeros(v.dim());
        for (mut o, p) in out.outer_iter_mut().zip(v.outer_iter()) {
            let n = p.len() as f64;
            let m = p.iter().map(|&x| x as f64).sum::<f64>() / n;
            let w: Vec<f64> = match prep {
                Prep::Centre => p.iter().map(|&x| x as f64).collect(),
                Prep::Normalise => p.iter().map(|&x| ((x as f64 / m) as f32) as f64).collect(),
            };
            let mw = w.iter().sum::<f64>() / n;
            o.iter_mut()
                .zip(&w)
                .for_each(|(o, &x)| *o = C32::new((x - mw) as f32, 0.0));
        }
        qobm_core::fft::fft2_planes(&mut out, Direction::Forward);
        out
    }

    #[test]
    fn half_spectrum_power_is_the_full_spectrum_power_and_its_mirror() {
        for (ny, nx) in [(12, 10), (9, 11)] {
            let v = wavy(5, ny, nx);
            for prep in [Prep::Centre, Prep::Normalise] {
                let full = full_spectra(&v, prep);
                let half = plane_power(v.view(), prep);
                let scale = half.iter().fold(0f64, |a, &b| a.max(b));
                assert!(scale > 0.0);
                for j in 0..ny {
                    for i in 0..nx {
                        let f: f64 = (0..5).map(|z| full[[z, j, i]].norm_sqr() as f64).sum();
                        let h = if i < nx / 2 + 1 {
                            half[[j, i]]
                        } else {
                            half[[(ny - j) % ny, nx - i]]
                        };
                        assert!(
                            (f - h).abs() <= 1e-5 * scale,
                            "{ny}x{nx} ({j}, {i}): {f} vs {h}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn integrated_skewness_matches_the_complex_transform() {
        for (ny, nx) in [(16, 12), (15, 13)] {
            let v = wavy(4, ny, nx);
            let g = qobm_core::Grid::new([4, ny, nx], [1.0, 0.1, 0.1]).unwrap();
            let (fy, fx) = (g.freq_y(), g.freq_x());
            let (axis, eps) = (30.0f64, 0.5);
            // ψ by the complex 2D FFT of every plane, its skewness in two passes
            let mut spec = full_spectra(&v, Prep::Centre);
            let (s, c) = axis.to_radians().sin_cos();
            for mut plane in spec.outer_iter_mut() {
                for ((j, i), x) in plane.indexed_iter_mut() {
                    let qe = fx[i] * c + fy[j] * s;
                    let w = (qe / (qe * qe + eps * eps)) as f32;
                    *x = C32::new(x.im * w, -x.re * w);
                }
            }
            qobm_core::fft::fft2_planes(&mut spec, Direction::Inverse);
            let n = spec.len() as f64;
            let mean = spec.iter().map(|x| x.re as f64).sum::<f64>() / n;
            let m2 = spec
                .iter()
                .map(|x| (x.re as f64 - mean).powi(2))
                .sum::<f64>()
                / n;
            let m3 = spec
                .iter()
                .map(|x| (x.re as f64 - mean).powi(3))
                .sum::<f64>()
                / n;
            let want = m3 / m2.powf(1.5);
            let got = integrated_skewness(&HalfPlane::new(ny, nx), v.view(), &fy, &fx, axis, eps);
            assert!(want.abs() > 1e-3, "degenerate test volume: skewness {want}");
            assert!(
                (got - want).abs() <= 1e-3 * want.abs().max(1.0),
                "{ny}x{nx}: {got} vs {want}"
            );
        }
    }
}
