//! Tikhonov (seed Eq. 17, f32 FFT path) against an independent dense f64 solve of the
//! normal equations built without any FFT, on prime sizes.

mod common;

use common::{dft3, forward_f64};
use ndarray::Array3;
use num_complex::Complex64;
use qobm_core::{fft::PadMode, fftfreq, progress::Job, C32};
use qobm_recon::{Alpha, TikhonovPlan};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

const SHAPE: [usize; 3] = [5, 7, 11];

fn signed(n: usize) -> Vec<i64> {
    fftfreq(n, 1.0 / n as f64)
        .iter()
        .map(|v| v.round() as i64)
        .collect()
}

/// Hermitian OTF: even magnitude, odd phase, even support mask.
fn otf(seed: f64, mask: impl Fn(i64, i64, i64) -> bool) -> Array3<C32> {
    let (sz, sy, sx) = (signed(SHAPE[0]), signed(SHAPE[1]), signed(SHAPE[2]));
    Array3::from_shape_fn((SHAPE[0], SHAPE[1], SHAPE[2]), |(z, y, x)| {
        let (a, b, c) = (sz[z], sy[y], sx[x]);
        if !mask(a, b, c) {
            return C32::new(0.0, 0.0);
        }
        let mag = 1.0 + 0.4 * ((a + 2 * b + 3 * c) as f64 * seed).cos();
        let ph = 0.7 * seed * (a + 2 * b - c) as f64;
        let v = Complex64::from_polar(mag, ph);
        C32::new(v.re as f32, v.im as f32)
    })
}

fn otfs() -> Vec<Array3<C32>> {
    vec![
        otf(1.0, |z, _, x| x.abs() <= 3 && z.abs() <= 1),
        otf(1.7, |z, y, _| y.abs() <= 2 && z.abs() <= 2),
    ]
}

fn random(seed: u64) -> Array3<f64> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    Array3::from_shape_fn((SHAPE[0], SHAPE[1], SHAPE[2]), |_| rng.gen_range(-1.0..1.0))
}

/// Solves A x = b by Gaussian elimination with partial pivoting (f64).
fn solve_dense(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for c in 0..n {
        let p = (c..n)
            .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
            .unwrap();
        a.swap(c, p);
        b.swap(c, p);
        for r in c + 1..n {
            let f = a[r][c] / a[c][c];
            if f != 0.0 {
                let (top, bottom) = a.split_at_mut(r);
                for (x, y) in bottom[0][c..].iter_mut().zip(&top[c][c..]) {
                    *x -= f * y;
                }
                b[r] -= f * b[c];
            }
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let s: f64 = (r + 1..n).map(|k| a[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    x
}

#[test]
fn tikhonov_matches_dense_f64_normal_equations_on_prime_sizes() {
    let t = otfs();
    let n: usize = SHAPE.iter().product();
    // Dense convolution matrices, one column per unit vector (no FFT involved).
    let mut cols: Vec<Vec<Vec<f64>>> = vec![Vec::new(), Vec::new()];
    for j in 0..n {
        let mut e = Array3::<f64>::zeros((SHAPE[0], SHAPE[1], SHAPE[2]));
        e.as_slice_mut().unwrap()[j] = 1.0;
        for k in 0..2 {
            cols[k].push(forward_f64(&e, &t[k]).into_raw_vec_and_offset().0);
        }
    }
    let x_true = random(1);
    let data: Vec<Array3<f64>> = (0..2)
        .map(|k| {
            let mut d = forward_f64(&x_true, &t[k]);
            common::add_noise(&mut d, 0.05, 10 + k as u64);
            d
        })
        .collect();
    let plan = TikhonovPlan::new(&[t[0].view(), t[1].view()], SHAPE, PadMode::Zero).unwrap();
    let alpha = 0.05 * plan.s_max();
    // Normal equations: (Σ_k A_kᵀA_k + α/N... ) — with d = F⁻¹{T F{x}}, the Fourier solve
    // x = F⁻¹{Σ T* D / (Σ|T|² + α)} solves (Σ A_kᵀ A_k + α I) x = Σ A_kᵀ d_k exactly.
    let mut m = vec![vec![0.0; n]; n];
    let mut rhs = vec![0.0; n];
    for k in 0..2 {
        let dk = data[k].as_slice().unwrap();
        for i in 0..n {
            for j in 0..n {
                let s: f64 = (0..n).map(|r| cols[k][i][r] * cols[k][j][r]).sum();
                m[i][j] += s;
            }
            rhs[i] += (0..n).map(|r| cols[k][i][r] * dk[r]).sum::<f64>();
        }
    }
    for (i, row) in m.iter_mut().enumerate() {
        row[i] += alpha;
    }
    let x_ref = solve_dense(m, rhs);
    let d32: Vec<Array3<f32>> = data.iter().map(|d| d.mapv(|v| v as f32)).collect();
    let (x, choice) = plan
        .solve(
            &[d32[0].view(), d32[1].view()],
            Alpha::Fixed(alpha),
            &Job::silent(),
        )
        .unwrap();
    assert_eq!(choice.alpha, alpha);
    let xs = x.as_slice().unwrap();
    let scale = x_ref.iter().fold(0f64, |a, v| a.max(v.abs()));
    let err = xs
        .iter()
        .zip(&x_ref)
        .fold(0f64, |a, (p, q)| a.max((*p as f64 - q).abs()))
        / scale;
    assert!(
        err < 1e-4,
        "f32 Fourier Tikhonov vs dense f64: max rel error {err:.2e}"
    );
}

#[test]
fn small_alpha_recovers_the_object_within_the_otf_support() {
    let t = otfs();
    let x_true = random(2);
    let data: Vec<Array3<f32>> = t
        .iter()
        .map(|tk| forward_f64(&x_true, tk).mapv(|v| v as f32))
        .collect();
    let plan = TikhonovPlan::new(&[t[0].view(), t[1].view()], SHAPE, PadMode::Zero).unwrap();
    let (x, _) = plan
        .solve(
            &[data[0].view(), data[1].view()],
            Alpha::Fixed(1e-9 * plan.s_max()),
            &Job::silent(),
        )
        .unwrap();
    // Independent reference: the truth band-limited to the support, by naive f64 DFT.
    let mut f = dft3(&x_true.mapv(|v| Complex64::new(v, 0.0)), false);
    for ((i, v), (a, b)) in f.indexed_iter_mut().zip(t[0].iter().zip(t[1].iter())) {
        let _ = i;
        if a.norm_sqr() + b.norm_sqr() == 0.0 {
            *v = Complex64::new(0.0, 0.0);
        }
    }
    let proj = dft3(&f, true).mapv(|c| c.re);
    let scale = proj.iter().fold(0f64, |a, v| a.max(v.abs()));
    let err = x
        .iter()
        .zip(proj.iter())
        .fold(0f64, |a, (p, q)| a.max((*p as f64 - q).abs()))
        / scale;
    assert!(
        err < 1e-4,
        "recovered vs truth within the support: max rel error {err:.2e}"
    );
    // ... and the support is a real restriction: the truth itself is not recovered.
    let full = x
        .iter()
        .zip(x_true.iter())
        .fold(0f64, |a, (p, q)| a.max((*p as f64 - q).abs()));
    assert!(
        full > 0.1,
        "support should exclude part of the object (diff {full})"
    );
}
