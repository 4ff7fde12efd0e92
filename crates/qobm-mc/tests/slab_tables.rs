//! The slab kernel against published tables and exact solutions. Photon counts are chosen
//! for CI (a few 10^4 – 10^5); bounds are a few standard errors plus the table's rounding.

use qobm_core::progress::Job;
use qobm_mc::{run_slab, Estimate, SlabOptions, Stack};

fn run(spec: &str, n_above: f64, n_below: f64, photons: u64, seed: u64) -> qobm_mc::SlabResult {
    let s = Stack::parse(spec, n_above, n_below).unwrap();
    run_slab(
        &s,
        &SlabOptions {
            photons,
            seed,
            batch_size: 2000,
        },
        &Job::silent(),
    )
    .unwrap()
}

/// |est − reference| within k standard errors, plus `tol` for the reference's own precision.
fn check(name: &str, e: Estimate, reference: f64, tol: f64, k: f64) {
    let dev = (e.mean - reference).abs();
    assert!(
        e.std_err > 0.0 && e.std_err.is_finite(),
        "{name}: bad std_err {e:?}"
    );
    assert!(
        dev <= k * e.std_err + tol,
        "{name}: {:.6} ± {:.6} vs reference {reference:.6} ({:.1} SE)",
        e.mean,
        e.std_err,
        dev / e.std_err
    );
}

/// van de Hulst (1980) via the MCML paper's Table 1: τ = 2, albedo 0.9, g = 0.75, matched
/// boundaries: Rd = 0.09739, Tt = 0.66096. (MCML 2.0's own sample1a.mco at 10^6 photons:
/// Rd 0.09721 ± 0.00023, A 0.24182, Tb 0.13494, Td 0.52603.)
#[test]
fn van_de_hulst_slab() {
    let r = run("1.0,10,90,0.75,0.02", 1.0, 1.0, 60_000, 11);
    check("Rd", r.diffuse_reflectance, 0.09739, 1e-5, 3.5);
    check("Tt", r.total_transmittance, 0.66096, 1e-5, 3.5);
    // ballistic transmittance is exp(−µt d) = exp(−2) exactly for matched boundaries
    check("Tb", r.unscattered_transmittance, (-2.0f64).exp(), 0.0, 3.5);
    assert_eq!(r.specular.mean, 0.0);
}

/// Index-mismatched semi-infinite medium (n = 1.5, µa = 10, µs = 90 /cm, g = 0): MCML 2.0's
/// distributed sample1b.mco gives Rsp = 0.04, Rd = 0.220348 ± 0.000916 (10^5 photons); the MCML
/// paper compares Rsp + Rd with Giovanelli's (1955) 0.2600.
#[test]
fn mismatched_semi_infinite_giovanelli() {
    let r = run("1.5,10,90,0,inf", 1.0, 1.0, 60_000, 12);
    assert!((r.specular.mean - 0.04).abs() < 1e-15);
    // combine our SE with MCML's
    let se = (r.diffuse_reflectance.std_err.powi(2) + 0.000916f64.powi(2)).sqrt();
    let dev = (r.diffuse_reflectance.mean - 0.220348).abs();
    assert!(
        dev < 3.5 * se,
        "Rd {:?} vs MCML 0.220348 ± 0.000916",
        r.diffuse_reflectance
    );
    check(
        "Rsp+Rd vs Giovanelli",
        Estimate {
            mean: r.specular.mean + r.diffuse_reflectance.mean,
            std_err: r.diffuse_reflectance.std_err,
        },
        0.2600,
        5e-4,
        3.5,
    );
    assert_eq!(r.total_transmittance.mean, 0.0);
}

/// Two layers under air, index mismatched at both interfaces, semi-infinite second layer
/// (Virtual Photonics MCCL wiki, "MCCL validation and comparison with MCML", MCML at 10^6
/// photons: Rsp = 0.0170, Rd = 0.1050). Layer 1: 0.1 mm, µa 2/mm, µs 20/mm, g 0.7, n 1.3;
/// layer 2: µa 1/mm, µs 20/mm, g 0.9, n 1.4.
#[test]
fn two_layer_mcml() {
    let r = run(
        "1.3,20,200,0.7,0.01; 1.4,10,200,0.9,inf",
        1.0,
        1.0,
        60_000,
        13,
    );
    assert!((r.specular.mean - 0.0170).abs() < 5e-5, "{:?}", r.specular);
    check("Rd", r.diffuse_reflectance, 0.1050, 5e-4, 3.5);
    assert_eq!(r.total_transmittance.mean, 0.0);
}

/// Chandrasekhar's H function for isotropic scattering with albedo ω, by iterating
/// H(µ) = 1 / (1 − (ω/2) µ ∫₀¹ H(µ')/(µ + µ') dµ') on a Gauss–Legendre grid (monotone from H = 1).
fn h_function(omega: f64, mu: f64) -> f64 {
    let n = 96;
    let (x, w) = gauss_legendre01(n);
    let eval = |h: &[f64], m: f64| {
        let s: f64 = (0..n).map(|j| w[j] * h[j] / (m + x[j])).sum();
        1.0 / (1.0 - 0.5 * omega * m * s)
    };
    let mut h = vec![1.0; n];
    for _ in 0..20_000 {
        let hn: Vec<f64> = x.iter().map(|&m| eval(&h, m)).collect();
        let change = hn
            .iter()
            .zip(&h)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        h = hn;
        if change < 1e-13 {
            break;
        }
    }
    eval(&h, mu)
}

fn gauss_legendre01(n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut xs = Vec::new();
    let mut ws = Vec::new();
    for i in 1..=n {
        let mut x = (std::f64::consts::PI * (i as f64 - 0.25) / (n as f64 + 0.5)).cos();
        let mut dp = 0.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
            let dx = p1 / dp;
            x -= dx;
            if dx.abs() < 1e-15 {
                break;
            }
        }
        xs.push(0.5 * (x + 1.0));
        ws.push(1.0 / ((1.0 - x * x) * dp * dp));
    }
    (xs, ws)
}

/// Semi-infinite, matched boundary, isotropic scattering: the exact plane albedo for normal
/// incidence is 1 − H(1)·sqrt(1 − ω) (Chandrasekhar 1960, §XXVI; Giovanelli 1955).
#[test]
fn semi_infinite_isotropic_h_function() {
    // The H function itself: H(1) for ω = 1 is 2.9078 (Chandrasekhar's table).
    assert!(
        (h_function(1.0, 1.0) - 2.9078).abs() < 2e-3,
        "{}",
        h_function(1.0, 1.0)
    );
    let omega: f64 = 0.9;
    let exact = 1.0 - h_function(omega, 1.0) * (1.0 - omega).sqrt();
    println!(
        "H(1; ω = 0.9) = {}, plane albedo = {exact}",
        h_function(omega, 1.0)
    );
    let r = run("1.0,10,90,0,inf", 1.0, 1.0, 60_000, 14);
    check("Rd vs H function", r.diffuse_reflectance, exact, 1e-5, 3.5);
}

/// A clear-absorbing slab (µs = 0) between air: every interaction absorbs everything, so the
/// result is the exact incoherent multiple-reflection sum
/// T = (1−R)² e^{−τ}/(1 − R² e^{−2τ}), R_d = R(1−R)² e^{−2τ}/(1 − R² e^{−2τ}).
#[test]
fn non_scattering_mismatched_slab_exact() {
    let (n, mua, d) = (1.5f64, 5.0f64, 0.1f64);
    let r0 = ((n - 1.0) / (n + 1.0)).powi(2);
    let e = (-mua * d).exp();
    let t = (1.0 - r0).powi(2) * e / (1.0 - r0 * r0 * e * e);
    let rd = r0 * (1.0 - r0).powi(2) * e * e / (1.0 - r0 * r0 * e * e);
    let r = run(&format!("{n},{mua},0,0,{d}"), 1.0, 1.0, 40_000, 15);
    check("T", r.total_transmittance, t, 0.0, 3.5);
    check("Tb", r.unscattered_transmittance, t, 0.0, 3.5);
    check("Rd", r.diffuse_reflectance, rd, 0.0, 3.5);
    assert!((r.specular.mean - r0).abs() < 1e-15);
}

/// Weight bookkeeping is exact per photon: Rsp + Rd + A + Tt equals 1 plus the roulette's net
/// weight to rounding, and the roulette's net is zero within its standard error.
#[test]
fn energy_conservation() {
    for (spec, na, nb) in [
        ("1.37,0.5,80,0.9,0.05", 1.0, 1.0),
        (
            "1.5,1,50,0.8,0.02; 1.33,2,100,0.0,0.03; 1.4,1,30,-0.3,inf",
            1.0,
            1.0,
        ),
        (
            "1.0,0,0,0,0.1; 1.4,2,100,0.9,0.05; 1.52,0,0,0,0.1",
            1.0,
            1.33,
        ),
    ] {
        let r = run(spec, na, nb, 20_000, 16);
        let total = r.specular.mean
            + r.diffuse_reflectance.mean
            + r.absorbed.mean
            + r.total_transmittance.mean;
        assert!(
            (total - r.roulette_net.mean - 1.0).abs() < 1e-12,
            "{spec}: {total} {:?}",
            r.roulette_net
        );
        assert!(
            r.roulette_net.mean.abs() < 4.0 * r.roulette_net.std_err + 1e-12,
            "{spec}: {:?}",
            r.roulette_net
        );
        assert!(
            (total - 1.0).abs() < 4.0 * r.roulette_net.std_err + 1e-12,
            "{spec}: {total}"
        );
    }
}

/// Glass on top: MCML's specular reflectance includes the glass's multiple reflections.
#[test]
fn glass_specular() {
    let r = run("1.5,0,0,0,0.1; 1.33,1,100,0.9,0.1", 1.0, 1.0, 4_000, 17);
    let r1: f64 = 0.04;
    let r2: f64 = ((1.5f64 - 1.33) / (1.5 + 1.33)).powi(2);
    let expect = r1 + (1.0 - r1).powi(2) * r2 / (1.0 - r1 * r2);
    assert!((r.specular.mean - expect).abs() < 1e-15);
}
