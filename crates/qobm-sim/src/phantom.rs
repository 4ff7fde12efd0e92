//! Δn phantoms on a [`Grid`]: spheres, bead sets, a cell, a tissue-like texture.
//!
//! Positions are in µm in the volume's own frame: voxel `(k, j, i)` sits at
//! `(k·dz, j·dy, i·dx)`, so [`center_of`] (the voxel `n/2` along every axis) is the natural
//! centre of an FFT grid. Values are Δn = n − n0 (dimensionless).
//!
//! Edges are anti-aliased by **partial volume**: a voxel whose centre is farther from a
//! surface than half its diagonal is fully in or out; the others are supersampled on an
//! `s × s × s` lattice and get the inside fraction. Shapes add their Δn (a nucleus inside a
//! cell adds to the cytoplasm).
//!
//! ```
//! use qobm_core::Grid;
//! use qobm_sim::phantom::{center_of, sphere};
//! let g = Grid::new([32, 32, 32], [0.25, 0.25, 0.25]).unwrap();
//! let v = sphere(&g, center_of(&g), 2.0, 0.05);
//! let vol: f64 = v.view().iter().map(|&x| x as f64).sum::<f64>() * 0.25f64.powi(3);
//! let exact = 0.05 * 4.0 / 3.0 * std::f64::consts::PI * 8.0;
//! assert!((vol - exact).abs() / exact < 0.01);
//! ```

use ndarray::{Array3, Axis};
use qobm_core::{fft, Grid, Volume, C32};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;

/// Supersampling factor per axis for boundary voxels (odd, so the centre is a sample).
pub const SUPERSAMPLE: usize = 5;

/// The voxel `n/2` along every axis, in µm: `[z, y, x]` ([`Grid::centre_um`]).
pub fn center_of(grid: &Grid) -> [f64; 3] {
    grid.centre_um()
}

/// A solid shape with a conservative distance bound.
#[derive(Debug, Clone)]
pub enum Shape {
    /// Ellipsoid with centre `[z, y, x]` µm and semi-axes `[az, ay, ax]` µm (axis-aligned).
    Ellipsoid {
        /// Centre `[z, y, x]` in µm.
        center: [f64; 3],
        /// Semi-axes `[az, ay, ax]` in µm.
        semi: [f64; 3],
    },
    /// A tube (capsule) of `radius` µm around the polyline `points` (`[z, y, x]` µm).
    Tube {
        /// Polyline vertices `[z, y, x]` in µm.
        points: Vec<[f64; 3]>,
        /// Tube radius in µm.
        radius: f64,
    },
}

impl Shape {
    /// A sphere of radius `r` µm.
    pub fn sphere(center: [f64; 3], r: f64) -> Shape {
        Shape::Ellipsoid {
            center,
            semi: [r, r, r],
        }
    }

    /// Whether the point `p` (µm) is inside.
    fn inside(&self, p: [f64; 3]) -> bool {
        self.bound(p) < 0.0 || self.exact_inside(p)
    }

    fn exact_inside(&self, p: [f64; 3]) -> bool {
        match self {
            Shape::Ellipsoid { center, semi } => {
                let f2: f64 = (0..3).map(|i| ((p[i] - center[i]) / semi[i]).powi(2)).sum();
                f2 <= 1.0
            }
            Shape::Tube { .. } => self.bound(p) <= 0.0,
        }
    }

    /// A signed value whose magnitude is a lower bound of the distance to the surface (µm),
    /// negative inside.
    fn bound(&self, p: [f64; 3]) -> f64 {
        match self {
            Shape::Ellipsoid { center, semi } => {
                // For a convex body E ∋ 0 scaled by f: fE ⊇ E ⊕ ball((f−1)·min a), so
                // |f − 1|·min(a) bounds the distance from the level set f to the surface.
                let f: f64 = (0..3)
                    .map(|i| ((p[i] - center[i]) / semi[i]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let amin = semi.iter().cloned().fold(f64::INFINITY, f64::min);
                (f - 1.0) * amin
            }
            Shape::Tube { points, radius } => {
                let mut d2 = f64::INFINITY;
                if points.len() == 1 {
                    d2 = dist2(p, points[0]);
                }
                for w in points.windows(2) {
                    d2 = d2.min(seg_dist2(p, w[0], w[1]));
                }
                d2.sqrt() - radius
            }
        }
    }

    /// Axis-aligned bounding box `(lo, hi)` in µm.
    fn bbox(&self) -> ([f64; 3], [f64; 3]) {
        match self {
            Shape::Ellipsoid { center, semi } => (
                [0, 1, 2].map(|i| center[i] - semi[i]),
                [0, 1, 2].map(|i| center[i] + semi[i]),
            ),
            Shape::Tube { points, radius } => {
                let mut lo = [f64::INFINITY; 3];
                let mut hi = [f64::NEG_INFINITY; 3];
                for q in points {
                    for i in 0..3 {
                        lo[i] = lo[i].min(q[i] - radius);
                        hi[i] = hi[i].max(q[i] + radius);
                    }
                }
                (lo, hi)
            }
        }
    }
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum()
}

fn seg_dist2(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
    let l2: f64 = ab.iter().map(|x| x * x).sum();
    let t = if l2 > 0.0 {
        (ab.iter().zip(&ap).map(|(x, y)| x * y).sum::<f64>() / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist2(p, [a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2]])
}

/// Adds `dn × (inside fraction)` of `shape` to `vol` (partial-volume anti-aliasing).
pub fn add_shape(vol: &mut Array3<f32>, grid: &Grid, shape: &Shape, dn: f64) {
    let d = grid.voxel_um();
    let s = grid.shape();
    let half_diag = 0.5 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let (lo, hi) = shape.bbox();
    let range = |i: usize| {
        let a = ((lo[i] / d[i]).floor() - 1.0).max(0.0) as usize;
        let b = (((hi[i] / d[i]).ceil() + 2.0).max(0.0) as usize).min(s[i]);
        a..b.max(a)
    };
    let (rz, ry, rx) = (range(0), range(1), range(2));
    let ss = SUPERSAMPLE;
    let frac = |p: [f64; 3]| -> f64 {
        let b = shape.bound(p);
        if b > half_diag {
            return 0.0;
        }
        if b < -half_diag {
            return 1.0;
        }
        let mut n = 0usize;
        for a in 0..ss {
            for bb in 0..ss {
                for c in 0..ss {
                    let o = |t: usize, i: usize| ((t as f64 + 0.5) / ss as f64 - 0.5) * d[i];
                    if shape.inside([p[0] + o(a, 0), p[1] + o(bb, 1), p[2] + o(c, 2)]) {
                        n += 1;
                    }
                }
            }
        }
        n as f64 / (ss * ss * ss) as f64
    };
    vol.axis_iter_mut(Axis(0))
        .into_par_iter()
        .enumerate()
        .for_each(|(k, mut plane)| {
            if !rz.contains(&k) {
                return;
            }
            for j in ry.clone() {
                for i in rx.clone() {
                    let f = frac(grid.voxel_um_at([k, j, i]));
                    if f > 0.0 {
                        plane[[j, i]] += (dn * f) as f32;
                    }
                }
            }
        });
}

/// A single sphere of radius `radius_um` and contrast `dn` centred at `center` (µm).
pub fn sphere(grid: &Grid, center: [f64; 3], radius_um: f64, dn: f64) -> Volume<f32> {
    let s = grid.shape();
    let mut a = Array3::<f32>::zeros((s[0], s[1], s[2]));
    add_shape(&mut a, grid, &Shape::sphere(center, radius_um), dn);
    let mut v = Volume::new(*grid, a).expect("shape matches grid by construction");
    v.set_meta("phantom", format!("sphere r={radius_um} um dn={dn}"));
    v
}

/// `count` non-overlapping beads of radius `radius_um` and contrast `dn` at random positions
/// (seeded), kept `margin_um` from every face. Fewer beads are placed if they do not fit
/// (after 1000 tries per bead); the number placed is in the volume's metadata.
pub fn beads(
    grid: &Grid,
    count: usize,
    radius_um: f64,
    dn: f64,
    margin_um: f64,
    seed: u64,
) -> Volume<f32> {
    let s = grid.shape();
    let ext = grid.extent_um();
    let d = grid.voxel_um();
    let mid = grid.centre_um();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut centres: Vec<[f64; 3]> = Vec::new();
    let m = radius_um + margin_um;
    'outer: for _ in 0..count {
        for _ in 0..1000 {
            // voxel i covers (i ± 1/2)·d, so the faces sit at −d/2 and extent − d/2
            let c = [0, 1, 2].map(|i| {
                if ext[i] > 2.0 * m {
                    rng.gen_range(m - 0.5 * d[i]..ext[i] - 0.5 * d[i] - m)
                } else {
                    mid[i]
                }
            });
            if centres
                .iter()
                .all(|q| dist2(*q, c) > (2.0 * radius_um).powi(2))
            {
                centres.push(c);
                continue 'outer;
            }
        }
    }
    let mut a = Array3::<f32>::zeros((s[0], s[1], s[2]));
    for c in &centres {
        add_shape(&mut a, grid, &Shape::sphere(*c, radius_um), dn);
    }
    let mut v = Volume::new(*grid, a).expect("shape matches grid by construction");
    v.set_meta(
        "phantom",
        format!(
            "beads n={} r={radius_um} um dn={dn} seed={seed}",
            centres.len()
        ),
    );
    v
}

/// Parameters of [`cell`].
#[derive(Debug, Clone)]
pub struct CellParams {
    /// Cell semi-axes `[az, ay, ax]` in µm.
    pub body_semi_um: [f64; 3],
    /// Cytoplasm Δn.
    pub body_dn: f64,
    /// Nucleus semi-axes in µm (centred, slightly offset in x).
    pub nucleus_semi_um: [f64; 3],
    /// Extra Δn of the nucleus (added to the cytoplasm).
    pub nucleus_dn: f64,
    /// Number of granules (lipid droplets, vesicles) in the cytoplasm.
    pub granules: usize,
    /// Granule radius range in µm.
    pub granule_radius_um: (f64, f64),
    /// Extra Δn of a granule.
    pub granule_dn: f64,
    /// RNG seed of the granule positions.
    pub seed: u64,
}

impl Default for CellParams {
    fn default() -> Self {
        CellParams {
            body_semi_um: [4.0, 7.0, 9.0],
            body_dn: 0.012,
            nucleus_semi_um: [2.5, 3.5, 4.0],
            nucleus_dn: 0.010,
            granules: 40,
            granule_radius_um: (0.25, 0.6),
            granule_dn: 0.025,
            seed: 1,
        }
    }
}

/// An ellipsoidal cell with a nucleus and granules, centred at [`center_of`].
pub fn cell(grid: &Grid, p: &CellParams) -> Volume<f32> {
    let s = grid.shape();
    let c = center_of(grid);
    let mut a = Array3::<f32>::zeros((s[0], s[1], s[2]));
    add_shape(
        &mut a,
        grid,
        &Shape::Ellipsoid {
            center: c,
            semi: p.body_semi_um,
        },
        p.body_dn,
    );
    let nc = [c[0], c[1], c[2] + 0.15 * p.body_semi_um[2]];
    let nucleus = Shape::Ellipsoid {
        center: nc,
        semi: p.nucleus_semi_um,
    };
    add_shape(&mut a, grid, &nucleus, p.nucleus_dn);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(p.seed);
    let mut placed = 0;
    for _ in 0..p.granules {
        for _ in 0..200 {
            let r = rng.gen_range(p.granule_radius_um.0..=p.granule_radius_um.1);
            let q = [0, 1, 2].map(|i| c[i] + rng.gen_range(-1.0..1.0) * p.body_semi_um[i]);
            // Inside the body with a margin r, outside the nucleus with a margin r.
            let body_in = Shape::Ellipsoid {
                center: c,
                semi: p.body_semi_um.map(|x| (x - r).max(1e-3)),
            };
            let nuc_out = Shape::Ellipsoid {
                center: nc,
                semi: p.nucleus_semi_um.map(|x| x + r),
            };
            if body_in.exact_inside(q) && !nuc_out.exact_inside(q) {
                add_shape(&mut a, grid, &Shape::sphere(q, r), p.granule_dn);
                placed += 1;
                break;
            }
        }
    }
    let mut v = Volume::new(*grid, a).expect("shape matches grid by construction");
    v.set_meta("phantom", format!("cell granules={placed} seed={}", p.seed));
    v
}

/// Parameters of [`tissue`].
#[derive(Debug, Clone)]
pub struct TissueParams {
    /// RMS Δn of the band-limited background.
    pub background_rms_dn: f64,
    /// Correlation length of the background (Gaussian spectrum, 1/e² width) in µm.
    pub correlation_um: f64,
    /// Number of axon-like tubes.
    pub axons: usize,
    /// Tube radius range in µm.
    pub axon_radius_um: (f64, f64),
    /// Δn of a tube (added to the background).
    pub axon_dn: f64,
    /// Number of cell bodies (ellipsoids flattened along z, each with a nucleus), placed
    /// after the tubes from the same seed (0: the texture and tubes alone).
    pub cells: usize,
    /// Cell body lateral semi-axis range in µm (the axial one is 0.6× it).
    pub cell_radius_um: (f64, f64),
    /// Δn of a cell body (added to the background).
    pub cell_dn: f64,
    /// Δn a nucleus adds on top of its cell (radius 0.45× the cell's, off-centre).
    pub nucleus_dn: f64,
    /// RNG seed.
    pub seed: u64,
}

impl Default for TissueParams {
    fn default() -> Self {
        TissueParams {
            background_rms_dn: 0.004,
            correlation_um: 1.5,
            axons: 12,
            axon_radius_um: (0.4, 1.2),
            axon_dn: 0.015,
            cells: 0,
            cell_radius_um: (2.0, 3.5),
            cell_dn: 0.008,
            nucleus_dn: 0.012,
            seed: 1,
        }
    }
}

/// A tissue-like texture: band-limited Gaussian random Δn (zero mean, RMS
/// `background_rms_dn`, spectrum ∝ exp(−2π²ℓ²|q|²)) plus gently curved axon-like tubes
/// running mostly laterally. Deterministic for a given seed and thread count-independent.
pub fn tissue(grid: &Grid, p: &TissueParams) -> Volume<f32> {
    let s = grid.shape();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(p.seed);
    let mut bg = Array3::<C32>::zeros((s[0], s[1], s[2]));
    let normal = rand_distr::StandardNormal;
    for x in bg.iter_mut() {
        let g: f64 = rng.sample(normal);
        *x = C32::new(g as f32, 0.0);
    }
    fft::fft3(&mut bg, fft::Direction::Forward);
    let (fz, fy, fx) = (grid.freq_z(), grid.freq_y(), grid.freq_x());
    let l2 = p.correlation_um * p.correlation_um;
    for ((k, j, i), x) in bg.indexed_iter_mut() {
        let q2 = fz[k] * fz[k] + fy[j] * fy[j] + fx[i] * fx[i];
        *x *= (-2.0 * std::f64::consts::PI.powi(2) * l2 * q2).exp() as f32;
    }
    fft::fft3(&mut bg, fft::Direction::Inverse);
    let mut a = bg.mapv(|c| c.re);
    let n = a.len() as f64;
    let mean = a.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    let scale = if var > 0.0 {
        p.background_rms_dn / var.sqrt()
    } else {
        0.0
    };
    a.mapv_inplace(|x| ((x as f64 - mean) * scale) as f32);
    let ext = grid.extent_um();
    for _ in 0..p.axons {
        let r = rng.gen_range(p.axon_radius_um.0..=p.axon_radius_um.1);
        let start = [0, 1, 2].map(|i| rng.gen_range(0.0..ext[i]));
        let theta: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
        let tilt: f64 = rng.gen_range(-0.3..0.3);
        let dir = [tilt, theta.sin(), theta.cos()];
        let len = ext[1].max(ext[2]) * 1.5;
        let nseg = 12;
        let bend: f64 = rng.gen_range(-0.08..0.08);
        let mut pts = Vec::with_capacity(nseg + 1);
        for t in 0..=nseg {
            let u = (t as f64 / nseg as f64 - 0.5) * len;
            let ang = theta + bend * u;
            pts.push([
                start[0] + dir[0] * u,
                start[1] + ang.sin() * u,
                start[2] + ang.cos() * u,
            ]);
        }
        add_shape(
            &mut a,
            grid,
            &Shape::Tube {
                points: pts,
                radius: r,
            },
            p.axon_dn,
        );
    }
    for _ in 0..p.cells {
        let r = rng.gen_range(p.cell_radius_um.0..=p.cell_radius_um.1);
        let c = [0, 1, 2].map(|i| rng.gen_range(0.0..ext[i]));
        let body = Shape::Ellipsoid {
            center: c,
            semi: [0.6 * r, r, r],
        };
        add_shape(&mut a, grid, &body, p.cell_dn);
        let off: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
        let nc = [
            c[0],
            c[1] + 0.25 * r * off.sin(),
            c[2] + 0.25 * r * off.cos(),
        ];
        add_shape(&mut a, grid, &Shape::sphere(nc, 0.45 * r), p.nucleus_dn);
    }
    let mut v = Volume::new(*grid, a).expect("shape matches grid by construction");
    v.set_meta(
        "phantom",
        format!("tissue axons={} cells={} seed={}", p.axons, p.cells, p.seed),
    );
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_partial_volume_is_exact_in_total_and_graded_at_the_edge() {
        let g = Grid::new([40, 40, 40], [0.2, 0.2, 0.2]).unwrap();
        let r = 2.33;
        let v = sphere(&g, center_of(&g), r, 1.0);
        let tot: f64 = v.view().iter().map(|&x| x as f64).sum::<f64>() * 0.008;
        let exact = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
        assert!((tot - exact).abs() / exact < 2e-3, "{tot} vs {exact}");
        let graded = v.view().iter().filter(|&&x| x > 0.0 && x < 1.0).count();
        assert!(graded > 100, "edge voxels with partial values: {graded}");
        assert_eq!(v.view()[[20, 20, 20]], 1.0);
        assert_eq!(v.view()[[0, 0, 0]], 0.0);
    }

    #[test]
    fn tube_volume_matches_cylinder() {
        let g = Grid::new([20, 40, 60], [0.2, 0.2, 0.2]).unwrap();
        let mut a = Array3::<f32>::zeros((20, 40, 60));
        // Capsule from x = 2 to 10 µm: cylinder + sphere ends.
        let t = Shape::Tube {
            points: vec![[2.0, 4.0, 2.0], [2.0, 4.0, 10.0]],
            radius: 1.0,
        };
        add_shape(&mut a, &g, &t, 1.0);
        let tot: f64 = a.iter().map(|&x| x as f64).sum::<f64>() * 0.008;
        let exact = std::f64::consts::PI * 8.0 + 4.0 / 3.0 * std::f64::consts::PI;
        assert!((tot - exact).abs() / exact < 5e-3, "{tot} vs {exact}");
    }

    #[test]
    fn cell_has_cytoplasm_nucleus_and_granules() {
        let g = Grid::new([24, 112, 128], [0.5, 0.15, 0.15]).unwrap();
        let p = CellParams::default();
        let v = cell(&g, &p);
        let c = center_of(&g);
        let idx = |z: f64, y: f64, x: f64| {
            [
                (z / 0.5).round() as usize,
                (y / 0.15).round() as usize,
                (x / 0.15).round() as usize,
            ]
        };
        // Inside the nucleus (centre shifted +0.15·ax in x): cytoplasm + nucleus.
        let n = v.view()[idx(c[0], c[1], c[2] + 0.15 * p.body_semi_um[2])];
        assert!((n as f64 - (p.body_dn + p.nucleus_dn)).abs() < 1e-6, "{n}");
        // Outside the cell: 0.
        assert_eq!(v.view()[[0, 0, 0]], 0.0);
        // Granules (cytoplasm + granule = 0.037) are the only voxels above the nucleus
        // level + half a granule's contrast.
        let thr = (p.body_dn + p.nucleus_dn + 0.5 * p.granule_dn) as f32;
        let hot = v.view().iter().filter(|&&x| x > thr).count();
        assert!(hot > 20, "granule voxels: {hot}");
        assert!(v.meta()["phantom"].contains("granules="));
    }

    #[test]
    fn tissue_is_seeded_and_has_the_requested_rms_background() {
        let g = Grid::new([16, 32, 32], [0.5, 0.25, 0.25]).unwrap();
        let p = TissueParams {
            axons: 0,
            ..Default::default()
        };
        let a = tissue(&g, &p);
        let b = tissue(&g, &p);
        assert_eq!(a.view(), b.view());
        let n = a.view().len() as f64;
        let rms = (a.view().iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / n).sqrt();
        assert!((rms - p.background_rms_dn).abs() < 1e-6, "{rms}");
        let c = tissue(&g, &TissueParams { seed: 2, ..p });
        assert_ne!(a.view(), c.view());
    }

    #[test]
    fn tissue_cells_add_bodies_and_brighter_nuclei_and_keep_the_tubes() {
        let g = Grid::new([16, 64, 64], [0.5, 0.2, 0.2]).unwrap();
        let base = TissueParams {
            background_rms_dn: 0.0,
            ..Default::default()
        };
        let tubes = tissue(&g, &base);
        let with = TissueParams {
            cells: 6,
            ..base.clone()
        };
        let v = tissue(&g, &with);
        assert_eq!(v.view(), tissue(&g, &with).view(), "seeded");
        let extra = &v.view() - &tubes.view();
        // every changed voxel is a body (cell_dn), a nucleus on a body (cell + nucleus
        // Δn) or a partial-volume edge between: nothing exceeds one body + one nucleus per
        // overlapping cell, and both levels are present
        let body = extra
            .iter()
            .filter(|&&x| (x as f64 - with.cell_dn).abs() < 1e-6)
            .count();
        let nucleus = extra
            .iter()
            .filter(|&&x| (x as f64 - with.cell_dn - with.nucleus_dn).abs() < 1e-6)
            .count();
        assert!(
            body > 100 && nucleus > 20,
            "body {body}, nucleus {nucleus} voxels"
        );
        assert!(body > nucleus, "nuclei are smaller than their cells");
        assert!(extra.iter().all(|&x| x >= 0.0), "cells only add index");
        assert!(v.meta()["phantom"].contains("cells=6"));
    }
}
