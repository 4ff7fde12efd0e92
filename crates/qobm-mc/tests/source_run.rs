//! mc_source: determinism across thread counts, adaptive stopping, the cache, the sign of the
//! source's asymmetry, and that the forward/adjoint comparison can fail.

use qobm_core::{progress::Job, Grid, Optics};
use qobm_mc::{mc_source, Fibre, McMethod, McSourceOptions, StopReason, Tissue};

fn small(method: McMethod) -> (McSourceOptions, Grid, Optics) {
    let grid = Grid::new([1, 8, 8], [1.0, 0.5, 0.5]).unwrap();
    let optics = Optics::new(0.72, 1.37, 0.7).unwrap();
    let opts = McSourceOptions {
        tissue: Tissue::custom(1.37, 1.0, 100.0, 0.8).unwrap(),
        tissue_thickness_cm: 0.05,
        fov_radius_um: 200.0,
        fibre: Fibre {
            offset_mm: 0.5,
            ..Fibre::default()
        },
        target_rel_err: 1e-9,
        max_photons: 8_000,
        batch_size: 250,
        method,
        cache: false,
        ..McSourceOptions::default()
    };
    (opts, grid, optics)
}

#[test]
fn deterministic_across_thread_counts() {
    for method in [McMethod::Adjoint, McMethod::Forward] {
        let (opts, grid, optics) = small(method);
        let run = |t: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap();
            pool.install(|| mc_source(&opts, &grid, &optics, &Job::silent()).unwrap())
        };
        let a = run(1);
        let bits = |r: &qobm_mc::McSourceResult| {
            r.flux
                .iter()
                .chain(r.flux_err.iter())
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        assert!(a.flux.sum() > 0.0);
        for t in [2, 3] {
            assert_eq!(bits(&a), bits(&run(t)), "{method:?}: {t} threads");
        }
    }
}

#[test]
fn stops_at_target_or_budget() {
    let (mut opts, grid, optics) = small(McMethod::Adjoint);
    opts.target_rel_err = 0.5;
    opts.max_photons = 400_000;
    let r = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    assert_eq!(r.stats.stop, StopReason::Converged);
    assert!(
        r.stats.rel_err <= 0.5 && r.stats.photons < 400_000,
        "{:?}",
        r.stats
    );
    opts.target_rel_err = 1e-6;
    opts.max_photons = 16_000;
    let r = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    assert_eq!(r.stats.stop, StopReason::PhotonBudget);
    assert_eq!(r.stats.photons, 16_000);
}

#[test]
fn light_from_the_minus_x_fibre_travels_toward_plus_x() {
    let (mut opts, grid, optics) = small(McMethod::Adjoint);
    opts.max_photons = 40_000;
    opts.batch_size = 1000;
    let r = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    let c = r.source.centroid(); // [u_y, u_x]
    assert!(c[1] > 0.0, "centroid {c:?}");
    assert!(c[0].abs() < 1e-12, "mirror-symmetrised: {c:?}");
    // std_err is a Source on the same grid, zero outside the pupil
    assert!(r
        .std_err
        .weights()
        .iter()
        .zip(r.source.weights().iter())
        .all(|(e, s)| *e >= 0.0 && (*s > 0.0 || *e == 0.0)));
}

#[test]
fn cache_hit_corruption_and_recompute() {
    let dir = std::env::temp_dir().join(format!("qobm-mc-cache-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (mut opts, grid, optics) = small(McMethod::Adjoint);
    opts.cache = true;
    opts.cache_dir = Some(dir.clone());
    let a = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    assert!(!a.stats.cache_hit);
    let b = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    assert!(b.stats.cache_hit);
    assert_eq!(a.flux, b.flux);
    assert_eq!(a.flux_err, b.flux_err);
    // a different seed is a different entry
    let c = mc_source(
        &McSourceOptions {
            seed: 2,
            ..opts.clone()
        },
        &grid,
        &optics,
        &Job::silent(),
    )
    .unwrap();
    assert!(!c.stats.cache_hit);
    assert_ne!(a.flux, c.flux);
    // corrupt every entry: detected, recomputed, rewritten
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let t = std::fs::read_to_string(&p).unwrap();
        std::fs::write(&p, t.replacen("flux", "flUx", 1)).unwrap();
    }
    let d = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    assert!(!d.stats.cache_hit);
    assert_eq!(a.flux, d.flux);
    let e = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    assert!(e.stats.cache_hit);
    // truncated file
    for en in std::fs::read_dir(&dir).unwrap() {
        let p = en.unwrap().path();
        std::fs::write(&p, "{\"checksum\":").unwrap();
    }
    assert!(
        !mc_source(&opts, &grid, &optics, &Job::silent())
            .unwrap()
            .stats
            .cache_hit
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn comparison_detects_a_wrong_geometry() {
    // the forward/adjoint agreement test is sensitive: moving the fibre by 1 mm changes the
    // flux by many standard errors
    let (mut opts, grid, optics) = small(McMethod::Adjoint);
    opts.max_photons = 40_000;
    opts.batch_size = 1000;
    let a = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    opts.fibre.offset_mm = 1.5;
    let b = mc_source(&opts, &grid, &optics, &Job::silent()).unwrap();
    let z = (a.stats.pupil_flux - b.stats.pupil_flux)
        / a.stats.pupil_flux_err.hypot(b.stats.pupil_flux_err);
    assert!(z > 6.0, "z = {z}");
}

#[test]
fn invalid_options_are_named() {
    let (mut opts, grid, optics) = small(McMethod::Adjoint);
    opts.depth_um = 1e4; // below a 0.05 cm slab
    assert!(mc_source(&opts, &grid, &optics, &Job::silent())
        .unwrap_err()
        .to_string()
        .contains("depth_um"));
    let (mut opts, ..) = small(McMethod::Adjoint);
    opts.fibre.cant_deg = 80.0;
    assert!(mc_source(&opts, &grid, &optics, &Job::silent())
        .unwrap_err()
        .to_string()
        .contains("cant"));
    let (mut opts, ..) = small(McMethod::Adjoint);
    opts.fibre.na = 1.2;
    assert!(mc_source(&opts, &grid, &optics, &Job::silent())
        .unwrap_err()
        .to_string()
        .contains("fibre_na"));
}
