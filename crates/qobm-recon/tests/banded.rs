//! The band-limited whole-field Tikhonov (`BandedPlan`) against the padded-volume solve it
//! replaces (`TikhonovPlan` on the same padded grid, built from the full half spectra of
//! `otf3d_half`): bit for bit at one α for one and two stacks, even and odd axes, zero
//! and mirrored z padding, the default (PSF) lateral padding; the same α by GCV and by
//! the discrepancy principle; and a NaN in a plane named by stack, plane and pixel.

use ndarray::Array3;
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::{otf3d_half, otf3d_support, pair, OtfOptions, Source, Target};
use qobm_recon::{Alpha, BandedPlan, ReconError, TikhonovPlan};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn optics() -> Optics {
    Optics::new(0.72, 1.4, 0.7).unwrap()
}

#[allow(clippy::result_large_err)] // the closures return the crate's own Result type
/// Both plans of `n` pairs (azimuths 0°, 90°, …) on `grid` with `opts`.
fn plans(grid: &Grid, opts: &OtfOptions, n: usize, mode: PadMode) -> (TikhonovPlan, BandedPlan) {
    let o = optics();
    let s = Source::lobe(grid, &o, 0.5, 0.0, 0.2).unwrap();
    let job = Job::silent();
    let az = |k: usize| 90.0 * k as f64 + 7.0;
    let mut pad = [0; 3];
    let halves: Vec<_> = (0..n)
        .map(|k| {
            let h = otf3d_half(grid, &o, &pair(&s, az(k)), opts, &job).unwrap();
            pad = h.pad;
            h.data
        })
        .collect();
    let mut it = halves.into_iter();
    let full =
        TikhonovPlan::from_half_fn(n, grid.shape(), pad, mode, |_| Ok(it.next().unwrap())).unwrap();
    let banded = BandedPlan::from_support_fn(n, grid.shape(), mode, |k| {
        Ok(otf3d_support(grid, &o, &pair(&s, az(k)), opts, &job)?)
    })
    .unwrap();
    (full, banded)
}

/// Difference-like data: the forward model of a few beads would do, but any data test the
/// linear algebra; smooth random structure plus white noise.
fn data(shape: [usize; 3], seed: u64) -> Array3<f32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let c: Vec<[f64; 3]> = (0..3)
        .map(|_| {
            [
                rng.gen_range(0.0..shape[0] as f64),
                rng.gen_range(0.0..shape[1] as f64),
                rng.gen_range(0.0..shape[2] as f64),
            ]
        })
        .collect();
    Array3::from_shape_fn((shape[0], shape[1], shape[2]), |(z, y, x)| {
        let mut v = 0.0;
        for p in &c {
            let r2 = ((z as f64 - p[0]) / 2.0).powi(2)
                + ((y as f64 - p[1]) / 4.0).powi(2)
                + ((x as f64 - p[2]) / 4.0).powi(2);
            v += (x as f64 - p[2]) * (-r2).exp() * 0.01;
        }
        (v + rng.gen_range(-1e-3..1e-3)) as f32
    })
}

fn bits_equal(a: &Array3<f32>, b: &Array3<f32>) -> bool {
    a.dim() == b.dim() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn banded_solve_is_the_padded_solve_bit_for_bit() {
    let exact = |z, xy| OtfOptions {
        target: Target::Dn,
        pad_z: Some(z),
        pad_xy: Some(xy),
        ..Default::default()
    };
    let default_xy = OtfOptions {
        pad_z: Some(0),
        ..Default::default()
    };
    let job = Job::silent();
    for (i, (shape, voxel, opts, mode)) in [
        ([10, 40, 36], [0.4, 0.15, 0.15], exact(0, 8), PadMode::Zero), // even
        ([9, 33, 35], [0.4, 0.15, 0.15], exact(3, 5), PadMode::Zero),  // odd, z padded
        (
            [7, 32, 30],
            [0.4, 0.15, 0.15],
            exact(5, 6),
            PadMode::Reflect,
        ), // z mirrored
        ([6, 24, 24], [0.5, 0.12, 0.12], default_xy, PadMode::Zero),   // PSF padding
        ([6, 16, 16], [0.5, 0.3, 0.3], exact(0, 4), PadMode::Zero),    // coarse: the band fills
    ]
    .into_iter()
    .enumerate()
    {
        let g = Grid::new(shape, voxel).unwrap();
        for n in [1, 2] {
            let (full, banded) = plans(&g, &opts, n, mode);
            assert_eq!(banded.pad_shape(), full.pad_shape(), "case {i}");
            assert_eq!(banded.s_max().to_bits(), full.s_max().to_bits(), "case {i}");
            let d: Vec<Array3<f32>> = (0..n)
                .map(|k| data(shape, 10 * i as u64 + k as u64))
                .collect();
            let v: Vec<_> = d.iter().map(|a| a.view()).collect();
            let a = Alpha::Fixed(1e-3 * full.s_max());
            let (xf, _) = full.solve(&v, a, &job).unwrap();
            let (xb, _) = banded.solve(&v, a, &job).unwrap();
            assert!(xf.iter().any(|v| v.abs() > 0.0));
            assert!(
                bits_equal(&xf, &xb),
                "case {i}, K = {n}: max |diff| {}",
                xf.iter()
                    .zip(&xb)
                    .fold(0f32, |m, (a, b)| m.max((a - b).abs()))
            );
            // The automatic rules on the banded statistics: the same α (the sums run in
            // another order, so to rounding).
            for rule in [Alpha::Gcv, Alpha::Discrepancy { tau: 1.0 }] {
                let (_, cf) = full.solve(&v, rule, &job).unwrap();
                let (xb, cb) = banded.solve(&v, rule, &job).unwrap();
                let rel = (cb.alpha / cf.alpha - 1.0).abs();
                assert!(
                    rel < 1e-6,
                    "case {i}, K = {n}, {rule:?}: α {} vs {}",
                    cb.alpha,
                    cf.alpha
                );
                let np = (cb.noise_power / cf.noise_power - 1.0).abs();
                assert!(
                    np < 1e-6,
                    "case {i}, K = {n}: noise power {} vs {}",
                    cb.noise_power,
                    cf.noise_power
                );
                let (xf2, _) = full.solve(&v, Alpha::Fixed(cb.alpha), &job).unwrap();
                assert!(bits_equal(&xf2, &xb), "case {i}, K = {n}, {rule:?}: x");
            }
        }
    }
}

#[test]
fn the_band_is_a_fraction_of_the_half_spectrum() {
    // 0.119 µm pixels, NA 0.7 at 0.72 µm: 2NA/λ0 = 1.94 cycles/µm of 4.2 at Nyquist.
    let g = Grid::new([4, 128, 128], [0.5, 0.119, 0.119]).unwrap();
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    let (_, b) = plans(&g, &opts, 1, PadMode::Zero);
    let frac = b.columns() as f64 / (128.0 * 65.0);
    let disk = std::f64::consts::PI * (2.0 * 0.7 / 0.72 * 0.119f64).powi(2);
    assert!((frac / disk - 1.0).abs() < 0.05, "{frac} vs {disk}");
}

#[test]
fn a_nan_in_a_plane_is_named() {
    let g = Grid::new([10, 24, 24], [0.4, 0.15, 0.15]).unwrap();
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(4),
        ..Default::default()
    };
    let (_, b) = plans(&g, &opts, 2, PadMode::Zero);
    let d0 = data(g.shape(), 1);
    let mut d1 = data(g.shape(), 2);
    d1[[9, 5, 7]] = f32::NAN;
    let err = b
        .solve(&[d0.view(), d1.view()], Alpha::Gcv, &Job::silent())
        .unwrap_err();
    match &err {
        ReconError::NonFinite {
            source_name,
            plane,
            y,
            x,
            ..
        } => assert_eq!((source_name.as_str(), *plane, *y, *x), ("stack 1", 9, 5, 7)),
        e => panic!("{e}"),
    }
    let short = Array3::<f32>::zeros((9, 24, 24));
    assert!(b
        .solve(&[d0.view(), short.view()], Alpha::Gcv, &Job::silent())
        .is_err());
}
