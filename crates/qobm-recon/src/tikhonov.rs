//! Direct Tikhonov inversion over any number of difference stacks (seed Eq. 17), with the
//! regularisation α fixed or chosen automatically (GCV or a discrepancy principle).
//!
//! Everything is diagonal in Fourier space, so a solve costs K real-to-complex forward
//! transforms plus one inverse (≈ (K + 1)/2 complex 3D FFTs of the padded size), and the
//! automatic choice of α works on a histogram of (Σ|T|², |Σ T*D|²) built in one pass.
//! OTFs of real inputs are Hermitian, so only the half-spectrum `[pz, py, px/2 + 1]` of
//! each OTF is kept: memory is 4 bytes per padded voxel per OTF plus 2 for Σ|T|².
//!
//! A solve streams the stacks: stack 0 is transformed straight into the back-projection
//! buffer b, each further stack into one reused half-spectrum buffer and accumulated into
//! b, so its transient is two half-spectra (8 bytes per padded voxel) whatever K. The
//! transforms read the unpadded stack row by row (no padded real copy; rows and planes
//! that are all padding are not transformed), and the inverse writes only the cropped
//! output (no padded real volume). Each 1D line goes through the same plan with the same
//! arithmetic as `fft::rfft3(pad(..))` / `fft::crop(fft::irfft3(..))`, so the values are
//! those of the padded transforms (tested).

use ndarray::{s, Array3, ArrayView3, Axis};
use rayon::prelude::*;

use crate::util::{half_weight, shape3, std_slice, CHUNK};
use crate::{ReconError, Result};
use qobm_core::fft::{self, Direction, PadMode};
use qobm_core::progress::Job;
use qobm_core::C32;

/// How the Tikhonov regularisation α (units of |T|², as in seed Eq. 17) is set.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Alpha {
    /// A fixed α ≥ 0 (0 = least squares; frequencies where Σ|T|² = 0 are set to 0).
    Fixed(f64),
    /// α = r · max Σ|T|² (dimensionless r, comparable across OTF normalisations).
    Relative(f64),
    /// Generalised cross-validation, minimised over log α in Fourier space.
    Gcv,
    /// Morozov's discrepancy principle: the residual energy equals `tau` × the noise
    /// energy, with the noise power measured from the data outside the OTF support. When
    /// the data cannot be fitted to the noise level at any α (model error above the noise),
    /// falls back to GCV with a warning.
    Discrepancy {
        /// Safety factor τ (1.0 is the classical choice).
        tau: f64,
    },
}

impl Default for Alpha {
    /// GCV (see the crate docs for why).
    fn default() -> Self {
        Alpha::Gcv
    }
}

/// The α actually used and how it was found.
#[derive(Debug, Clone)]
pub struct AlphaChoice {
    /// α in units of |T|².
    pub alpha: f64,
    /// α / max Σ|T|² (dimensionless, comparable across OTF normalisations).
    pub alpha_rel: f64,
    /// The rule that produced it.
    pub rule: Alpha,
    /// Noise power per frequency sample, Σ_k |D_k(q)|² averaged outside the OTF support.
    pub noise_power: f64,
    /// (α, criterion) pairs evaluated on the coarse log grid (GCV value or residual/target).
    pub curve: Vec<(f64, f64)>,
}

/// Fourier-space data of one solve: the back-projection b = Σ_k T_k* D_k and energies.
#[derive(Debug)]
pub struct Spectra {
    /// Σ_k conj(T_k) · D_k on the half-spectrum grid.
    pub(crate) b: Array3<C32>,
    /// Σ_q Σ_k |D_k(q)|² over the full spectrum.
    pub(crate) energy: f64,
    /// Σ over out-of-support frequencies of Σ_k |D_k|², and their (weighted) count.
    pub(crate) noise_sum: f64,
    pub(crate) noise_count: f64,
}

/// The half-spectrum buffers a sequence of solves on one plan reuses
/// ([`TikhonovPlan::spectra_reusing`], [`TikhonovPlan::solve_spectra_into`]): fresh memory
/// is zeroed by the kernel page by page when first touched, which for half spectra of
/// about a GB costs a sizeable part of a solve. Empty until the first solve.
#[derive(Debug, Default)]
pub struct SpectraBuffers {
    b: Option<Array3<C32>>,
    d: Option<Array3<C32>>,
}

/// OTFs prepared for repeated solves on one data shape (the "cached OTF" of the bench).
#[derive(Debug, Clone)]
pub struct TikhonovPlan {
    data_shape: [usize; 3],
    pad_shape: [usize; 3],
    half: Vec<Array3<C32>>,
    s: Array3<f32>,
    s_max: f64,
    support_rel: f64,
    pad_mode: PadMode,
}

/// Relative level of Σ|T|² below which a frequency counts as outside the OTF support.
pub const SUPPORT_REL: f64 = 1e-4;

/// Frequencies with Σ|T|² + α below `FLOOR_REL · max Σ|T|²` are set to 0 (keeps α = 0 finite).
pub const FLOOR_REL: f64 = 1e-12;

/// The half spectrum (`[.., .., ..px/2+1]`) of OTF `k`, after checking it is finite and
/// warning (tracing) when it is not Hermitian.
fn half_spectrum(k: usize, t: ArrayView3<C32>) -> Result<Array3<C32>> {
    check_finite_otf(k, t)?;
    let dev = hermitian_deviation(&t);
    warn_not_hermitian(k, dev);
    let ph = t.shape()[2] / 2 + 1;
    let (pz, py, _) = t.dim();
    let mut h = zeroed::<C32>((pz, py, ph));
    h.outer_iter_mut()
        .into_par_iter()
        .zip(t.outer_iter().into_par_iter())
        .for_each(|(mut o, p)| o.assign(&p.slice(s![.., ..ph])));
    Ok(h)
}

/// The first NaN/Inf of OTF `k` in C order, as an error (planes scanned in parallel).
fn check_finite_otf(k: usize, t: ArrayView3<C32>) -> Result<()> {
    let bad = t
        .outer_iter()
        .into_par_iter()
        .enumerate()
        .filter_map(|(z, p)| {
            p.indexed_iter()
                .find(|(_, v)| !(v.re.is_finite() && v.im.is_finite()))
                .map(|((y, x), v)| (z, y, x, v.re))
        })
        .min_by_key(|&(z, y, x, _)| (z, y, x));
    match bad {
        Some((plane, y, x, value)) => Err(ReconError::NonFinite {
            source_name: format!("OTF {k}"),
            plane,
            y,
            x,
            value,
        }),
        None => Ok(()),
    }
}

fn warn_not_hermitian(k: usize, dev: f64) {
    if dev > 1e-3 {
        tracing::warn!("OTF {k} is not Hermitian (max |T(q) - T*(-q)| / max|T| = {dev:.2e}); its Hermitian part is used");
    }
}

/// Checks half spectrum `k` (`[pz, py, px/2 + 1]`, standard layout) in one parallel pass:
/// the first NaN/Inf in C order is an error; returns max |T(q) − conj T(−q)| / max |T| over
/// the planes q_x = 0 and (even `px`) q_x = px/2, the only columns whose mirror lies inside
/// the half.
fn check_half(k: usize, h: &ArrayView3<C32>, px: usize) -> Result<f64> {
    let (pz, py, ph) = h.dim();
    let mut cols = vec![0];
    if px.is_multiple_of(2) && ph > 1 {
        cols.push(ph - 1);
    }
    let (bad, dev, mx) = (0..pz)
        .into_par_iter()
        .map(|z| {
            let zm = (pz - z) % pz;
            let (mut dev, mut mx, mut bad) = (0f64, 0f32, None);
            for (i, v) in h.index_axis(Axis(0), z).iter().enumerate() {
                if !(v.re.is_finite() && v.im.is_finite()) {
                    bad = Some((z, i / ph, i % ph, v.re));
                    break;
                }
                mx = mx.max(v.norm_sqr());
            }
            for &x in &cols {
                for y in 0..py {
                    let a = h[[z, y, x]];
                    let b = h[[zm, (py - y) % py, x]].conj();
                    dev = dev.max((a - b).norm() as f64);
                }
            }
            (bad, dev, mx)
        })
        .reduce(
            || (None, 0.0, 0.0),
            |a, b| {
                let bad = match (a.0, b.0) {
                    (Some(x), Some(y)) => Some(if (x.0, x.1, x.2) <= (y.0, y.1, y.2) {
                        x
                    } else {
                        y
                    }),
                    (x, y) => x.or(y),
                };
                (bad, a.1.max(b.1), a.2.max(b.2))
            },
        );
    if let Some((plane, y, x, value)) = bad {
        return Err(ReconError::NonFinite {
            source_name: format!("OTF {k}"),
            plane,
            y,
            x,
            value,
        });
    }
    let mx = (mx as f64).sqrt();
    Ok(if mx > 0.0 { dev / mx } else { 0.0 })
}

impl TikhonovPlan {
    /// Prepares `otfs` (full complex spectra in FFT order on the padded grid, all one shape,
    /// each ≥ `data_shape`) for data stacks of shape `data_shape`, padded with `pad_mode`
    /// (data at the origin, cropped back after the solve). Allocates K half-spectra and
    /// Σ|T|² (4K + 2 bytes per padded voxel). Warns (tracing) when an OTF is not Hermitian.
    pub fn new(
        otfs: &[ArrayView3<C32>],
        data_shape: [usize; 3],
        pad_mode: PadMode,
    ) -> Result<Self> {
        if otfs.is_empty() {
            return Err(ReconError::invalid("otfs", 0, "at least one OTF is needed"));
        }
        Self::from_fn(otfs.len(), data_shape, pad_mode, |k| {
            Ok(ndarray::CowArray::from(otfs[k].view()))
        })
    }

    /// As [`TikhonovPlan::new`], but the K OTFs come one at a time from `next(k)` and each
    /// full spectrum is dropped once its half has been taken: peak memory is one full OTF
    /// (8 bytes per padded voxel) plus the plan, instead of all K full OTFs plus the plan
    /// (the reconstruction pipeline computes or loads its OTFs this way).
    pub fn from_fn<'a>(
        k: usize,
        data_shape: [usize; 3],
        pad_mode: PadMode,
        mut next: impl FnMut(usize) -> Result<ndarray::CowArray<'a, C32, ndarray::Ix3>>,
    ) -> Result<Self> {
        if k == 0 {
            return Err(ReconError::invalid("otfs", 0, "at least one OTF is needed"));
        }
        let mut pad_shape = [0; 3];
        let mut half = Vec::with_capacity(k);
        for i in 0..k {
            let t = next(i)?;
            if i == 0 {
                pad_shape = shape3(&t.view());
                if (0..3).any(|a| data_shape[a] > pad_shape[a] || data_shape[a] == 0) {
                    return Err(ReconError::ShapeMismatch {
                        context: "Tikhonov: data larger than the OTF's padded grid".into(),
                        expected: pad_shape.to_vec(),
                        got: data_shape.to_vec(),
                    });
                }
            } else if shape3(&t.view()) != pad_shape {
                return Err(ReconError::ShapeMismatch {
                    context: format!("Tikhonov: OTF {i} vs OTF 0"),
                    expected: pad_shape.to_vec(),
                    got: t.shape().to_vec(),
                });
            }
            half.push(half_spectrum(i, t.view())?);
        }
        Self::from_halves(half, data_shape, pad_shape, pad_mode)
    }

    /// As [`TikhonovPlan::from_fn`], but `next(k)` gives OTF `k`'s half spectrum
    /// (`[pz, py, px/2 + 1]` of the padded shape `pad_shape`, as
    /// `qobm_optics::otf3d_half` builds it) and the plan keeps it as is: no full spectrum
    /// exists. Checks every half is finite and warns (tracing) when its self-mirrored planes
    /// (q_x = 0, and q_x = px/2 for even px) are not Hermitian; equals [`TikhonovPlan::new`]
    /// of the full OTFs bit for bit.
    pub fn from_half_fn(
        k: usize,
        data_shape: [usize; 3],
        pad_shape: [usize; 3],
        pad_mode: PadMode,
        mut next: impl FnMut(usize) -> Result<Array3<C32>>,
    ) -> Result<Self> {
        if k == 0 {
            return Err(ReconError::invalid("otfs", 0, "at least one OTF is needed"));
        }
        if (0..3).any(|a| data_shape[a] > pad_shape[a] || data_shape[a] == 0) {
            return Err(ReconError::ShapeMismatch {
                context: "Tikhonov: data larger than the OTF's padded grid".into(),
                expected: pad_shape.to_vec(),
                got: data_shape.to_vec(),
            });
        }
        let want = [pad_shape[0], pad_shape[1], pad_shape[2] / 2 + 1];
        let mut half = Vec::with_capacity(k);
        for i in 0..k {
            let mut h = next(i)?;
            if !h.is_standard_layout() {
                h = h.as_standard_layout().into_owned();
            }
            if shape3(&h.view()) != want {
                return Err(ReconError::ShapeMismatch {
                    context: format!(
                        "Tikhonov: half spectrum of OTF {i} (padded shape {pad_shape:?})"
                    ),
                    expected: want.to_vec(),
                    got: h.shape().to_vec(),
                });
            }
            warn_not_hermitian(i, check_half(i, &h.view(), pad_shape[2])?);
            half.push(h);
        }
        Self::from_halves(half, data_shape, pad_shape, pad_mode)
    }

    /// The plan of K checked half spectra: Σ|T|² and its maximum.
    fn from_halves(
        half: Vec<Array3<C32>>,
        data_shape: [usize; 3],
        pad_shape: [usize; 3],
        pad_mode: PadMode,
    ) -> Result<Self> {
        let mut sarr = zeroed::<f32>((pad_shape[0], pad_shape[1], pad_shape[2] / 2 + 1));
        let s_max = {
            let hs: Vec<&[C32]> = half.iter().map(|h| h.as_slice().unwrap_or(&[])).collect();
            std_slice(&mut sarr)
                .par_chunks_mut(CHUNK)
                .enumerate()
                .map(|(c, ch)| {
                    let mut m = 0f32;
                    for (j, o) in ch.iter_mut().enumerate() {
                        let i = c * CHUNK + j;
                        *o = hs.iter().map(|h| h[i].norm_sqr() as f64).sum::<f64>() as f32;
                        m = m.max(*o);
                    }
                    m
                })
                .reduce(|| 0f32, f32::max) as f64
        };
        if s_max <= 0.0 {
            return Err(ReconError::invalid(
                "otfs",
                "all zero",
                "the OTFs carry no signal",
            ));
        }
        Ok(TikhonovPlan {
            data_shape,
            pad_shape,
            half,
            s: sarr,
            s_max,
            support_rel: SUPPORT_REL,
            pad_mode,
        })
    }

    /// Shape of the data stacks this plan accepts.
    pub fn data_shape(&self) -> [usize; 3] {
        self.data_shape
    }
    /// The padded (computation) shape.
    pub fn pad_shape(&self) -> [usize; 3] {
        self.pad_shape
    }
    /// max_q Σ_k |T_k(q)|².
    pub fn s_max(&self) -> f64 {
        self.s_max
    }
    /// Number of OTFs / stacks.
    pub fn len(&self) -> usize {
        self.half.len()
    }
    /// Never true (a plan holds at least one OTF).
    pub fn is_empty(&self) -> bool {
        self.half.is_empty()
    }
    pub(crate) fn s(&self) -> &Array3<f32> {
        &self.s
    }

    /// Pads, transforms and back-projects the data: b = Σ_k T_k* D_k (seed Eq. 17's
    /// numerator), plus the energies the α rules need. Errors on a count or shape mismatch
    /// or NaN/Inf (naming `stack k`).
    pub fn spectra(&self, data: &[ArrayView3<f32>], job: &Job) -> Result<Spectra> {
        self.spectra_reusing(data, job, &mut SpectraBuffers::default())
    }

    /// [`Self::spectra`] in the buffers of `bufs` (taken, or allocated when empty or of
    /// another shape; the result holds b, `bufs` keeps the per-stack buffer). Same bits.
    pub fn spectra_reusing(
        &self,
        data: &[ArrayView3<f32>],
        job: &Job,
        bufs: &mut SpectraBuffers,
    ) -> Result<Spectra> {
        if data.len() != self.half.len() {
            return Err(ReconError::invalid(
                "stacks",
                data.len(),
                format!("{} OTFs were given: one stack per OTF", self.half.len()),
            ));
        }
        let [pz, py, px] = self.pad_shape;
        let half = (pz, py, px / 2 + 1);
        // Stack 0 straight into b; every further stack into one reused buffer `d`. Each
        // stack's shape is checked, then it is transformed with its NaN/Inf scan fused into
        // the row copy (same order, hence the same first error, as checking all first).
        let fits = |a: &Array3<C32>| a.dim() == half && a.is_standard_layout();
        let mut b = bufs.b.take().filter(fits).unwrap_or_else(|| zeroed(half));
        let d = &mut bufs.d;
        if !d.as_ref().is_some_and(fits) {
            *d = None;
        }
        let mut tot = [0f64; 3];
        for (k, x) in data.iter().enumerate() {
            job.check()?;
            if shape3(x) != self.data_shape {
                return Err(ReconError::ShapeMismatch {
                    context: format!("Tikhonov: stack {k}"),
                    expected: self.data_shape.to_vec(),
                    got: x.shape().to_vec(),
                });
            }
            let buf = if k == 0 {
                &mut b
            } else {
                d.get_or_insert_with(|| zeroed::<C32>(half))
            };
            if let Some((plane, y, xi, value)) =
                rfft3_padded_into(x.view(), self.pad_shape, self.pad_mode, buf)
            {
                return Err(ReconError::NonFinite {
                    source_name: format!("stack {k}"),
                    plane,
                    y,
                    x: xi,
                    value,
                });
            }
            let p = match (k, &*d) {
                (0, _) if data.len() > 1 => None,
                (0, _) => Some(self.back_project(&mut b, None)),
                (_, Some(dk)) => Some(self.back_project(&mut b, Some((dk, k)))),
                (_, None) => None,
            };
            if let Some(p) = p {
                tot.iter_mut().zip(p).for_each(|(t, v)| *t += v);
            }
            job.inc(1);
        }
        Ok(Spectra {
            b,
            energy: tot[0],
            noise_sum: tot[1],
            noise_count: tot[2],
        })
    }

    /// One back-projection pass (seed Eq. 17 numerator, f64 accumulation per frequency),
    /// returning its (Σ w·|D|², Σ_out-of-support w·|D|², Σ_out-of-support w) partial sums.
    ///
    /// * `next = None` (K = 1): b holds D_0 and becomes conj(T_0)·D_0.
    /// * `next = Some((D_1, 1))`: b holds D_0 and becomes conj(T_0)·D_0 + conj(T_1)·D_1, both
    ///   terms summed in f64 before one rounding (so K = 2 rounds exactly once).
    /// * `next = Some((D_k, k))`, k ≥ 2: b holds the partial sum and gains conj(T_k)·D_k.
    ///
    /// The out-of-support sample count is only taken in the first pass.
    fn back_project(&self, b: &mut Array3<C32>, next: Option<(&Array3<C32>, usize)>) -> [f64; 3] {
        let px = self.pad_shape[2];
        let ph = px / 2 + 1;
        let thr = (self.support_rel * self.s_max) as f32;
        let first = next.is_none_or(|(_, k)| k == 1);
        let t0 = self.half[0].as_slice().unwrap_or(&[]);
        let (dn, tn) = match next {
            Some((d, k)) => (
                d.as_slice().unwrap_or(&[]),
                self.half[k].as_slice().unwrap_or(&[]),
            ),
            None => (&[][..], &[][..]),
        };
        let ss = self.s.as_slice().unwrap_or(&[]);
        // (re, im, |D|²) += conj(t)·d in f64
        let term = |acc: &mut (f64, f64, f64), d: C32, t: C32| {
            let (dr, di, tr, ti) = (d.re as f64, d.im as f64, t.re as f64, t.im as f64);
            acc.0 += tr * dr + ti * di;
            acc.1 += tr * di - ti * dr;
            acc.2 += dr * dr + di * di;
        };
        let parts: Vec<[f64; 3]> = std_slice(b)
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(c, ch)| {
                let mut acc = [0f64; 3];
                let i0 = c * CHUNK;
                let r = i0..i0 + ch.len();
                let (t0, ss) = (&t0[r.clone()], &ss[r.clone()]);
                let (dn, tn) = if tn.is_empty() {
                    (&[][..], &[][..])
                } else {
                    (&dn[r.clone()], &tn[r])
                };
                // Column of the first sample, then counted (no division per sample).
                let mut col = i0 % ph;
                for (j, v) in ch.iter_mut().enumerate() {
                    let w = half_weight(col, px);
                    col += 1;
                    if col == ph {
                        col = 0;
                    }
                    let mut a = (0f64, 0f64, 0f64);
                    if first {
                        term(&mut a, *v, t0[j]);
                    } else {
                        (a.0, a.1) = (v.re as f64, v.im as f64);
                    }
                    if !tn.is_empty() {
                        term(&mut a, dn[j], tn[j]);
                    }
                    *v = C32::new(a.0 as f32, a.1 as f32);
                    acc[0] += w * a.2;
                    if ss[j] <= thr {
                        acc[1] += w * a.2;
                        if first {
                            acc[2] += w;
                        }
                    }
                }
                acc
            })
            .collect();
        let mut tot = [0f64; 3];
        for p in &parts {
            for i in 0..3 {
                tot[i] += p[i];
            }
        }
        tot
    }

    /// Chooses α for the back-projected data `sp` by `rule`.
    pub fn choose_alpha(&self, sp: &Spectra, rule: Alpha) -> Result<AlphaChoice> {
        let stats = AlphaStats {
            s_max: self.s_max,
            stacks: self.half.len(),
            energy: sp.energy,
            noise_sum: sp.noise_sum,
            noise_count: sp.noise_count,
        };
        choose_alpha(&stats, || Histogram::new(self, sp), rule)
    }

    /// Seed Eq. 17 for back-projected data: x = F⁻¹{ b / (Σ|T|² + α) }, cropped to the data
    /// shape. Frequencies with Σ|T|² + α ≤ [`FLOOR_REL`]·max Σ|T|² are set to 0. Works in
    /// place in `sp`'s buffer and allocates only the (data-shaped) result.
    pub fn solve_spectra(&self, mut sp: Spectra, alpha: f64) -> Array3<f32> {
        self.divide(&mut sp.b, alpha);
        irfft3_cropped(&mut sp.b, self.pad_shape[2], self.data_shape)
    }

    /// [`Self::solve_spectra`] into `out` (replaced unless a standard-layout array of the
    /// data shape; every element is overwritten), `sp`'s buffer handed back to `bufs`.
    /// Same bits.
    pub fn solve_spectra_into(
        &self,
        mut sp: Spectra,
        alpha: f64,
        out: &mut Array3<f32>,
        bufs: &mut SpectraBuffers,
    ) {
        let [nz, ny, nx] = self.data_shape;
        if out.dim() != (nz, ny, nx) || !out.is_standard_layout() {
            *out = zeroed((nz, ny, nx));
        }
        self.divide(&mut sp.b, alpha);
        irfft3_cropped_into(&mut sp.b, self.pad_shape[2], out);
        bufs.b = Some(sp.b);
    }

    /// Like [`Self::solve_spectra`] but keeps `sp` and returns the full padded solution.
    pub(crate) fn solve_padded(&self, sp: &Spectra, alpha: f64) -> Array3<f32> {
        let mut b = sp.b.clone();
        self.divide(&mut b, alpha);
        fft::irfft3(b, self.pad_shape[2])
    }

    /// b ← b / (Σ|T|² + α) (seed Eq. 17), 0 where the denominator is at or below the floor.
    fn divide(&self, b: &mut Array3<C32>, alpha: f64) {
        let floor = (FLOOR_REL * self.s_max) as f32;
        let a = alpha as f32;
        let ss = self.s.as_slice().unwrap_or(&[]);
        std_slice(b)
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, ch)| {
                for (j, v) in ch.iter_mut().enumerate() {
                    *v = divided(*v, ss[c * CHUNK + j], a, floor);
                }
            });
    }

    /// The estimator's impulse response to stack `k` (data → solution, seed Eq. 17),
    /// g_k = F⁻¹{conj(T_k) / (Σ|T|² + α)}, on the padded grid (FFT order, centre at voxel 0),
    /// into `out`; `scratch` is a half spectrum of the padded grid used as work space (its
    /// contents are destroyed). Both are replaced when not of the padded grid's shapes.
    pub(crate) fn kernel_into(
        &self,
        k: usize,
        alpha: f64,
        scratch: &mut Array3<C32>,
        out: &mut Array3<f32>,
    ) {
        let [pz, py, px] = self.pad_shape;
        if scratch.dim() != self.half[k].dim() || !scratch.is_standard_layout() {
            *scratch = zeroed(self.half[k].dim());
        }
        if out.dim() != (pz, py, px) || !out.is_standard_layout() {
            *out = zeroed((pz, py, px));
        }
        ndarray::Zip::from(&mut *scratch)
            .and(&self.half[k])
            .par_for_each(|g, t| *g = t.conj());
        self.divide(scratch, alpha);
        fft::irfft3_into(scratch, out);
    }

    /// Σ over the padded grid of |e|², e = Σ_k (g_k · m) ⊛ d_k: the part of the padded
    /// solution of `data` (zero-padded, one stack per OTF) that the impulse responses
    /// [`Self::kernel_into`] make where `m(y, x)` is true (lateral FFT-order offsets). With
    /// `m` true everywhere it is ‖x‖² of the padded solution. Holds four padded volumes'
    /// worth of buffers, the plan aside (16 bytes per padded voxel): the kernels and the data's
    /// spectra are recomputed per call, 3 transforms per stack and one inverse.
    pub(crate) fn masked_response_energy(
        &self,
        data: &[ArrayView3<f32>],
        alpha: f64,
        m: impl Fn(usize, usize) -> bool,
    ) -> Result<f64> {
        let [pz, py, px] = self.pad_shape;
        let half = (pz, py, px / 2 + 1);
        let mut acc = zeroed::<C32>(half);
        let mut th = zeroed::<C32>(half);
        let mut dh = zeroed::<C32>(half);
        let mut g = zeroed::<f32>((pz, py, px));
        // the lateral mask, evaluated once for every plane and stack
        let keep: Vec<bool> = (0..py * px).map(|i| m(i / px, i % px)).collect();
        for (k, d) in data.iter().enumerate() {
            if shape3(d) != self.data_shape {
                return Err(ReconError::ShapeMismatch {
                    context: format!("Tikhonov response: stack {k}"),
                    expected: self.data_shape.to_vec(),
                    got: d.shape().to_vec(),
                });
            }
            self.kernel_into(k, alpha, &mut th, &mut g);
            g.outer_iter_mut().into_par_iter().for_each(|mut plane| {
                plane.iter_mut().zip(&keep).for_each(|(v, &k)| {
                    if !k {
                        *v = 0.0;
                    }
                })
            });
            fft::rfft3_into(g.view(), &mut th);
            if let Some((plane, y, x, value)) =
                rfft3_padded_into(d.view(), self.pad_shape, PadMode::Zero, &mut dh)
            {
                return Err(ReconError::NonFinite {
                    source_name: format!("stack {k}"),
                    plane,
                    y,
                    x,
                    value,
                });
            }
            ndarray::Zip::from(&mut acc)
                .and(&th)
                .and(&dh)
                .par_for_each(|a, &t, &d| *a += t * d);
        }
        drop((th, dh));
        fft::irfft3_into(&mut acc, &mut g);
        Ok(g.iter().map(|&v| (v as f64).powi(2)).sum())
    }

    /// Lateral energy map of the estimator's impulse responses (data → solution, seed
    /// Eq. 17): e(y, x) = Σ_k Σ_z |g_k(z, y, x)|², g_k of [`Self::kernel_into`]. How far it
    /// reaches is how much overlap a tile needs. Holds one half spectrum and one padded
    /// real volume.
    pub fn kernel_energy(&self, alpha: f64) -> ndarray::Array2<f64> {
        let [_, py, px] = self.pad_shape;
        let mut e = ndarray::Array2::<f64>::zeros((py, px));
        let (mut g, mut r) = (zeroed::<C32>((0, 0, 0)), zeroed::<f32>((0, 0, 0)));
        for k in 0..self.half.len() {
            self.kernel_into(k, alpha, &mut g, &mut r);
            for plane in r.outer_iter() {
                ndarray::Zip::from(&mut e)
                    .and(&plane)
                    .for_each(|e, &v| *e += (v as f64) * (v as f64));
            }
        }
        e
    }

    /// A complete solve: back-projection, α by `rule`, inversion (seed Eq. 17).
    pub fn solve(
        &self,
        data: &[ArrayView3<f32>],
        rule: Alpha,
        job: &Job,
    ) -> Result<(Array3<f32>, AlphaChoice)> {
        job.start("tikhonov", data.len() as u64 + 1);
        let sp = self.spectra(data, job)?;
        let choice = self.choose_alpha(&sp, rule)?;
        job.check()?;
        let x = self.solve_spectra(sp, choice.alpha);
        job.inc(1);
        job.finish();
        Ok((x, choice))
    }
}

/// What the α rules need of a solve's back-projected spectra besides their histogram.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AlphaStats {
    /// max Σ|T|².
    pub s_max: f64,
    /// Number of stacks K.
    pub stacks: usize,
    /// Σ_q Σ_k |D_k(q)|² over the full spectrum.
    pub energy: f64,
    /// The same over out-of-support frequencies, and their (full-spectrum) count.
    pub noise_sum: f64,
    pub noise_count: f64,
}

/// Chooses α by `rule` from a solve's statistics and the histogram `hist` builds (only
/// built for the rules that need it).
pub(crate) fn choose_alpha(
    sp: &AlphaStats,
    hist: impl Fn() -> Histogram,
    rule: Alpha,
) -> Result<AlphaChoice> {
    let s_max = sp.s_max;
    let noise_power = if sp.noise_count > 0.0 {
        sp.noise_sum / sp.noise_count
    } else {
        0.0
    };
    let mk = |alpha: f64, curve| AlphaChoice {
        alpha,
        alpha_rel: alpha / s_max,
        rule,
        noise_power,
        curve,
    };
    match rule {
        Alpha::Fixed(a) => {
            if !(a.is_finite() && a >= 0.0) {
                return Err(ReconError::invalid("alpha", a, "must be finite and >= 0"));
            }
            Ok(mk(a, Vec::new()))
        }
        Alpha::Relative(r) => {
            if !(r.is_finite() && r >= 0.0) {
                return Err(ReconError::invalid(
                    "alpha_rel",
                    r,
                    "must be finite and >= 0",
                ));
            }
            Ok(mk(r * s_max, Vec::new()))
        }
        Alpha::Gcv => {
            // GCV restricted to the OTF's support (Σ|T|² > SUPPORT_REL·max): outside it the
            // residual does not depend on α and the influence matrix is 0, and counting
            // those samples makes the GCV denominator ≈ 1, so its minimum runs to α → 0.
            let h = hist();
            let e_in = sp.energy - sp.noise_sum;
            let m = h.count * sp.stacks as f64;
            let f = |a: f64| {
                let (fit, tr) = h.fit_and_trace(a);
                let resid = (e_in - fit).max(0.0);
                let den = 1.0 - tr / m;
                (resid / m) / (den * den)
            };
            let (a, curve) = minimise_log(f, s_max * 1e-10, s_max * 10.0);
            tracing::info!(alpha = a, alpha_rel = a / s_max, "Tikhonov: alpha by GCV");
            Ok(mk(a, curve))
        }
        Alpha::Discrepancy { tau } => {
            if !(tau.is_finite() && tau > 0.0) {
                return Err(ReconError::invalid("tau", tau, "must be finite and > 0"));
            }
            if sp.noise_count <= 0.0 || noise_power <= 0.0 {
                return Err(ReconError::invalid(
                    "alpha",
                    "discrepancy",
                    "no frequencies outside the OTF support to measure the noise",
                ));
            }
            // Over the support: residual energy = τ × the noise energy expected there.
            let h = hist();
            let target = tau * h.count * noise_power;
            let e_in = sp.energy - sp.noise_sum;
            let g = |a: f64| (e_in - h.fit_and_trace(a).0) / target;
            let (lo, hi) = (s_max * 1e-10, s_max * 10.0);
            let mut curve = Vec::new();
            let (mut l, mut u) = (lo.ln(), hi.ln());
            for i in 0..=55 {
                let a = (l + (u - l) * i as f64 / 55.0).exp();
                curve.push((a, g(a)));
            }
            if g(lo) >= 1.0 {
                // The model cannot fit the data to the noise level (e.g. an object beyond
                // first Born): the principle has no solution; α → 0 would only amplify
                // the model error, so GCV decides instead.
                tracing::warn!(
                    misfit_over_noise = g(lo),
                    "discrepancy principle: the residual exceeds the noise level even at the smallest alpha (model error above the noise); using GCV"
                );
                let mut c = choose_alpha(sp, hist, Alpha::Gcv)?;
                c.rule = rule;
                return Ok(c);
            }
            let a = if g(hi) <= 1.0 {
                tracing::warn!("discrepancy principle: residual below the noise level even at the largest alpha");
                hi
            } else {
                for _ in 0..80 {
                    let mid = 0.5 * (l + u);
                    if g(mid.exp()) > 1.0 {
                        u = mid;
                    } else {
                        l = mid;
                    }
                }
                (0.5 * (l + u)).exp()
            };
            tracing::info!(
                alpha = a,
                alpha_rel = a / s_max,
                noise_power,
                "Tikhonov: alpha by discrepancy"
            );
            Ok(mk(a, curve))
        }
    }
}

/// Seed Eq. 17 at one frequency: `b / (s + a)` with s = Σ|T|², 0 where the denominator is
/// at or below `floor` (in f32, as every Tikhonov solve divides).
#[inline]
pub(crate) fn divided(b: C32, s: f32, a: f32, floor: f32) -> C32 {
    let den = s + a;
    if den > floor {
        b / den
    } else {
        C32::new(0.0, 0.0)
    }
}

/// The data plane that padded plane `z` holds: `PadMode::Zero` zero-pads every axis (None
/// past the data); any other mode mirrors along z only (numpy 'symmetric', period 2·nz) and
/// zero-pads laterally (an opposed pair's PSF is even in z, so a mirrored object gives
/// mirrored data, while the difference signal is odd along the shear, so a lateral mirror
/// would flip its sign).
pub(crate) fn source_plane(z: usize, nz: usize, mode: PadMode) -> Option<usize> {
    match mode {
        PadMode::Zero => (z < nz).then_some(z),
        _ => {
            let m = z % (2 * nz);
            Some(if m < nz { m } else { 2 * nz - 1 - m })
        }
    }
}

/// A zeroed volume in fresh memory: `fft::pad` of an empty array (an axis of length 0 is
/// zero-padded whatever the mode), which like the transforms' outputs is advised to use
/// transparent huge pages, so first touching a large buffer costs about a quarter of the
/// page faults of `Array3::zeros`.
fn zeroed<T: Copy + Default + Send + Sync>(shape: (usize, usize, usize)) -> Array3<T> {
    fft::pad(
        Array3::<T>::default((0, 0, 0)).view(),
        [shape.0, shape.1, shape.2],
        PadMode::Zero,
    )
}

/// The half spectrum of `d` padded to `pad` by `mode` (data at the origin, see
/// [`source_plane`]), written into `out` (`[pz, py, px/2 + 1]`, every element overwritten).
/// Same lines, plans and order as `fft::rfft3` of the padded volume (r2c rows, then y, then
/// z), but reads `d` row by row: no padded copy, and all-padding rows and planes are set to
/// 0 instead of transformed. Returns the first NaN/Inf of `d` in C order as
/// (plane, y, x, value), in which case `out` holds garbage.
fn rfft3_padded_into(
    d: ArrayView3<f32>,
    pad: [usize; 3],
    mode: PadMode,
    out: &mut Array3<C32>,
) -> Option<(usize, usize, usize, f32)> {
    let [pz, py, px] = pad;
    let ph = px / 2 + 1;
    let (nz, ny, nx) = d.dim();
    let (r2c, _) = fft::planner().plan_real(px);
    let zero = C32::new(0.0, 0.0);
    let buf = std_slice(out);
    let bad = buf
        .par_chunks_mut(py * ph)
        .enumerate()
        .filter_map(|(z, plane)| {
            let Some(sz) = source_plane(z, nz, mode) else {
                plane.fill(zero);
                return None;
            };
            let src = d.index_axis(Axis(0), sz);
            let mut row = vec![0f32; px];
            let mut scratch = r2c.make_scratch_vec();
            let mut bad = None;
            for (y, o) in plane.chunks_exact_mut(ph).enumerate() {
                if y >= ny {
                    o.fill(zero);
                    continue;
                }
                let s = src.row(y);
                match s.as_slice() {
                    Some(s) => row[..nx].copy_from_slice(s),
                    None => row[..nx].iter_mut().zip(s).for_each(|(r, &v)| *r = v),
                }
                if bad.is_none() {
                    bad =
                        (row[..nx].iter().position(|v| !v.is_finite())).map(|x| (sz, y, x, row[x]));
                }
                row[nx..].fill(0.0); // r2c overwrites its input
                                     // Lengths match the plan by construction, so this cannot fail.
                let _ = r2c.process_with_scratch(&mut row, o, &mut scratch);
            }
            if bad.is_none() {
                fft::fft_axis_raw(plane, [1, py, ph], 1, Direction::Forward);
            }
            bad
        })
        .min_by_key(|&(z, y, x, _)| (z, y, x));
    if bad.is_none() {
        fft::fft_axis_raw(buf, [pz, py, ph], 0, Direction::Forward);
    }
    bad
}

/// `fft::crop(fft::irfft3(spec, px), shape)` without the padded real volume: inverse z over
/// the whole half spectrum (in place; `spec` is scratch afterwards), then y and c2r only
/// for the planes and rows inside `shape`, scaled by 1/(pz·py·px) as irfft3 does and
/// written straight into the cropped result.
fn irfft3_cropped(spec: &mut Array3<C32>, px: usize, shape: [usize; 3]) -> Array3<f32> {
    let mut out = zeroed::<f32>((shape[0], shape[1], shape[2]));
    irfft3_cropped_into(spec, px, &mut out);
    out
}

/// [`irfft3_cropped`] into `out` (standard layout, `[nz, ny, nx]` with nz ≤ pz, ny ≤ py,
/// nx ≤ px), every element overwritten.
fn irfft3_cropped_into(spec: &mut Array3<C32>, px: usize, out: &mut Array3<f32>) {
    let (pz, py, ph) = spec.dim();
    let (_, ny, nx) = out.dim();
    let buf = std_slice(spec);
    fft::fft_axis_raw(buf, [pz, py, ph], 0, Direction::Inverse);
    let (_, c2r) = fft::planner().plan_real(px);
    let scale = 1.0 / (pz * py * px) as f32;
    std_slice(out)
        .par_chunks_mut(ny * nx)
        .zip(buf.par_chunks_mut(py * ph))
        .for_each(|(op, plane)| {
            fft::fft_axis_raw(plane, [1, py, ph], 1, Direction::Inverse);
            let mut row = vec![0f32; px];
            let mut scratch = c2r.make_scratch_vec();
            for (o, r) in op.chunks_exact_mut(nx).zip(plane.chunks_exact_mut(ph)) {
                // c2r needs a real DC (and Nyquist for even px), as in fft::irfft3.
                r[0].im = 0.0;
                if px.is_multiple_of(2) {
                    r[ph - 1].im = 0.0;
                }
                // Lengths match the plan by construction, so this cannot fail.
                let _ = c2r.process_with_scratch(r, &mut row, &mut scratch);
                o.iter_mut().zip(&row).for_each(|(o, &v)| *o = v * scale);
            }
        });
}

/// max |T(q) − conj T(−q)| / max |T| (0 for a Hermitian array).
pub(crate) fn hermitian_deviation(t: &ArrayView3<C32>) -> f64 {
    let [nz, ny, nx] = shape3(t);
    let (dev, mx) = (0..nz)
        .into_par_iter()
        .map(|z| {
            let zm = (nz - z) % nz;
            let mut dev = 0f64;
            let mut mx = 0f64;
            for y in 0..ny {
                let ym = (ny - y) % ny;
                for x in 0..nx {
                    let xm = (nx - x) % nx;
                    let a = t[[z, y, x]];
                    let b = t[[zm, ym, xm]].conj();
                    dev = dev.max((a - b).norm() as f64);
                    mx = mx.max(a.norm() as f64);
                }
            }
            (dev, mx)
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0.max(b.0), a.1.max(b.1)));
    if mx > 0.0 {
        dev / mx
    } else {
        0.0
    }
}

/// Σ_q w·|b|² and Σ_q w binned by log Σ|T|²: the α rules then cost O(bins) per α.
pub(crate) struct Histogram {
    /// (S at bin centre, Σ w·B, Σ w) per bin.
    bins: Vec<(f64, f64, f64)>,
    /// Σ w over the support (number of full-spectrum frequencies in it).
    count: f64,
}

const BINS_PER_DECADE: f64 = 200.0;
const DECADES: f64 = 5.0;

impl Histogram {
    fn new(plan: &TikhonovPlan, sp: &Spectra) -> Histogram {
        let px = plan.pad_shape[2];
        let ph = px / 2 + 1;
        let ss = plan.s.as_slice().unwrap_or(&[]);
        let bs = sp.b.as_slice().unwrap_or(&[]);
        Histogram::build(plan.s_max, plan.support_rel, ss.len(), |i| {
            (ss[i], bs[i], half_weight(i % ph, px))
        })
    }

    /// The histogram of `n` samples `sample(i) = (Σ|T|², b, full-spectrum weight)`: samples
    /// with Σ|T|² ≤ `support_rel · s_max` are left out. Deterministic for any thread count:
    /// fixed chunks of consecutive indices, partial histograms summed in chunk order.
    pub(crate) fn build(
        s_max: f64,
        support_rel: f64,
        n: usize,
        sample: impl Fn(usize) -> (f32, C32, f64) + Sync,
    ) -> Histogram {
        let nb = (BINS_PER_DECADE * DECADES) as usize;
        let lmax = s_max.log10();
        let lmin = lmax - DECADES;
        let thr = support_rel * s_max;
        let bin_of = |s: f64| -> Option<usize> {
            if s <= thr {
                return None;
            }
            let l = s.log10();
            Some((((l - lmin) * BINS_PER_DECADE).floor().max(0.0) as usize).min(nb - 1))
        };
        let chunk = CHUNK * 16;
        let parts: Vec<Vec<(f64, f64)>> = (0..n.div_ceil(chunk))
            .into_par_iter()
            .map(|c| {
                let mut h = vec![(0f64, 0f64); nb];
                for i in c * chunk..((c + 1) * chunk).min(n) {
                    let (s, b, w) = sample(i);
                    if let Some(k) = bin_of(s as f64) {
                        h[k].0 += w * b.norm_sqr() as f64;
                        h[k].1 += w;
                    }
                }
                h
            })
            .collect();
        let mut bins: Vec<(f64, f64, f64)> = (0..nb)
            .map(|k| {
                (
                    10f64.powf(lmin + (k as f64 + 0.5) / BINS_PER_DECADE),
                    0.0,
                    0.0,
                )
            })
            .collect();
        for p in &parts {
            for (b, q) in bins.iter_mut().zip(p) {
                b.1 += q.0;
                b.2 += q.1;
            }
        }
        bins.retain(|b| b.2 > 0.0);
        let count = bins.iter().map(|b| b.2).sum();
        Histogram { bins, count }
    }

    /// (Σ w·B(S + 2α)/(S + α)², Σ w·S/(S + α)): the fitted energy removed from the
    /// residual and the trace of the influence matrix.
    fn fit_and_trace(&self, a: f64) -> (f64, f64) {
        self.bins.iter().fold((0.0, 0.0), |(f, t), &(s, b, w)| {
            let d = s + a;
            (f + b * (s + 2.0 * a) / (d * d), t + w * s / d)
        })
    }
}

/// Minimises `f` over log α in [lo, hi]: a grid of 10 points per decade, then golden
/// section around the best grid point. Returns the minimiser and the grid curve.
fn minimise_log(f: impl Fn(f64) -> f64, lo: f64, hi: f64) -> (f64, Vec<(f64, f64)>) {
    let (l0, l1) = (lo.ln(), hi.ln());
    let n = ((l1 - l0) / std::f64::consts::LN_10 * 10.0).ceil().max(2.0) as usize;
    let curve: Vec<(f64, f64)> = (0..=n)
        .map(|i| (l0 + (l1 - l0) * i as f64 / n as f64).exp())
        .map(|a| (a, f(a)))
        .collect();
    let best = curve
        .iter()
        .enumerate()
        .filter(|(_, c)| c.1.is_finite())
        .min_by(|a, b| a.1 .1.total_cmp(&b.1 .1))
        .map_or(0, |(i, _)| i);
    let mut a = curve[best.saturating_sub(1)].0.ln();
    let mut b = curve[(best + 1).min(n)].0.ln();
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let fl = |x: f64| f(x.exp());
    let mut c = b - g * (b - a);
    let mut d = a + g * (b - a);
    let (mut fc, mut fd) = (fl(c), fl(d));
    for _ in 0..40 {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = fl(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = fl(d);
        }
    }
    (((a + b) / 2.0).exp(), curve)
}

#[cfg(test)]
mod tests {
    //! The streamed solve against the unstreamed one it replaced: padded copies transformed
    //! by `fft::rfft3`, all K spectra kept and back-projected in one f64 pass, inverted by
    //! `fft::irfft3` and cropped.

    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// Pads a data stack to the OTF grid, data at the origin (the test reference for
    /// [`rfft3_padded_into`]). `PadMode::Reflect` mirrors along
    /// z only (an opposed pair's PSF is even in z, so a mirrored object gives mirrored data) and
    /// zero-pads laterally (the difference signal is odd along the shear, so a lateral mirror
    /// would flip its sign); `PadMode::Zero` zero-pads every axis.
    fn pad_data(d: ArrayView3<f32>, shape: [usize; 3], mode: PadMode) -> Array3<f32> {
        match mode {
            PadMode::Zero => fft::pad(d, shape, PadMode::Zero),
            _ => {
                let (nz, ny, nx) = d.dim();
                let mut out = Array3::<f32>::zeros((shape[0], shape[1], shape[2]));
                out.axis_iter_mut(ndarray::Axis(0))
                    .into_par_iter()
                    .enumerate()
                    .for_each(|(z, mut plane)| {
                        let m = z % (2 * nz);
                        let sz = if m < nz { m } else { 2 * nz - 1 - m };
                        plane
                            .slice_mut(s![..ny, ..nx])
                            .assign(&d.slice(s![sz, .., ..]));
                    });
                out
            }
        }
    }

    fn random(shape: [usize; 3], seed: u64) -> Array3<f32> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        Array3::from_shape_fn((shape[0], shape[1], shape[2]), |_| rng.gen_range(-1.0..1.0))
    }

    /// Hermitian OTFs: spectra of real random kernels.
    fn plan(pad: [usize; 3], data: [usize; 3], k: usize, mode: PadMode) -> TikhonovPlan {
        let otfs: Vec<Array3<C32>> = (0..k)
            .map(|i| fft::fft3_real(random(pad, 100 + i as u64).view()))
            .collect();
        let views: Vec<_> = otfs.iter().map(|o| o.view()).collect();
        TikhonovPlan::new(&views, data, mode).unwrap()
    }

    /// The replaced `spectra`: every padded stack through fft::rfft3, one f64 pass over all K.
    fn reference_spectra(p: &TikhonovPlan, data: &[ArrayView3<f32>]) -> Spectra {
        let specs: Vec<Array3<C32>> = data
            .iter()
            .map(|d| fft::rfft3(pad_data(d.view(), p.pad_shape, p.pad_mode).view()))
            .collect();
        let px = p.pad_shape[2];
        let thr = (p.support_rel * p.s_max) as f32;
        let mut b = specs[0].clone();
        let mut tot = [0f64; 3];
        for (i, v) in b.iter_mut().enumerate() {
            let w = half_weight(i % (px / 2 + 1), px);
            let (mut br, mut bi, mut e) = (0f64, 0f64, 0f64);
            for (k, sk) in specs.iter().enumerate() {
                let d = sk.as_slice().unwrap()[i];
                let t = p.half[k].as_slice().unwrap()[i];
                let (dr, di, tr, ti) = (d.re as f64, d.im as f64, t.re as f64, t.im as f64);
                br += tr * dr + ti * di;
                bi += tr * di - ti * dr;
                e += dr * dr + di * di;
            }
            *v = C32::new(br as f32, bi as f32);
            tot[0] += w * e;
            if p.s.as_slice().unwrap()[i] <= thr {
                tot[1] += w * e;
                tot[2] += w;
            }
        }
        Spectra {
            b,
            energy: tot[0],
            noise_sum: tot[1],
            noise_count: tot[2],
        }
    }

    fn max_rel(a: &Array3<f32>, b: &Array3<f32>) -> f32 {
        let m = b.iter().fold(0f32, |m, v| m.max(v.abs()));
        a.iter().zip(b).fold(0f32, |d, (x, y)| d.max((x - y).abs())) / m
    }

    const CASES: [([usize; 3], [usize; 3], PadMode); 5] = [
        ([5, 12, 10], [7, 16, 15], PadMode::Zero), // odd px, z padded
        ([6, 12, 10], [6, 16, 16], PadMode::Zero), // even px, no z padding
        ([3, 9, 7], [8, 12, 12], PadMode::Reflect), // z mirrored, nz < 4
        ([2, 5, 6], [3, 5, 6], PadMode::Zero),     // nz < 4 planes (unfused core path)
        ([1, 16, 16], [1, 20, 24], PadMode::Reflect), // Nz = 1
    ];

    /// The truncation estimator's energy against a direct evaluation: each kernel from the
    /// full complex OTF (f64 denominator, complex inverse FFT), masked, and convolved with
    /// the zero-padded data by the circular sum itself (no FFT), for a lateral disc mask,
    /// its complement and the whole grid; the whole grid is also the padded solve's ‖x‖².
    #[test]
    fn masked_response_energy_is_the_direct_circular_sum() {
        let (pad, ds, alpha) = ([3usize, 8, 6], [2usize, 6, 5], 0.3);
        let p = plan(pad, ds, 2, PadMode::Zero);
        let otfs: Vec<Array3<C32>> = (0..2)
            .map(|i| fft::fft3_real(random(pad, 100 + i as u64).view()))
            .collect();
        let data: Vec<Array3<f32>> = (0..2).map(|i| random(ds, 7 + i)).collect();
        let views: Vec<_> = data.iter().map(|d| d.view()).collect();
        let kernels: Vec<Array3<f64>> = otfs
            .iter()
            .map(|t| {
                let mut g = Array3::from_shape_fn(t.dim(), |i| {
                    let s: f64 = otfs.iter().map(|o| o[i].norm_sqr() as f64).sum();
                    t[i].conj() / (s + alpha) as f32
                });
                fft::fft3(&mut g, Direction::Inverse);
                g.mapv(|c| c.re as f64)
            })
            .collect();
        let [pz, py, px] = pad;
        let direct = |m: &dyn Fn(usize, usize) -> bool| -> f64 {
            let mut e = Array3::<f64>::zeros((pz, py, px));
            for (g, d) in kernels.iter().zip(&data) {
                for ((z, y, x), &dv) in d.indexed_iter() {
                    for ((a, b, c), &gv) in g.indexed_iter() {
                        if m(b, c) {
                            e[[(z + a) % pz, (y + b) % py, (x + c) % px]] += gv * dv as f64;
                        }
                    }
                }
            }
            e.iter().map(|v| v * v).sum()
        };
        let disc = |y: usize, x: usize| {
            let (dy, dx) = (y.min(py - y), x.min(px - x));
            dy * dy + dx * dx <= 4
        };
        let out = |y: usize, x: usize| !disc(y, x);
        let all = |_: usize, _: usize| true;
        for (name, m) in [
            ("disc", &disc as &(dyn Fn(usize, usize) -> bool + Sync)),
            ("outside", &out),
            ("all", &all),
        ] {
            let got = p.masked_response_energy(&views, alpha, m).unwrap();
            let want = direct(m);
            assert!(
                want > 0.0 && ((got - want) / want).abs() < 1e-4,
                "{name}: {got} against the direct sum {want}"
            );
        }
        let x = p.solve_padded(&p.spectra(&views, &Job::silent()).unwrap(), alpha);
        let x2: f64 = x.iter().map(|&v| (v as f64).powi(2)).sum();
        let got = p.masked_response_energy(&views, alpha, all).unwrap();
        assert!(((got - x2) / x2).abs() < 1e-5, "{got} against ‖x‖² {x2}");
        assert!(
            p.masked_response_energy(&views, alpha, |_, _| false)
                .unwrap()
                == 0.0
        );
    }

    #[test]
    fn padded_forward_equals_rfft3_of_the_padded_copy() {
        for (i, (ds, pad, mode)) in CASES.into_iter().enumerate() {
            let d = random(ds, i as u64);
            let want = fft::rfft3(pad_data(d.view(), pad, mode).view());
            // A dirty buffer: every element must be overwritten.
            let mut got = Array3::from_elem(want.dim(), C32::new(f32::NAN, 7.0));
            assert!(rfft3_padded_into(d.view(), pad, mode, &mut got).is_none());
            assert!(got == want, "case {i}: {ds:?} -> {pad:?} {mode:?}");
            // A non-standard-layout input (an x-reversed view) reads the same samples.
            let r = Array3::from_shape_fn(d.dim(), |(z, y, x)| d[[z, y, ds[2] - 1 - x]]);
            let rev = r.slice(s![.., .., ..;-1]);
            assert!(!rev.is_standard_layout(), "case {i}: {:?}", rev.strides());
            assert!(rfft3_padded_into(rev, pad, mode, &mut got).is_none());
            assert!(got == want, "case {i}: strided input");
        }
    }

    #[test]
    fn cropped_inverse_equals_irfft3_then_crop() {
        for (i, (ds, pad, _)) in CASES.into_iter().enumerate() {
            let spec = fft::rfft3(random(pad, 50 + i as u64).view());
            let want = fft::crop(fft::irfft3(spec.clone(), pad[2]).view(), ds);
            let mut scratch = spec.clone();
            let got = irfft3_cropped(&mut scratch, pad[2], ds);
            assert!(got == want, "case {i}: {pad:?} -> {ds:?}");
        }
    }

    #[test]
    fn fused_nan_scan_reports_what_check_finite_reports() {
        let (ds, pad) = ([5, 12, 10], [7, 16, 15]);
        let mut d = random(ds, 3);
        d[[3, 7, 2]] = f32::INFINITY;
        d[[3, 2, 9]] = f32::NAN; // first in C order
        d[[4, 0, 0]] = f32::NAN;
        let mut out = Array3::<C32>::zeros((pad[0], pad[1], pad[2] / 2 + 1));
        for mode in [PadMode::Zero, PadMode::Reflect] {
            let (z, y, x, v) = rfft3_padded_into(d.view(), pad, mode, &mut out).unwrap();
            assert_eq!((z, y, x), (3, 2, 9));
            assert!(v.is_nan());
        }
        match crate::util::check_finite(d.view(), "stack 1") {
            Err(ReconError::NonFinite { plane, y, x, .. }) => assert_eq!((plane, y, x), (3, 2, 9)),
            other => panic!("check_finite: {other:?}"),
        }
        let p = plan(pad, ds, 2, PadMode::Zero);
        let ok = random(ds, 4);
        let err = p
            .spectra(&[ok.view(), d.view()], &Job::silent())
            .unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("stack 1") && msg.contains('3'), "{msg}");
    }

    #[test]
    fn streamed_solve_equals_the_unstreamed_solve() {
        let job = Job::silent();
        for (i, (ds, pad, mode)) in CASES.into_iter().enumerate() {
            for k in 1..=3 {
                let p = plan(pad, ds, k, mode);
                let data: Vec<Array3<f32>> = (0..k)
                    .map(|j| random(ds, 10 * i as u64 + j as u64))
                    .collect();
                let views: Vec<_> = data.iter().map(|d| d.view()).collect();
                let got = p.spectra(&views, &job).unwrap();
                let want = reference_spectra(&p, &views);
                let alpha = 1e-2 * p.s_max();
                let (xg, xw) = (p.solve_spectra(got, alpha), {
                    let mut b = want.b.clone();
                    p.divide(&mut b, alpha);
                    fft::crop(fft::irfft3(b, pad[2]).view(), ds)
                });
                let got = p.spectra(&views, &job).unwrap();
                let e = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1e-300);
                if k <= 2 {
                    // One f64 accumulation and one rounding per frequency, as before.
                    assert!(got.b == want.b, "case {i}, K = {k}: b");
                    assert!(xg == xw, "case {i}, K = {k}: x");
                    assert_eq!(
                        (got.energy, got.noise_sum, got.noise_count),
                        (want.energy, want.noise_sum, want.noise_count),
                        "case {i}, K = {k}"
                    );
                } else {
                    // K > 2 rounds the running sum to f32 once per extra stack.
                    assert!(
                        max_rel(&xg, &xw) < 1e-6,
                        "case {i}, K = {k}: {}",
                        max_rel(&xg, &xw)
                    );
                    assert!(e(got.energy, want.energy), "case {i}, K = {k}: energy");
                    assert!(e(got.noise_sum, want.noise_sum), "case {i}, K = {k}: noise");
                    assert_eq!(got.noise_count, want.noise_count, "case {i}, K = {k}");
                }
                // The whole solve (GCV) against the reference spectra's α and inversion.
                let (x, ch) = p.solve(&views, Alpha::Gcv, &job).unwrap();
                let cw = p.choose_alpha(&want, Alpha::Gcv).unwrap();
                let tol = if k <= 2 { 0.0 } else { 1e-6 };
                assert!(
                    (ch.alpha / cw.alpha - 1.0).abs() <= tol,
                    "case {i}, K = {k}: alpha {} vs {}",
                    ch.alpha,
                    cw.alpha
                );
                let mut b = want.b.clone();
                p.divide(&mut b, cw.alpha);
                let xr = fft::crop(fft::irfft3(b, pad[2]).view(), ds);
                assert!(max_rel(&x, &xr) < 1e-6, "case {i}, K = {k}: GCV solve");
            }
        }
    }

    #[test]
    fn streamed_solve_is_bitwise_identical_for_1_and_3_threads() {
        // Half spectrum 8·64·36 = 18432 samples: two reduction chunks.
        let (ds, pad) = ([8, 60, 64], [8, 64, 70]);
        let p = plan(pad, ds, 3, PadMode::Zero);
        let data: Vec<Array3<f32>> = (0..3).map(|j| random(ds, 70 + j)).collect();
        let views: Vec<_> = data.iter().map(|d| d.view()).collect();
        let run = |n: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap();
            pool.install(|| p.solve(&views, Alpha::Gcv, &Job::silent()).unwrap())
        };
        let ((x1, c1), (x3, c3)) = (run(1), run(3));
        assert_eq!(c1.alpha.to_bits(), c3.alpha.to_bits());
        assert!(x1.iter().zip(&x3).all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn reused_buffers_give_the_same_bits_as_fresh_ones() {
        // Solves of different data through one set of buffers (the second and third reuse
        // the first's half spectra and output array) against fresh solves; then a plan of
        // another shape through the same buffers (they are replaced, not misused).
        let job = Job::silent();
        let mut bufs = SpectraBuffers::default();
        let mut out = Array3::<f32>::zeros((1, 1, 1));
        for (ds, pad, k) in [([6, 20, 18], [8, 24, 22], 2), ([5, 16, 15], [8, 20, 18], 3)] {
            let p = plan(pad, ds, k, PadMode::Zero);
            for seed in 0..3 {
                let data: Vec<Array3<f32>> = (0..k)
                    .map(|j| random(ds, 40 + 7 * seed + j as u64))
                    .collect();
                let views: Vec<_> = data.iter().map(|d| d.view()).collect();
                let want = p.solve_spectra(p.spectra(&views, &job).unwrap(), 0.05 * p.s_max());
                let sp = p.spectra_reusing(&views, &job, &mut bufs).unwrap();
                p.solve_spectra_into(sp, 0.05 * p.s_max(), &mut out, &mut bufs);
                assert!(out == want, "shape {ds:?}, seed {seed}");
                assert!(bufs.b.is_some() && (k == 1 || bufs.d.is_some()));
            }
        }
    }
}
