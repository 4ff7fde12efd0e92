//! Held-out scenes of `qobm bench recon --suite held-out`: phantoms not used to tune any
//! default (other radii, Δn and depths, a bead off-centre, two beads at different depths, a
//! deep stack, a cell-like scene), built from qobm-sim's public phantom API with every
//! object's position kept for scoring, and the scores that need more than one bead:
//! a granule's excess projected path, the volume's Δn mass and the floor in empty planes.

use ndarray::{Array3, ArrayView3};
use qobm_core::Grid;
use qobm_recon::metrics::{projected_opl, ring_path, Bead};
use qobm_sim::phantom::{add_shape, center_of, Shape};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// A scene: the truth Δn and the objects scored in it (each a sphere with its true local
/// Δn, i.e. its own contrast plus whatever it is embedded in).
pub(super) struct Scene {
    /// Row label.
    pub name: String,
    /// The grid the truth lives on.
    pub grid: Grid,
    /// True Δn.
    pub truth: Array3<f32>,
    /// Scored objects: (label, sphere with its true local Δn).
    pub objects: Vec<(String, Bead)>,
    /// Whether the objects are granules inside a body (scored by excess path, summarised).
    pub cell: bool,
}

/// Spheres `(offset from the grid centre [z, y, x] µm, radius µm, Δn)` on `grid`.
pub(super) fn beads(name: &str, grid: Grid, spheres: &[([f64; 3], f64, f64)]) -> Scene {
    let s = grid.shape();
    let c = center_of(&grid);
    let mut a = Array3::<f32>::zeros((s[0], s[1], s[2]));
    let mut objects = Vec::new();
    for (k, &(off, r, dn)) in spheres.iter().enumerate() {
        let p = [0, 1, 2].map(|i| c[i] + off[i]);
        add_shape(&mut a, &grid, &Shape::sphere(p, r), dn);
        let label = if spheres.len() == 1 {
            "bead".to_string()
        } else {
            format!("bead {} (z {:+.1} µm)", k + 1, off[0])
        };
        objects.push((
            label,
            Bead {
                center_um: p,
                radius_um: r,
                dn,
            },
        ));
    }
    Scene {
        name: name.into(),
        grid,
        truth: a,
        objects,
        cell: false,
    }
}

/// A cell-like scene: an ellipsoidal low-contrast body (semi-axes `body_um`, Δn `body_dn`)
/// centred on the grid, a nucleus (semi-axes 0.45× the body's, +`nucleus_dn`, offset in x)
/// and `granules` spheres of radius `granule_r_um` (+`granule_dn`) placed at seeded random
/// positions inside the body, outside the nucleus and apart from each other.
pub(super) struct CellSpec {
    pub body_um: [f64; 3],
    pub body_dn: f64,
    pub nucleus_dn: f64,
    pub granules: usize,
    pub granule_r_um: (f64, f64),
    pub granule_dn: f64,
    pub seed: u64,
}

/// Builds the cell scene of `spec` on `grid` (see [`CellSpec`]).
pub(super) fn cell(name: &str, grid: Grid, spec: &CellSpec) -> Scene {
    let s = grid.shape();
    let c = center_of(&grid);
    let mut a = Array3::<f32>::zeros((s[0], s[1], s[2]));
    let body = spec.body_um;
    add_shape(
        &mut a,
        &grid,
        &Shape::Ellipsoid {
            center: c,
            semi: body,
        },
        spec.body_dn,
    );
    let nsemi = body.map(|v| 0.45 * v);
    let nc = [c[0], c[1], c[2] + 0.3 * body[2]];
    add_shape(
        &mut a,
        &grid,
        &Shape::Ellipsoid {
            center: nc,
            semi: nsemi,
        },
        spec.nucleus_dn,
    );
    let inside = |p: [f64; 3], cen: [f64; 3], semi: [f64; 3]| {
        (0..3)
            .map(|i| ((p[i] - cen[i]) / semi[i]).powi(2))
            .sum::<f64>()
            <= 1.0
    };
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(spec.seed);
    let mut objects: Vec<(String, Bead)> = vec![(
        "nucleus".into(),
        Bead {
            center_um: nc,
            radius_um: nsemi.iter().cloned().fold(f64::INFINITY, f64::min),
            dn: spec.body_dn + spec.nucleus_dn,
        },
    )];
    let mut placed: Vec<([f64; 3], f64)> = Vec::new();
    for _ in 0..spec.granules {
        for _ in 0..500 {
            let r = rng.gen_range(spec.granule_r_um.0..=spec.granule_r_um.1);
            let p = [0, 1, 2].map(|i| c[i] + rng.gen_range(-1.0..1.0) * body[i]);
            // inside the body and outside the nucleus by a margin r, ≥ 4r from other granules
            // (so each granule's annulus of the excess-path score holds no other granule)
            let ok = inside(p, c, body.map(|v| (v - r).max(1e-3)))
                && !inside(p, nc, nsemi.map(|v| v + 2.0 * r))
                && placed.iter().all(|(q, rq)| {
                    let d2: f64 = (0..3).map(|i| (p[i] - q[i]).powi(2)).sum();
                    let lat = ((p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
                    d2.sqrt() > 4.0 * (r + rq) || lat > 3.0 * (r + rq)
                });
            if ok {
                add_shape(&mut a, &grid, &Shape::sphere(p, r), spec.granule_dn);
                placed.push((p, r));
                objects.push((
                    format!("granule {}", placed.len()),
                    Bead {
                        center_um: p,
                        radius_um: r,
                        dn: spec.body_dn + spec.granule_dn,
                    },
                ));
                break;
            }
        }
    }
    Scene {
        name: name.into(),
        grid,
        truth: a,
        objects,
        cell: true,
    }
}


/// A granule's excess projected path (µm): the mean column ∫x dz within R/2 of its axis
/// minus the mean over the annulus 1.5R … 2.5R (the body and nucleus around it, and any
/// offset of the planes, cancel). Scored against the same quantity of the truth.
pub(super) fn excess_path(x: ArrayView3<f32>, grid: &Grid, b: &Bead) -> f64 {
    let r = b.radius_um;
    projected_opl(x, grid, b) - ring_path(x, grid, b, 1.5 * r, 2.5 * r)
}

/// Σx / Σtruth: the Δn mass of the volume relative to the truth's.
pub(super) fn mass_ratio(x: ArrayView3<f32>, truth: ArrayView3<f32>) -> f64 {
    let s = |a: ArrayView3<f32>| a.iter().map(|&v| v as f64).sum::<f64>();
    s(x) / s(truth)
}

/// The mean Δn of `x` over the planes where the truth is 0 everywhere (NaN when none is).
pub(super) fn empty_plane_floor(x: ArrayView3<f32>, truth: ArrayView3<f32>) -> f64 {
    let (mut s, mut n) = (0f64, 0usize);
    for (xp, tp) in x.outer_iter().zip(truth.outer_iter()) {
        if tp.iter().all(|&v| v == 0.0) {
            s += xp.iter().map(|&v| v as f64).sum::<f64>();
            n += xp.len();
        }
    }
    if n > 0 {
        s / n as f64
    } else {
        f64::NAN
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The scores of the truth against itself are the ideal ones, and a uniform offset of
    /// every plane cancels in the excess path but not in the mass or the floor.
    #[test]
    fn truth_scores_itself_ideally_and_the_excess_path_ignores_plane_offsets() {
        let g = Grid::new([24, 64, 64], [0.4, 0.12, 0.12]).unwrap();
        let spec = CellSpec {
            body_um: [2.0, 3.0, 3.0],
            body_dn: 0.005,
            nucleus_dn: 0.005,
            granules: 4,
            granule_r_um: (0.3, 0.4),
            granule_dn: 0.02,
            seed: 2,
        };
        let s = cell("c", g, &spec);
        assert!(s.objects.len() >= 3, "{} objects", s.objects.len());
        let t = s.truth.view();
        assert!((mass_ratio(t, t) - 1.0).abs() < 1e-12);
        assert_eq!(empty_plane_floor(t, t), 0.0);
        let lifted = s.truth.mapv(|v| v + 0.003);
        assert!((empty_plane_floor(lifted.view(), t) - 0.003).abs() < 1e-6);
        assert!(mass_ratio(lifted.view(), t) > 1.5);
        for (_, b) in &s.objects[1..] {
            let (e0, e1) = (
                excess_path(t, &s.grid, b),
                excess_path(lifted.view(), &s.grid, b),
            );
            // a granule of radius R, Δn 0.02: ∫ over the central disc ≈ 2·0.02·R·0.9
            assert!(e0 > 0.02 * b.radius_um, "excess {e0}");
            assert!((e0 - e1).abs() < 1e-3 * e0.abs().max(1e-3), "{e0} vs {e1}");
        }
    }
}
