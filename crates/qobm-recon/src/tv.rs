//! Total-variation regularised, sign-constrained deconvolution by ADMM.
//!
//! Minimises J(x) = ½ Σ_k ‖T_k x − d_k‖² / S_max + ½ r ‖x‖² + ½ m ‖G_σ ∗ x‖² +
//! λ · TV(x) subject to the sign constraint, on the padded grid with periodic boundaries (so
//! the data step is diagonal in Fourier space), where S_max = max Σ|T_k|² makes λ independent
//! of the OTF's scale. TV(x) = Σ_voxels |∇_w x| with forward differences weighted by
//! h_min/h_axis (voxel-size weighting: a gradient is measured per smallest voxel size; the z
//! weight can be scaled by [`TvOptions::z_weight`]), isotropic (Euclidean norm of
//! the three components) or anisotropic (sum of absolute values).
//!
//! Splitting: z₁ = ∇_w x, z₂ = x. Each iteration costs one real-to-complex forward and one
//! inverse 3D FFT (≈ 1 complex FFT), the diagonal Fourier step and two real-space passes
//! (row-wise neighbour indexing): the state is the pre-shrink v = (∇x + u₁, x + u₂), 4
//! floats per voxel, from which z = (shrink, Π)(v) and u = v − z are recomputed — the first
//! pass rebuilds z − u plane by plane for the divergence, the second updates v.

use ndarray::{Array3, ArrayView3};
use rayon::prelude::*;

use crate::tikhonov::{Alpha, Spectra, TikhonovPlan};
use crate::util::{half_weight, std_slice};
use crate::{ReconError, Result};
use qobm_core::fft;
use qobm_core::progress::Job;
use qobm_core::C32;

/// Sign constraint on the reconstructed quantity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum Constraint {
    /// x ≥ 0 (Δn ≥ 0 for a Δn OTF).
    #[default]
    NonNegative,
    /// x ≤ 0 (e.g. V ≤ 0 ⇔ Δn ≥ 0 for a V OTF).
    NonPositive,
    /// No constraint.
    None,
}

/// How [`tv`] fixes the plane means — the q⊥ = 0 line of the spectrum, one value per plane,
/// which an opposed-pair difference stack does not see (its OTF is 0 there) and which the
/// sign constraint otherwise lifts by the clipped noise (a positive floor in empty planes).
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum PlaneMeans {
    /// Only the ridge [`TvOptions::mean_ridge`] pulls the local means, and so each plane's
    /// mean, toward 0, at a rate ≈ m/(m + ρ) per iteration; nothing fixes them exactly.
    Ridge,
    /// A background region of known Δn: x = `dn` on the lateral padding outside the measured
    /// field and on a rim `rim_um` wide inside its lateral edges, in every plane (a constraint
    /// of the ADMM's x-copy, together with the sign constraint). This fixes each plane's
    /// offset through the region's values; it assumes the field's edge holds only medium.
    /// With no lateral padding and `rim_um` 0 the region is the field's outermost row and
    /// column.
    Background {
        /// Width of the rim inside the field's lateral edges (µm, ≥ 0).
        rim_um: f64,
        /// Known Δn (units of x) of the background region.
        dn: f64,
    },
    /// Every plane of the padded grid has mean 0 (tissue reconstructed relative to its mean
    /// per plane, exact): needs [`Constraint::None`], since a sign-constrained x of mean 0 is 0.
    ZeroMean,
}

impl Default for PlaneMeans {
    /// [`PlaneMeans::Background`] with Δn = 0 on the lateral padding (or the field's outer
    /// rows and columns without padding): chosen on the tuned bench scenes, where it lowers
    /// TV's error on all three against the ridge alone.
    fn default() -> Self {
        PlaneMeans::Background {
            rim_um: 0.0,
            dn: 0.0,
        }
    }
}

impl std::fmt::Display for PlaneMeans {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PlaneMeans::Ridge => write!(f, "ridge toward 0 (mean_ridge)"),
            PlaneMeans::Background { rim_um, dn } => write!(
                f,
                "background region of known dn = {dn} (lateral padding + {rim_um} um rim)"
            ),
            PlaneMeans::ZeroMean => write!(f, "zero mean per plane"),
        }
    }
}

/// Options of [`tv`].
#[derive(Debug, Clone)]
pub struct TvOptions {
    /// TV weight λ (the data term is normalised by max Σ|T|²; units of x). Default 6e-6 for
    /// a Δn target, set by hand once for the three bead scenes of `qobm bench recon`
    /// (multi-slice data, 20,000 e⁻ background): not an automatic choice. Larger λ: flatter,
    /// lower-contrast objects; smaller: noisier and more axially compressed.
    pub lambda: f64,
    /// ADMM penalty ρ (same normalisation), default 0.01 (converges ≈ 3× faster than 0.1
    /// on the bench scenes); 0 = 10·λ / rms|∇x| of the warm start.
    pub rho: f64,
    /// Iteration cap. Default 20: on the bench beads core Δn and FWHM_z settle by then (they
    /// move by ≤ 3 points of % and ≤ 0.05 up to 150 iterations) while the relative RMSE
    /// keeps falling slowly (0.301 → 0.270 → 0.222 at 20, 30, 150 on the 3 µm bead) at 5–7×
    /// the cost; raise it when the whole volume matters more than the objects' values.
    pub max_iter: usize,
    /// Stop when ‖x_{k+1} − x_k‖ / ‖x_k‖ < `tol` (default 5e-3; ≈ 1e-2 after 20 iterations
    /// on the bench beads).
    pub tol: f64,
    /// Isotropic (true) or anisotropic TV.
    pub isotropic: bool,
    /// Sign constraint (default x ≥ 0).
    pub constraint: Constraint,
    /// Voxel size `[dz, dy, dx]` in µm (for the gradient weights).
    pub voxel_um: [f64; 3],
    /// α of the Tikhonov warm start.
    pub warm_alpha: Alpha,
    /// Ridge weight r of ½ r ‖x‖² in the objective (same normalisation as the data term, so
    /// comparable to a relative Tikhonov α). The data term of a difference stack does not
    /// see the mean of x (T(0) = 0), and neither does TV: without a ridge the sign
    /// constraint lifts the background by the clipped noise (on the 6 µm bench bead: a
    /// background of +3e-4, 6 % of its Δn, and a projected path +9.8 % with r = 0; −1.0 %
    /// with r = 1e-4; λ = 1e-5, 200 iterations). It acts on the mean
    /// at a rate ≈ r/(r + ρ) per iteration, so within the default 20 iterations only partly.
    /// Default 5e-5.
    pub ridge: f64,
    /// Multiplier of the z-gradient weight h_min/dz (default 1: TV measured per µm along
    /// every axis). The data leave the missing cone free, and for a fixed projected path TV
    /// is lowest for an axially *stretched* object (its top and bottom faces shrink as the
    /// height grows, the sides do not change), so the z weight sets the axial spread: on the
    /// 3 µm bench bead (40 planes, λ 6e-6, 20 it, before the plane-mean ridge and
    /// over-relaxation) z weights 3.3 / 1 / 0.4 / 0.13 give core
    /// Δn −22 / −7 / +4 / +10 % and FWHM_z/true 1.29 / 1.05 / 0.91 / 0.83. The weight that
    /// lands a bead's core on truth depends on the stack depth and the bead (BENCHMARKS "TV z
    /// weight"), so it is a knob, not a calibration.
    pub z_weight: f64,
    /// Weight m of ½ m ‖G_σ ∗ x‖², a ridge on the local lateral means of x: G_σ is a
    /// normalised lateral Gaussian of σ = [`TvOptions::mean_ridge_um`], so the ridge acts
    /// on the lowest lateral frequencies only (symbol m·exp(−4π²σ²|q⊥|²), m at q⊥ = 0, the
    /// line a difference stack's OTF is zero on and TV does not see either). Without it the
    /// sign constraint lifts every plane by its clipped noise and the projected path of a
    /// bead grows with the number of empty planes; it leaves the frequencies the data see
    /// well alone. Default 1e-3: it acts at a rate ≈ m/(m + ρ) per iteration (9 % at
    /// ρ = 0.01). On the bench beads (20 it, plain ADMM, as a plane-mean ridge) it takes
    /// TV's projected-path error from +6.1 / +7.7 / +11.3 % to +0.7 / −0.5 / +3.0 % on 40
    /// planes, from +8.4 / +12.5 / +26.5 % to +3.4 / +3.8 / +10.6 % on 64, lowers the RMSE in
    /// all six cases and moves core Δn by ≤ 3.5 points; 1e-2 also pulls down the beads' own
    /// means (6 µm core −25 %). It applies under every [`PlaneMeans`] rule; with
    /// [`PlaneMeans::Ridge`] it is the only thing acting on the plane means.
    pub mean_ridge: f64,
    /// σ (µm) of the lateral Gaussian window whose means [`TvOptions::mean_ridge`] pulls
    /// toward 0; `f64::INFINITY`: the whole plane of the padded grid (½ m Σ_z N⊥ mean_z²).
    /// A finite window makes the objective local: it does not depend on the field's size or
    /// its lateral padding, so a tile of the field solves the field's objective (a plane
    /// mean is a sum over the whole field, which no tile holds). Default 5 µm: the window's
    /// area 4πσ² (314 µm²) is that of the padded plane of the bench scenes the weight was
    /// set on (96² voxels of 0.12 µm, padded to 150²: 324 µm²), so there the two forms pull
    /// alike (the window's symbol at the first non-zero frequency of that grid is 0.05). On
    /// a wider field a plane-mean ridge weakens as 1 / the padded area; this one does not.
    pub mean_ridge_um: f64,
    /// Over-relaxation α of the z- and u-updates (∇x and x replaced by α·(∇x, x) +
    /// (1 − α)·z of the previous iteration; Eckstein–Bertsekas), in (0, 2); 1 is plain ADMM.
    /// Default 1.5: on the six bench scenes (3 beads × 40 and 64 planes, λ 6e-6, 20 it) it
    /// lowers the objective reached in every case, and the rel. RMSE from 0.328 / 0.280 /
    /// 0.464 to 0.301 / 0.254 / 0.446 (40 planes) and from 0.436 / 0.359 / 0.526 to 0.405 /
    /// 0.330 / 0.513 (64). The first iteration is not relaxed.
    pub relax: f64,
    /// How the plane means, which the data do not see, are fixed (see [`PlaneMeans`]);
    /// logged and returned in [`TvResult::plane_means`].
    pub plane_means: PlaneMeans,
    /// Where the plan's data grid lies in the measured field ([`FieldWindow`]; `None`: it
    /// is the whole field). [`PlaneMeans::Background`] pins only voxels outside the field:
    /// a tile's lateral padding and overlap inside the field are sample, not medium.
    pub window: Option<FieldWindow>,
    /// The data term's normalisation S (|T|² units; `None`: the plan's own
    /// [`TikhonovPlan::s_max`]). λ, ρ, the ridges and the data term are all relative to S,
    /// and a plan's max Σ|T|² depends on its grid's frequency lattice: tiles pass the
    /// field's (the probe's) S so every tile solves the same objective.
    pub data_scale: Option<f64>,
}

/// The place of a solve's data grid in the measured field (lateral voxels): data voxel
/// `[y, x]` of the plan is field voxel `origin + [y, x]`. The plan's lateral padding beyond
/// its data is periodic: its first half continues the data past their last row (column),
/// its second half precedes their first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldWindow {
    /// Field voxel `[y, x]` of the plan's data voxel `[0, 0]` (negative at the field's edges).
    pub origin: [i64; 2],
    /// The field's lateral size `[ny, nx]` (voxels).
    pub field: [usize; 2],
    /// The period `[py, px]` (≥ the field) the plan's data were read with, when they were
    /// (the field repeated with a gap of zeros after each copy, as on the untiled solve's
    /// periodic padded grid: the gaps are outside the field); `None`: the field once.
    pub period: Option<[usize; 2]>,
}

impl FieldWindow {
    /// Field coordinate along `axis` (0: y, 1: x) of padded-grid index `i` of a plan with
    /// `n` data and `p` padded voxels on that axis.
    fn field_coord(&self, axis: usize, i: usize, n: usize, p: usize) -> i64 {
        let off = if i < n + (p - n) / 2 {
            i as i64
        } else {
            i as i64 - p as i64
        };
        let c = self.origin[axis] + off;
        match self.period {
            Some(p) if p[axis] > 0 => c.rem_euclid(p[axis] as i64),
            _ => c,
        }
    }
}

impl Default for TvOptions {
    fn default() -> Self {
        TvOptions {
            lambda: 6e-6,
            rho: 0.01,
            max_iter: 20,
            tol: 5e-3,
            isotropic: true,
            constraint: Constraint::NonNegative,
            voxel_um: [1.0, 1.0, 1.0],
            warm_alpha: Alpha::Gcv,
            ridge: 5e-5,
            z_weight: 1.0,
            mean_ridge: 1e-3,
            mean_ridge_um: 5.0,
            relax: 1.5,
            plane_means: PlaneMeans::default(),
            window: None,
            data_scale: None,
        }
    }
}

/// Outcome of [`tv`].
#[derive(Debug, Clone)]
pub struct TvResult {
    /// The reconstruction, cropped to the data shape.
    pub x: Array3<f32>,
    /// The Tikhonov warm start (cropped), for comparison.
    pub warm: Array3<f32>,
    /// α of the warm start.
    pub warm_alpha: f64,
    /// Iterations run.
    pub iterations: usize,
    /// Whether the relative-change tolerance was reached before `max_iter`.
    pub converged: bool,
    /// Objective J(x_k) after each iteration.
    pub objective: Vec<f64>,
    /// ‖x_{k+1} − x_k‖ / ‖x_k‖ after each iteration.
    pub rel_change: Vec<f64>,
    /// The ρ used.
    pub rho: f64,
    /// How the plane means were fixed (as in the options), for provenance.
    pub plane_means: PlaneMeans,
}

/// TV-ADMM deconvolution (see the module docs), warm-started from Tikhonov with
/// `opts.warm_alpha`, stopping when the relative change drops below `opts.tol`.
/// Logs the objective per iteration (tracing, debug level), reports progress per
/// iteration and honours cancellation. Allocates ≈ 37 bytes per padded voxel beyond the plan
/// and the data (peak RSS, `qobm bench tikhonov --tv` at 64×512×512).
pub fn tv(
    plan: &TikhonovPlan,
    data: &[ArrayView3<f32>],
    opts: &TvOptions,
    job: &Job,
) -> Result<TvResult> {
    for (field, v, reason) in [
        ("lambda", opts.lambda, "must be finite and >= 0"),
        ("rho", opts.rho, "must be finite and >= 0 (0 = automatic)"),
        ("tol", opts.tol, "must be finite and >= 0"),
        ("ridge", opts.ridge, "must be finite and >= 0"),
        ("mean_ridge", opts.mean_ridge, "must be finite and >= 0"),
        ("z_weight", opts.z_weight, "must be finite and >= 0"),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(ReconError::invalid(field, v, reason));
        }
    }
    if opts.mean_ridge_um.is_nan() || opts.mean_ridge_um <= 0.0 {
        return Err(ReconError::invalid(
            "mean_ridge_um",
            opts.mean_ridge_um,
            "must be > 0 µm (inf: the whole plane)",
        ));
    }
    if let Some(sc) = opts.data_scale.filter(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(ReconError::invalid(
            "data_scale",
            sc,
            "must be finite and > 0 (|T|² units)",
        ));
    }
    if !(opts.relax.is_finite() && opts.relax > 0.0 && opts.relax < 2.0) {
        return Err(ReconError::invalid(
            "relax",
            opts.relax,
            "must be in (0, 2) (1 = no over-relaxation)",
        ));
    }
    if opts.voxel_um.iter().any(|h| !(h.is_finite() && *h > 0.0)) {
        return Err(ReconError::invalid(
            "voxel_um",
            format!("{:?}", opts.voxel_um),
            "must be finite and > 0",
        ));
    }
    match opts.plane_means {
        PlaneMeans::Background { rim_um, dn } => {
            if !(rim_um.is_finite() && rim_um >= 0.0) {
                return Err(ReconError::invalid(
                    "plane_means.rim_um",
                    rim_um,
                    "must be finite and >= 0 µm",
                ));
            }
            if !dn.is_finite() {
                return Err(ReconError::invalid("plane_means.dn", dn, "must be finite"));
            }
        }
        PlaneMeans::ZeroMean if opts.constraint != Constraint::None => {
            return Err(ReconError::invalid(
                "plane_means",
                "zero mean",
                "needs constraint None (a sign-constrained volume of mean 0 is 0)",
            ));
        }
        _ => {}
    }
    tracing::info!(plane_means = %opts.plane_means, "tv: how the plane means (unseen by the data) are fixed");
    job.start("tv", opts.max_iter as u64 + 1);
    let sp = plan.spectra(data, job)?;
    let choice = plan.choose_alpha(&sp, opts.warm_alpha)?;
    let x0 = plan.solve_padded(&sp, choice.alpha);
    job.inc(1);
    let warm = fft::crop(x0.view(), plan.data_shape());
    let r = admm(plan, &sp, x0, opts, job)?;
    job.finish();
    Ok(TvResult {
        x: fft::crop(r.0.view(), plan.data_shape()),
        warm,
        warm_alpha: choice.alpha,
        iterations: r.1.len(),
        converged: r.3,
        objective: r.1,
        rel_change: r.2,
        rho: r.4,
        plane_means: opts.plane_means,
    })
}

type AdmmOut = (Array3<f32>, Vec<f64>, Vec<f64>, bool, f64);

fn admm(
    plan: &TikhonovPlan,
    sp: &Spectra,
    x: Array3<f32>,
    opts: &TvOptions,
    job: &Job,
) -> Result<AdmmOut> {
    let [pz, py, px] = plan.pad_shape();
    let ph = px / 2 + 1;
    let n = pz * py * px;
    let plane = py * px;
    let hmin = opts.voxel_um.iter().cloned().fold(f64::INFINITY, f64::min);
    let w = [
        opts.z_weight * hmin / opts.voxel_um[0],
        hmin / opts.voxel_um[1],
        hmin / opts.voxel_um[2],
    ];
    let smax = opts.data_scale.unwrap_or_else(|| plan.s_max());
    let lam = opts.lambda;
    // Automatic ρ: scale of the gradient of the warm start (so λ/ρ is a fraction of it).
    let rho = if opts.rho > 0.0 {
        opts.rho
    } else {
        let g = grad_rms(&x, w);
        if g > 0.0 {
            (10.0 * lam / g).clamp(1e-6, 1e3)
        } else {
            1e-2
        }
    };
    let (rho1, rho2) = (rho, rho);
    let (ridge, mean_ridge) = (opts.ridge, opts.mean_ridge);
    // Fourier symbol of ∇_wᵀ∇_w: Σ_a w_a² · 4 sin²(π k_a / N_a).
    let sym = |nn: usize, wa: f64| -> Vec<f64> {
        (0..nn)
            .map(|k| 4.0 * wa * wa * (std::f64::consts::PI * k as f64 / nn as f64).sin().powi(2))
            .collect()
    };
    let (lz, ly, lx) = (sym(pz, w[0]), sym(py, w[1]), sym(px, w[2]));
    let (gy, gx) = (
        mean_window(py, opts.voxel_um[1], opts.mean_ridge_um),
        mean_window(px, opts.voxel_um[2], opts.mean_ridge_um),
    );
    // State per voxel, 4 floats: the pre-shrink values v = (∇x + u₁ (3), x + u₂) of the last
    // step 3. z = (shrink(v₁..₃), Π(v₄)) and u = v − z follow from it, so z and u are
    // recomputed where needed instead of stored (16 instead of 32 bytes per voxel, the same
    // f32 operations, so the same iterates). Before the first step 3 the state is the start
    // z₁ = ∇x₀, z₂ = Π(x₀), u = 0, which step 1 and step 3 build from x₀ themselves.
    let sh = [pz, py, px];
    let wf = w.map(|v| v as f32);
    let tau = (lam / rho1) as f32;
    let relax = opts.relax as f32;
    // The x-copy z₂'s constraint set: the sign constraint, and x = bg_dn on the background
    // region of `PlaneMeans::Background` (one lateral mask shared by every plane).
    let (bg, bg_dn) = background_mask(plan, opts);
    let zero_mean = opts.plane_means == PlaneMeans::ZeroMean;
    let pj = |j: usize, v: f32| -> f32 {
        if bg.get(j).copied().unwrap_or(false) {
            bg_dn
        } else {
            project(v, opts.constraint)
        }
    };
    let mut state = vec![0f32; 4 * n];
    // Step 1 works on one block of consecutive planes per thread, each with two plane buffers
    // of z − u allocated once here.
    let block = pz.div_ceil(rayon::current_num_threads().max(1));
    let mut zbuf: Vec<(Vec<f32>, Vec<f32>)> = (0..pz.div_ceil(block))
        .map(|_| (vec![0f32; 4 * plane], vec![0f32; 4 * plane]))
        .collect();
    // `r` (step 1's right-hand side) is free once transformed: it then keeps x_k while the
    // inverse transform writes x_{k+1}, so no separate copy of the previous iterate.
    let mut r = Array3::<f32>::zeros((pz, py, px));
    let mut spec = Array3::<C32>::zeros((pz, py, ph));
    let ss = plan.s().as_slice().unwrap_or(&[]);
    // The x-step's denominator S/S_max + r (+ m on q⊥ = 0) + ρ₁|∇̂|² + ρ₂ does not change
    // between iterations.
    let hplane = py * ph;
    let inv_smax = (1.0 / smax) as f32;
    let mut inv_den = vec![0f32; pz * hplane];
    inv_den
        .par_chunks_mut(hplane)
        .enumerate()
        .for_each(|(iz, p)| {
            for iy in 0..py {
                for ix in 0..ph {
                    let i = iz * hplane + iy * ph + ix;
                    let m = mean_ridge * gy[iy] * gx[ix];
                    let den =
                        ss[i] as f64 / smax + ridge + m + rho1 * (lz[iz] + ly[iy] + lx[ix]) + rho2;
                    // zero mean per plane: the q⊥ = 0 line of x is 0 after every x-step
                    p[iy * ph + ix] = if zero_mean && iy == 0 && ix == 0 {
                        0.0
                    } else {
                        (1.0 / den) as f32
                    };
                }
            }
        });
    let mut objective = Vec::new();
    let mut rel = Vec::new();
    let mut converged = false;
    let mut x = x;
    for it in 0..opts.max_iter {
        job.check()?;
        // 1. r = ρ₁ ∇ᵀ(z₁ − u₁) + ρ₂ (z₂ − u₂), with z − u rebuilt plane by plane into the
        //    buffers of a block of consecutive planes (plane z's becomes plane z + 1's "previous")
        {
            let first = it == 0;
            let (st, x0): (&[f32], &[f32]) = (&state, x.as_slice().unwrap_or(&[]));
            let (r1, r2) = (rho1 as f32, rho2 as f32);
            let fill = |zp: usize, q: &mut [f32]| {
                if first {
                    for_grad_plane(x0, zp, sh, wf, |j, g, _| {
                        q[4 * j..4 * j + 3].copy_from_slice(&g);
                        q[4 * j + 3] = pj(j, x0[zp * plane + j]);
                    });
                } else {
                    let vs = &st[4 * zp * plane..4 * (zp + 1) * plane];
                    for (j, (qv, v)) in q.chunks_exact_mut(4).zip(vs.chunks_exact(4)).enumerate() {
                        let (zz, z2) =
                            (shrink([v[0], v[1], v[2]], tau, opts.isotropic), pj(j, v[3]));
                        for a in 0..3 {
                            let u = v[a] - zz[a];
                            qv[a] = zz[a] - u;
                        }
                        let u3 = v[3] - z2;
                        qv[3] = z2 - u3;
                    }
                }
            };
            std_slice(&mut r)
                .par_chunks_mut(block * plane)
                .zip(zbuf.par_iter_mut())
                .enumerate()
                .for_each(|(b, (rb, (cur, prev)))| {
                    let z0 = b * block;
                    fill((z0 + pz - 1) % pz, prev);
                    for (k, rp) in rb.chunks_mut(plane).enumerate() {
                        fill(z0 + k, cur);
                        div_plane(cur, prev, [py, px], wf, |j, div, pos| {
                            rp[j] = r1 * div + r2 * pos
                        });
                        std::mem::swap(cur, prev);
                    }
                });
        }
        // 2. data step, diagonal in Fourier space (one z plane of the half-spectrum per task)
        let bs = sp.b.as_slice().unwrap_or(&[]);
        fft::rfft3_into(r.view(), &mut spec);
        let parts: Vec<[f64; 2]> = std_slice(&mut spec)
            .par_chunks_mut(hplane)
            .enumerate()
            .map(|(iz, sp_plane)| {
                let mut acc = [0f64; 2];
                let o = iz * hplane;
                for (iy, rowv) in sp_plane.chunks_mut(ph).enumerate() {
                    let mut rs = [0f32; 2];
                    for (ix, v) in rowv.iter_mut().enumerate() {
                        let i = o + iy * ph + ix;
                        let b = bs[i] * inv_smax;
                        let xv = (b + *v) * inv_den[i];
                        *v = xv;
                        // ½‖Tx − d‖²/S_max in Fourier space: S|X|² − 2 Re(X b*) (+ ‖d‖², added
                        // below), and ‖G ∗ x‖² = Σ |Ĝ|²|X|²; f32 per row, f64 across rows
                        let hw = half_weight(ix, px) as f32;
                        let p2 = xv.norm_sqr();
                        rs[0] += hw * (ss[i] * inv_smax * p2 - 2.0 * (xv.re * b.re + xv.im * b.im));
                        rs[1] += hw * gy[iy] as f32 * gx[ix] as f32 * p2;
                    }
                    acc[0] += rs[0] as f64;
                    acc[1] += rs[1] as f64;
                }
                acc
            })
            .collect();
        let sum2 = |a: usize| parts.iter().map(|p| p[a]).sum::<f64>();
        let data_term = 0.5 * (sum2(0) + sp.energy / smax) / n as f64;
        let mean_term = 0.5 * mean_ridge * sum2(1) / n as f64;
        std::mem::swap(&mut x, &mut r);
        fft::irfft3_into(&mut spec, &mut x);
        let xs: &[f32] = x.as_slice().unwrap_or(&[]);
        let xp: &[f32] = r.as_slice().unwrap_or(&[]);
        // 3. v = (∇x + u₁, x + u₂) with u from the previous v (the z-update and the dual
        //    update of scaled ADMM, z and u implied by v), TV(x), change
        let first = it == 0;
        let parts: Vec<[f64; 4]> = state
            .par_chunks_mut(4 * plane)
            .enumerate()
            .map(|(z, vp)| {
                // f32 sums per row, f64 across rows (deterministic: fixed order)
                let mut acc = [0f64; 4];
                let mut row = [0f32; 4];
                for_grad_plane(xs, z, sh, wf, |j, g, last| {
                    let i = z * plane + j;
                    let v = &mut vp[4 * j..4 * j + 4];
                    row[0] += if opts.isotropic {
                        (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt()
                    } else {
                        g[0].abs() + g[1].abs() + g[2].abs()
                    };
                    // u = v − z of the previous step 3 (0 at the start)
                    if first {
                        v[..3].copy_from_slice(&g);
                        v[3] = xs[i];
                    } else {
                        let zz = shrink([v[0], v[1], v[2]], tau, opts.isotropic);
                        let z2 = pj(j, v[3]);
                        let u = [v[0] - zz[0], v[1] - zz[1], v[2] - zz[2], v[3] - z2];
                        if relax == 1.0 {
                            for a in 0..3 {
                                v[a] = g[a] + u[a];
                            }
                            v[3] = xs[i] + u[3];
                        } else {
                            for a in 0..3 {
                                v[a] = relax * g[a] + (1.0 - relax) * zz[a] + u[a];
                            }
                            v[3] = relax * xs[i] + (1.0 - relax) * z2 + u[3];
                        }
                    }
                    let d = xs[i] - xp[i];
                    row[1] += d * d;
                    row[2] += xp[i] * xp[i];
                    row[3] += xs[i] * xs[i];
                    if last {
                        for a in 0..4 {
                            acc[a] += row[a] as f64;
                        }
                        row = [0.0; 4];
                    }
                });
                acc
            })
            .collect();
        let mut tot = [0f64; 4];
        for p in &parts {
            for a in 0..4 {
                tot[a] += p[a];
            }
        }
        let obj = data_term + mean_term + 0.5 * ridge * tot[3] + lam * tot[0];
        let change = if tot[2] > 0.0 {
            (tot[1] / tot[2]).sqrt()
        } else {
            tot[1].sqrt()
        };
        tracing::debug!(
            iteration = it + 1,
            objective = obj,
            data = data_term,
            tv = tot[0],
            rel_change = change,
            "tv-admm"
        );
        objective.push(obj);
        rel.push(change);
        job.inc(1);
        if change < opts.tol {
            converged = true;
            break;
        }
    }
    // Return the feasible iterate z₂ = Π(x + u₂) projected once more onto the constraint.
    std_slice(&mut x).par_chunks_mut(plane).for_each(|p| {
        for (j, v) in p.iter_mut().enumerate() {
            *v = pj(j, *v);
        }
    });
    tracing::info!(
        iterations = objective.len(),
        converged,
        rho,
        objective = objective.last().copied().unwrap_or(f64::NAN),
        "tv-admm finished"
    );
    Ok((x, objective, rel, converged, rho))
}

/// The lateral background mask (`[py·px]`, row-major; empty unless
/// [`PlaneMeans::Background`]) and its Δn: every padded-grid voxel outside the measured field
/// ([`TvOptions::window`]; without one the plan's data are the field, so that is the lateral
/// padding) plus a rim of `rim_um` inside the field's edges; or, when that is empty and the
/// data are the whole field, the field's outermost row and column. A tile inside the field
/// has an empty mask (its padding is sample, not medium).
fn background_mask(plan: &TikhonovPlan, opts: &TvOptions) -> (Vec<bool>, f32) {
    let [_, ny, nx] = plan.data_shape();
    let [_, py, px] = plan.pad_shape();
    lateral_background([ny, nx], [py, px], opts)
}

/// [`background_mask`] for lateral data size `[ny, nx]` on a padded plane `[py, px]`.
fn lateral_background(data: [usize; 2], padded: [usize; 2], opts: &TvOptions) -> (Vec<bool>, f32) {
    let PlaneMeans::Background { rim_um, dn } = opts.plane_means else {
        return (Vec::new(), 0.0);
    };
    let ([ny, nx], [py, px]) = (data, padded);
    let win = opts.window.unwrap_or(FieldWindow {
        origin: [0, 0],
        field: [ny, nx],
        period: None,
    });
    let ry = (rim_um / opts.voxel_um[1]).round() as i64;
    let rx = (rim_um / opts.voxel_um[2]).round() as i64;
    let (fy, fx) = (win.field[0] as i64, win.field[1] as i64);
    let outside_y: Vec<bool> = (0..py)
        .map(|y| {
            let c = win.field_coord(0, y, ny, py);
            c < ry || c + ry >= fy
        })
        .collect();
    let outside_x: Vec<bool> = (0..px)
        .map(|x| {
            let c = win.field_coord(1, x, nx, px);
            c < rx || c + rx >= fx
        })
        .collect();
    let mut m = vec![false; py * px];
    let mut count = 0usize;
    for y in 0..py {
        for x in 0..px {
            let out = outside_y[y] || outside_x[x];
            m[y * px + x] = out;
            count += out as usize;
        }
    }
    if count == 0 && opts.window.is_none() {
        // no lateral padding and no rim: the outermost row and column of the field
        for y in 0..py {
            for x in 0..px {
                m[y * px + x] = y == 0 || x == 0 || y + 1 == py || x + 1 == px;
            }
        }
    }
    (m, dn as f32)
}

/// |Ĝ(q)|² of the mean ridge's lateral window on one axis of `n` padded voxels of `h` µm,
/// in FFT order: exp(−4π²σ²q²) with σ = `sigma_um`, or for σ = ∞ (the plane mean) 1 at
/// q = 0 and 0 elsewhere. The 2D window is the product of the two axes'.
fn mean_window(n: usize, h: f64, sigma_um: f64) -> Vec<f64> {
    (0..n)
        .map(|k| {
            if sigma_um.is_finite() {
                let q = if k <= n / 2 {
                    k as f64
                } else {
                    k as f64 - n as f64
                } / (n as f64 * h);
                (-4.0 * (std::f64::consts::PI * sigma_um * q).powi(2)).exp()
            } else {
                (k == 0) as u8 as f64
            }
        })
        .collect()
}

#[inline]
fn project(v: f32, c: Constraint) -> f32 {
    match c {
        Constraint::NonNegative => v.max(0.0),
        Constraint::NonPositive => v.min(0.0),
        Constraint::None => v,
    }
}

#[inline]
fn shrink(v: [f32; 3], tau: f32, iso: bool) -> [f32; 3] {
    if iso {
        let m = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if m <= tau {
            [0.0; 3]
        } else {
            let f = 1.0 - tau / m;
            [v[0] * f, v[1] * f, v[2] * f]
        }
    } else {
        v.map(|c| c.signum() * (c.abs() - tau).max(0.0))
    }
}

/// Calls `f(j, [g_z, g_y, g_x], last)` for every voxel `j` (flat index within the plane) of
/// plane `z`: the weighted forward differences w_a (x[i + e_a] − x[i]), periodic; `last` is
/// true at the end of each row.
#[inline]
fn for_grad_plane(
    x: &[f32],
    z: usize,
    [nz, ny, nx]: [usize; 3],
    w: [f32; 3],
    mut f: impl FnMut(usize, [f32; 3], bool),
) {
    let plane = ny * nx;
    let (o, oz) = (z * plane, ((z + 1) % nz) * plane);
    for y in 0..ny {
        let (r, ry, rz) = (o + y * nx, o + ((y + 1) % ny) * nx, oz + y * nx);
        for xi in 0..nx {
            let v = x[r + xi];
            let last = xi + 1 == nx;
            let xn = if last { 0 } else { xi + 1 };
            f(
                y * nx + xi,
                [
                    w[0] * (x[rz + xi] - v),
                    w[1] * (x[ry + xi] - v),
                    w[2] * (x[r + xn] - v),
                ],
                last,
            );
        }
    }
}

/// Calls `f(j, div, pos)` for every voxel `j` of a plane with div = ∇_wᵀ(z₁ − u₁) =
/// Σ_a w_a (g_a[i − e_a] − g_a[i]) and pos = z₂ − u₂, from the plane's z − u (`cur`, 4
/// floats per voxel) and the previous plane's (`prev`, periodic), `[ny, nx]` per plane.
#[inline]
fn div_plane(
    cur: &[f32],
    prev: &[f32],
    [ny, nx]: [usize; 2],
    w: [f32; 3],
    mut f: impl FnMut(usize, f32, f32),
) {
    for y in 0..ny {
        let (r, rym) = (y * nx, ((y + ny - 1) % ny) * nx);
        for xi in 0..nx {
            let i = r + xi;
            let xm = if xi == 0 { nx - 1 } else { xi - 1 };
            let div = w[0] * (prev[4 * i] - cur[4 * i])
                + w[1] * (cur[4 * (rym + xi) + 1] - cur[4 * i + 1])
                + w[2] * (cur[4 * (r + xm) + 2] - cur[4 * i + 2]);
            f(i, div, cur[4 * i + 3]);
        }
    }
}

fn grad_rms(x: &Array3<f32>, w: [f64; 3]) -> f64 {
    let s = x.shape();
    let sh = [s[0], s[1], s[2]];
    let Some(xs) = x.as_slice() else { return 0.0 };
    let wf = w.map(|v| v as f32);
    let parts: Vec<f64> = (0..sh[0])
        .into_par_iter()
        .map(|z| {
            let mut acc = 0f64;
            for_grad_plane(xs, z, sh, wf, |_, g, _| {
                acc += (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]) as f64;
            });
            acc
        })
        .collect();
    (parts.iter().sum::<f64>() / xs.len() as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_background_is_the_padding_outside_the_field_only() {
        let o = TvOptions::default();
        // the whole field (no window): the padding beyond 6 × 5 data on an 8 × 8 plane
        let (m, _) = lateral_background([6, 5], [8, 8], &o);
        for y in 0..8 {
            for x in 0..8 {
                assert_eq!(m[y * 8 + x], y >= 6 || x >= 5, "{y} {x}");
            }
        }
        // a tile inside a 100 × 100 field: its padding is field, nothing is pinned
        let inside = TvOptions {
            window: Some(FieldWindow {
                origin: [40, 40],
                field: [100, 100],
                period: None,
            }),
            ..o.clone()
        };
        let (m, _) = lateral_background([6, 5], [8, 8], &inside);
        assert!(m.iter().all(|&b| !b));
        // a tile whose data start 2 voxels before the field's first row and end 1 voxel
        // past its last column: data rows 0, 1, padding row 7 (it precedes the data: field
        // row −3), data column 4 (field column 100) and padding column 5 (it continues the
        // data: 101) are outside; padding columns 6, 7 precede the data (94, 95), in the field
        let edge = TvOptions {
            window: Some(FieldWindow {
                origin: [-2, 96],
                field: [100, 100],
                period: None,
            }),
            ..o.clone()
        };
        let (m, _) = lateral_background([6, 5], [8, 8], &edge);
        for y in 0..8 {
            for x in 0..8 {
                let want = y < 2 || y == 7 || x == 4 || x == 5;
                assert_eq!(m[y * 8 + x], want, "{y} {x}");
            }
        }
        // the field read with period 104 (a gap of 4 after each copy): data rows 0..6 are
        // field rows −6..0, i.e. 98, 99 (field), 100..103 (the gap); padding row 6 continues
        // (0) and row 7 precedes (−7: 97); padding columns 6, 7 precede column 0 (−2, −1:
        // 102, 103, the gap)
        let periodic = TvOptions {
            window: Some(FieldWindow {
                origin: [-6, 0],
                field: [100, 100],
                period: Some([104, 104]),
            }),
            ..o
        };
        let (m, _) = lateral_background([6, 5], [8, 8], &periodic);
        for y in 0..8 {
            for x in 0..8 {
                let want = (2..6).contains(&y) || x >= 6;
                assert_eq!(m[y * 8 + x], want, "{y} {x}");
            }
        }
    }

    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// Seeded uniform values in [−1, 1).
    fn pattern(n: usize, seed: u64) -> Vec<f32> {
        let mut r = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n).map(|_| r.gen_range(-1.0f32..1.0)).collect()
    }

    fn grad_and_div(x: &[f32], q: &[f32], sh: [usize; 3], w: [f32; 3]) -> (Vec<f32>, Vec<f32>) {
        let plane = sh[1] * sh[2];
        let mut g = vec![0f32; 3 * x.len()];
        let mut d = vec![0f32; x.len()];
        for z in 0..sh[0] {
            for_grad_plane(x, z, sh, w, |j, gv, _| {
                g[3 * (z * plane + j)..3 * (z * plane + j) + 3].copy_from_slice(&gv)
            });
            let prev = ((z + sh[0] - 1) % sh[0]) * plane;
            div_plane(
                &q[4 * z * plane..4 * (z + 1) * plane],
                &q[4 * prev..4 * (prev + plane)],
                [sh[1], sh[2]],
                w,
                |j, dv, _| d[z * plane + j] = dv,
            );
        }
        (g, d)
    }

    /// The divergence pass is the exact adjoint of the gradient pass (⟨∇x, q⟩ = ⟨x, ∇ᵀq⟩),
    /// periodic, on prime and degenerate shapes.
    #[test]
    fn divergence_is_the_adjoint_of_the_gradient() {
        for sh in [[5, 7, 11], [1, 1, 3], [2, 3, 1], [3, 1, 1], [13, 2, 5]] {
            let n = sh[0] * sh[1] * sh[2];
            let w = [0.3, 1.0, 0.7];
            let x = pattern(n, 1);
            let q4 = pattern(4 * n, 2);
            let (g, d) = grad_and_div(&x, &q4, sh, w);
            let lhs: f64 = (0..n)
                .map(|i| {
                    (0..3)
                        .map(|a| g[3 * i + a] as f64 * q4[4 * i + a] as f64)
                        .sum::<f64>()
                })
                .sum();
            let rhs: f64 = (0..n).map(|i| x[i] as f64 * d[i] as f64).sum();
            assert!(
                (lhs - rhs).abs() <= 1e-5 * (lhs.abs() + rhs.abs() + 1.0),
                "{sh:?}: <grad x, q> = {lhs}, <x, div q> = {rhs}"
            );
        }
    }

    /// ∇ᵀ∇ applied in real space equals the Fourier symbol the x-step divides by,
    /// Σ_a w_a² 4 sin²(π k_a / N_a) (checked against a direct DFT on a prime shape).
    #[test]
    fn laplacian_symbol_matches_the_real_space_operator() {
        let sh = [3, 5, 7];
        let n = 105;
        let w = [0.3f32, 1.0, 0.7];
        let x = pattern(n, 3);
        let (g, _) = grad_and_div(&x, &vec![0.0; 4 * n], sh, w);
        let mut q4 = vec![0f32; 4 * n];
        for i in 0..n {
            q4[4 * i..4 * i + 3].copy_from_slice(&g[3 * i..3 * i + 3]);
        }
        let (_, lap) = grad_and_div(&x, &q4, sh, w);
        // direct DFT of x and of ∇ᵀ∇x (f64)
        let dft = |v: &[f32], k: [usize; 3]| {
            let (mut re, mut im) = (0f64, 0f64);
            for z in 0..3 {
                for y in 0..5 {
                    for xx in 0..7 {
                        let ph = -2.0 * std::f64::consts::PI * (k[0] * z) as f64 / 3.0
                            - 2.0 * std::f64::consts::PI * (k[1] * y) as f64 / 5.0
                            - 2.0 * std::f64::consts::PI * (k[2] * xx) as f64 / 7.0;
                        let a = v[(z * 5 + y) * 7 + xx] as f64;
                        re += a * ph.cos();
                        im += a * ph.sin();
                    }
                }
            }
            (re, im)
        };
        for k in [[0, 0, 0], [1, 2, 3], [2, 4, 6], [0, 1, 0], [1, 0, 5]] {
            let sym: f64 = (0..3)
                .map(|a| {
                    let nn = sh[a] as f64;
                    4.0 * (w[a] as f64).powi(2)
                        * (std::f64::consts::PI * k[a] as f64 / nn).sin().powi(2)
                })
                .sum();
            let (xr, xi) = dft(&x, k);
            let (lr, li) = dft(&lap, k);
            assert!(
                (lr - sym * xr).abs() < 1e-4 && (li - sym * xi).abs() < 1e-4,
                "k {k:?}: DFT(∇ᵀ∇x) = ({lr}, {li}), symbol × DFT(x) = ({}, {})",
                sym * xr,
                sym * xi
            );
        }
    }
}
