//! Henyey–Greenstein sampling: mean cosine, histogram against the analytic density, g = 0.

use qobm_mc::__private::{hg_cos, spin_stats};
use rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn uniforms(seed: u64) -> impl FnMut() -> f64 {
    let mut r = Xoshiro256PlusPlus::seed_from_u64(seed);
    move || ((r.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
}

/// HG cumulative distribution in µ = cos θ:
/// P(µ) = (1 − g²)/(2g) · [1/sqrt(1 + g² − 2gµ) − 1/(1 + g)].
fn hg_cdf(g: f64, mu: f64) -> f64 {
    if g == 0.0 {
        return 0.5 * (mu + 1.0);
    }
    (1.0 - g * g) / (2.0 * g) * (1.0 / (1.0 + g * g - 2.0 * g * mu).sqrt() - 1.0 / (1.0 + g))
}

#[test]
fn mean_cosine_is_g() {
    for (i, g) in [-0.5, 0.0, 0.3, 0.75, 0.9, 0.99].into_iter().enumerate() {
        let mut u = uniforms(100 + i as u64);
        let n = 400_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let c = hg_cos(g, u());
            assert!((-1.0..=1.0).contains(&c));
            s += c;
            s2 += c * c;
        }
        let mean = s / n as f64;
        let se = ((s2 / n as f64 - mean * mean) / n as f64).sqrt();
        assert!(
            (mean - g).abs() < 4.0 * se,
            "g = {g}: mean cos {mean} ± {se}"
        );
        // second moment of HG: <µ²> = (1 + 2g²)/3
        let m2 = s2 / n as f64;
        assert!(
            (m2 - (1.0 + 2.0 * g * g) / 3.0).abs() < 0.005,
            "g = {g}: <µ²> = {m2}"
        );
    }
}

#[test]
fn histogram_matches_density_chi_square() {
    for (i, g) in [0.0, 0.5, 0.9, -0.7].into_iter().enumerate() {
        let mut u = uniforms(200 + i as u64);
        let bins = 40;
        let n = 200_000;
        let mut h = vec![0u64; bins];
        for _ in 0..n {
            let c = hg_cos(g, u());
            let b = (((c + 1.0) * 0.5 * bins as f64) as usize).min(bins - 1);
            h[b] += 1;
        }
        let mut chi2 = 0.0;
        for (b, &count) in h.iter().enumerate() {
            let lo = -1.0 + 2.0 * b as f64 / bins as f64;
            let hi = -1.0 + 2.0 * (b + 1) as f64 / bins as f64;
            let e = n as f64 * (hg_cdf(g, hi) - hg_cdf(g, lo));
            chi2 += (count as f64 - e).powi(2) / e;
        }
        // 39 degrees of freedom: P(chi² > 80) ≈ 1e-4
        assert!(chi2 < 80.0, "g = {g}: chi² = {chi2}");
    }
}

#[test]
fn wrong_density_is_rejected() {
    // the chi-square test above can fail: samples for g = 0.5 tested against g = 0.45
    let mut u = uniforms(7);
    let bins = 40;
    let n = 200_000;
    let mut h = vec![0u64; bins];
    for _ in 0..n {
        let c = hg_cos(0.5, u());
        h[(((c + 1.0) * 0.5 * bins as f64) as usize).min(bins - 1)] += 1;
    }
    let chi2: f64 = (0..bins)
        .map(|b| {
            let lo = -1.0 + 2.0 * b as f64 / bins as f64;
            let hi = lo + 2.0 / bins as f64;
            let e = n as f64 * (hg_cdf(0.45, hi) - hg_cdf(0.45, lo));
            (h[b] as f64 - e).powi(2) / e
        })
        .sum();
    assert!(chi2 > 200.0, "chi² = {chi2}");
}

#[test]
fn g_zero_limit_is_continuous() {
    // the g = 0 branch (uniform µ) is the limit of the HG inverse CDF
    let mut u = uniforms(9);
    for _ in 0..10_000 {
        let xi = u();
        let iso = hg_cos(0.0, xi);
        assert_eq!(iso, 2.0 * xi - 1.0);
        assert!((hg_cos(1e-6, xi) - iso).abs() < 1e-5);
        assert!((hg_cos(-1e-6, xi) - iso).abs() < 1e-5);
    }
}

#[test]
fn spin_keeps_unit_directions_and_mean_cosine() {
    // oblique, near-vertical (simplified branch) and downward/upward incoming directions
    let s = 0.5f64.sqrt();
    for (i, dir) in [
        [s, 0.0, s],
        [0.0, 0.6, -0.8],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
        [1.0, 0.0, 0.0],
    ]
    .into_iter()
    .enumerate()
    {
        for g in [0.0, 0.9, -0.4] {
            let n = 200_000;
            let (mean, dev) = spin_stats(dir, g, n, 40 + i as u64);
            assert!(dev < 1e-12, "{dir:?}: |u| off by {dev}");
            // SE of the mean cosine <= 1/sqrt(n)
            assert!(
                (mean - g).abs() < 4.0 / (n as f64).sqrt(),
                "{dir:?} g={g}: mean cos {mean}"
            );
        }
    }
}
