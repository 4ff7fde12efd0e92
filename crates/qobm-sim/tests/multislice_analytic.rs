//! Multi-slice against analytic results: slab phase, thin and thick gratings, power
//! conservation, the sign of defocus (light travels toward −z), determinism.

use std::f64::consts::PI;

use ndarray::{Array2, Array3};
use qobm_core::{progress::Job, Grid, Optics};
use qobm_sim::multislice::{bin_source_points, exit_field, multislice, MultisliceOptions};

fn paraxial(substeps: usize) -> MultisliceOptions {
    MultisliceOptions {
        wide_angle: false,
        substeps,
        pupil: true,
    }
}

fn wide(substeps: usize) -> MultisliceOptions {
    MultisliceOptions {
        wide_angle: true,
        substeps,
        pupil: true,
    }
}
use qobm_sim::C64;

fn optics() -> Optics {
    Optics::new(0.72, 1.533, 0.7).unwrap()
}

/// Bessel J_n by its power series (|x| ≤ 2 here, 30 terms are exact to f64).
fn bessel_j(n: u32, x: f64) -> f64 {
    let mut s = 0.0;
    let mut fact_k = 1.0;
    for k in 0..30u32 {
        if k > 0 {
            fact_k *= k as f64;
        }
        let fact_kn: f64 = (1..=(k + n)).map(|i| i as f64).product();
        s += (-1f64).powi(k as i32) * (x / 2.0).powi((2 * k + n) as i32) / (fact_k * fact_kn);
    }
    s
}

/// 2D DFT coefficient of `e` at (ky, kx) divided by N (plane-wave amplitude).
fn coeff(e: &Array2<C64>, ky: i64, kx: i64) -> C64 {
    let (ny, nx) = e.dim();
    let mut s = C64::new(0.0, 0.0);
    for ((y, x), v) in e.indexed_iter() {
        let ph = -2.0 * PI * (ky as f64 * y as f64 / ny as f64 + kx as f64 * x as f64 / nx as f64);
        s += v * C64::from_polar(1.0, ph);
    }
    s / (ny * nx) as f64
}

#[test]
fn uniform_slab_adds_k0_dn_l() {
    let g = Grid::new([10, 8, 8], [0.5, 0.2, 0.2]).unwrap();
    let o = optics();
    let dn0 = Array3::<f32>::zeros((10, 8, 8));
    let mut dn = dn0.clone();
    let (ddn, l) = (0.02f32, 2.0); // slabs 3..7 (4 × 0.5 µm)
    for k in 3..7 {
        dn.index_axis_mut(ndarray::Axis(0), k).fill(ddn);
    }
    let e0 = exit_field(dn0.view(), &g, &o, 0, 0, &paraxial(3)).unwrap();
    let expect = C64::from_polar(1.0, o.k0() * ddn as f64 * l);
    for opts in [paraxial(3), wide(3)] {
        let e = exit_field(dn.view(), &g, &o, 0, 0, &opts).unwrap();
        for (a, b) in e.iter().zip(e0.iter()) {
            assert!((a / b - expect).norm() < 1e-6, "{} vs {}", a / b, expect);
            assert!((a.norm() - 1.0).abs() < 1e-6);
        }
    }
    // An empty volume: the plane wave only picks up exp(i2π η(0) · nz·dz).
    let p0 = C64::from_polar(1.0, 2.0 * PI * o.ewald_radius() * 5.0);
    assert!((e0[[3, 3]] - p0).norm() < 1e-9);
}

#[test]
fn thin_phase_grating_orders_are_bessel_amplitudes() {
    // One thin slab with Δn = a·cos(2π x/Λ): exp(iφ0 cos) = Σ i^n J_n(φ0) e^{i n g x}.
    let (nx, dx, periods) = (64, 0.1, 4);
    let g = Grid::new([1, 4, nx], [0.05, 0.1, dx]).unwrap();
    let o = optics();
    let phi0 = 0.8;
    let a = phi0 / (o.k0() * 0.05);
    let mut dn = Array3::<f32>::zeros((1, 4, nx));
    for ((_, _, x), v) in dn.indexed_iter_mut() {
        *v = (a * (2.0 * PI * (periods * x) as f64 / nx as f64).cos()) as f32;
    }
    let e = exit_field(dn.view(), &g, &o, 0, 0, &paraxial(1)).unwrap();
    for n in 0..4u32 {
        let c = coeff(&e, 0, n as i64 * periods as i64).norm();
        let cm = coeff(&e, 0, -(n as i64) * periods as i64).norm();
        let j = bessel_j(n, phi0).abs();
        // f32 Δn storage limits the phase to ~1e-7 relative.
        assert!(
            (c - j).abs() < 2e-6 && (cm - j).abs() < 2e-6,
            "order {n}: {c}, {cm} vs J = {j}"
        );
    }
}

#[test]
fn thick_weak_grating_first_order_follows_the_born_phase_mismatch() {
    // Δn = a cos(g x) over a thickness L, on-axis plane wave. The first order grows as
    // |c1| = (k0 a / 2)·|∫_0^L exp(i α t) dt|, α = 2π(η(1/Λ) − η(0)) (first Born, weak a).
    // The split-step samples the integral at the sub-slice centres: h·|sin(αL/2)/sin(αh/2)|.
    let (nx, dx, lam) = (32, 0.1, 0.8);
    let (nz, dz, sub) = (8, 0.25, 2);
    let g = Grid::new([nz, 4, nx], [dz, 0.1, dx]).unwrap();
    let o = optics();
    let a = 1e-4;
    let mut dn = Array3::<f32>::zeros((nz, 4, nx));
    for ((_, _, x), v) in dn.indexed_iter_mut() {
        *v = (a * (2.0 * PI * x as f64 * dx / lam).cos()) as f32;
    }
    let l = nz as f64 * dz;
    let h = dz / sub as f64;
    let alpha = 2.0 * PI * (o.eta(1.0 / lam, 0.0) - o.eta(0.0, 0.0));
    let cont = o.k0() * a / 2.0 * (2.0 * (alpha * l / 2.0).sin() / alpha).abs();
    let disc = o.k0() * a / 2.0 * h * ((alpha * l / 2.0).sin() / (alpha * h / 2.0).sin()).abs();
    let thin = o.k0() * a / 2.0 * l;
    // Paraxial screens: exactly the discrete sum; wide-angle screens: times the obliquity
    // 1/cos θ1 = n0/(λ0 η(1/Λ)) of the non-paraxial Born model.
    let obl = o.ewald_radius() / o.eta(1.0 / lam, 0.0);
    assert!(obl > 1.1);
    let mut c1 = 0.0;
    for (opts, k) in [(paraxial(sub), 1.0), (wide(sub), obl)] {
        let e = exit_field(dn.view(), &g, &o, 0, 0, &opts).unwrap();
        let c0 = coeff(&e, 0, 0);
        c1 = (coeff(&e, 0, 4) / c0).norm();
        assert!(
            (c1 - k * disc).abs() / disc < 1e-4,
            "wide {}: split-step {c1} vs discrete Born {}",
            opts.wide_angle,
            k * disc
        );
        assert!(
            (c1 - k * cont).abs() / cont < 0.01,
            "wide {}: split-step {c1} vs continuous Born {}",
            opts.wide_angle,
            k * cont
        );
    }
    // The thick grating really dephases: the thin-screen answer is far off.
    assert!(thin / c1 > 1.5, "thin {thin} vs {c1}");
}

#[test]
fn pure_phase_object_conserves_power_without_pupil() {
    // dx = 0.4 µm: every grid frequency (corner |f| = 1.77 /µm) propagates in n0/λ0 = 2.13 /µm.
    let g = Grid::new([12, 24, 24], [0.5, 0.4, 0.4]).unwrap();
    let o = optics();
    let mut dn = Array3::<f32>::zeros((12, 24, 24));
    let mut s = 12345u64;
    for v in dn.iter_mut() {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *v = ((s >> 40) as f64 / (1u64 << 24) as f64 * 0.3) as f32;
    }
    let e = exit_field(dn.view(), &g, &o, 2, 23, &paraxial(2)).unwrap();
    let p: f64 = e.iter().map(|c| c.norm_sqr()).sum::<f64>() / e.len() as f64;
    assert!((p - 1.0).abs() < 1e-12, "exit power {p}");
    // The object scatters strongly (otherwise the check is empty).
    assert!(coeff(&e, 2, -1).norm() < 0.9);
    // Refocused to every plane without pupil: each plane keeps the incident power.
    let mut w = Array2::<f64>::zeros((24, 24));
    w[[2, 23]] = 0.7;
    w[[0, 1]] = 0.3;
    let pts = bin_source_points(&[w.view()], &g, &o, 1).unwrap();
    let out = multislice(
        dn.view(),
        &g,
        &o,
        &pts,
        &MultisliceOptions {
            wide_angle: false,
            substeps: 2,
            pupil: false,
        },
        &Job::silent(),
    )
    .unwrap();
    for plane in out.stacks[0].outer_iter() {
        let m = plane.iter().map(|&x| x as f64).sum::<f64>() / plane.len() as f64;
        assert!((m - 1.0).abs() < 1e-6, "plane mean {m}");
    }
    assert!((out.i0[0] - 1.0).abs() < 1e-12);
}

#[test]
fn defocus_sign_follows_light_travelling_toward_minus_z() {
    // A weak thin grating in slab k, on-axis coherent light. The focus at z_j images the exit
    // field back-propagated to z_j; after the grating the wave has travelled D = z_k − z_j
    // toward −z (negative for a deeper focus: a virtual plane). Weak phase φ0 cos(gx):
    // I_j(x) = 1 − 2 φ0 sin(β) cos(g x), β = 2π(η(g) − η(0))·(z_k − z_j).
    let (nz, dz, nx, dx, lam) = (16, 0.5, 32, 0.1, 1.6);
    let g = Grid::new([nz, 4, nx], [dz, 0.1, dx]).unwrap();
    let o = optics();
    let k = 9;
    let phi0 = 1e-3;
    let a = phi0 / (o.k0() * dz);
    let mut dn = Array3::<f32>::zeros((nz, 4, nx));
    for x in 0..nx {
        dn[[k, 0, x]] = (a * (2.0 * PI * x as f64 * dx / lam).cos()) as f32;
        for y in 1..4 {
            dn[[k, y, x]] = dn[[k, 0, x]];
        }
    }
    let mut w = Array2::<f64>::zeros((4, nx));
    w[[0, 0]] = 1.0;
    let pts = bin_source_points(&[w.view()], &g, &o, 1).unwrap();
    let out = multislice(
        dn.view(),
        &g,
        &o,
        &pts,
        &MultisliceOptions {
            wide_angle: true,
            substeps: 1,
            pupil: true,
        },
        &Job::silent(),
    )
    .unwrap();
    let d_eta = o.eta(1.0 / lam, 0.0) - o.eta(0.0, 0.0);
    let mut checked = 0;
    for j in 0..nz {
        let beta = 2.0 * PI * d_eta * (k as f64 - j as f64) * dz;
        // Wide-angle screens: the first orders carry the obliquity 1/cos θ1.
        let obl = o.ewald_radius() / o.eta(1.0 / lam, 0.0);
        let expect = -2.0 * phi0 * obl * beta.sin();
        // Amplitude of cos(g x) in plane j: 2/N Σ I cos(g x).
        let plane = out.stacks[0].index_axis(ndarray::Axis(0), j);
        let amp: f64 = (0..nx)
            .map(|x| plane[[0, x]] as f64 * (2.0 * PI * x as f64 * dx / lam).cos())
            .sum::<f64>()
            * 2.0
            / nx as f64;
        assert!(
            (amp - expect).abs() < 0.02 * 2.0 * phi0 + 1e-7,
            "plane {j}: {amp} vs {expect}"
        );
        if expect.abs() > phi0 {
            checked += 1;
        }
    }
    assert!(
        checked >= 4,
        "the test must see defocus contrast in several planes"
    );
}

#[test]
fn multislice_is_bitwise_identical_for_any_thread_count() {
    let g = Grid::new([6, 16, 16], [0.5, 0.2, 0.2]).unwrap();
    let o = optics();
    let dn = qobm_sim::phantom::sphere(&g, [1.5, 1.6, 1.6], 1.0, 0.03);
    let mut w = Array2::<f64>::zeros((16, 16));
    for (i, v) in w.iter_mut().enumerate() {
        *v = (i % 7) as f64;
    }
    let w2 = w.t().to_owned();
    let pts = bin_source_points(&[w.view(), w2.view()], &g, &o, 1).unwrap();
    let run = || {
        multislice(
            dn.view(),
            &g,
            &o,
            &pts,
            &MultisliceOptions::default(),
            &Job::silent(),
        )
        .unwrap()
    };
    let a = run();
    let b = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(run);
    let c = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap()
        .install(run);
    assert!(a.stacks == b.stacks && a.stacks == c.stacks);
}

#[test]
fn stride_binning_preserves_each_led_total_and_commutes_with_rotation() {
    let g = Grid::new([1, 32, 32], [0.5, 0.15, 0.15]).unwrap();
    let o = optics();
    let mut w = Array2::<f64>::zeros((32, 32));
    for ((iy, ix), v) in w.indexed_iter_mut() {
        *v = ((iy * 31 + ix * 17) % 11) as f64;
    }
    // Rotation by 90° on the signed-index lattice: (ky, kx) -> (kx, -ky).
    let n = 32i64;
    let sg = |i: usize| {
        if (i as i64) < n / 2 {
            i as i64
        } else {
            i as i64 - n
        }
    };
    let mut r = Array2::<f64>::zeros((32, 32));
    for ((iy, ix), &v) in w.indexed_iter() {
        let (ky, kx) = (sg(iy), sg(ix));
        let (ry, rx) = (kx, -ky);
        if ry == -n / 2 || rx == -n / 2 || ky == -n / 2 || kx == -n / 2 {
            continue; // the Nyquist row has no rotated twin
        }
        r[[ry.rem_euclid(n) as usize, rx.rem_euclid(n) as usize]] += v;
    }
    let mut w_clean = w.clone();
    for i in 0..32 {
        w_clean[[16, i]] = 0.0;
        w_clean[[i, 16]] = 0.0;
    }
    // Odd strides have no ties; even strides split tied weights between both neighbours.
    for stride in [2usize, 3, 4] {
        let pts = bin_source_points(&[w_clean.view(), r.view()], &g, &o, stride).unwrap();
        for l in 0..2 {
            let kept: f64 = pts.points.iter().map(|p| p.w[l]).sum::<f64>() + pts.dropped_weight[l];
            assert!((kept - pts.total_weight[l]).abs() < 1e-9 * pts.total_weight[l]);
        }
        // Every kept point's LED-0 weight equals LED-1's weight at the rotated point.
        let find = |iy: usize, ix: usize| {
            pts.points
                .iter()
                .find(|p| p.iy == iy && p.ix == ix)
                .map(|p| p.w[1])
                .unwrap_or(0.0)
        };
        let mut n_checked = 0;
        for p in &pts.points {
            let (ky, kx) = (sg(p.iy), sg(p.ix));
            assert!(ky % stride as i64 == 0 && kx % stride as i64 == 0);
            let (ry, rx) = (kx, -ky);
            let rw = find(ry.rem_euclid(n) as usize, rx.rem_euclid(n) as usize);
            assert!(
                (p.w[0] - rw).abs() < 1e-9,
                "({ky},{kx}): {} vs {rw}",
                p.w[0]
            );
            n_checked += 1;
        }
        assert!(n_checked > 20);
    }
}
