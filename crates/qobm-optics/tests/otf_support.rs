//! The OTF vanishes outside the theoretical support: laterally |q| ≤ NA/λ0 + NA_ill/λ0,
//! axially the Ewald caps q_z ∈ ±{η(u) − η(u+q)} swept over the source disc and pupil
//! (computed here by fine continuous sampling, independent of the lattice code). The
//! reference evaluation is exactly zero there; the fast one carries the leakage of the
//! z-truncated PSF, bounded here by 0.5/distance (in q_z bins).

use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::{otf3d, Illumination, Method, OtfOptions, Source};

fn signed(i: usize, n: usize) -> i64 {
    if i < n.div_ceil(2) {
        i as i64
    } else {
        i as i64 - n as i64
    }
}

#[test]
fn otf_vanishes_outside_ewald_cap_support() {
    let (nz, n, dz, dx) = (48usize, 40usize, 0.3, 0.12);
    let g = Grid::new([nz, n, n], [dz, dx, dx]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let na_ill = 0.4;
    let s = Source::disc(&g, &o, na_ill).unwrap();
    let il = Illumination::Single(s);
    let fc = 0.7 / 0.72;
    let fs = na_ill / 0.72;
    let r = 1.4 / 0.72;
    let eta = |y: f64, x: f64| (r * r - y * y - x * x).sqrt();
    let df = 1.0 / (n as f64 * dx);
    let dqz = 1.0 / (nz as f64 * dz);
    for method in [Method::Reference, Method::Fast] {
        let opts = OtfOptions {
            method,
            pad_z: Some(0),
            pad_xy: Some(0),
            ..Default::default()
        };
        let t = otf3d(&g, &o, &il, &opts, &Job::silent()).unwrap().data;
        let mx = t.iter().fold(0f32, |m, v| m.max(v.norm()));
        let (mut worst_lat, mut worst_ax) = (0f32, 0f32);
        // worst leak at ≥ 2, 4, 8, 16 bins from the caps
        let mut by_dist = [0f32; 4];
        for iy in 0..n {
            for ix in 0..n {
                let (qy, qx) = (signed(iy, n) as f64 * df, signed(ix, n) as f64 * df);
                let qn = (qy * qy + qx * qx).sqrt();
                if qn > fc + fs + 1e-9 {
                    for z in 0..nz {
                        worst_lat = worst_lat.max(t[[z, iy, ix]].norm());
                    }
                    continue;
                }
                // q_z range of both caps (epi sign: −(η(u+q) − η(u)) and −(η(u) − η(u−q)))
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                let m = 60;
                for a in -m..=m {
                    for b in -m..=m {
                        let (uy, ux) = (a as f64 / m as f64 * fs, b as f64 / m as f64 * fs);
                        if uy * uy + ux * ux > fs * fs {
                            continue;
                        }
                        for sg in [1.0, -1.0] {
                            let (fy, fx) = (uy + sg * qy, ux + sg * qx);
                            if fy * fy + fx * fx <= fc * fc {
                                let qz = sg * (eta(uy, ux) - eta(fy, fx));
                                lo = lo.min(qz);
                                hi = hi.max(qz);
                            }
                        }
                    }
                }
                if lo > hi {
                    continue;
                }
                for z in 0..nz {
                    let qz = signed(z, nz) as f64 * dqz;
                    let d = ((lo - qz).max(qz - hi) / dqz) as f32;
                    if d > 1.5 {
                        worst_ax = worst_ax.max(t[[z, iy, ix]].norm());
                    }
                    for (k, m) in [2.0, 4.0, 8.0, 16.0].iter().enumerate() {
                        if d >= *m {
                            by_dist[k] = by_dist[k].max(t[[z, iy, ix]].norm() / mx);
                        }
                    }
                }
            }
        }
        eprintln!("{method:?}: leak at >= 2/4/8/16 bins {by_dist:?}");
        eprintln!(
            "{method:?}: outside lateral support {:.2e}, outside axial caps {:.2e} (of max)",
            worst_lat / mx,
            worst_ax / mx
        );
        assert!(
            worst_lat <= 1e-5 * mx,
            "{method:?}: lateral leak {}",
            worst_lat / mx
        );
        if method == Method::Reference {
            assert!(
                worst_ax <= 1e-6 * mx,
                "reference: axial leak {}",
                worst_ax / mx
            );
        } else {
            // The fast TF is the exact DFT of the PSF truncated to the z window: outside the
            // caps it carries the Dirichlet leakage of that truncation, decaying ~1/distance.
            for (k, m) in [2.0f32, 4.0, 8.0, 16.0].iter().enumerate() {
                assert!(
                    by_dist[k] <= 0.5 / m,
                    "fast: leak {} at >= {m} bins",
                    by_dist[k]
                );
            }
        }
    }
}
