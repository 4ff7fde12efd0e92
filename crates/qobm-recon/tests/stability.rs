//! Stability: α = 0, NaN/Inf inputs, a + b = 0, Nz = 1, mismatched shapes, prime sizes,
//! exact to_ri inversion.

mod common;

use ndarray::{Array2, Array3};
use qobm_core::{fft::PadMode, progress::Job, Grid, Optics, Volume, C32};
use qobm_recon::{
    dn_from_v, stack2d, subtract, to_ri, tv, v_from_n, Alpha, Quantity, ReconError, SubtractMode,
    SubtractOptions, TikhonovPlan, TvOptions,
};

fn vol(shape: [usize; 3], f: impl Fn(usize, usize, usize) -> f32) -> Volume<f32> {
    let g = Grid::new(shape, [0.5, 0.1, 0.1]).unwrap();
    Volume::new(
        g,
        Array3::from_shape_fn((shape[0], shape[1], shape[2]), |(z, y, x)| f(z, y, x)),
    )
    .unwrap()
}

/// An OTF that is zero on most frequencies (a thin band around q_x = ±1 bin).
fn sparse_otf(shape: [usize; 3]) -> Array3<C32> {
    Array3::from_shape_fn((shape[0], shape[1], shape[2]), |(_, _, x)| {
        if x == 1 {
            C32::new(0.0, 2.0)
        } else if x == shape[2] - 1 {
            C32::new(0.0, -2.0)
        } else {
            C32::new(0.0, 0.0)
        }
    })
}

#[test]
fn alpha_zero_gives_finite_output_where_the_otf_vanishes() {
    let shape = [6, 8, 10];
    let t = sparse_otf([8, 8, 10]);
    let plan = TikhonovPlan::new(&[t.view()], shape, PadMode::Zero).unwrap();
    let d = vol(shape, |z, y, x| {
        ((z * 31 + y * 7 + x * 3) % 11) as f32 - 5.0
    });
    let (x, _) = plan
        .solve(&[d.view()], Alpha::Fixed(0.0), &Job::silent())
        .unwrap();
    assert!(x.iter().all(|v| v.is_finite()));
    assert!(
        x.iter().any(|v| *v != 0.0),
        "the band inside the support must come through"
    );
    let err = plan
        .solve(&[d.view()], Alpha::Fixed(-1.0), &Job::silent())
        .unwrap_err();
    assert!(
        matches!(err, ReconError::InvalidParameter { field: "alpha", .. }),
        "{err}"
    );
}

#[test]
fn nan_and_inf_inputs_name_the_file_and_plane() {
    let mut a = vol([4, 5, 6], |_, _, _| 100.0);
    a.data_mut()[[2, 3, 1]] = f32::NAN;
    a.set_meta("file", "led_a.tif");
    let b = vol([4, 5, 6], |_, _, _| 100.0);
    let e = subtract(&a, &b, &SubtractOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("led_a.tif") && e.contains("plane z = 2"), "{e}");
    let mut c = vol([4, 5, 6], |_, _, _| 100.0);
    c.data_mut()[[3, 0, 0]] = f32::INFINITY;
    let e = subtract(&b, &c, &SubtractOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("stack b") && e.contains("plane z = 3") && e.contains("inf"),
        "{e}"
    );
    // Deconvolution inputs too.
    let t = sparse_otf([4, 5, 6]);
    let plan = TikhonovPlan::new(&[t.view(), t.view()], [4, 5, 6], PadMode::Zero).unwrap();
    let e = plan
        .solve(&[b.view(), c.view()], Alpha::Gcv, &Job::silent())
        .unwrap_err()
        .to_string();
    assert!(e.contains("stack 1") && e.contains("plane z = 3"), "{e}");
}

#[test]
fn zero_sum_pixels_are_masked_counted_never_nan() {
    let a = vol([2, 3, 4], |z, y, x| {
        if (z + y + x) % 3 == 0 {
            10.0
        } else {
            30.0 + x as f32
        }
    });
    let b = vol(
        [2, 3, 4],
        |z, y, x| if (z + y + x) % 3 == 0 { 10.0 } else { 20.0 },
    );
    let opts = SubtractOptions {
        offset_adu: 10.0,
        ..Default::default()
    };
    let d = subtract(&a, &b, &opts).unwrap();
    let expected = (0..2)
        .flat_map(|z| (0..3).flat_map(move |y| (0..4).map(move |x| (z, y, x))))
        .filter(|(z, y, x)| (z + y + x) % 3 == 0)
        .count();
    assert_eq!(d.meta()["masked_pixels"], expected.to_string());
    assert!(d.view().iter().all(|v| v.is_finite()));
    // (30 + x − 10 − (20 − 10)) / (30 + x − 10 + 10) at a non-masked pixel
    let v = d.view()[[0, 0, 1]];
    assert!((v - 11.0 / 31.0).abs() < 1e-6, "{v}");
    // A threshold masks more; a flat field of 2 halves the raw difference.
    let d2 = subtract(
        &a,
        &b,
        &SubtractOptions {
            offset_adu: 10.0,
            threshold: 1e6,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(d2.meta()["masked_pixels"], "24");
    let flat = vol([1, 3, 4], |_, _, _| 2.0);
    let o = SubtractOptions {
        offset_adu: 10.0,
        mode: SubtractMode::Difference,
        flat: Some(flat),
        threshold: 0.0,
    };
    let d3 = subtract(&a, &b, &o).unwrap();
    assert!((d3.view()[[0, 0, 1]] - 5.5).abs() < 1e-6);
    // Different shapes are an error.
    let c = vol([2, 3, 5], |_, _, _| 1.0);
    assert!(matches!(
        subtract(&a, &c, &SubtractOptions::default()),
        Err(ReconError::ShapeMismatch { .. })
    ));
}

#[test]
fn single_plane_stacks_work_in_every_method() {
    let shape = [1, 8, 9];
    let d = vol(shape, |_, y, x| ((y * 3 + x) % 5) as f32 * 0.01);
    let t = sparse_otf([1, 8, 9]);
    let plan = TikhonovPlan::new(&[t.view()], shape, PadMode::Zero).unwrap();
    let (x, _) = plan.solve(&[d.view()], Alpha::Gcv, &Job::silent()).unwrap();
    assert!(x.iter().all(|v| v.is_finite()));
    let r = tv(
        &plan,
        &[d.view()],
        &TvOptions {
            voxel_um: [0.5, 0.1, 0.1],
            max_iter: 5,
            ..Default::default()
        },
        &Job::silent(),
    )
    .unwrap();
    assert!(r.x.iter().all(|v| v.is_finite() && *v >= 0.0));
    let t2 = Array2::from_shape_fn((8, 9), |(_, x)| t[[0, 0, x]]);
    let (dn, _) = stack2d(
        &[d.view()],
        &[t2.view()],
        Alpha::Fixed(0.0),
        8.7,
        0.5,
        &Job::silent(),
    )
    .unwrap();
    assert_eq!(dn.shape(), &[1, 8, 9]);
    assert!(dn.iter().all(|v| v.is_finite()));
}

#[test]
fn stacks_of_different_shapes_are_an_error() {
    let t = sparse_otf([8, 8, 10]);
    let plan = TikhonovPlan::new(&[t.view(), t.view()], [6, 8, 10], PadMode::Zero).unwrap();
    let a = vol([6, 8, 10], |_, _, _| 0.0);
    let b = vol([5, 8, 10], |_, _, _| 0.0);
    let e = plan
        .solve(&[a.view(), b.view()], Alpha::Gcv, &Job::silent())
        .unwrap_err();
    assert!(
        matches!(&e, ReconError::ShapeMismatch { context, .. } if context.contains("stack 1")),
        "{e}"
    );
    // Wrong count, and data larger than the OTF grid.
    assert!(plan.solve(&[a.view()], Alpha::Gcv, &Job::silent()).is_err());
    assert!(TikhonovPlan::new(&[t.view()], [9, 8, 10], PadMode::Zero).is_err());
    let t2 = sparse_otf([8, 8, 9]);
    assert!(TikhonovPlan::new(&[t.view(), t2.view()], [6, 8, 9], PadMode::Zero).is_err());
}

#[test]
fn cancellation_stops_tv() {
    let shape = [4, 8, 10];
    let t = sparse_otf(shape);
    let plan = TikhonovPlan::new(&[t.view()], shape, PadMode::Zero).unwrap();
    let d = vol(shape, |_, _, x| x as f32);
    let job = Job::silent();
    job.cancel();
    let e = tv(&plan, &[d.view()], &TvOptions::default(), &job).unwrap_err();
    assert!(e.is_cancelled(), "{e}");
}

#[test]
fn to_ri_inverts_the_scattering_potential_exactly() {
    let o = Optics::new(0.72, 1.533, 0.7).unwrap();
    let ns = [1.533, 1.581, 1.40, 1.70, 1.0];
    let g = Grid::new([1, 1, ns.len()], [1.0; 3]).unwrap();
    let v = Volume::from_vec(g, ns.iter().map(|&n| v_from_n(n, &o) as f32).collect()).unwrap();
    let n = to_ri(&v, Quantity::V, &o).unwrap();
    for (a, b) in n.view().iter().zip(ns) {
        assert!((*a as f64 - b).abs() < 2e-6, "{a} vs {b}");
    }
    // Not only the linear approximation: V for Δn = 0.048 differs from −2k0²n0Δn by ~1.6 %.
    let dn = 0.048;
    let lin = -2.0 * o.k0().powi(2) * o.n0() * dn;
    let exact = v_from_n(o.n0() + dn, &o);
    assert!(((exact - lin) / lin).abs() > 0.01);
    assert!((dn_from_v(exact, &o).unwrap() - dn).abs() < 1e-12);
    let d = Volume::from_vec(g, vec![0.01, -0.02, 0.0, 0.1, 0.048]).unwrap();
    let n = to_ri(&d, Quantity::Dn, &o).unwrap();
    assert!((n.view()[[0, 0, 1]] - (1.533 - 0.02) as f32).abs() < 1e-6);
    // No real index → an error naming the voxel.
    let bad = Volume::from_vec(g, vec![0.0, 0.0, 1e6, 0.0, 0.0]).unwrap();
    let e = to_ri(&bad, Quantity::V, &o).unwrap_err().to_string();
    assert!(e.contains("[0, 0, 2]"), "{e}");
}

/// The streaming constructor (one owned OTF at a time, as the pipeline builds its plan)
/// solves exactly as `new` on views; an OTF of another shape, and an error from the
/// producer, stop it with that error.
#[test]
#[allow(clippy::result_large_err)] // the closures return the crate's own Result type
fn plan_from_owned_otfs_one_at_a_time_equals_the_plan_from_views() {
    let t0 = sparse_otf([8, 8, 10]);
    let t1 = t0.mapv(|v| v * C32::new(0.5, 0.0));
    let a = vol([6, 8, 10], |z, y, x| {
        ((z * 7 + y * 3 + x) % 5) as f32 * 0.01
    });
    let b = vol([6, 8, 10], |z, y, x| {
        ((z + y * 5 + x * 2) % 7) as f32 * 0.01
    });
    let views = [a.view(), b.view()];
    let byref = TikhonovPlan::new(&[t0.view(), t1.view()], [6, 8, 10], PadMode::Zero).unwrap();
    let owned = [t0.clone(), t1.clone()];
    let streamed = TikhonovPlan::from_fn(2, [6, 8, 10], PadMode::Zero, |k| {
        Ok(ndarray::CowArray::from(owned[k].clone()))
    })
    .unwrap();
    let (x0, c0) = byref.solve(&views, Alpha::Gcv, &Job::silent()).unwrap();
    let (x1, c1) = streamed.solve(&views, Alpha::Gcv, &Job::silent()).unwrap();
    assert_eq!(c0.alpha, c1.alpha);
    assert_eq!(x0, x1);
    let t2 = sparse_otf([8, 8, 9]);
    let e = TikhonovPlan::from_fn(2, [6, 8, 9], PadMode::Zero, |k| {
        Ok(ndarray::CowArray::from(if k == 0 {
            t0.view()
        } else {
            t2.view()
        }))
    })
    .unwrap_err();
    assert!(
        matches!(&e, ReconError::ShapeMismatch { context, .. } if context.contains("OTF 1")),
        "{e}"
    );
    let e = TikhonovPlan::from_fn(2, [6, 8, 10], PadMode::Zero, |k| {
        if k == 0 {
            Ok(ndarray::CowArray::from(t0.view()))
        } else {
            Err(ReconError::Acquisition {
                dir: "acq".into(),
                reason: "cache file truncated".into(),
            })
        }
    })
    .unwrap_err();
    assert!(e.to_string().contains("cache file truncated"), "{e}");
}

/// Line-profile output: a series of the wrong length or a name that would break the CSV is
/// an error naming it, and nothing is written.
#[test]
fn bad_profile_series_are_errors_naming_them() {
    let dir = std::env::temp_dir().join(format!("qobm-profile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let stem = dir.join("p");
    let pos = [0.0, 0.5, 1.0];
    let e = qobm_recon::metrics::write_profile(&stem, "x", &pos, &[("a,b", &[1.0, 2.0, 3.0])])
        .unwrap_err()
        .to_string();
    assert!(e.contains("a,b") && e.contains("comma"), "{e}");
    let e = qobm_recon::metrics::write_profile(&stem, "x", &pos, &[("tv", &[1.0, 2.0])])
        .unwrap_err()
        .to_string();
    assert!(e.contains("tv"), "{e}");
    assert!(!dir.join("p.csv").exists() && !dir.join("p.png").exists());
    let g = Grid::new([2, 3, 4], [0.5, 0.1, 0.1]).unwrap();
    let v = Array3::<f32>::zeros((2, 3, 4));
    let e = qobm_recon::metrics::line_profiles(v.view(), &g, [0.0, f64::NAN, 0.0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("profile point"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A DPC-like OTF on `shape`: i·(sin 2πk_x/N_x + ½ sin 2πk_y/N_y), Hermitian and zero on the
/// whole q⊥ = 0 line (the plane means a difference stack does not see), for every q_z.
fn dpc_like_otf(shape: [usize; 3]) -> Array3<C32> {
    let tau = 2.0 * std::f32::consts::PI;
    Array3::from_shape_fn((shape[0], shape[1], shape[2]), |(_, y, x)| {
        let v = (tau * x as f32 / shape[2] as f32).sin()
            + 0.5 * (tau * y as f32 / shape[1] as f32).sin();
        C32::new(0.0, v)
    })
}

/// Noise-only data through a sign-constrained TV: with nothing fixing the plane means the
/// clipped noise lifts every plane (a positive floor); a background region of known Δn 0
/// (the lateral padding) holds the floor near 0; zero mean per plane (no sign constraint)
/// gives plane means of 0, and asking for it with a sign constraint is an error naming
/// the option.
#[test]
fn tv_plane_mean_rules_fix_the_floor_the_data_cannot_see() {
    use qobm_recon::{Constraint, PlaneMeans};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let shape = [8, 16, 16];
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
    let nd = Normal::new(0.0f32, 0.01).unwrap();
    let d = Array3::from_shape_fn((8, 16, 16), |_| nd.sample(&mut rng));
    let padded = dpc_like_otf([8, 24, 24]);
    let plan = TikhonovPlan::new(&[padded.view()], shape, PadMode::Zero).unwrap();
    let base = TvOptions {
        max_iter: 40,
        tol: 0.0,
        ridge: 0.0,
        mean_ridge: 0.0,
        lambda: 1e-4,
        ..Default::default()
    };
    let mean = |x: &Array3<f32>| x.iter().map(|&v| v as f64).sum::<f64>() / x.len() as f64;
    let run = |o: &TvOptions| tv(&plan, &[d.view()], o, &Job::silent()).unwrap();
    let free = run(&TvOptions {
        plane_means: PlaneMeans::Ridge,
        ..base.clone()
    });
    let bg = run(&TvOptions {
        plane_means: PlaneMeans::Background {
            rim_um: 0.0,
            dn: 0.0,
        },
        ..base.clone()
    });
    let (f_free, f_bg) = (mean(&free.x), mean(&bg.x));
    eprintln!("floor: free {f_free:.2e}, background {f_bg:.2e}");
    assert!(
        f_free > 1e-4,
        "positivity alone should lift the floor: {f_free}"
    );
    assert!(
        f_bg.abs() < 0.3 * f_free,
        "background {f_bg} vs free {f_free}"
    );
    assert_eq!(
        bg.plane_means,
        PlaneMeans::Background {
            rim_um: 0.0,
            dn: 0.0
        }
    );
    // zero mean, no sign constraint, no padding: every plane's mean is 0
    let otf = dpc_like_otf(shape);
    let p0 = TikhonovPlan::new(&[otf.view()], shape, PadMode::Zero).unwrap();
    let zm = TvOptions {
        plane_means: PlaneMeans::ZeroMean,
        constraint: Constraint::None,
        ..base.clone()
    };
    let r = tv(&p0, &[d.view()], &zm, &Job::silent()).unwrap();
    let scale = r.x.iter().map(|v| v.abs()).fold(0f32, f32::max);
    assert!(scale > 0.0);
    for p in r.x.outer_iter() {
        let m = p.iter().map(|&v| v as f64).sum::<f64>() / p.len() as f64;
        assert!(
            m.abs() < 1e-5 * scale as f64,
            "plane mean {m} (max |x| {scale})"
        );
    }
    let e = tv(
        &p0,
        &[d.view()],
        &TvOptions {
            constraint: Constraint::NonNegative,
            ..zm
        },
        &Job::silent(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("plane_means"), "{e}");
}
