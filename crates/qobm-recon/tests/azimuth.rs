//! `estimate_azimuth` on pairs simulated at known azimuths (first-Born and multi-slice,
//! camera noise; a bead and a tissue texture): the error is within 3 reported standard
//! deviations, the angle runs the manifest's way (+30° is +30°, not −30° or 210°), the
//! reported uncertainty matches the scatter over noise realisations, the DPC sign constant
//! matches the pair OTF, and a manifest wrong by 20° is warned about and fixed by
//! `AzimuthSource::Estimate`.

use qobm_core::progress::Job;
use qobm_core::Volume;
use qobm_optics::{otf2d, pair, Source};
use qobm_recon::azimuth::{
    estimate_azimuth, estimate_pair_azimuth, wrap_deg, AzimuthEstimate, AzimuthOptions,
    AZIMUTH_WARN_DEG, DPC_SIGN,
};
use qobm_recon::metrics::{projected_opl, Bead};
use qobm_recon::pipeline::{reconstruct, AzimuthSource, ReconOptions};
use qobm_sim::simulate::{
    named_scene_scaled, simulate, write_acquisition, Model, SimOptions, SimResult,
};

/// Simulates the scene (`scale` of its named size) with LEDs at `azimuths`; camera on.
fn sim(
    scene: &str,
    scale: f64,
    model: Model,
    azimuths: Vec<f64>,
    seed: u64,
    source: Option<Source>,
) -> SimResult {
    let sc = named_scene_scaled(scene, scale).unwrap();
    let mut o = SimOptions {
        model,
        azimuths_deg: azimuths,
        stride: 1, // a coarser source grid breaks the lobe's mirror symmetry (≈ 2° bias)
        source,
        ..SimOptions::default()
    };
    o.camera.seed = seed;
    simulate(&sc, &o, &Job::silent()).unwrap()
}

/// The estimate for LEDs 0 and 1 of `r` (camera offset removed).
fn estimate(r: &SimResult) -> AzimuthEstimate {
    let off = r.camera.as_ref().map_or(0.0, |c| c.offset_adu) as f32;
    let a = r.stacks[0].map(|&v| v - off);
    let b = r.stacks[1].map(|&v| v - off);
    estimate_pair_azimuth(
        &a,
        &b,
        &AzimuthOptions::for_optics(&r.optics),
        &Job::silent(),
    )
    .unwrap()
}

fn check(label: &str, e: &AzimuthEstimate, truth: f64) {
    let err = wrap_deg(e.azimuth_deg - truth);
    eprintln!(
        "{label}: truth {truth}°, estimate {:.2}° ± {:.2}° (error {err:+.2}°, skew {:.2})",
        e.azimuth_deg, e.sigma_deg, e.sign_skewness
    );
    assert!(
        e.sigma_deg < 3.0,
        "{label}: uncertainty {:.2}° too large for this SNR",
        e.sigma_deg
    );
    assert!(
        err.abs() <= 3.0 * e.sigma_deg,
        "{label}: error {err:+.2}° > 3σ = {:.2}°",
        3.0 * e.sigma_deg
    );
}

#[test]
fn first_born_pairs_at_known_azimuths_within_three_sigma() {
    for az in [0.0, 30.0, 137.0, 250.0] {
        let r = sim("weak-bead", 0.5, Model::Born, vec![az, az + 180.0], 1, None);
        check(&format!("born bead {az}"), &estimate(&r), az);
        let r = sim("tissue", 0.33, Model::Born, vec![az, az + 180.0], 1, None);
        check(&format!("born tissue {az}"), &estimate(&r), az);
    }
}

#[test]
fn multislice_pair_at_plus_30_estimates_plus_30() {
    for scene in ["weak-bead", "tissue"] {
        let scale = if scene == "tissue" { 0.33 } else { 0.5 };
        let r = sim(scene, scale, Model::Multislice, vec![30.0, 210.0], 2, None);
        let e = estimate(&r);
        check(&format!("multislice {scene} 30"), &e, 30.0);
        // not the mirror image nor the swapped pair
        assert!(
            wrap_deg(e.azimuth_deg + 30.0).abs() > 20.0
                && wrap_deg(e.azimuth_deg - 210.0).abs() > 20.0
        );
    }
    // the swapped pair (b, a) is the pair at 210°
    let r = sim(
        "weak-bead",
        0.5,
        Model::Multislice,
        vec![210.0, 30.0],
        2,
        None,
    );
    check("multislice bead 210", &estimate(&r), 210.0);
}

/// The convention checked without `Source::rotated`: the LED at manifest azimuth 0 uses a
/// half-disc built directly toward 30° (centroid along (cos 30°, sin 30°), x = column).
#[test]
fn a_source_built_toward_30_degrees_estimates_30() {
    let sc = named_scene_scaled("weak-bead", 0.5).unwrap();
    let s = Source::half_disc(sc.dn.grid(), &sc.optics, 0.6, 30.0).unwrap();
    let c = s.centroid(); // [u_y, u_x]
    let centroid_deg = c[0].atan2(c[1]).to_degrees();
    eprintln!("half-disc centroid at {centroid_deg:.2}° (pixelated disc)");
    assert!((centroid_deg - 30.0).abs() < 3.0, "{centroid_deg}");
    let r = sim("weak-bead", 0.5, Model::Born, vec![0.0, 180.0], 3, Some(s));
    check("half-disc toward 30", &estimate(&r), 30.0);
}

#[test]
fn dpc_sign_is_the_sign_of_the_pair_otf() {
    let sc = named_scene_scaled("weak-bead", 0.5).unwrap();
    let g = *sc.dn.grid();
    for az in [0.0f64, 90.0, 30.0] {
        let src = Source::default_lobe(&g, &sc.optics).unwrap();
        let t = otf2d(&g, &sc.optics, &pair(&src, az)).unwrap();
        // the lowest frequencies along +e: Im T has the sign DPC_SIGN
        let (fy, fx) = (g.freq_y(), g.freq_x());
        let (s, c) = az.to_radians().sin_cos();
        let mut acc = 0.0;
        for ((j, i), v) in t.indexed_iter() {
            let qe = fx[i] * c + fy[j] * s;
            if fx[i].hypot(fy[j]) < 0.5 {
                acc += v.im as f64 * qe;
            }
        }
        assert!(acc * DPC_SIGN > 0.0, "azimuth {az}: Σ Im T·q_e = {acc}");
    }
}

#[test]
fn reported_uncertainty_matches_the_scatter_over_noise_realisations() {
    let n = 10;
    let est: Vec<AzimuthEstimate> = (0..n)
        .map(|seed| {
            estimate(&sim(
                "weak-bead",
                0.5,
                Model::Born,
                vec![30.0, 210.0],
                100 + seed,
                None,
            ))
        })
        .collect();
    let d: Vec<f64> = est.iter().map(|e| wrap_deg(e.azimuth_deg - 30.0)).collect();
    let m = d.iter().sum::<f64>() / n as f64;
    let scatter = (d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    let sigma = (est.iter().map(|e| e.sigma_deg.powi(2)).sum::<f64>() / n as f64).sqrt();
    eprintln!("noise scatter {scatter:.3}°, rms reported σ {sigma:.3}°, mean error {m:+.3}°");
    // σ is neither blind to the noise nor a blanket bound many times the scatter
    assert!(
        scatter <= 2.0 * sigma && sigma <= 4.0 * scatter,
        "scatter {scatter} vs σ {sigma}"
    );
}

#[test]
fn more_noise_gives_a_larger_uncertainty() {
    let sc = named_scene_scaled("weak-bead", 0.5).unwrap();
    let mut sig = Vec::new();
    for photons in [20_000.0, 1_000.0] {
        let mut o = SimOptions {
            model: Model::Born,
            azimuths_deg: vec![30.0, 210.0],
            ..SimOptions::default()
        };
        o.camera.photons_bg = photons;
        let r = simulate(&sc, &o, &Job::silent()).unwrap();
        let e = estimate(&r);
        eprintln!(
            "photons {photons}: {:.2}° ± {:.2}°",
            e.azimuth_deg, e.sigma_deg
        );
        assert!(wrap_deg(e.azimuth_deg - 30.0).abs() <= 3.0 * e.sigma_deg);
        sig.push(e.sigma_deg);
    }
    assert!(
        sig[1] > 1.5 * sig[0],
        "σ at 1000 photons {} vs 20000 {}",
        sig[1],
        sig[0]
    );
}

#[test]
fn manifest_wrong_by_20_degrees_is_warned_and_the_estimate_fixes_it() {
    let tmp = tempfile_dir();
    let truth_az = [30.0, 120.0, 210.0, 300.0];
    let r = sim("weak-bead", 0.5, Model::Born, truth_az.to_vec(), 4, None);
    let dir = tmp.join("acq");
    write_acquisition(&r, &dir, &Job::silent()).unwrap();
    // the LED ring is 20° off what the manifest says
    shift_manifest(&dir, -20.0);
    let g = *r.truth.grid();
    let bead = Bead {
        center_um: qobm_sim::phantom::center_of(&g),
        radius_um: 1.5,
        dn: 0.01,
    };
    let want = projected_opl(r.truth.view(), &g, &bead);
    let run = |az| reconstruct_with_azimuth(&dir, az);
    let wrong = run(AzimuthSource::Manifest);
    let fixed = run(AzimuthSource::Estimate);
    let warned: Vec<_> = wrong
        .warnings
        .iter()
        .filter(|w| w.contains("manifest azimuth"))
        .collect();
    assert_eq!(
        warned.len(),
        2,
        "one warning per pair: {:?}",
        wrong.warnings
    );
    assert!(
        warned[0].contains(&format!("{AZIMUTH_WARN_DEG}")),
        "{}",
        warned[0]
    );
    for p in &fixed.azimuths {
        let e = p.estimate.as_ref().unwrap();
        assert_eq!(p.used_deg, e.azimuth_deg);
        let truth = p.manifest_deg + 20.0;
        assert!(
            wrap_deg(e.azimuth_deg - truth).abs() <= 3.0 * e.sigma_deg,
            "{p:?}"
        );
    }
    let err = |x: &Volume<f32>| (projected_opl(x.view(), &g, &bead) - want).abs() / want;
    let (ew, ef) = (err(&wrong.dn), err(&fixed.dn));
    eprintln!(
        "projected path error: manifest wrong by 20° {:.1} %, estimate {:.1} %",
        100.0 * ew,
        100.0 * ef
    );
    assert!(
        ef < 0.1 && ef < 0.3 * ew,
        "estimate {ef} vs wrong manifest {ew}"
    );
    std::fs::remove_dir_all(&tmp).ok();
}

/// Adds `deg` to every LED azimuth the manifest in `dir` names.
fn shift_manifest(dir: &std::path::Path, deg: f64) {
    let man = dir.join("acquisition.toml");
    let text = std::fs::read_to_string(&man).unwrap();
    let mut out = String::new();
    for line in text.lines() {
        match line.trim().strip_prefix("azimuth_deg = ") {
            Some(v) => {
                let a: f64 = v.parse().unwrap();
                out.push_str(&format!("azimuth_deg = {:.1}\n", a + deg));
            }
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    assert_ne!(out, text);
    std::fs::write(&man, out).unwrap();
}

/// A stack deeper than [`qobm_recon::pipeline::AZIMUTH_CHECK_PLANES`]: the manifest check
/// estimates from every other plane, still finds a manifest 20° off (one warning per pair),
/// and agrees with the every-plane estimate within their combined uncertainty.
#[test]
fn the_manifest_check_on_a_deep_stack_uses_fewer_planes_and_still_finds_a_wrong_manifest() {
    // its own folder: the other tests remove theirs when they end
    let tmp = std::env::temp_dir().join(format!("qobm-azimuth-deep-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let grid = qobm_core::Grid::new([96, 96, 96], [0.25, 0.15, 0.15]).unwrap();
    assert!(grid.shape()[0] > qobm_recon::pipeline::AZIMUTH_CHECK_PLANES);
    let sc = qobm_sim::simulate::Scene {
        name: "deep weak bead".into(),
        dn: qobm_sim::phantom::sphere(&grid, qobm_sim::phantom::center_of(&grid), 1.5, 0.01),
        optics: qobm_core::Optics::new(0.72, 1.533, 0.7).unwrap(),
        description: "3 um bead, dn 0.01, 96 planes of 0.25 um".into(),
    };
    let o = SimOptions {
        model: Model::Born,
        azimuths_deg: vec![30.0, 120.0, 210.0, 300.0],
        stride: 1,
        ..SimOptions::default()
    };
    let r = simulate(&sc, &o, &Job::silent()).unwrap();
    let dir = tmp.join("acq");
    write_acquisition(&r, &dir, &Job::silent()).unwrap();
    shift_manifest(&dir, -20.0);
    let run = |az| reconstruct_with_azimuth(&dir, az);
    let check = run(AzimuthSource::Manifest);
    let full = run(AzimuthSource::Estimate);
    let warned = check
        .warnings
        .iter()
        .filter(|w| w.contains("manifest azimuth"))
        .count();
    assert_eq!(warned, 2, "{:?}", check.warnings);
    for (c, f) in check.azimuths.iter().zip(&full.azimuths) {
        let (ec, ef) = (c.estimate.as_ref().unwrap(), f.estimate.as_ref().unwrap());
        let truth = c.manifest_deg + 20.0;
        eprintln!(
            "truth {truth}°: check {:.2}° ± {:.2}°, every plane {:.2}° ± {:.2}°",
            ec.azimuth_deg, ec.sigma_deg, ef.azimuth_deg, ef.sigma_deg
        );
        assert!(
            wrap_deg(ec.azimuth_deg - truth).abs() <= 3.0 * ec.sigma_deg,
            "{c:?}"
        );
        let both = (ec.sigma_deg.powi(2) + ef.sigma_deg.powi(2)).sqrt();
        assert!(
            wrap_deg(ec.azimuth_deg - ef.azimuth_deg).abs() <= 3.0 * both,
            "{c:?} vs {f:?}"
        );
    }
    std::fs::remove_dir_all(&tmp).ok();
}

/// The untiled reconstruction of `dir` (no OTF cache) with the azimuths `az` asks for.
fn reconstruct_with_azimuth(
    dir: &std::path::Path,
    az: AzimuthSource,
) -> qobm_recon::pipeline::Reconstruction {
    let o = ReconOptions {
        cache: None,
        azimuth: az,
        ..Default::default()
    };
    reconstruct(dir, &o, &Job::silent()).unwrap()
}

/// A fresh temporary folder for this test process.
fn tempfile_dir() -> std::path::PathBuf {
    let p = std::env::temp_dir().join(format!("qobm-azimuth-{}", std::process::id()));
    std::fs::create_dir_all(&p).unwrap();
    p
}

#[test]
fn estimate_costs_a_few_2d_ffts_of_the_stack() {
    let r = sim("weak-bead", 0.5, Model::Born, vec![30.0, 210.0], 5, None);
    let d = qobm_recon::subtract(&r.stacks[0], &r.stacks[1], &Default::default()).unwrap();
    // Each time is the fastest of `reps` runs, the three measured in turn within each rep so
    // that a load from the suite's other tests falls on all of them alike
    let reps = 11;
    let time = |f: &mut dyn FnMut()| {
        let t = std::time::Instant::now();
        f();
        t.elapsed().as_secs_f64()
    };
    let mut c = d.view().mapv(|v| qobm_core::C32::new(v, 0.0));
    let o = AzimuthOptions::for_optics(&r.optics);
    let (mut t2, mut t3, mut te) = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
    for _ in 0..reps {
        t2 = t2.min(time(&mut || {
            qobm_core::fft::fft2_planes(&mut c, qobm_core::fft::Direction::Forward)
        }));
        t3 = t3.min(time(&mut || {
            qobm_core::fft::fft3(&mut c, qobm_core::fft::Direction::Forward)
        }));
        te = te.min(time(&mut || {
            estimate_azimuth(&d, Some(&d), &o, &Job::silent()).unwrap();
        }));
    }
    eprintln!(
        "stack {:?}: estimate {:.2} ms = {:.1} × one 2D FFT of the planes ({:.2} ms), {:.1} × one 3D FFT ({:.2} ms)",
        d.shape(), te * 1e3, te / t2, t2 * 1e3, te / t3, t3 * 1e3
    );
    // three 2D passes (difference, sum, integration) plus O(N) binning; loose for a busy CI
    assert!(te < 30.0 * t2, "estimate {te} s vs 2D FFT {t2} s");
}

#[test]
fn bad_inputs_are_named_errors() {
    let sc = named_scene_scaled("weak-bead", 0.25).unwrap();
    let g = *sc.dn.grid();
    let mut v = sc.dn.clone();
    v.set_meta("file", "d.tif");
    let mut w = v.view().to_owned();
    w[[1, 2, 3]] = f32::NAN;
    let mut bad = Volume::new(g, w).unwrap();
    bad.set_meta("file", "d.tif");
    let e = estimate_azimuth(&bad, None, &AzimuthOptions::default(), &Job::silent()).unwrap_err();
    assert!(
        e.to_string().contains("d.tif") && e.to_string().contains("z = 1"),
        "{e}"
    );
    let o = AzimuthOptions {
        q_min_cpum: Some(50.0),
        ..Default::default()
    };
    let e = estimate_azimuth(&v, None, &o, &Job::silent()).unwrap_err();
    assert!(e.to_string().contains("q_min_cpum"), "{e}");
    let small = qobm_core::Grid::new([1, 8, 4], [1.0; 3]).unwrap();
    let e = estimate_azimuth(
        &Volume::new(small, ndarray::Array3::zeros((1, 8, 4))).unwrap(),
        None,
        &AzimuthOptions::default(),
        &Job::silent(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("8 × 8"), "{e}");
}
