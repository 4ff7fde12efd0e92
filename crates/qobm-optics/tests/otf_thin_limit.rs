//! Thin limit: the fast 3D OTF's z = 0 plane equals the thin-slab 2D OTF, and otf2d equals
//! seed Eq. 9 summed by naive loops written here.

mod common;

use common::{ifft_z, signed};
use ndarray::Array2;
use qobm_core::progress::Job;
use qobm_core::{fftfreq, Grid, Optics, C32};
use qobm_optics::{otf2d, otf2d_born, otf3d, pair, Illumination, OtfOptions, Source};

/// Naive Σ_u S P(u) [g(u+q) − g(u−q)] · i / I0 with g = P (Eq. 9) or P·n0/(λ0 η) (Born).
fn naive(grid: &Grid, o: &Optics, w: &Array2<f64>, i0: f64, born: bool) -> Array2<C32> {
    let s = grid.shape();
    let v = grid.voxel_um();
    let (ny, nx) = (s[1], s[2]);
    let (fy, fx) = (fftfreq(ny, v[1]), fftfreq(nx, v[2]));
    let fc = o.na() / o.wavelength_um();
    let r = o.n0() / o.wavelength_um();
    let g = |ky: i64, kx: i64| {
        let (y, x) = (
            ky as f64 / (ny as f64 * v[1]),
            kx as f64 / (nx as f64 * v[2]),
        );
        if y * y + x * x > fc * fc {
            0.0
        } else if born {
            r / (r * r - y * y - x * x).sqrt()
        } else {
            1.0
        }
    };
    let mut t = Array2::<C32>::zeros((ny, nx));
    for qy in 0..ny {
        for qx in 0..nx {
            let (ky, kx) = (signed(qy, ny), signed(qx, nx));
            let mut acc = 0.0;
            for ((uy, ux), &wt) in w.indexed_iter() {
                if wt == 0.0 || fy[uy] * fy[uy] + fx[ux] * fx[ux] > fc * fc {
                    continue;
                }
                let (sy, sx) = (signed(uy, ny), signed(ux, nx));
                acc += wt * (g(sy + ky, sx + kx) - g(sy - ky, sx - kx));
            }
            t[[qy, qx]] = C32::new(0.0, (acc / i0) as f32);
        }
    }
    t
}

fn setup() -> (Grid, Optics, Source) {
    let g = Grid::new([8, 40, 40], [0.3, 0.12, 0.12]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::lobe(&g, &o, 0.45, 25.0, 0.2).unwrap();
    (g, o, s)
}

#[test]
fn otf2d_equals_naive_eq9_single_and_pair() {
    let (g, o, s) = setup();
    let i0s = common::i0(&g, &o, &s.weights().to_owned());
    let t = otf2d(&g, &o, &Illumination::Single(s.clone())).unwrap();
    let n = naive(&g, &o, &s.weights().to_owned(), i0s, false);
    let e = common::rel_max_err_c(t.iter(), n.iter());
    assert!(e < 1e-5, "single: rel err {e}");
    let Illumination::Pair(a, b) = pair(&s, 0.0) else {
        unreachable!()
    };
    let w = &a.weights() - &b.weights();
    let i0p =
        common::i0(&g, &o, &a.weights().to_owned()) + common::i0(&g, &o, &b.weights().to_owned());
    let t = otf2d(&g, &o, &Illumination::Pair(a, b)).unwrap();
    let n = naive(&g, &o, &w, i0p, false);
    let e = common::rel_max_err_c(t.iter(), n.iter());
    assert!(e < 1e-5, "pair: rel err {e}");
}

#[test]
fn fast_z0_plane_equals_thin_slab_otf() {
    let (g, o, s) = setup();
    let il = pair(&s, 0.0);
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    let otf = otf3d(&g, &o, &il, &opts, &Job::silent()).unwrap();
    let h = ifft_z(&otf.data);
    // T_Δn = Δz · FFT_z(h): h(q, 0) = ifft_z(T)[0]/Δz; per phase φ = k0 Δn Δz: / k0.
    let s3 = (1.0 / (o.k0() * g.voxel_um()[0])) as f32;
    let plane: Array2<C32> = h.index_axis(ndarray::Axis(0), 0).map(|v| v * s3);
    let born = otf2d_born(&g, &o, &il).unwrap();
    let e = common::rel_max_err_c(plane.iter(), born.iter());
    assert!(e < 2e-5, "fast z=0 vs otf2d_born: {e}");
    let Illumination::Pair(a, b) = &il else {
        unreachable!()
    };
    let i0p =
        common::i0(&g, &o, &a.weights().to_owned()) + common::i0(&g, &o, &b.weights().to_owned());
    let n = naive(&g, &o, &(&a.weights() - &b.weights()), i0p, true);
    let e = common::rel_max_err_c(plane.iter(), n.iter());
    assert!(e < 2e-5, "fast z=0 vs naive Born sum: {e}");
    // The thin-screen Eq. 9 differs only by the obliquity n0/(λ0 η) ≤ 1/cos θ_max.
    let eq9 = otf2d(&g, &o, &il).unwrap();
    let m = eq9.iter().fold(0f32, |m, v| m.max(v.norm()));
    let cmax = 1.0 / (1.0 - (0.7f32 / 1.4).powi(2)).sqrt();
    for (p, q) in plane.iter().zip(eq9.iter()) {
        assert!(p.norm() <= q.norm() * cmax + 1e-4 * m);
    }
}
