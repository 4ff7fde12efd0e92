//! The qOBM illumination source S(u) at the focal plane, by Monte Carlo: plain forward
//! transport from the fibre, or the exact adjoint (reciprocal) problem launched from the
//! focal region with the scene's rotational and mirror symmetry.
//!
//! ## What is estimated
//!
//! F(B): the fraction of the fibre's power that crosses the focal plane (depth `depth_um`
//! below the tissue surface) *toward the objective* inside the field of view (a disc of
//! radius `fov_radius_um` on the objective axis), with transverse frequency
//! u = n·sinθ·(cos φ, sin φ)/λ0 (cycles/µm, n the tissue index) in the grid cell B. Only cells
//! whose centre lies inside the pupil (|u| ≤ NA/λ0) are recorded: nothing else reaches the
//! OTF. F is a **flux** histogram (photons crossing a plane); `Source::from_flux` turns it into
//! intensity weights (÷ cos θ) — the one place that conversion happens.
//!
//! ## Forward estimator
//!
//! Photons leave the fibre face (uniform over the core, uniform radiance within the NA), enter
//! the sample with Fresnel transmission, and every upward crossing of the focal plane inside
//! the field of view adds the packet's weight to the cell of its direction.
//!
//! ## Adjoint estimator (exact by reciprocity)
//!
//! The radiative transfer equation with a symmetric phase function and Fresnel interfaces is
//! reciprocal: for two phase-space cells *a*, *b* filled with uniform radiance, the transfer
//! probabilities satisfy P(a→b)·G_a = P(b̄→ā)·G_b with G the basic étendue n²·A·∫cosθ dΩ and b̄
//! the time-reversed cell. For a focal-plane cell B, G_B = n²·A_fov·(λ0/n)²·Δu_xΔu_y =
//! A_fov·λ0²·Δu_xΔu_y, the same for every cell; for the fibre G_F = A_core·π·NA². So
//! F(B) = P_adj(B)·G_B/G_F, where P_adj(B) is the probability that a packet launched at a
//! uniform point of the field of view with the reversed direction of a uniform u in B (i.e.
//! downward, transverse −u) leaves the sample and enters the fibre core within its NA.
//!
//! Two exact symmetries then make nearly every adjoint packet count:
//! * **rotation about the objective axis** — the field of view is a disc on the axis, the
//!   layered medium is laterally homogeneous and isotropic, so rotating a whole trajectory by β
//!   gives an equally likely trajectory whose launch frequency is R_β·u. Each escaping packet
//!   is scored for `rotation_samples` stratified angles β inside the window of angles that can
//!   bring its exit point onto the fibre's acceptance footprint (exact average over β);
//! * **mirror symmetry** y → −y of the scene: S(u_x, u_y) = S(u_x, −u_y); each batch's
//!   histogram is symmetrised before its variance is taken.
//!
//! Standard errors come from batch-to-batch variance; the run stops when the relative error of
//! S inside the pupil reaches `target_rel_err`, or at the photon (or optional time) budget.

use std::f64::consts::PI;
use std::path::PathBuf;

use ndarray::Array2;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::Source;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::{Fibre, FibreGeom, Tissue};
use crate::medium::{Layer, Medium, Stack};
use crate::transport::{fresnel, trace, Photon, Rng, Tally};
use crate::{McError, Result};

/// Which estimator [`mc_source`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum McMethod {
    /// Plain forward transport from the fibre (slow for the real geometry; the reference).
    Forward,
    /// The adjoint problem from the focal region with rotation + mirror symmetry (default).
    Adjoint,
}

/// Options of [`mc_source`]. Lengths in the units their names say.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct McSourceOptions {
    /// Bulk optical properties of the tissue.
    pub tissue: Tissue,
    /// Tissue thickness in cm (`f64::INFINITY`: semi-infinite).
    pub tissue_thickness_cm: f64,
    /// Clear or turbid layers above the tissue (glass slide, coverslip, ...), top first.
    pub cover_layers: Vec<Layer>,
    /// Refractive index between the fibre and the sample (air: 1.0).
    pub n_above: f64,
    /// Refractive index below the tissue (if it is finite).
    pub n_below: f64,
    /// Depth of the focal plane below the tissue surface, µm.
    pub depth_um: f64,
    /// Radius of the field of view on the objective axis, µm.
    pub fov_radius_um: f64,
    /// The illumination fibre.
    pub fibre: Fibre,
    /// Stop when the relative standard error of S inside the pupil is below this (0.02 = 2 %).
    /// Cost grows with the number of pupil cells: on the real qOBM scene the adjoint reaches
    /// ~22 % per cell on a 64² grid with 2·10^5 packets (BENCHMARKS.md), so 2 % usually ends
    /// at the photon budget; the achieved error is in [`McStats::rel_err`].
    pub target_rel_err: f64,
    /// Photon budget (launched packets).
    pub max_photons: u64,
    /// Optional wall-time budget, seconds. Stopping on time makes results depend on the
    /// machine: such results are not cached.
    pub max_seconds: Option<f64>,
    /// Packets per batch (each batch has its own random stream).
    pub batch_size: u64,
    /// Random seed.
    pub seed: u64,
    /// Estimator.
    pub method: McMethod,
    /// Stratified rotation angles scored per escaping adjoint packet.
    pub rotation_samples: u32,
    /// Symmetrise S under u_y → −u_y (exact for this scene).
    pub mirror: bool,
    /// Russian roulette threshold weight (unbiased for any value; MCML uses 1e-4). A higher
    /// threshold ends long, heavily absorbed paths sooner.
    pub roulette_threshold: f64,
    /// Forward packets traced for the photon-visitation picture (0: none).
    pub visitation_photons: u64,
    /// Use the result cache.
    pub cache: bool,
    /// Cache directory (default `$QOBM_CACHE/mc`, else the user cache dir `qobm/mc`).
    pub cache_dir: Option<PathBuf>,
}

impl Default for McSourceOptions {
    fn default() -> Self {
        McSourceOptions {
            tissue: Tissue {
                name: "grey_matter".into(),
                n: 1.37,
                mua_per_cm: 0.22,
                mus_per_cm: 80.0,
                g: 0.90,
            },
            tissue_thickness_cm: f64::INFINITY,
            cover_layers: Vec::new(),
            n_above: 1.0,
            n_below: 1.0,
            depth_um: 50.0,
            fov_radius_um: 50.0,
            fibre: Fibre::default(),
            target_rel_err: 0.02,
            max_photons: 20_000_000,
            max_seconds: None,
            batch_size: 2_000,
            seed: 1,
            method: McMethod::Adjoint,
            rotation_samples: 16,
            mirror: true,
            roulette_threshold: 1e-2,
            visitation_photons: 0,
            cache: true,
            cache_dir: None,
        }
    }
}

/// Why a run stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum StopReason {
    /// The relative error target was reached.
    Converged,
    /// The photon budget was used up.
    PhotonBudget,
    /// The time budget was used up.
    TimeBudget,
}

/// Run statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct McStats {
    /// Estimator used.
    pub method: McMethod,
    /// Packets launched.
    pub photons: u64,
    /// Batches run.
    pub batches: u64,
    /// Wall time of the transport, seconds (of the original run for a cache hit).
    pub seconds: f64,
    /// Relative standard error of S inside the pupil: RMS per-cell standard error over the
    /// mean S of the pupil cells.
    pub rel_err: f64,
    /// Why the run stopped.
    pub stop: StopReason,
    /// Fraction of the fibre's power crossing the focal plane toward the objective in the
    /// field of view and the pupil (the sum of the flux histogram), with its standard error.
    pub pupil_flux: f64,
    /// Standard error of `pupil_flux`.
    pub pupil_flux_err: f64,
    /// Scoring events (forward: plane crossings; adjoint: accepted rotated exits).
    pub events: u64,
    /// Whether the result came from the cache.
    pub cache_hit: bool,
}

/// A coarse 2D histogram of where forward packets interact, projected along y (seed Fig. 1b).
#[derive(Debug, Clone, PartialEq)]
pub struct Visitation {
    /// Weighted interaction counts `[nz, nx]`.
    pub density: Array2<f64>,
    /// x range (mm) covered by the columns.
    pub x_range_mm: [f64; 2],
    /// z range (mm, depth below the surface) covered by the rows.
    pub z_range_mm: [f64; 2],
}

/// The result of [`mc_source`].
#[derive(Debug, Clone)]
pub struct McSourceResult {
    /// S(u) as intensity weights (from the flux histogram via `Source::from_flux`).
    pub source: Source,
    /// Per-cell standard error of S, same units and conversion.
    pub std_err: Source,
    /// The flux histogram F(B) per fibre photon (FFT order), before the ÷cos θ conversion.
    pub flux: Array2<f64>,
    /// Standard error of `flux`.
    pub flux_err: Array2<f64>,
    /// Run statistics.
    pub stats: McStats,
    /// The visitation picture, if requested.
    pub visitation: Option<Visitation>,
}

/// Frequency cells recorded: those whose centre is inside the pupil.
pub(crate) struct Bins {
    ny: usize,
    nx: usize,
    dfy: f64,
    dfx: f64,
    /// full-grid index (iy·nx + ix) → compact index or u32::MAX
    lut: Vec<u32>,
    /// compact → (iy, ix)
    cells: Vec<(usize, usize)>,
    /// compact → compact index of the u_y-mirrored cell
    mirror: Vec<u32>,
}

impl Bins {
    fn new(grid: &Grid, cutoff: f64) -> Bins {
        let [_, ny, nx] = grid.shape();
        let (fy, fx) = (grid.freq_y(), grid.freq_x());
        let mut lut = vec![u32::MAX; ny * nx];
        let mut cells = Vec::new();
        for iy in 0..ny {
            for ix in 0..nx {
                if fy[iy] * fy[iy] + fx[ix] * fx[ix] <= cutoff * cutoff {
                    lut[iy * nx + ix] = cells.len() as u32;
                    cells.push((iy, ix));
                }
            }
        }
        let mirror = cells
            .iter()
            .map(|&(iy, ix)| lut[((ny - iy) % ny) * nx + ix])
            .collect();
        let v = grid.voxel_um();
        Bins {
            ny,
            nx,
            dfy: 1.0 / (ny as f64 * v[1]),
            dfx: 1.0 / (nx as f64 * v[2]),
            lut,
            cells,
            mirror,
        }
    }

    #[inline(always)]
    fn index(&self, uy: f64, ux: f64) -> Option<usize> {
        let ky = (uy / self.dfy).round() as i64;
        let kx = (ux / self.dfx).round() as i64;
        let (ny, nx) = (self.ny as i64, self.nx as i64);
        if ky < -(ny / 2) || ky > (ny - 1) / 2 || kx < -(nx / 2) || kx > (nx - 1) / 2 {
            return None;
        }
        let c = self.lut[(ky.rem_euclid(ny) * nx + kx.rem_euclid(nx)) as usize];
        (c != u32::MAX).then_some(c as usize)
    }

    fn len(&self) -> usize {
        self.cells.len()
    }
}

/// Everything the per-batch kernels need, in kernel units (cm; frequencies cycles/µm).
struct Scene {
    medium: Medium,
    fibre: FibreGeom,
    n_above: f64,
    /// focal plane z (cm) and its layer
    zf: f64,
    layer_f: usize,
    n_f: f64,
    fov_r: f64,
    lambda_um: f64,
    bins: Bins,
    /// adjoint launch disc radius in u (cycles/µm)
    u_max: f64,
    rot_k: u32,
}

struct ForwardTally<'a> {
    s: &'a Scene,
    h: &'a mut [f64],
    events: u64,
}

impl Tally for ForwardTally<'_> {
    #[inline(always)]
    fn hop(&mut self, p: &Photon, z_from: f64, _step: f64) {
        let zf = self.s.zf;
        if z_from > zf && p.z <= zf {
            // upward crossing: back-track to the plane
            let t = (p.z - zf) / p.uz;
            let x = p.x - t * p.ux;
            let y = p.y - t * p.uy;
            if x * x + y * y <= self.s.fov_r * self.s.fov_r {
                let k = self.s.medium.layers[p.layer].n / self.s.lambda_um;
                if let Some(b) = self.s.bins.index(k * p.uy, k * p.ux) {
                    self.h[b] += p.w;
                    self.events += 1;
                }
            }
        }
    }
}

struct AdjointTally<'a> {
    s: &'a Scene,
    h: &'a mut [f64],
    /// launch frequency of the current packet (u_x, u_y), cycles/µm
    u: [f64; 2],
    /// one uniform per stratum, drawn before tracing (keeps the tally free of the RNG)
    strata: &'a [f64],
    events: u64,
}

impl Tally for AdjointTally<'_> {
    #[inline]
    fn exit_top(&mut self, p: &Photon) {
        let f = &self.s.fibre;
        let rho = p.x.hypot(p.y);
        let d = f.fp_center[0].hypot(f.fp_center[1]);
        let rr = f.fp_radius;
        // window of rotation angles β that can bring (x, y) onto the footprint disc
        let (b0, width) = if d == 0.0 || rho == 0.0 {
            if (d == 0.0 && rho <= rr) || (rho == 0.0 && d <= rr) {
                (0.0, 2.0 * PI)
            } else {
                return;
            }
        } else {
            let c = (rho * rho + d * d - rr * rr) / (2.0 * rho * d);
            if c > 1.0 {
                return;
            }
            let half = if c <= -1.0 { PI } else { c.acos() };
            let centre = f.fp_center[1].atan2(f.fp_center[0]) - p.y.atan2(p.x);
            (centre - half, 2.0 * half)
        };
        let k = self.s.rot_k as usize;
        let wscore = p.w * width / (2.0 * PI * k as f64);
        for (j, &xi) in self.strata.iter().enumerate().take(k) {
            let beta = b0 + (j as f64 + xi) * width / k as f64;
            let (sb, cb) = beta.sin_cos();
            let x = cb * p.x - sb * p.y;
            let y = sb * p.x + cb * p.y;
            let dir = [cb * p.ux - sb * p.uy, sb * p.ux + cb * p.uy, p.uz];
            if f.accepts(x, y, dir) {
                let ux = cb * self.u[0] - sb * self.u[1];
                let uy = sb * self.u[0] + cb * self.u[1];
                if let Some(b) = self.s.bins.index(uy, ux) {
                    self.h[b] += wscore;
                    self.events += 1;
                }
            }
        }
    }
}

struct VisitTally {
    d: Array2<f64>,
    x0: f64,
    dx: f64,
    dz: f64,
}

impl Tally for VisitTally {
    #[inline]
    fn absorb(&mut self, p: &Photon, dw: f64) {
        let (nz, nx) = self.d.dim();
        let ix = ((p.x - self.x0) / self.dx).floor();
        let iz = (p.z / self.dz).floor();
        if ix >= 0.0 && iz >= 0.0 && (ix as usize) < nx && (iz as usize) < nz {
            self.d[[iz as usize, ix as usize]] += p.w + dw;
        }
    }
}

impl Scene {
    fn new(o: &McSourceOptions, grid: &Grid, optics: &Optics) -> Result<Scene> {
        let t = &o.tissue;
        let tissue = Layer::new(t.n, t.mua_per_cm, t.mus_per_cm, t.g, o.tissue_thickness_cm)?;
        if tissue.is_clear() {
            return Err(McError::invalid(
                "tissue",
                &t.name,
                "the tissue must scatter or absorb",
            ));
        }
        let mut layers = o.cover_layers.clone();
        let cover: f64 = layers.iter().map(|l| l.thickness_cm).sum();
        layers.push(tissue);
        let stack = Stack::new(o.n_above, o.n_below, layers)?;
        if !(o.depth_um.is_finite()
            && o.depth_um > 0.0
            && o.depth_um * 1e-4 < o.tissue_thickness_cm)
        {
            return Err(McError::invalid(
                "depth_um",
                o.depth_um,
                "the focal plane must lie inside the tissue (> 0 µm, < its thickness)",
            ));
        }
        if !(o.fov_radius_um.is_finite() && o.fov_radius_um > 0.0) {
            return Err(McError::invalid(
                "fov_radius_um",
                o.fov_radius_um,
                "must be > 0 µm",
            ));
        }
        if !(o.target_rel_err.is_finite() && o.target_rel_err > 0.0) {
            return Err(McError::invalid(
                "target_rel_err",
                o.target_rel_err,
                "must be > 0",
            ));
        }
        if o.batch_size == 0 || o.max_photons < 2 * o.batch_size {
            return Err(McError::invalid(
                "max_photons",
                o.max_photons,
                format!("need >= 2 batches of batch_size = {}", o.batch_size),
            ));
        }
        if o.rotation_samples == 0 || o.rotation_samples > 4096 {
            return Err(McError::invalid(
                "rotation_samples",
                o.rotation_samples,
                "must be in 1..=4096",
            ));
        }
        if (t.n - optics.n0()).abs() > 1e-9 {
            tracing::warn!(tissue_n = t.n, n0 = optics.n0(), "mc_source: tissue index differs from the optics' n0; u is binned with the tissue index");
        }
        if !(o.roulette_threshold.is_finite()
            && o.roulette_threshold > 0.0
            && o.roulette_threshold < 1.0)
        {
            return Err(McError::invalid(
                "roulette_threshold",
                o.roulette_threshold,
                "must be in (0, 1)",
            ));
        }
        let mut medium = Medium::from_stack(&stack);
        medium.roulette_w = o.roulette_threshold;
        let fibre = FibreGeom::new(&o.fibre, o.n_above)?;
        let zf = cover + o.depth_um * 1e-4;
        let layer_f = medium.n_layers; // the tissue is the last layer
        let bins = Bins::new(grid, optics.cutoff_freq());
        if bins.len() == 0 {
            return Err(McError::invalid(
                "grid",
                format!("{:?}", grid.shape()),
                "no frequency cell inside the pupil",
            ));
        }
        let v = grid.voxel_um();
        let cell_half_diag = 0.5
            * (1.0 / (grid.shape()[1] as f64 * v[1])).hypot(1.0 / (grid.shape()[2] as f64 * v[2]));
        let u_max = optics.cutoff_freq() + cell_half_diag * 1.0001;
        let ewald_t = t.n / optics.wavelength_um();
        if u_max >= ewald_t {
            return Err(McError::invalid(
                "grid",
                format!("{:?}", grid.shape()),
                "frequency cells too coarse: pupil cells reach the tissue's Ewald radius",
            ));
        }
        Ok(Scene {
            medium,
            fibre,
            n_above: o.n_above,
            zf,
            layer_f,
            n_f: t.n,
            fov_r: o.fov_radius_um * 1e-4,
            lambda_um: optics.wavelength_um(),
            bins,
            u_max,
            rot_k: o.rotation_samples,
        })
    }

    /// Forward launch: fibre → surface → Fresnel transmission (weight 1 − R) → first layer.
    #[inline]
    fn forward_photon(&self, rng: &mut Rng) -> Photon {
        let (xy, d) = self.fibre.emit(&mut || rng.uniform());
        let n1 = self.medium.layers[1].n;
        let (r, ca2) = fresnel(self.n_above, n1, d[2]);
        let k = self.n_above / n1;
        Photon::new([xy[0], xy[1], 0.0], [d[0] * k, d[1] * k, ca2], 1.0 - r, 1)
    }

    /// Factor turning adjoint scores per launched packet into F(B) per fibre photon:
    /// π u_max² (launch density per cell) × G_B / G_F.
    fn adjoint_norm(&self) -> f64 {
        let a_fov = PI * self.fov_r * self.fov_r; // cm²
        let lam_cm = self.lambda_um * 1e-4;
        let u_max_cm = self.u_max * 1e4; // cycles/cm
        PI * u_max_cm * u_max_cm * a_fov * lam_cm * lam_cm / self.fibre.etendue(self.n_above)
    }

    fn run_batch(
        &self,
        method: McMethod,
        seed: u64,
        b: u64,
        n: u64,
        mirror: bool,
    ) -> (Vec<f64>, u64) {
        let mut h = vec![0.0; self.bins.len()];
        let mut rng = Rng::for_batch(seed, 1 + method as u64, b);
        let events;
        match method {
            McMethod::Forward => {
                let mut t = ForwardTally {
                    s: self,
                    h: &mut h,
                    events: 0,
                };
                for _ in 0..n {
                    let mut p = self.forward_photon(&mut rng);
                    trace(&self.medium, &mut p, &mut rng, &mut t);
                }
                events = t.events;
            }
            McMethod::Adjoint => {
                let mut strata = vec![0.0; self.rot_k as usize];
                let mut ev = 0;
                let lam_over_n = self.lambda_um / self.n_f;
                for _ in 0..n {
                    // uniform point in the field of view, uniform u in the launch disc
                    let r = self.fov_r * rng.uniform().sqrt();
                    let (sa, ca) = (2.0 * PI * rng.uniform()).sin_cos();
                    let ru = self.u_max * rng.uniform().sqrt();
                    let (sb, cb) = (2.0 * PI * rng.uniform()).sin_cos();
                    let u = [ru * cb, ru * sb];
                    for s in strata.iter_mut() {
                        *s = rng.uniform();
                    }
                    // reversed direction: transverse −u·λ0/n, downward
                    let tx = -u[0] * lam_over_n;
                    let ty = -u[1] * lam_over_n;
                    let tz = (1.0 - tx * tx - ty * ty).sqrt();
                    let mut p =
                        Photon::new([r * ca, r * sa, self.zf], [tx, ty, tz], 1.0, self.layer_f);
                    let mut t = AdjointTally {
                        s: self,
                        h: &mut h,
                        u,
                        strata: &strata,
                        events: 0,
                    };
                    trace(&self.medium, &mut p, &mut rng, &mut t);
                    ev += t.events;
                }
                events = ev;
            }
        }
        if mirror {
            let hm: Vec<f64> = (0..h.len())
                .map(|i| 0.5 * (h[i] + h[self.bins.mirror[i] as usize]))
                .collect();
            h = hm;
        }
        (h, events)
    }

    fn visitation(&self, photons: u64, seed: u64) -> Visitation {
        // x from 2 mm beyond the fibre to 2 mm past the axis, z 0..3 mm, 50 µm cells
        let x0 = self.fibre.c[0] - 0.2;
        let x1 = 0.2;
        let (nx, nz) = (((x1 - x0) / 0.005).ceil() as usize, 60usize);
        let mut d = Array2::zeros((nz, nx));
        let bs = 1000u64;
        let nb = photons.div_ceil(bs);
        let parts: Vec<Array2<f64>> = (0..nb)
            .into_par_iter()
            .map(|b| {
                let mut rng = Rng::for_batch(seed, 100, b);
                let mut t = VisitTally {
                    d: Array2::zeros((nz, nx)),
                    x0,
                    dx: 0.005,
                    dz: 0.005,
                };
                for _ in 0..bs.min(photons - b * bs) {
                    let mut p = self.forward_photon(&mut rng);
                    trace(&self.medium, &mut p, &mut rng, &mut t);
                }
                t.d
            })
            .collect();
        for p in parts {
            d += &p;
        }
        Visitation {
            density: d,
            x_range_mm: [10.0 * x0, 10.0 * (x0 + nx as f64 * 0.005)],
            z_range_mm: [0.0, 10.0 * nz as f64 * 0.005],
        }
    }
}

/// Computes the qOBM source S(u) for `grid`'s lateral frequency grid and `optics`' pupil.
///
/// Deterministic for any thread count (batch-indexed random streams, fixed rounds of 32
/// batches, ordered reduction), unless a time budget stops it. Results are cached
/// (content-addressed by every option, the grid, the optics, the seed and the code version).
///
/// ```
/// use qobm_core::{progress::Job, Grid, Optics};
/// use qobm_mc::{mc_source, McSourceOptions, Tissue};
/// let grid = Grid::new([1, 16, 16], [1.0, 0.25, 0.25]).unwrap();
/// let optics = Optics::new(0.72, 1.37, 0.7).unwrap();
/// let opts = McSourceOptions {
///     tissue: Tissue::custom(1.37, 1.0, 100.0, 0.8).unwrap(),
///     fibre: qobm_mc::Fibre { offset_mm: 1.0, ..Default::default() },
///     max_photons: 8_000, batch_size: 1000, cache: false, ..Default::default()
/// };
/// let r = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
/// assert!(r.source.centroid()[1] > 0.0, "light from the −x fibre travels toward +x");
/// ```
pub fn mc_source(
    o: &McSourceOptions,
    grid: &Grid,
    optics: &Optics,
    job: &Job,
) -> Result<McSourceResult> {
    let scene = Scene::new(o, grid, optics)?;
    let key = crate::cache::key(o, grid, optics)?;
    if o.cache {
        if let Some(hit) = crate::cache::load(o, &key, grid) {
            let (flux, flux_err, mut stats) = hit;
            stats.cache_hit = true;
            let visitation =
                (o.visitation_photons > 0).then(|| scene.visitation(o.visitation_photons, o.seed));
            return finish(grid, optics, flux, flux_err, stats, visitation);
        }
    }
    let t0 = std::time::Instant::now();
    let nbins = scene.bins.len();
    let mut sum = vec![0.0; nbins];
    let mut sum2 = vec![0.0; nbins];
    let (mut tot, mut tot2) = (0.0, 0.0);
    let mut events = 0u64;
    let bs = o.batch_size;
    let max_batches = o.max_photons / bs;
    let round = 32u64;
    let mut nb = 0u64;
    let norm = match o.method {
        McMethod::Forward => 1.0,
        McMethod::Adjoint => scene.adjoint_norm(),
    };
    // per-cell 1/cos θ, to measure the error of S (intensity), not of the flux
    let inv_cos: Vec<f64> = {
        let (fy, fx) = (grid.freq_y(), grid.freq_x());
        scene
            .bins
            .cells
            .iter()
            .map(|&(iy, ix)| optics.ewald_radius() / optics.eta(fx[ix], fy[iy]).max(1e-300))
            .collect()
    };
    let mut rel_err;
    let stop;
    job.start("mc_source", max_batches * bs);
    loop {
        job.check()?;
        let b1 = (nb + round).min(max_batches);
        // A cancelled job skips the round's remaining batches (cancellation is sticky, so
        // a skipped batch always ends the run below).
        let res: Option<Vec<(Vec<f64>, u64)>> = (nb..b1)
            .into_par_iter()
            .map(|b| {
                (!job.is_cancelled()).then(|| scene.run_batch(o.method, o.seed, b, bs, o.mirror))
            })
            .collect();
        let Some(res) = res else {
            return Err(qobm_core::CoreError::Cancelled.into());
        };
        for (h, ev) in &res {
            let mut t = 0.0;
            for i in 0..nbins {
                let m = h[i] / bs as f64;
                sum[i] += m;
                sum2[i] += m * m;
                t += m;
            }
            tot += t;
            tot2 += t * t;
            events += ev;
        }
        job.inc((b1 - nb) * bs);
        nb = b1;
        // relative error of S inside the pupil
        let nbf = nb as f64;
        let (mut s_mean, mut var_sum) = (0.0, 0.0);
        for i in 0..nbins {
            let m = sum[i] / nbf;
            let var = ((sum2[i] / nbf - m * m).max(0.0)) / (nbf - 1.0);
            s_mean += m * inv_cos[i];
            var_sum += var * inv_cos[i] * inv_cos[i];
        }
        s_mean /= nbins as f64;
        rel_err = if s_mean > 0.0 {
            (var_sum / nbins as f64).sqrt() / s_mean
        } else {
            f64::INFINITY
        };
        tracing::debug!(batches = nb, rel_err, "mc_source round");
        if rel_err <= o.target_rel_err {
            stop = StopReason::Converged;
            break;
        }
        if nb >= max_batches {
            stop = StopReason::PhotonBudget;
            break;
        }
        if o.max_seconds
            .is_some_and(|s| t0.elapsed().as_secs_f64() >= s)
        {
            stop = StopReason::TimeBudget;
            break;
        }
    }
    job.finish();
    let nbf = nb as f64;
    let [_, ny, nx] = grid.shape();
    let mut flux = Array2::zeros((ny, nx));
    let mut flux_err = Array2::zeros((ny, nx));
    for (i, &(iy, ix)) in scene.bins.cells.iter().enumerate() {
        let m = sum[i] / nbf;
        let var = ((sum2[i] / nbf - m * m).max(0.0)) / (nbf - 1.0);
        flux[[iy, ix]] = m * norm;
        flux_err[[iy, ix]] = var.sqrt() * norm;
    }
    let tm = tot / nbf;
    let stats = McStats {
        method: o.method,
        photons: nb * bs,
        batches: nb,
        seconds: t0.elapsed().as_secs_f64(),
        rel_err,
        stop,
        pupil_flux: tm * norm,
        pupil_flux_err: (((tot2 / nbf - tm * tm).max(0.0)) / (nbf - 1.0)).sqrt() * norm,
        events,
        cache_hit: false,
    };
    tracing::info!(?stats, "mc_source done");
    if o.cache && stop != StopReason::TimeBudget {
        if let Err(e) = crate::cache::store(o, &key, &flux, &flux_err, &stats) {
            tracing::warn!(error = %e, "mc_source: could not write the cache entry");
        }
    }
    let visitation =
        (o.visitation_photons > 0).then(|| scene.visitation(o.visitation_photons, o.seed));
    finish(grid, optics, flux, flux_err, stats, visitation)
}

fn finish(
    grid: &Grid,
    optics: &Optics,
    flux: Array2<f64>,
    flux_err: Array2<f64>,
    stats: McStats,
    visitation: Option<Visitation>,
) -> Result<McSourceResult> {
    let source = Source::from_flux(grid, optics, flux.clone())?;
    let std_err = Source::from_flux(grid, optics, flux_err.clone())?;
    Ok(McSourceResult {
        source,
        std_err,
        flux,
        flux_err,
        stats,
        visitation,
    })
}
