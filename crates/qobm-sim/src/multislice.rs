//! Multi-slice (beam-propagation) forward model, independent of the OTF code.
//!
//! For every source point u (a transverse frequency on the volume's lateral FFT grid, cycles/µm)
//! a unit plane wave `exp(i2π u·x)` enters the volume at its **deep** face
//! `z_bottom = (nz − ½)·dz` and travels toward −z (epi-mode: light reaches the objective from
//! deep to shallow, DESIGN.md). Each voxel slab `[z_k − dz/2, z_k + dz/2]` is split into
//! `substeps` sub-slices of thickness `h = dz/substeps`; the split-step angular-spectrum
//! method alternates free propagation in n0 and thin phase screens:
//!
//! * propagation by a distance D toward −z: `Ê(f) ← Ê(f)·exp(i2π η(f) D)`, η(f) =
//!   sqrt((n0/λ0)² − |f|²); evanescent components (|f| ≥ n0/λ0) are dropped;
//! * screen at the centre of each sub-slice. Paraxial: `E(x) ← E(x)·exp(i k0 Δn(x) h)`
//!   (seed Eq. 1/3 with φ = k0 Δn h). Wide-angle (default, [`MultisliceOptions::wide_angle`]):
//!   `Ê ← Ê + K(f)·F{(exp(i k0 Δn h) − 1)·E}` with K = n0/(λ0 η(f)) = 1/cos θ_f, the
//!   obliquity of the scattered wave in the Helmholtz equation, so that for a weak object the
//!   model reduces to the non-paraxial first-Born model (the 1/η of DESIGN.md's OTF) instead
//!   of its paraxial version. Same cost (two FFTs per screen).
//!
//! Runs of empty slabs cost nothing: the field is propagated once across them.
//!
//! **Focus.** With the objective focused at depth z_j, the camera records the field that
//! left the object, *virtually back-propagated* in the homogeneous medium to the plane z_j
//! and cut by the pupil: `E_j = F⁻¹{ P(f) · Ê_exit(f) · exp(−i2π η(f)(z_j − z_exit)) }`
//! (the wave travels toward −z, so going back to a deeper plane undoes the phase
//! `exp(+i2πη·distance)`). Here z_exit is the last screen (nothing but background lies
//! above it), P(f) = 1 for |f| ≤ NA/λ0. Focal plane j is at z_j = j·dz, the centre of voxel
//! slab j, as in the OTF model.
//!
//! The intensity stack of one LED is `I_j(x) = Σ_u S(u)·|E_j(x; u)|²`. Source points are
//! shared between LEDs: one propagation serves all LEDs that have weight at that point.
//!
//! **Determinism.** Points are processed in a fixed order in batches of [`BATCH`]; within a
//! batch the exit fields are computed in parallel (independent), then the refocus is parallel
//! over focal planes, each plane accumulating its points in batch order in f64. The result is
//! bitwise identical for any thread count.

use std::collections::BTreeMap;

use ndarray::{Array3, ArrayView2, ArrayView3};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use rayon::prelude::*;

use crate::fft2::{Fft2, Work, C64};
use crate::{Result, SimError};

/// Number of source points propagated together (fixed: results do not depend on threads).
pub const BATCH: usize = 8;

/// One source point shared by several LEDs: its grid frequency and one weight per LED.
#[derive(Debug, Clone, PartialEq)]
pub struct MsPoint {
    /// Row index of u on the lateral FFT grid (FFT order).
    pub iy: usize,
    /// Column index of u on the lateral FFT grid (FFT order).
    pub ix: usize,
    /// u_y in cycles/µm.
    pub fy: f64,
    /// u_x in cycles/µm.
    pub fx: f64,
    /// Intensity weight S_l(u) for each LED l.
    pub w: Vec<f64>,
}

/// Source points after stride binning, with what was dropped.
#[derive(Debug, Clone)]
pub struct SourcePoints {
    /// Propagating points in a fixed (row-major FFT-index) order.
    pub points: Vec<MsPoint>,
    /// Per LED: total weight before binning.
    pub total_weight: Vec<f64>,
    /// Per LED: weight of evanescent points (|u| ≥ n0/λ0) that were dropped.
    pub dropped_weight: Vec<f64>,
    /// The stride used.
    pub stride: usize,
}

/// The kept signed indices (multiples of `stride`) nearest to `k`, with their shares: one
/// at share 1, or — when `k` lies exactly half-way (even strides) — both neighbours at ½, so
/// the binning is unbiased and commutes with mirror and 90° rotations.
fn nearest_kept(k: i64, stride: usize) -> impl Iterator<Item = (i64, f64)> {
    let s = stride as i64;
    let lo = k.div_euclid(s) * s;
    let r = k - lo;
    let (a, b) = if 2 * r == s {
        ((lo, 0.5), Some((lo + s, 0.5)))
    } else if 2 * r < s {
        ((lo, 1.0), None)
    } else {
        ((lo + s, 1.0), None)
    };
    std::iter::once(a).chain(b)
}

fn signed(i: usize, n: usize) -> i64 {
    if i < n.div_ceil(2) {
        i as i64
    } else {
        i as i64 - n as i64
    }
}

/// Subsamples source weights (one 2D array per LED, FFT order on `grid`'s lateral frequency
/// grid) onto every `stride`-th frequency (signed indices multiple of `stride`, so DC is kept);
/// each point's weight moves to the nearest kept point (split equally between the two on a
/// tie), so each LED's total is preserved.
/// Points with |u| ≥ n0/λ0 cannot propagate and are dropped (their weight is reported).
pub fn bin_source_points(
    weights: &[ArrayView2<f64>],
    grid: &Grid,
    optics: &Optics,
    stride: usize,
) -> Result<SourcePoints> {
    if stride == 0 {
        return Err(SimError::invalid("stride", stride, "must be ≥ 1"));
    }
    let [_, ny, nx] = grid.shape();
    let nl = weights.len();
    let (fyv, fxv) = (grid.freq_y(), grid.freq_x());
    let mut map: BTreeMap<(usize, usize), Vec<f64>> = BTreeMap::new();
    let mut total = vec![0.0; nl];
    for (l, w) in weights.iter().enumerate() {
        if w.shape() != [ny, nx] {
            return Err(SimError::Core(qobm_core::CoreError::ShapeMismatch {
                context: "source weights vs grid".into(),
                expected: vec![ny, nx],
                got: w.shape().to_vec(),
            }));
        }
        for ((iy, ix), &v) in w.indexed_iter() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::invalid(
                    "source weight",
                    v,
                    format!("must be finite and ≥ 0 (at [{iy}, {ix}])"),
                ));
            }
            if v == 0.0 {
                continue;
            }
            total[l] += v;
            for (ky, fy) in nearest_kept(signed(iy, ny), stride) {
                for (kx, fx) in nearest_kept(signed(ix, nx), stride) {
                    let key = (
                        ky.rem_euclid(ny as i64) as usize,
                        kx.rem_euclid(nx as i64) as usize,
                    );
                    map.entry(key).or_insert_with(|| vec![0.0; nl])[l] += v * fy * fx;
                }
            }
        }
    }
    let r2 = optics.ewald_radius().powi(2);
    let mut dropped = vec![0.0; nl];
    let mut points = Vec::with_capacity(map.len());
    for ((iy, ix), w) in map {
        let (fy, fx) = (fyv[iy], fxv[ix]);
        if fy * fy + fx * fx >= r2 {
            for (d, v) in dropped.iter_mut().zip(&w) {
                *d += v;
            }
            continue;
        }
        points.push(MsPoint { iy, ix, fy, fx, w });
    }
    Ok(SourcePoints {
        points,
        total_weight: total,
        dropped_weight: dropped,
        stride,
    })
}

/// Cap of the wide-angle obliquity 1/cos θ (θ ≈ 76°): grazing components near the Ewald
/// radius never reach an NA ≤ 1.4 pupil directly and are kept from blowing up.
pub const MAX_OBLIQUITY: f64 = 4.0;

/// Options of the multi-slice model.
#[derive(Debug, Clone)]
pub struct MultisliceOptions {
    /// Wide-angle phase screens (default): the field scattered by each sub-slice,
    /// (e^{ik0Δn h} − 1)E, is weighted in Fourier space by the obliquity 1/cos θ_f =
    /// n0/(λ0 η(f)) (capped at [`MAX_OBLIQUITY`]) of the Helmholtz Green's function, so the
    /// weak-object limit is the non-paraxial first-Born model (DESIGN.md's 1/η). `false`:
    /// the classic paraxial screen E·e^{ik0Δn h}, exactly unitary (power-conserving) but
    /// ~1/cos θ too weak for oblique scattering (≈ 10 % at NA 0.7 in n0 = 1.53).
    pub wide_angle: bool,
    /// Sub-slices per voxel slab (≥ 1); the phase screens sit at the sub-slice centres.
    pub substeps: usize,
    /// Apply the detection pupil |f| ≤ NA/λ0 (false only for tests: then every propagating
    /// frequency reaches the camera).
    pub pupil: bool,
}

impl Default for MultisliceOptions {
    fn default() -> Self {
        MultisliceOptions {
            wide_angle: true,
            substeps: 2,
            pupil: true,
        }
    }
}

/// Result of [`multislice`].
#[derive(Debug, Clone)]
pub struct MsOutput {
    /// One intensity stack `[z_j, y, x]` per LED (unit plane waves weighted by S).
    pub stacks: Vec<Array3<f32>>,
    /// Per LED: the background intensity I0 = Σ_u S(u)·P(u)² of an empty volume.
    pub i0: Vec<f64>,
    /// Number of distinct source points propagated.
    pub points: usize,
}

/// Precomputed geometry shared by all source points.
struct Prop {
    fft: Fft2,
    ny: usize,
    nx: usize,
    /// η(f) in transposed spectral layout; negative marks an evanescent frequency.
    eta: Vec<f64>,
    /// Phase screens per slab (None = slab empty), real-space `[y][x]`.
    screens: Vec<Option<Vec<C64>>>,
    /// Screen positions (µm) from deep to shallow, with their slab index.
    order: Vec<(f64, usize)>,
    /// Kernel exp(i2πη h) for the sub-slice thickness.
    step_kernel: Vec<C64>,
    /// Obliquity factors n0/(λ0 η(f)) (capped) of the wide-angle screen; None = paraxial.
    obliquity: Option<Vec<f64>>,
    h: f64,
    z_bottom: f64,
}

impl Prop {
    fn new(
        dn: ArrayView3<f32>,
        grid: &Grid,
        optics: &Optics,
        opts: &MultisliceOptions,
    ) -> Result<Prop> {
        let substeps = opts.substeps;
        if substeps == 0 {
            return Err(SimError::invalid("substeps", substeps, "must be ≥ 1"));
        }
        let [nz, ny, nx] = grid.shape();
        if dn.shape() != [nz, ny, nx] {
            return Err(SimError::Core(qobm_core::CoreError::ShapeMismatch {
                context: "multislice: Δn vs grid".into(),
                expected: vec![nz, ny, nx],
                got: dn.shape().to_vec(),
            }));
        }
        if let Some(bad) = dn.iter().find(|v| !v.is_finite()) {
            return Err(SimError::invalid("dn", bad, "Δn must be finite"));
        }
        let [dz, _, _] = grid.voxel_um();
        let fft = Fft2::new(ny, nx);
        let (fyv, fxv) = (grid.freq_y(), grid.freq_x());
        let r2 = optics.ewald_radius().powi(2);
        let mut eta = vec![0.0; ny * nx];
        for (iy, &fy) in fyv.iter().enumerate() {
            for (ix, &fx) in fxv.iter().enumerate() {
                let e2 = r2 - fy * fy - fx * fx;
                eta[fft.spectral_index(iy, ix)] = if e2 > 0.0 { e2.sqrt() } else { -1.0 };
            }
        }
        let h = dz / substeps as f64;
        let k0h = optics.k0() * h;
        let screens: Vec<_> = (0..nz)
            .into_par_iter()
            .map(|k| {
                let plane = dn.index_axis(ndarray::Axis(0), k);
                if plane.iter().all(|&v| v == 0.0) {
                    return None;
                }
                // Thin phase screen exp(i k0 Δn h) (seed Eq. 1 with φ = k0 Δn h, Eq. 3).
                Some(
                    plane
                        .iter()
                        .map(|&v| C64::from_polar(1.0, k0h * v as f64))
                        .collect(),
                )
            })
            .collect();
        let mut order = Vec::new();
        for k in (0..nz).rev() {
            if screens[k].is_none() {
                continue;
            }
            let top = (k as f64 + 0.5) * dz;
            for s in 0..substeps {
                order.push((top - (s as f64 + 0.5) * h, k));
            }
        }
        let r = optics.ewald_radius();
        let obliquity = opts.wide_angle.then(|| {
            eta.iter()
                .map(|&e| {
                    if e > 0.0 {
                        (r / e).min(MAX_OBLIQUITY)
                    } else {
                        0.0
                    }
                })
                .collect()
        });
        let mut p = Prop {
            obliquity,
            fft,
            ny,
            nx,
            eta,
            screens,
            order,
            step_kernel: Vec::new(),
            h,
            z_bottom: (nz as f64 - 0.5) * dz,
        };
        p.step_kernel = p.kernel(h);
        Ok(p)
    }

    /// exp(i2πη D) for a propagation by D µm toward −z; 0 for evanescent frequencies.
    fn kernel(&self, d: f64) -> Vec<C64> {
        self.eta
            .iter()
            .map(|&e| {
                if e < 0.0 {
                    C64::new(0.0, 0.0)
                } else {
                    C64::from_polar(1.0, 2.0 * std::f64::consts::PI * e * d)
                }
            })
            .collect()
    }

    /// Where the exit field is referenced: the last screen, or the deep face if empty.
    fn z_exit(&self) -> f64 {
        self.order.last().map(|x| x.0).unwrap_or(self.z_bottom)
    }

    /// Transposed spectrum of the field at [`Prop::z_exit`] for a unit plane wave at (iy, ix).
    fn exit_spectrum(&self, iy: usize, ix: usize, w: &mut Work) -> Vec<C64> {
        let n = self.ny * self.nx;
        let mut spec = vec![C64::new(0.0, 0.0); n];
        // A unit plane wave exp(i2π u·x) at the deep face: a delta of height N.
        spec[self.fft.spectral_index(iy, ix)] = C64::new(n as f64, 0.0);
        let mut zpos = self.z_bottom;
        let mut field = vec![C64::new(0.0, 0.0); n];
        for &(zs, k) in &self.order {
            let d = zpos - zs;
            if (d - self.h).abs() <= 1e-12 * self.h {
                spec.iter_mut()
                    .zip(&self.step_kernel)
                    .for_each(|(f, k)| *f *= k);
            } else {
                spec.iter_mut()
                    .zip(self.kernel(d))
                    .for_each(|(f, k)| *f *= k);
            }
            field.copy_from_slice(&spec);
            self.fft.inverse(&mut field, w, None);
            let screen = self.screens[k]
                .as_ref()
                .expect("order lists non-empty slabs only");
            match &self.obliquity {
                None => {
                    field.iter_mut().zip(screen).for_each(|(f, s)| *f *= s);
                    self.fft.forward(&mut field, w);
                    spec.copy_from_slice(&field);
                }
                Some(kf) => {
                    // Wide-angle screen: the field scattered by the sub-slice, (e^{ik0Δn h} − 1)E,
                    // leaves in direction f with the obliquity n0/(λ0 η(f)) = 1/cos θ_f of the
                    // Helmholtz Green's function (first Born for one sub-slice).
                    field
                        .iter_mut()
                        .zip(screen)
                        .for_each(|(f, s)| *f *= s - 1.0);
                    self.fft.forward(&mut field, w);
                    spec.iter_mut()
                        .zip(&field)
                        .zip(kf)
                        .for_each(|((a, d), k)| *a += d * k);
                }
            }
            zpos = zs;
        }
        spec
    }
}

/// The complex field (real space `[y, x]`) just above the volume's shallow face
/// `z = −dz/2` for a unit plane wave with transverse frequency index `(iy, ix)` entering at the
/// deep face, without pupil. The phase reference is the plane wave's phase at the deep face, so
/// an empty volume gives `exp(i2π u·x + i2π η(u) · nz·dz)`. For tests and diagnostics.
pub fn exit_field(
    dn: ArrayView3<f32>,
    grid: &Grid,
    optics: &Optics,
    iy: usize,
    ix: usize,
    opts: &MultisliceOptions,
) -> Result<ndarray::Array2<C64>> {
    let p = Prop::new(dn, grid, optics, opts)?;
    let [_, ny, nx] = grid.shape();
    if iy >= ny || ix >= nx {
        return Err(SimError::invalid(
            "source index",
            format!("[{iy}, {ix}]"),
            format!("must be inside [{ny}, {nx}]"),
        ));
    }
    let mut w = p.fft.work();
    let mut spec = p.exit_spectrum(iy, ix, &mut w);
    let k = p.kernel(p.z_exit() + 0.5 * grid.voxel_um()[0]);
    for (s, k) in spec.iter_mut().zip(k) {
        *s *= k;
    }
    p.fft.inverse(&mut spec, &mut w, None);
    Ok(ndarray::Array2::from_shape_vec((ny, nx), spec).expect("length ny*nx"))
}

/// Multi-slice intensity stacks, one per LED, on the focal planes z_j = j·dz of `grid`.
///
/// `dn` is Δn on `grid`; `points` come from [`bin_source_points`]. Allocates one f64
/// accumulator per LED (`8·nz·ny·nx` bytes each) and the phase screens of the non-empty slabs (`16·ny·nx` bytes each).
/// Reports progress in source points and honours cancellation between batches.
pub fn multislice(
    dn: ArrayView3<f32>,
    grid: &Grid,
    optics: &Optics,
    points: &SourcePoints,
    opts: &MultisliceOptions,
    job: &Job,
) -> Result<MsOutput> {
    let prop = Prop::new(dn, grid, optics, opts)?;
    let [nz, ny, nx] = grid.shape();
    let dz = grid.voxel_um()[0];
    let nl = points.total_weight.len();
    let n = ny * nx;
    let (fyv, fxv) = (grid.freq_y(), grid.freq_x());
    let cut2 = optics.cutoff_freq().powi(2);
    // Detection band: the spectral indices that reach the camera, and their x-frequency rows.
    let mut band: Vec<usize> = Vec::new();
    let mut rows: Vec<usize> = Vec::new();
    for (ix, &fx) in fxv.iter().enumerate() {
        let before = band.len();
        for (iy, &fy) in fyv.iter().enumerate() {
            let s = prop.fft.spectral_index(iy, ix);
            let inside = if opts.pupil {
                fy * fy + fx * fx <= cut2
            } else {
                true
            };
            if inside && prop.eta[s] >= 0.0 {
                band.push(s);
            }
        }
        if band.len() > before {
            rows.push(ix);
        }
    }
    // Refocus factors exp(−i2πη(z_j − z_exit)) per focal plane, on the band only.
    let z_exit = prop.z_exit();
    let refocus: Vec<Vec<C64>> = (0..nz)
        .map(|j| {
            let d = j as f64 * dz - z_exit;
            band.iter()
                .map(|&s| C64::from_polar(1.0, -2.0 * std::f64::consts::PI * prop.eta[s] * d))
                .collect()
        })
        .collect();
    // I0 per LED: points whose own frequency passes the pupil.
    let mut i0 = vec![0.0; nl];
    for p in &points.points {
        if !opts.pupil || p.fy * p.fy + p.fx * p.fx <= cut2 {
            for (a, w) in i0.iter_mut().zip(&p.w) {
                *a += w;
            }
        }
    }
    tracing::info!(
        points = points.points.len(),
        stride = points.stride,
        screens = prop.order.len(),
        substeps = opts.substeps,
        "multislice: {nz}x{ny}x{nx}"
    );
    job.start("multislice", points.points.len() as u64);
    let mut acc: Vec<Vec<f64>> = vec![vec![0.0; nl * n]; nz];
    for batch in points.points.chunks(BATCH) {
        job.check()?;
        let spectra: Vec<Vec<C64>> = batch
            .par_iter()
            .map_init(|| prop.fft.work(), |w, p| prop.exit_spectrum(p.iy, p.ix, w))
            .collect();
        acc.par_iter_mut().enumerate().for_each_init(
            || (prop.fft.work(), vec![C64::new(0.0, 0.0); n]),
            |(w, buf), (j, acc_j)| {
                for (p, spec) in batch.iter().zip(&spectra) {
                    buf.iter_mut().for_each(|b| *b = C64::new(0.0, 0.0));
                    for (&s, r) in band.iter().zip(&refocus[j]) {
                        buf[s] = spec[s] * r;
                    }
                    prop.fft.inverse(buf, w, Some(&rows));
                    for (l, &wl) in p.w.iter().enumerate() {
                        if wl == 0.0 {
                            continue;
                        }
                        let a = &mut acc_j[l * n..(l + 1) * n];
                        for (a, e) in a.iter_mut().zip(buf.iter()) {
                            *a += wl * e.norm_sqr();
                        }
                    }
                }
            },
        );
        job.inc(batch.len() as u64);
    }
    job.finish();
    let stacks = (0..nl)
        .map(|l| {
            let mut s = Array3::<f32>::zeros((nz, ny, nx));
            for (j, acc_j) in acc.iter().enumerate() {
                for (o, &a) in s
                    .index_axis_mut(ndarray::Axis(0), j)
                    .iter_mut()
                    .zip(&acc_j[l * n..(l + 1) * n])
                {
                    *o = a as f32;
                }
            }
            s
        })
        .collect();
    Ok(MsOutput {
        stacks,
        i0,
        points: points.points.len(),
    })
}
