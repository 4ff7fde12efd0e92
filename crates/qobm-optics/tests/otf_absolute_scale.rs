//! Absolute scale and sign.
//!
//! * 2D: a weak thin phase grating imaged by an exact partially coherent angular-spectrum
//!   model (incoherent sum over source points of |IFFT(P·FFT(e^{iφ}·plane wave))|², no
//!   linearisation) matches the otf2d prediction to ±1%.
//! * 3D, epi-mode: a z-asymmetric weak object imaged by a first-Born angular-spectrum model
//!   with light travelling toward −z (tests/common) matches otf3d's forward model to ±1%,
//!   and the same OTF with q_z flipped (light toward +z) does not.

mod common;

use std::f64::consts::PI;

use ndarray::{Array2, Array3};
use qobm_core::fft::{self, Direction};
use qobm_core::progress::Job;
use qobm_core::{fftfreq, Grid, Optics, C32};
use qobm_optics::{otf2d, otf3d, pair, Illumination, OtfOptions, Source};

/// Exact thin-screen partially coherent image of phase φ: Σ_u S(u)|IFFT(P·FFT(e^{iφ} e^{2πiu·x}))|².
fn screen_image(g: &Grid, o: &Optics, s: &Source, phi: &Array2<f64>) -> Array2<f64> {
    let sh = g.shape();
    let v = g.voxel_um();
    let (ny, nx) = (sh[1], sh[2]);
    let (fy, fx) = (fftfreq(ny, v[1]), fftfreq(nx, v[2]));
    let fc = o.na() / o.wavelength_um();
    let mut img = Array2::<f64>::zeros((ny, nx));
    for p in s.points() {
        let mut e = Array3::<C32>::zeros((1, ny, nx));
        for y in 0..ny {
            for x in 0..nx {
                let ph = phi[[y, x]] + 2.0 * PI * (p.fy * y as f64 * v[1] + p.fx * x as f64 * v[2]);
                e[[0, y, x]] = C32::new(ph.cos() as f32, ph.sin() as f32);
            }
        }
        fft::fft2_planes(&mut e, Direction::Forward);
        for y in 0..ny {
            for x in 0..nx {
                if fy[y] * fy[y] + fx[x] * fx[x] > fc * fc {
                    e[[0, y, x]] = C32::default();
                }
            }
        }
        fft::fft2_planes(&mut e, Direction::Inverse);
        for y in 0..ny {
            for x in 0..nx {
                img[[y, x]] += p.w * e[[0, y, x]].norm_sqr() as f64;
            }
        }
    }
    img
}

fn predict2d(t: &Array2<C32>, phi: &Array2<f64>) -> Array2<f64> {
    let (ny, nx) = phi.dim();
    let mut c =
        Array3::<C32>::from_shape_fn((1, ny, nx), |(_, y, x)| C32::new(phi[[y, x]] as f32, 0.0));
    fft::fft2_planes(&mut c, Direction::Forward);
    for ((_, y, x), v) in c.indexed_iter_mut() {
        *v *= t[[y, x]];
    }
    fft::fft2_planes(&mut c, Direction::Inverse);
    Array2::from_shape_fn((ny, nx), |(y, x)| c[[0, y, x]].re as f64)
}

fn max_rel(a: &Array2<f64>, b: &Array2<f64>) -> (f64, f64) {
    let m = b.iter().fold(0f64, |m, v| m.max(v.abs()));
    let e = a
        .iter()
        .zip(b.iter())
        .fold(0f64, |m, (x, y)| m.max((x - y).abs()));
    (e / m, m)
}

#[test]
fn thin_grating_pair_and_single_match_otf2d() {
    let g = Grid::new([1, 64, 64], [1.0, 0.15, 0.15]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::lobe(&g, &o, 0.55, 0.0, 0.2).unwrap();
    let eps = 1e-3;
    let Illumination::Pair(s1, s2) = pair(&s, 0.0) else {
        unreachable!()
    };
    let tp = otf2d(&g, &o, &Illumination::Pair(s1.clone(), s2.clone())).unwrap();
    let ts = otf2d(&g, &o, &Illumination::Single(s1.clone())).unwrap();
    // gratings: (k_y, k_x) in lattice units and phase offsets; a sum of several is still weak
    for (ky, kx, psi) in [
        (0i32, 3i32, 0.3f64),
        (0, 9, 1.1),
        (5, 5, -0.7),
        (2, 13, 2.0),
    ] {
        let phi = Array2::from_shape_fn((64, 64), |(y, x)| {
            eps * (2.0 * PI * (ky as f64 * y as f64 + kx as f64 * x as f64) / 64.0 + psi).cos()
        });
        let i1 = screen_image(&g, &o, &s1, &phi);
        let i2 = screen_image(&g, &o, &s2, &phi);
        let d = Array2::from_shape_fn((64, 64), |(y, x)| {
            (i1[[y, x]] - i2[[y, x]]) / (i1[[y, x]] + i2[[y, x]])
        });
        let (e, m) = max_rel(&d, &predict2d(&tp, &phi));
        eprintln!("grating ({ky},{kx}) pair: amplitude {m:.3e}, rel err {e:.2e}");
        assert!(
            m > 0.05 * eps,
            "grating ({ky},{kx}): prediction too weak to test ({m})"
        );
        assert!(e < 0.01, "pair grating ({ky},{kx}): rel err {e}");
        let i0 = common::i0(&g, &o, &s1.weights().to_owned());
        let rel = i1.map(|v| v / i0 - 1.0);
        let (e, m) = max_rel(&rel, &predict2d(&ts, &phi));
        assert!(
            m > 0.05 * eps && e < 0.01,
            "single grating ({ky},{kx}): rel err {e}, amplitude {m}"
        );
    }
}

#[test]
fn epi_born_model_matches_otf3d_and_pins_the_qz_sign() {
    let g = Grid::new([16, 48, 48], [0.35, 0.15, 0.15]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::lobe(&g, &o, 0.5, 0.0, 0.3).unwrap();
    // z-asymmetric object: band-limited random structure in planes 3..=6 only
    let full = common::band_limited_object(&g, 1.8, 10.0, 3);
    let dn = Array3::from_shape_fn((16, 48, 48), |(z, y, x)| {
        if (3..=6).contains(&z) {
            1e-3 * full[[z, y, x]]
        } else {
            0.0
        }
    });
    let opts = OtfOptions {
        pad_z: Some(112),
        pad_xy: Some(0),
        ..Default::default()
    };
    for il in [Illumination::Single(s.clone()), pair(&s, 0.0)] {
        let otf = otf3d(&g, &o, &il, &opts, &Job::silent()).unwrap();
        let pred = otf.apply(dn.view()).unwrap();
        let (w, norm) = match &il {
            Illumination::Single(a) => (
                a.weights().to_owned(),
                common::i0(&g, &o, &a.weights().to_owned()),
            ),
            Illumination::Pair(a, b) => (
                &a.weights() - &b.weights(),
                common::i0(&g, &o, &a.weights().to_owned())
                    + common::i0(&g, &o, &b.weights().to_owned()),
            ),
        };
        let model = common::born_epi_model(&g, &o, &w, norm, &dn);
        let e = common::rel_max_err(&pred, &model);
        let amp = model.iter().fold(0f32, |m, v| m.max(v.abs()));
        eprintln!(
            "epi Born model vs otf3d ({}): amplitude {amp:.3e}, rel max err {e:.2e}",
            if otf.pair { "pair" } else { "single" }
        );
        assert!(e < 0.01, "rel err {e}");
        if !otf.pair {
            // flipping q_z (light toward +z) must be clearly wrong for a single LED
            let mut flipped = otf.clone();
            let nz = otf.pad[0];
            for ((z, y, x), v) in flipped.data.indexed_iter_mut() {
                *v = otf.data[[(nz - z) % nz, y, x]];
            }
            let ef = common::rel_max_err(&flipped.apply(dn.view()).unwrap(), &model);
            eprintln!("with q_z flipped: rel max err {ef:.2e}");
            assert!(
                ef > 0.2,
                "flipped q_z still matches ({ef}): the test cannot see the sign"
            );
        }
    }
}
