//! f32 round-trip accuracy of the FFT engine.
//!
//! Bound: for a forward then inverse transform of N = nz·ny·nx points in f32, the relative
//! L2 error ‖ifft(fft(x)) − x‖ / ‖x‖ stays below 1e-6 · log2 N (each of the log2 N butterfly
//! stages adds O(ε_f32 ≈ 6e-8) relative error; the constant leaves ~10× headroom over what
//! rustfft achieves). A missing or doubled 1/N, or one axis left untransformed, is O(1).

use ndarray::Array3;
use qobm_core::fft::{self, Direction};
use qobm_core::C32;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn rel_l2_c(a: &Array3<C32>, b: &Array3<C32>) -> f64 {
    let mut num = 0.0f64;
    let mut den = 0.0f64;
    for (x, y) in a.iter().zip(b.iter()) {
        num += ((x - y).norm_sqr()) as f64;
        den += y.norm_sqr() as f64;
    }
    (num / den).sqrt()
}

fn bound(shape: [usize; 3]) -> f64 {
    1e-6 * (shape.iter().product::<usize>() as f64).log2()
}

const SHAPES: [[usize; 3]; 5] = [
    [32, 64, 64],
    [30, 45, 50],
    [17, 19, 23],
    [1, 128, 243],
    [64, 1, 125],
];

#[test]
fn complex_round_trip_error_is_below_bound() {
    for (i, &sh) in SHAPES.iter().enumerate() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(100 + i as u64);
        let x = Array3::from_shape_simple_fn((sh[0], sh[1], sh[2]), || {
            C32::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0))
        });
        let mut y = x.clone();
        fft::fft3(&mut y, Direction::Forward);
        // Parseval (forward unnormalised): Σ|X|² = N Σ|x|², so the forward scale is checked
        // on its own, not only in combination with the inverse.
        let n = x.len() as f64;
        let ex: f64 = x.iter().map(|v| v.norm_sqr() as f64).sum();
        let ey: f64 = y.iter().map(|v| v.norm_sqr() as f64).sum();
        assert!(
            (ey / (n * ex) - 1.0).abs() < 1e-5,
            "Parseval {sh:?}: {}",
            ey / (n * ex)
        );
        fft::fft3(&mut y, Direction::Inverse);
        let e = rel_l2_c(&y, &x);
        eprintln!(
            "c2c round trip {sh:?}: rel L2 {e:.3e} (bound {:.3e})",
            bound(sh)
        );
        assert!(
            e < bound(sh),
            "c2c round trip {sh:?}: rel L2 {e:e} >= {:e}",
            bound(sh)
        );
    }
}

#[test]
fn real_round_trip_error_is_below_bound() {
    for (i, &sh) in SHAPES.iter().enumerate() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(200 + i as u64);
        let x = Array3::from_shape_simple_fn((sh[0], sh[1], sh[2]), || rng.gen_range(-1.0f32..1.0));
        let y = fft::irfft3(fft::rfft3(x.view()), sh[2]);
        let mut num = 0.0f64;
        let mut den = 0.0f64;
        for (a, b) in y.iter().zip(x.iter()) {
            num += ((a - b) as f64).powi(2);
            den += (*b as f64).powi(2);
        }
        let e = (num / den).sqrt();
        eprintln!(
            "r2c round trip {sh:?}: rel L2 {e:.3e} (bound {:.3e})",
            bound(sh)
        );
        assert!(
            e < bound(sh),
            "r2c round trip {sh:?}: rel L2 {e:e} >= {:e}",
            bound(sh)
        );
    }
}

#[test]
fn plane_round_trip_error_is_below_bound() {
    let sh = [8, 96, 75];
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(300);
    let x = Array3::from_shape_simple_fn((sh[0], sh[1], sh[2]), || {
        C32::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0))
    });
    let mut y = x.clone();
    fft::fft2_planes(&mut y, Direction::Forward);
    fft::fft2_planes(&mut y, Direction::Inverse);
    let b = 1e-6 * ((sh[1] * sh[2]) as f64).log2();
    let e = rel_l2_c(&y, &x);
    assert!(e < b, "fft2_planes round trip: rel L2 {e:e} >= {b:e}");
}

#[test]
fn large_real_transforms_agree_with_the_complex_transform() {
    // Outputs of >= 4 MiB take the huge-page-advised allocation path; the r2c half
    // spectrum must equal the first nx/2+1 columns of the complex FFT of the same data.
    let sh = [8, 256, 512];
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(400);
    let x = Array3::from_shape_simple_fn((sh[0], sh[1], sh[2]), || rng.gen_range(-1.0f32..1.0));
    let half = fft::rfft3(x.view());
    let nh = sh[2] / 2 + 1;
    assert!(half.len() * 8 >= 4 << 20);
    let full = fft::fft3_real(x.view());
    let want = full.slice(ndarray::s![.., .., ..nh]).to_owned();
    let e = rel_l2_c(&half, &want);
    assert!(e < 2e-6, "rfft3 vs fft3_real: rel L2 {e:e}");
    let back = fft::irfft3(half, sh[2]);
    let mut num = 0.0f64;
    let mut den = 0.0f64;
    for (a, b) in back.iter().zip(x.iter()) {
        num += ((a - b) as f64).powi(2);
        den += (*b as f64).powi(2);
    }
    let e = (num / den).sqrt();
    assert!(e < bound(sh), "irfft3 round trip {sh:?}: rel L2 {e:e}");
}
