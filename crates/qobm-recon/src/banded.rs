//! The whole-field Tikhonov solve (seed Eq. 17) on the OTF's lateral support only.
//!
//! A 3D OTF is exactly 0 outside the lateral band |q⊥| ≤ 2·NA/λ0, so the Tikhonov solution
//! x = F⁻¹{Σ_k T_k* D_k / (Σ|T|² + α)} has no energy there either: only the spectra's
//! columns (q_y, q_x) inside the band matter, a fraction π(2NA/λ0)²·Δy·Δx of the lateral
//! spectrum (a sixth of it for the seed's 0.119 µm pixels at NA 0.7, λ0 0.72 µm).
//! [`BandedPlan`] keeps the K OTFs on those columns only ([`qobm_optics::otf3d_support`])
//! and solves a field streamed plane by plane:
//!
//! 1. each plane of each difference stack is transformed laterally on the padded grid (r2c
//!    rows, then y only for the q_x columns the band reaches) and its band columns are kept;
//! 2. once every plane is in, each column is transformed along z, back-projected and divided
//!    as [`TikhonovPlan`] does, with α chosen by the same rules from the same statistics
//!    (the energy outside the band measured plane by plane by Parseval's theorem);
//! 3. each output plane is rebuilt from the columns (inverse z per column, then y and c2r
//!    per plane) and handed on in batches.
//!
//! Every 1D transform is the one the padded 3D transforms of [`TikhonovPlan`] apply to that
//! line, with the same plans, so for one α the result is [`TikhonovPlan`]'s on the same
//! padded grid bit for bit (K ≤ 2; tested), with memory ≈ (16K + 4) bytes per band sample
//! instead of per padded voxel, and no padded volume.

use std::ops::Range;

use ndarray::{Array3, ArrayView3, ArrayViewMut3, Axis};
use rayon::prelude::*;

use crate::tikhonov::{choose_alpha, divided, source_plane, AlphaStats, Histogram};
use crate::util::half_weight;
use crate::{Alpha, AlphaChoice, ReconError, Result, FLOOR_REL, SUPPORT_REL};
use qobm_core::fft::{self, Direction, PadMode};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use qobm_optics::SupportOtf;

/// Writes data planes `z` (a range, at most [`PLANE_BATCH`]) of every stack k into
/// `bufs[k]` (`[z.len(), ny, nx]`).
pub type PlaneFill<'a> = dyn FnMut(Range<usize>, &mut [Array3<f32>]) -> Result<()> + 'a;

/// A non-finite input sample: (stack, plane, y, x, value).
type BadSample = (usize, usize, usize, usize, f32);

/// Planes transformed per batch (per stack), forward and inverse.
pub const PLANE_BATCH: usize = 8;

/// K OTFs on their lateral band, prepared for solves of one data shape.
#[derive(Debug, Clone)]
pub struct BandedPlan {
    data_shape: [usize; 3],
    pad_shape: [usize; 3],
    pad_mode: PadMode,
    /// Half-spectrum slot iy·(px/2 + 1) + ix of each column, ascending.
    slots: Vec<usize>,
    /// q_x columns `0..width` of the half plane hold every slot.
    width: usize,
    /// Slot of each column in a `[py, width]` plane: iy·width + ix.
    wslots: Vec<usize>,
    /// T_k per column along z: `t[k][c·pz + kz]`.
    t: Vec<Vec<C32>>,
    /// Σ_k |T_k|², same layout.
    s: Vec<f32>,
    s_max: f64,
}

/// The band columns of a solve's data: b = Σ_k T_k* D_k and the α statistics.
#[derive(Debug)]
pub struct BandedSpectra {
    b: Vec<C32>,
    stats: AlphaStats,
}

impl BandedPlan {
    /// Prepares K band-limited OTFs, `next(k)` giving OTF `k` (all on one padded shape, each
    /// ≥ `data_shape`, with the same columns) for data stacks of `data_shape` padded by
    /// `pad_mode`. Checks every value is finite.
    pub fn from_support_fn(
        k: usize,
        data_shape: [usize; 3],
        pad_mode: PadMode,
        mut next: impl FnMut(usize) -> Result<SupportOtf>,
    ) -> Result<BandedPlan> {
        if k == 0 {
            return Err(ReconError::invalid("otfs", 0, "at least one OTF is needed"));
        }
        let mut t = Vec::with_capacity(k);
        let (mut pad_shape, mut slots) = ([0; 3], Vec::new());
        for i in 0..k {
            let o = next(i)?;
            if i == 0 {
                pad_shape = o.pad;
                slots = o.slots;
                if (0..3).any(|a| data_shape[a] > pad_shape[a] || data_shape[a] == 0) {
                    return Err(ReconError::ShapeMismatch {
                        context: "banded Tikhonov: data larger than the OTF's padded grid".into(),
                        expected: pad_shape.to_vec(),
                        got: data_shape.to_vec(),
                    });
                }
            } else if o.pad != pad_shape || o.slots != slots {
                return Err(ReconError::ShapeMismatch {
                    context: format!("banded Tikhonov: OTF {i}'s grid or band vs OTF 0's"),
                    expected: pad_shape.to_vec(),
                    got: o.pad.to_vec(),
                });
            }
            let pz = pad_shape[0];
            if o.data.len() != slots.len() * pz {
                return Err(ReconError::ShapeMismatch {
                    context: format!("banded Tikhonov: OTF {i}'s columns"),
                    expected: vec![slots.len(), pz],
                    got: vec![o.data.len()],
                });
            }
            if let Some(p) = o
                .data
                .iter()
                .position(|v| !(v.re.is_finite() && v.im.is_finite()))
            {
                let ph = pad_shape[2] / 2 + 1;
                let slot = slots[p / pz];
                return Err(ReconError::NonFinite {
                    source_name: format!(
                        "OTF {i} (band column q_y {}, q_x {})",
                        slot / ph,
                        slot % ph
                    ),
                    plane: p % pz,
                    y: slot / ph,
                    x: slot % ph,
                    value: o.data[p].re,
                });
            }
            t.push(o.data);
        }
        let ph = pad_shape[2] / 2 + 1;
        let width = slots.iter().map(|&s| s % ph + 1).max().unwrap_or(1);
        let wslots = slots.iter().map(|&s| (s / ph) * width + s % ph).collect();
        let n = slots.len() * pad_shape[0];
        let s: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|i| t.iter().map(|tk| tk[i].norm_sqr() as f64).sum::<f64>() as f32)
            .collect();
        let s_max = s.par_iter().cloned().reduce(|| 0f32, f32::max) as f64;
        if s_max <= 0.0 {
            return Err(ReconError::invalid(
                "otfs",
                "all zero",
                "the OTFs carry no signal",
            ));
        }
        Ok(BandedPlan {
            data_shape,
            pad_shape,
            pad_mode,
            slots,
            width,
            wslots,
            t,
            s,
            s_max,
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
    /// max Σ|T|².
    pub fn s_max(&self) -> f64 {
        self.s_max
    }
    /// Number of band columns (q_y, q_x) of the half spectrum.
    pub fn columns(&self) -> usize {
        self.slots.len()
    }

    /// The band spectra of K difference stacks streamed plane by plane: `fill(z, bufs)`
    /// writes planes `z` (a range of data planes, at most [`PLANE_BATCH`]) of stack k into
    /// `bufs[k]` (`[z.len(), ny, nx]`). A NaN or infinity in a plane is an error naming the
    /// stack, plane and pixel. Reports progress per batch and honours cancellation.
    pub fn spectra(&self, fill: &mut PlaneFill<'_>, job: &Job) -> Result<BandedSpectra> {
        let k = self.t.len();
        let [nz, ny, nx] = self.data_shape;
        let [pz, py, px] = self.pad_shape;
        let (ph, w, ncol) = (px / 2 + 1, self.width, self.slots.len());
        let mut d: Vec<Vec<C32>> = (0..k).map(|_| vec![C32::default(); ncol * pz]).collect();
        // Energy outside the band per data plane (full-spectrum weights, lateral Parseval).
        let mut out_energy = vec![0f64; nz];
        let mut bufs: Vec<Array3<f32>> = Vec::with_capacity(k);
        let mut planes: Vec<Vec<C32>> = Vec::new();
        let (r2c, _) = fft::planner().plan_real(px);
        let in_band = {
            let mut m = vec![false; py * w];
            self.wslots.iter().for_each(|&s| m[s] = true);
            m
        };
        job.start("banded tikhonov: forward", nz.div_ceil(PLANE_BATCH) as u64);
        for z0 in (0..nz).step_by(PLANE_BATCH) {
            job.check()?;
            let zs = z0..(z0 + PLANE_BATCH).min(nz);
            let nb = zs.len();
            bufs.truncate(k);
            for b in bufs.iter_mut() {
                if b.dim() != (nb, ny, nx) {
                    *b = Array3::zeros((nb, ny, nx));
                }
            }
            while bufs.len() < k {
                bufs.push(Array3::zeros((nb, ny, nx)));
            }
            fill(zs.clone(), &mut bufs)?;
            planes.resize_with(k * nb, Vec::new);
            // (k, plane) pairs in parallel: rows r2c, y for the band's q_x columns.
            let res: Vec<std::result::Result<f64, BadSample>> = planes
                .par_iter_mut()
                .enumerate()
                .map(|(i, p)| {
                    let (kk, j) = (i / nb, i % nb);
                    let src = bufs[kk].index_axis(Axis(0), j);
                    p.clear();
                    p.resize(py * w, C32::default());
                    let mut row = vec![0f32; px];
                    let mut half = vec![C32::default(); ph];
                    let mut scratch = r2c.make_scratch_vec();
                    let mut beyond = 0f64;
                    for y in 0..ny {
                        let s = src.row(y);
                        row[..nx].iter_mut().zip(s).for_each(|(r, &v)| *r = v);
                        if let Some(x) = row[..nx].iter().position(|v| !v.is_finite()) {
                            return Err((kk, z0 + j, y, x, row[x]));
                        }
                        row[nx..].fill(0.0);
                        let _ = r2c.process_with_scratch(&mut row, &mut half, &mut scratch);
                        // q_x columns past the band: their energy along y is py · Σ_y |R|².
                        for (ix, v) in half.iter().enumerate().skip(w) {
                            beyond += half_weight(ix, px) * v.norm_sqr() as f64;
                        }
                        p[y * w..(y + 1) * w].copy_from_slice(&half[..w]);
                    }
                    fft::fft_axis_raw(p, [1, py, w], 1, Direction::Forward);
                    let mut e = beyond * py as f64;
                    for (s, v) in p.iter().enumerate() {
                        if !in_band[s] {
                            e += half_weight(s % w, px) * v.norm_sqr() as f64;
                        }
                    }
                    Ok(e)
                })
                .collect();
            for (i, r) in res.into_iter().enumerate() {
                match r {
                    Ok(e) => out_energy[z0 + i % nb] += e,
                    Err((kk, plane, y, x, value)) => {
                        return Err(ReconError::NonFinite {
                            source_name: format!("stack {kk}"),
                            plane,
                            y,
                            x,
                            value,
                        })
                    }
                }
            }
            // Band columns of these planes into each stack's columns.
            for (kk, dk) in d.iter_mut().enumerate() {
                let pl = &planes[kk * nb..(kk + 1) * nb];
                dk.par_chunks_mut(pz)
                    .zip(self.wslots.par_iter())
                    .for_each(|(col, &ws)| {
                        for (j, p) in pl.iter().enumerate() {
                            col[z0 + j] = p[ws];
                        }
                    });
            }
            job.inc(1);
        }
        drop((bufs, planes));
        job.finish();
        let pad_mode = self.pad_mode;
        let out_total: f64 = (0..pz)
            .filter_map(|z| source_plane(z, nz, pad_mode))
            .map(|sz| out_energy[sz])
            .sum::<f64>()
            * pz as f64;
        // Mirrored planes (z padding), then z transforms of every column.
        let plan = fft::planner().plan(pz, Direction::Forward);
        let sl = plan.get_inplace_scratch_len();
        for dk in d.iter_mut() {
            dk.par_chunks_mut(pz).for_each_init(
                || vec![C32::default(); sl],
                |scr, col| {
                    if pad_mode != PadMode::Zero {
                        for z in nz..pz {
                            if let Some(sz) = source_plane(z, nz, pad_mode) {
                                col[z] = col[sz];
                            }
                        }
                    }
                    if pz > 1 {
                        plan.process_with_scratch(col, scr);
                    }
                },
            );
        }
        // b = Σ_k T_k* D_k (f64, one rounding) into d[0]; energy in and out of the support.
        let thr = (SUPPORT_REL * self.s_max) as f32;
        let mut rest = d.split_off(1);
        let mut b = d.pop().unwrap_or_default();
        let colw: Vec<f64> = self
            .slots
            .iter()
            .map(|&s| half_weight(s % ph, px))
            .collect();
        let sums = b
            .par_chunks_mut(pz)
            .enumerate()
            .map(|(c, col)| {
                let wgt = colw[c];
                let mut acc = [0f64; 3];
                for (kz, v) in col.iter_mut().enumerate() {
                    let i = c * pz + kz;
                    let (mut re, mut im, mut e) = (0f64, 0f64, 0f64);
                    for kk in 0..k {
                        let dv = if kk == 0 { *v } else { rest[kk - 1][i] };
                        let t = self.t[kk][i];
                        let (dr, di, tr, ti) =
                            (dv.re as f64, dv.im as f64, t.re as f64, t.im as f64);
                        re += tr * dr + ti * di;
                        im += tr * di - ti * dr;
                        e += dr * dr + di * di;
                    }
                    *v = C32::new(re as f32, im as f32);
                    if self.s[i] <= thr {
                        acc[1] += wgt * e;
                    } else {
                        acc[0] += wgt * e;
                        acc[2] += wgt;
                    }
                }
                acc
            })
            .collect::<Vec<_>>();
        rest.clear();
        let (mut e_in, mut e_low, mut n_in) = (0f64, 0f64, 0f64);
        for a in &sums {
            e_in += a[0];
            e_low += a[1];
            n_in += a[2];
        }
        let stats = AlphaStats {
            s_max: self.s_max,
            stacks: k,
            energy: e_in + e_low + out_total,
            noise_sum: e_low + out_total,
            noise_count: (pz * py * px) as f64 - n_in,
        };
        Ok(BandedSpectra { b, stats })
    }

    /// Chooses α for `sp` by `rule` ([`crate::TikhonovPlan::choose_alpha`]'s rules on the
    /// same statistics).
    pub fn choose_alpha(&self, sp: &BandedSpectra, rule: Alpha) -> Result<AlphaChoice> {
        let (ph, px, pz) = (
            self.pad_shape[2] / 2 + 1,
            self.pad_shape[2],
            self.pad_shape[0],
        );
        let hist = || {
            Histogram::build(self.s_max, SUPPORT_REL, sp.b.len(), |i| {
                (self.s[i], sp.b[i], half_weight(self.slots[i / pz] % ph, px))
            })
        };
        choose_alpha(&sp.stats, hist, rule)
    }

    /// Seed Eq. 17 for `sp` and `alpha`: the solution's data planes, handed to
    /// `emit(z0, planes)` in order in batches of at most [`PLANE_BATCH`] (`[n, ny, nx]`
    /// starting at data plane `z0`). Frequencies with Σ|T|² + α at or below
    /// [`FLOOR_REL`]·max Σ|T|² are set to 0. Reports progress and honours cancellation.
    pub fn solve_spectra(
        &self,
        mut sp: BandedSpectra,
        alpha: f64,
        emit: &mut dyn FnMut(usize, ArrayView3<f32>) -> Result<()>,
        job: &Job,
    ) -> Result<()> {
        let [nz, ny, nx] = self.data_shape;
        let [pz, py, px] = self.pad_shape;
        let (ph, w) = (px / 2 + 1, self.width);
        let floor = (FLOOR_REL * self.s_max) as f32;
        let a = alpha as f32;
        let plan = fft::planner().plan(pz, Direction::Inverse);
        let sl = plan.get_inplace_scratch_len();
        sp.b.par_chunks_mut(pz)
            .zip(self.s.par_chunks(pz))
            .for_each_init(
                || vec![C32::default(); sl],
                |scr, (col, s)| {
                    for (v, &sv) in col.iter_mut().zip(s) {
                        *v = divided(*v, sv, a, floor);
                    }
                    if pz > 1 {
                        plan.process_with_scratch(col, scr);
                    }
                },
            );
        let (_, c2r) = fft::planner().plan_real(px);
        let scale = 1.0 / (pz * py * px) as f32;
        let mut out = Array3::<f32>::zeros((PLANE_BATCH.min(nz), ny, nx));
        job.start("banded tikhonov: inverse", nz.div_ceil(PLANE_BATCH) as u64);
        for z0 in (0..nz).step_by(PLANE_BATCH) {
            job.check()?;
            let nb = PLANE_BATCH.min(nz - z0);
            if out.dim().0 != nb {
                out = Array3::zeros((nb, ny, nx));
            }
            let b = &sp.b;
            out.axis_iter_mut(Axis(0))
                .into_par_iter()
                .enumerate()
                .for_each(|(j, mut o)| {
                    let z = z0 + j;
                    let mut p = vec![C32::default(); py * w];
                    for (c, &ws) in self.wslots.iter().enumerate() {
                        p[ws] = b[c * pz + z];
                    }
                    fft::fft_axis_raw(&mut p, [1, py, w], 1, Direction::Inverse);
                    let mut half = vec![C32::default(); ph];
                    let mut row = vec![0f32; px];
                    let mut scratch = c2r.make_scratch_vec();
                    for (y, mut line) in o.outer_iter_mut().enumerate() {
                        half[..w].copy_from_slice(&p[y * w..(y + 1) * w]);
                        half[w..].fill(C32::default());
                        // c2r needs a real DC (and Nyquist for even px), as irfft3 does.
                        half[0].im = 0.0;
                        if px.is_multiple_of(2) {
                            half[ph - 1].im = 0.0;
                        }
                        let _ = c2r.process_with_scratch(&mut half, &mut row, &mut scratch);
                        line.iter_mut()
                            .zip(&row[..nx])
                            .for_each(|(o, &v)| *o = v * scale);
                    }
                });
            emit(z0, out.view())?;
            job.inc(1);
        }
        job.finish();
        Ok(())
    }

    /// A whole solve of in-memory stacks (one per OTF, each of the data shape): band
    /// spectra, α by `rule`, the solution as one volume.
    pub fn solve(
        &self,
        data: &[ArrayView3<f32>],
        rule: Alpha,
        job: &Job,
    ) -> Result<(Array3<f32>, AlphaChoice)> {
        if data.len() != self.t.len() {
            return Err(ReconError::invalid(
                "stacks",
                data.len(),
                format!("{} OTFs were given: one stack per OTF", self.t.len()),
            ));
        }
        for (k, d) in data.iter().enumerate() {
            if d.shape() != self.data_shape {
                return Err(ReconError::ShapeMismatch {
                    context: format!("banded Tikhonov: stack {k}"),
                    expected: self.data_shape.to_vec(),
                    got: d.shape().to_vec(),
                });
            }
        }
        let mut fill = |zs: Range<usize>, bufs: &mut [Array3<f32>]| -> Result<()> {
            for (b, d) in bufs.iter_mut().zip(data) {
                b.assign(&d.slice(ndarray::s![zs.clone(), .., ..]));
            }
            Ok(())
        };
        let sp = self.spectra(&mut fill, job)?;
        let c = self.choose_alpha(&sp, rule)?;
        let [nz, ny, nx] = self.data_shape;
        let mut x = Array3::<f32>::zeros((nz, ny, nx));
        let mut put = |z0: usize, p: ArrayView3<f32>| -> Result<()> {
            place(x.view_mut(), z0, p);
            Ok(())
        };
        self.solve_spectra(sp, c.alpha, &mut put, job)?;
        Ok((x, c))
    }
}

/// The predicted peak (bytes) of a banded solve of a `data` field on the padded grid
/// `padded` with K = `k` stacks, before any OTF is built: the plan (K OTFs and Σ|T|² on the
/// band), K band spectra, and the plane batches of the forward and inverse passes, the band
/// counted on the padded grid's lattice (|q⊥| ≤ 2·NA/λ0, half spectrum).
pub fn predicted_bytes(data: [usize; 3], padded: &Grid, optics: &Optics, k: usize) -> u64 {
    let [pz, py, px] = padded.shape();
    let fc = 2.0 * optics.na() / optics.wavelength_um();
    let fx = padded.freq_x();
    let (mut columns, mut width) = (0, 1);
    for f in padded.freq_y() {
        let n = fx[..px / 2 + 1]
            .iter()
            .filter(|&&g| f * f + g * g <= fc * fc)
            .count();
        columns += n;
        width = width.max(n);
    }
    let k = k as u64;
    let band = (columns * pz) as u64;
    let batch = (PLANE_BATCH * (data[1] * data[2] * 4 + py * width * 8)) as u64;
    band * (8 * k + 4 + 8 * k) + k * batch
}

/// Copies `planes` into `dst` from plane `z0` on.
pub(crate) fn place(mut dst: ArrayViewMut3<f32>, z0: usize, planes: ArrayView3<f32>) {
    let n = planes.dim().0;
    dst.slice_mut(ndarray::s![z0..z0 + n, .., ..])
        .assign(&planes);
}
