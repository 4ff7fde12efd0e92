//! On a simulated bead (first-Born data through qobm-optics' otf3d, with Gaussian noise):
//! GCV's α within a factor 3 of the RMSE-best α, the discrepancy principle's residual at the
//! noise level and its error near the best; TV improves core Δn and FWHM_z over
//! Tikhonov; stack2d with the OTF-calibrated slice recovers a z-invariant object; a strong
//! object warns.

mod common;

use ndarray::{Array2, Array3, Axis};
use qobm_core::{fft::PadMode, progress::Job, Grid, Optics, C32};
use qobm_optics::{otf3d, pair, Otf, OtfOptions, Source};
use qobm_recon::metrics::{bead_metrics, rel_rmse, Bead};
use qobm_recon::{born_warnings, stack2d, tv, Alpha, PlaneMeans, TikhonovPlan, TvOptions};

struct Scene {
    grid: Grid,
    optics: Optics,
    otfs: Vec<Array3<C32>>,
    truth: Array3<f32>,
    data: Vec<Array3<f32>>,
    bead: Bead,
}

/// The two pair OTFs (lobe source, 0° and 90°) on the stack's own grid: no z padding (the
/// pipeline's convention) and no lateral padding.
fn pair_otfs(grid: &Grid, optics: &Optics) -> Vec<Otf> {
    let src = Source::lobe(grid, optics, 0.55, 0.0, 0.25).unwrap();
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    [0.0, 90.0]
        .iter()
        .map(|&az| otf3d(grid, optics, &pair(&src, az), &opts, &Job::silent()).unwrap())
        .collect()
}

fn scene(r_um: f64, dn: f64, sigma: f64) -> Scene {
    let optics = Optics::new(0.72, 1.533, 0.7).unwrap();
    let grid = Grid::new([24, 48, 48], [0.4, 0.12, 0.12]).unwrap();
    let otfs = pair_otfs(&grid, &optics);
    let c = [12.0 * 0.4, 24.0 * 0.12, 24.0 * 0.12];
    let bead = Bead {
        center_um: c,
        radius_um: r_um,
        dn,
    };
    let truth = common::bead(&grid, c, r_um, dn);
    let data = otfs
        .iter()
        .enumerate()
        .map(|(k, t)| {
            let mut d = t.apply(truth.view()).unwrap().mapv(|v| v as f64);
            common::add_noise(&mut d, sigma, 7 + k as u64);
            d.mapv(|v| v as f32)
        })
        .collect();
    Scene {
        grid,
        optics,
        otfs: otfs.into_iter().map(|o| o.data).collect(),
        truth,
        data,
        bead,
    }
}

fn plan(s: &Scene) -> TikhonovPlan {
    TikhonovPlan::new(
        &[s.otfs[0].view(), s.otfs[1].view()],
        s.grid.shape(),
        PadMode::Zero,
    )
    .unwrap()
}

/// With the OTF on the stack's own z grid (no zero-padded planes fitted as data) GCV lands
/// within a factor 3 of the RMSE-best α of an eighth-decade sweep (measured: 3.3e-4 vs 3.2e-4).
#[test]
fn automatic_alpha_is_within_a_factor_3_of_the_rmse_best_alpha() {
    let s = scene(1.5, 0.01, 0.005);
    let p = plan(&s);
    let views = [s.data[0].view(), s.data[1].view()];
    let mut best = (f64::INFINITY, 0.0);
    for i in 0..=40 {
        let a = p.s_max() * 10f64.powf(-6.0 + 0.125 * i as f64);
        let (x, _) = p.solve(&views, Alpha::Fixed(a), &Job::silent()).unwrap();
        let e = rel_rmse(x.view(), s.truth.view()).unwrap();
        if e < best.0 {
            best = (e, a);
        }
    }
    for rule in [Alpha::Gcv, Alpha::Discrepancy { tau: 1.0 }] {
        let (x, c) = p.solve(&views, rule, &Job::silent()).unwrap();
        let e = rel_rmse(x.view(), s.truth.view()).unwrap();
        eprintln!(
            "{rule:?}: alpha_rel {:.3e} (best {:.3e}), rmse {e:.4} (best {:.4})",
            c.alpha_rel,
            best.1 / p.s_max(),
            best.0
        );
        let ratio = c.alpha / best.1;
        if rule == Alpha::Gcv {
            assert!(
                (1.0 / 3.0..=3.0).contains(&ratio),
                "{rule:?}: alpha / best alpha = {ratio:.2}"
            );
        } else {
            // What the principle guarantees: the residual of the fit, computed here in real
            // space through the forward model, equals the noise energy that was added
            // (K·N·σ², σ known to this test, not the solver's estimate). The in-support
            // part is set to τ × the noise there; the out-of-support data is pure noise that
            // no x explains; the sample noise energy deviates from K·N·σ² by
            // ~√(2/(K·N)) ≈ 0.4 %, the solver's noise estimate by about as much.
            let n = s.truth.len() as f64;
            let sigma = 0.005;
            let mut resid = 0.0;
            for (t, d) in s.otfs.iter().zip(&s.data) {
                let fit = common::forward_fft(&x, t);
                resid += fit
                    .iter()
                    .zip(d.iter())
                    .map(|(f, &y)| (f - y as f64).powi(2))
                    .sum::<f64>();
            }
            let noise = 2.0 * n * sigma * sigma;
            eprintln!(
                "discrepancy: residual / noise energy = {:.4}",
                resid / noise
            );
            assert!(
                (resid / noise - 1.0).abs() < 0.05,
                "residual {resid:.4e} vs noise energy {noise:.4e}"
            );
            // and it reconstructs about as well as the best α of the sweep
            assert!(
                e <= 1.2 * best.0,
                "discrepancy rmse {e:.4} vs best {:.4}",
                best.0
            );
        }
    }
}

#[test]
fn tv_improves_core_dn_and_axial_width_over_tikhonov() {
    let s = scene(1.5, 0.01, 0.005);
    let p = plan(&s);
    let views = [s.data[0].view(), s.data[1].view()];
    let opts = TvOptions {
        voxel_um: s.grid.voxel_um(),
        ..Default::default()
    };
    let r = tv(&p, &views, &opts, &Job::silent()).unwrap();
    let mt = bead_metrics(r.warm.view(), &s.grid, &s.bead, Some(s.truth.view())).unwrap();
    let mv = bead_metrics(r.x.view(), &s.grid, &s.bead, Some(s.truth.view())).unwrap();
    eprintln!(
        "tikhonov {mt:?}\ntv {mv:?}\niterations {} converged {} obj {:?}",
        r.iterations, r.converged, r.objective
    );
    assert!(
        mv.core_err_pct.abs() < mt.core_err_pct.abs(),
        "core: tv {} vs tikhonov {}",
        mv.core_err_pct,
        mt.core_err_pct
    );
    assert!(
        mv.fwhm_z_ratio < mt.fwhm_z_ratio,
        "fwhm_z: tv {} vs tikhonov {}",
        mv.fwhm_z_ratio,
        mt.fwhm_z_ratio
    );
    assert!(mv.rel_rmse < mt.rel_rmse);
    assert!(
        r.objective.first() > r.objective.last(),
        "objective must decrease: {:?}",
        r.objective
    );
}

/// The ridge pins the mean that neither the difference data (T(0) = 0) nor TV sees: without
/// it the sign constraint lifts the background by the clipped noise. It acts on the mean at
/// a rate ≈ r/(r + ρ) per iteration, hence 150 iterations here. A negative ridge is an error
/// naming the field.
#[test]
fn tv_ridge_keeps_the_background_at_zero() {
    let s = scene(1.5, 0.01, 0.005);
    let p = plan(&s);
    let views = [s.data[0].view(), s.data[1].view()];
    let background = |ridge: f64| {
        let opts = TvOptions {
            voxel_um: s.grid.voxel_um(),
            ridge,
            mean_ridge: 0.0,
            plane_means: PlaneMeans::Ridge,
            max_iter: 150,
            tol: 0.0,
            ..Default::default()
        };
        let r = tv(&p, &views, &opts, &Job::silent()).unwrap();
        qobm_recon::metrics::shell_mean(r.x.view(), &s.grid, &s.bead, 2.0 * 1.5, 1e9)
    };
    let (free, pinned) = (background(0.0), background(TvOptions::default().ridge));
    eprintln!("background mean Δn: ridge 0 {free:.2e}, default ridge {pinned:.2e}");
    assert!(pinned < 0.5 * free, "ridge 0: {free}, default: {pinned}");
    assert!(pinned < 0.05 * s.bead.dn, "background {pinned}");
    let bad = TvOptions {
        ridge: -1.0,
        ..Default::default()
    };
    let e = tv(&p, &views, &bad, &Job::silent())
        .unwrap_err()
        .to_string();
    assert!(e.contains("ridge"), "{e}");
}

/// The plane-mean ridge removes what the sign constraint adds to the plane means (which
/// neither the difference data nor TV see) within the default 20 iterations, without the
/// uniform ridge: background and projected-path error both fall. A negative weight is an
/// error naming the field.
#[test]
fn tv_mean_ridge_removes_the_clipped_noise_from_the_plane_means() {
    let s = scene(1.5, 0.01, 0.005);
    let p = plan(&s);
    let views = [s.data[0].view(), s.data[1].view()];
    let run = |mean_ridge: f64| {
        let opts = TvOptions {
            voxel_um: s.grid.voxel_um(),
            ridge: 0.0,
            mean_ridge,
            plane_means: PlaneMeans::Ridge,
            ..Default::default()
        };
        let r = tv(&p, &views, &opts, &Job::silent()).unwrap();
        let bg = qobm_recon::metrics::shell_mean(r.x.view(), &s.grid, &s.bead, 2.0 * 1.5, 1e9);
        let m = bead_metrics(r.x.view(), &s.grid, &s.bead, Some(s.truth.view())).unwrap();
        (bg, m.opl_err_pct.abs())
    };
    let ((bg0, opl0), (bg1, opl1)) = (run(0.0), run(TvOptions::default().mean_ridge));
    eprintln!("mean ridge 0: background {bg0:.2e}, |OPL err| {opl0:.1} %; default: {bg1:.2e}, {opl1:.1} %");
    assert!(bg1 < 0.5 * bg0, "background {bg0} -> {bg1}");
    assert!(opl1 < opl0, "|OPL error| {opl0} -> {opl1}");
    let bad = TvOptions {
        mean_ridge: f64::NAN,
        ..Default::default()
    };
    let e = tv(&p, &views, &bad, &Job::silent())
        .unwrap_err()
        .to_string();
    assert!(e.contains("mean_ridge"), "{e}");
    for w in [0.0, -1.0, f64::NAN] {
        let bad = TvOptions {
            mean_ridge_um: w,
            ..Default::default()
        };
        let e = tv(&p, &views, &bad, &Job::silent())
            .unwrap_err()
            .to_string();
        assert!(e.contains("mean_ridge_um"), "{w}: {e}");
    }
}

/// Over-relaxation speeds ADMM up: after the same number of iterations the objective is
/// lower with the default α = 1.5 than with plain ADMM (α = 1), and both approach the
/// 400-iteration value. α outside (0, 2) is an error naming the field.
#[test]
fn tv_over_relaxation_reaches_a_lower_objective_in_as_many_iterations() {
    let s = scene(1.5, 0.01, 0.005);
    let p = plan(&s);
    let views = [s.data[0].view(), s.data[1].view()];
    let obj = |relax: f64, max_iter: usize| {
        let opts = TvOptions {
            voxel_um: s.grid.voxel_um(),
            relax,
            max_iter,
            tol: 0.0,
            ..Default::default()
        };
        *tv(&p, &views, &opts, &Job::silent())
            .unwrap()
            .objective
            .last()
            .unwrap()
    };
    let (plain, relaxed, long) = (
        obj(1.0, 20),
        obj(TvOptions::default().relax, 20),
        obj(1.0, 400),
    );
    eprintln!("objective after 20 it: plain {plain:.6e}, relaxed {relaxed:.6e}; 400 it {long:.6e}");
    assert!(relaxed < plain, "relaxed {relaxed} vs plain {plain}");
    assert!(
        long <= relaxed,
        "400 iterations {long} vs relaxed 20 {relaxed}"
    );
    for bad in [0.0, 2.0, f64::NAN] {
        let o = TvOptions {
            relax: bad,
            ..Default::default()
        };
        let e = tv(&p, &views, &o, &Job::silent()).unwrap_err().to_string();
        assert!(e.contains("relax"), "{e}");
    }
}

/// The z weight sets TV's axial spread: with the data silent in the missing cone, a weaker
/// z-gradient penalty gives a shorter, higher bead and a stronger one a longer, lower bead
/// (same λ, same data). A negative weight is an error naming the field.
#[test]
fn tv_z_weight_sets_the_axial_spread() {
    let s = scene(1.5, 0.01, 0.005);
    let p = plan(&s);
    let views = [s.data[0].view(), s.data[1].view()];
    let run = |z_weight: f64| {
        let opts = TvOptions {
            voxel_um: s.grid.voxel_um(),
            z_weight,
            max_iter: 60,
            tol: 0.0,
            ..Default::default()
        };
        let r = tv(&p, &views, &opts, &Job::silent()).unwrap();
        bead_metrics(r.x.view(), &s.grid, &s.bead, Some(s.truth.view())).unwrap()
    };
    let (weak, base, strong) = (run(0.2), run(1.0), run(5.0));
    for (w, m) in [(0.2, &weak), (1.0, &base), (5.0, &strong)] {
        eprintln!(
            "z weight {w}: core {:+.1} %, FWHM_z/true {:.2}",
            m.core_err_pct, m.fwhm_z_ratio
        );
    }
    assert!(weak.fwhm_z_ratio < base.fwhm_z_ratio && base.fwhm_z_ratio < strong.fwhm_z_ratio);
    assert!(weak.core_dn > base.core_dn && base.core_dn > strong.core_dn);
    let bad = TvOptions {
        z_weight: -0.5,
        ..Default::default()
    };
    let e = tv(&p, &views, &bad, &Job::silent())
        .unwrap_err()
        .to_string();
    assert!(e.contains("z_weight"), "{e}");
}

/// An object that does not vary along z (a 2 µm cylinder along the optical axis, periodic z
/// model so it is exactly z-invariant): with the OTF-calibrated slice thickness stack2d gets
/// its Δn to within a factor 2 (measured +59 %: L(q⊥) grows towards low q⊥, where most of
/// a 2 µm cylinder's spectrum lies, and one Δz calibrates the band's peak); with the plane
/// step as Δz it is off by ≈ 15×.
#[test]
fn stack2d_with_the_calibrated_slice_recovers_a_z_invariant_object() {
    let optics = Optics::new(0.72, 1.533, 0.7).unwrap();
    let grid = Grid::new([16, 64, 64], [0.4, 0.12, 0.12]).unwrap();
    let otfs = pair_otfs(&grid, &optics);
    let (r, dn) = (1.0, 0.01);
    let mut truth = Array3::<f32>::zeros((16, 64, 64));
    for ((_, y, x), v) in truth.indexed_iter_mut() {
        let (dy, dx) = ((y as f64 - 32.0) * 0.12, (x as f64 - 32.0) * 0.12);
        if (dy * dy + dx * dx).sqrt() <= r {
            *v = dn as f32;
        }
    }
    let data: Vec<Array3<f32>> = otfs
        .iter()
        .map(|t| t.apply(truth.view()).unwrap())
        .collect();
    let ov: Vec<_> = otfs.iter().map(|o| o.data.view()).collect();
    let dz = grid.voxel_um()[0];
    let l = qobm_recon::effective_slice_um(&ov, dz).unwrap();
    let k0 = optics.k0();
    let nz = 16.0f32;
    let t2: Vec<Array2<C32>> = otfs
        .iter()
        .map(|t| {
            t.data
                .sum_axis(Axis(0))
                .mapv(|v| v / (nz * dz as f32 * k0 as f32))
        })
        .collect();
    let views = [data[0].view(), data[1].view()];
    let t2v = [t2[0].view(), t2[1].view()];
    let core = |slice: f64| {
        let (x, _) = stack2d(
            &views,
            &t2v,
            Alpha::Relative(1e-6),
            k0,
            slice,
            &Job::silent(),
        )
        .unwrap();
        let (mut s, mut n) = (0f64, 0usize);
        for ((_, y, xi), v) in x.indexed_iter() {
            let (dy, dx) = ((y as f64 - 32.0) * 0.12, (xi as f64 - 32.0) * 0.12);
            if (dy * dy + dx * dx).sqrt() <= r / 2.0 {
                s += *v as f64;
                n += 1;
            }
        }
        s / n as f64
    };
    let (cal, step) = (core(l), core(dz));
    eprintln!("L = {l:.3} µm; core Δn {cal:.5} (calibrated) vs {step:.5} (Δz = dz)");
    assert!(l > 5.0 * dz, "L = {l}");
    assert!(
        cal > 0.5 * dn && cal < 2.0 * dn,
        "calibrated core {cal} vs {dn}"
    );
    assert!(step > 10.0 * dn, "plane-step core {step}");
}

#[test]
fn a_strong_object_finishes_and_warns() {
    let s = scene(1.5, 0.06, 0.0);
    let p = plan(&s);
    let fixed = Alpha::Fixed(1e-2 * p.s_max());
    let (x, _) = p
        .solve(&[s.data[0].view(), s.data[1].view()], fixed, &Job::silent())
        .unwrap();
    assert!(x.iter().all(|v| v.is_finite()));
    let w = born_warnings(x.view(), &s.grid, &s.optics);
    assert!(!w.is_empty(), "no warning for a 3 µm bead of Δn 0.06");
    let weak = scene(1.5, 0.01, 0.0);
    let (x, _) = plan(&weak)
        .solve(
            &[weak.data[0].view(), weak.data[1].view()],
            fixed,
            &Job::silent(),
        )
        .unwrap();
    assert!(born_warnings(x.view(), &weak.grid, &weak.optics).is_empty());
}
