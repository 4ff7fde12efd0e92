//! The acquisition pipeline: opposed pairs found from the manifest, subtraction, OTFs with
//! the right orientation, outputs written — checked against a direct kernel solve.

mod common;

use qobm_core::acquisition::AcquisitionWriter;
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::tiff::PixelFormat;
use qobm_core::{Grid, Optics, Volume};
use qobm_optics::{otf3d, pair, OtfOptions, Target};
use qobm_recon::pipeline::{default_source, reconstruct, write_outputs, ReconOptions};
use qobm_recon::{Alpha, TikhonovPlan};

#[test]
fn reconstruct_matches_a_direct_solve_and_writes_every_output() {
    let dir = std::env::temp_dir().join(format!("qobm-recon-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let optics = Optics::new(0.72, 1.533, 0.7).unwrap();
    let grid = Grid::new([12, 32, 32], [0.4, 0.12, 0.12]).unwrap();
    let truth = common::bead(&grid, [6.0 * 0.4, 16.0 * 0.12, 16.0 * 0.12], 1.0, 0.01);
    // The OTFs the pipeline builds (same padding), the default lobe sampled on the OTF's
    // padded lateral grid as the pipeline samples it (built here from qobm-optics alone).
    let oo = OtfOptions {
        target: Target::Dn,
        pad_z: ReconOptions::default().otf_pad_z,
        ..Default::default()
    };
    let p = qobm_optics::padded_shape(&grid, &optics, &oo);
    let src = default_source(&grid.with_shape([12, p[1], p[2]]).unwrap(), &optics).unwrap();
    let otfs: Vec<_> = [0.0, 90.0]
        .iter()
        .map(|&a| otf3d(&grid, &optics, &pair(&src, a), &oo, &Job::silent()).unwrap())
        .collect();
    let d: Vec<_> = otfs
        .iter()
        .map(|o| o.apply(truth.view()).unwrap())
        .collect();
    // Stacks whose normalised difference is exactly d: I± = 1000 (1 ± d) + offset 100.
    let mut w = AcquisitionWriter::create(&dir, optics, grid.voxel_um()).unwrap();
    // Manifest order deliberately not pair-adjacent: 0, 90, 180, 270.
    for (name, az, k, sign) in [
        ("a", 0.0, 0, 1.0f32),
        ("b", 90.0, 1, 1.0),
        ("c", 180.0, 0, -1.0),
        ("e", 270.0, 1, -1.0),
    ] {
        let s = d[k].mapv(|v| 100.0 + 1000.0 * (1.0 + sign * v));
        w.write_led(name, az, &Volume::new(grid, s).unwrap(), PixelFormat::F32)
            .unwrap();
    }
    w.set_camera_offset(100.0).unwrap();
    w.finish().unwrap();
    let opts = ReconOptions {
        cache: None,
        ..Default::default()
    };
    let rec = reconstruct(&dir, &opts, &Job::silent()).unwrap();
    let plan = TikhonovPlan::new(
        &[otfs[0].data.view(), otfs[1].data.view()],
        grid.shape(),
        PadMode::Zero,
    )
    .unwrap();
    let (x, c) = plan
        .solve(&[d[0].view(), d[1].view()], Alpha::Gcv, &Job::silent())
        .unwrap();
    assert!(
        (c.alpha_rel - rec.alpha.1).abs() <= 1e-3 * c.alpha_rel,
        "{} vs {}",
        c.alpha_rel,
        rec.alpha.1
    );
    let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
    let err = x
        .iter()
        .zip(rec.dn.view().iter())
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()))
        / scale;
    assert!(err < 1e-3, "pipeline vs direct solve: {err}");
    assert!((rec.ri.view()[[6, 16, 16]] - (1.533 + rec.dn.view()[[6, 16, 16]])).abs() < 1e-6);
    let out = dir.join("out");
    let files = write_outputs(&rec, &dir, &out, serde_json::json!({"test": true}), None).unwrap();
    for f in [
        "dn.tif",
        "ri.tif",
        "dn_ortho.png",
        "dn_mip.png",
        "dn_fourier.png",
        "entropy.csv",
        "profile_x.csv",
        "profile_x.png",
        "profile_z.csv",
        "profile_z.png",
        "provenance.json",
    ] {
        assert!(
            files.contains(&out.join(f)) && out.join(f).exists(),
            "{f} missing"
        );
    }
    let prov = std::fs::read_to_string(out.join("provenance.json")).unwrap();
    assert!(
        prov.contains("\"inputs\"")
            && prov.contains("led_a.tif")
            && prov.contains("alpha_rel")
            && prov.contains("qobm-provenance/1"),
        "{prov}"
    );
    let back = qobm_core::tiff::read_volume(&out.join("dn.tif")).unwrap();
    assert_eq!(back.shape(), grid.shape());
    // The profiles pass through the largest |Δn| and hold the volume's values there.
    let (mut best, mut at) = (-1f32, [0usize; 3]);
    for ((z, y, x), v) in rec.dn.view().indexed_iter() {
        if v.abs() > best {
            (best, at) = (v.abs(), [z, y, x]);
        }
    }
    let csv = std::fs::read_to_string(out.join("profile_z.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("z_um,dn"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), grid.shape()[0]);
    for (z, r) in rows.iter().enumerate() {
        assert!((r[0] - z as f64 * 0.4).abs() < 1e-9);
        let v = rec.dn.view()[[z, at[1], at[2]]] as f64;
        assert!((r[1] - v).abs() <= 1e-6 * v.abs().max(1e-9), "{r:?} vs {v}");
    }
    assert!(prov.contains("largest |dn|"), "{prov}");
    // A point outside the grid is an error naming it, before anything is half-written.
    let e = write_outputs(
        &rec,
        &dir,
        &dir.join("out2"),
        serde_json::json!({}),
        Some([0.0, 0.0, 99.0]),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("profile point"), "{e}");

    // stack2d: the default slice thickness is the OTF-calibrated one; an explicit plane step
    // scales the result by exactly L / dz (seed Eq. 3 is linear in 1/Δz).
    // (stack2d's OTFs come from the source on the data grid, the 2D OTFs' lattice)
    let dz = grid.voxel_um()[0];
    let src2 = default_source(&grid, &optics).unwrap();
    let oo2 = OtfOptions {
        pad_z: Some(0),
        ..oo
    };
    let t2: Vec<_> = [0.0, 90.0]
        .iter()
        .map(|&a| otf3d(&grid, &optics, &pair(&src2, a), &oo2, &Job::silent()).unwrap())
        .collect();
    let l = qobm_recon::effective_slice_um(&[t2[0].data.view(), t2[1].data.view()], dz).unwrap();
    let s2 = |dz_slice_um| {
        let o = ReconOptions {
            cache: None,
            method: qobm_recon::pipeline::Method::Stack2d,
            dz_slice_um,
            ..Default::default()
        };
        reconstruct(&dir, &o, &Job::silent()).unwrap().dn
    };
    let (cal, step) = (s2(None), s2(Some(dz)));
    let peak = step.view().iter().fold(0f32, |m, v| m.max(v.abs()));
    let dev = cal
        .view()
        .iter()
        .zip(step.view().iter())
        .fold(0f32, |m, (a, b)| m.max((a * (l / dz) as f32 - b).abs()));
    assert!(l > 2.0 * dz, "L = {l}");
    assert!(
        dev < 1e-4 * peak,
        "calibrated × L/dz vs plane step: {dev} (peak {peak})"
    );

    // TV through the pipeline: finite, Δn ≥ 0, iterations recorded.
    let o = ReconOptions {
        cache: None,
        method: qobm_recon::pipeline::Method::Tv,
        ..Default::default()
    };
    let tv = reconstruct(&dir, &o, &Job::silent()).unwrap();
    assert!(tv.dn.view().iter().all(|v| v.is_finite() && *v >= 0.0));
    assert!(tv.iterations > 0);

    // z padding: reflect without added planes changes nothing and says so; with pad_z > 0
    // the stacks are mirrored into the added planes (no warning, a different solution).
    let padded = |pad, otf_pad_z| {
        let o = ReconOptions {
            cache: None,
            pad,
            otf_pad_z,
            ..Default::default()
        };
        reconstruct(&dir, &o, &Job::silent()).unwrap()
    };
    let r0 = padded(PadMode::Reflect, Some(0));
    assert_eq!(r0.dn.view(), rec.dn.view());
    assert!(
        r0.warnings.iter().any(|w| w.contains("no effect")),
        "{:?}",
        r0.warnings
    );
    let r8 = padded(PadMode::Reflect, Some(8));
    assert!(!r8.warnings.iter().any(|w| w.contains("no effect")));
    assert_eq!(r8.dn.shape(), rec.dn.shape());
    assert!(r8.dn.view().iter().all(|v| v.is_finite()));
    assert_ne!(r8.dn.view(), rec.dn.view());

    // A flat field reaches the subtraction: where it is 0 the differences are masked (and
    // counted in a warning), elsewhere a uniform flat leaves them unchanged.
    let fg = Grid::new([1, 32, 32], grid.voxel_um()).unwrap();
    let flat =
        ndarray::Array3::from_shape_fn((1, 32, 32), |(_, _, x)| if x < 8 { 0.0 } else { 2.0 });
    let o = ReconOptions {
        cache: None,
        flat: Some(Volume::new(fg, flat).unwrap()),
        ..Default::default()
    };
    let rf = reconstruct(&dir, &o, &Job::silent()).unwrap();
    assert!(
        rf.warnings.iter().any(|w| w.contains("masked")),
        "{:?}",
        rf.warnings
    );
    for ((az, f), (az0, p)) in rf.differences.iter().zip(rec.differences.iter()) {
        assert_eq!(az, az0);
        for ((z, y, x), v) in f.view().indexed_iter() {
            if x < 8 {
                assert_eq!(*v, 0.0);
            } else {
                assert!((v - p.view()[[z, y, x]]).abs() < 1e-6);
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Where the pipeline's source comes from.
#[derive(Clone, Copy)]
enum SourceIn {
    File,
    Model,
    None,
}

/// A two-LED acquisition of a bead simulated (first Born) with `src`, its manifest naming
/// the source as `how`. Returns the folder.
fn folder_with_source(tag: &str, src: &qobm_optics::Source, how: SourceIn) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("qobm-recon-src-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let optics = Optics::new(0.72, 1.533, 0.7).unwrap();
    let grid = Grid::new([8, 24, 24], [0.4, 0.12, 0.12]).unwrap();
    let truth = common::bead(&grid, grid.centre_um(), 0.8, 0.01);
    let oo = OtfOptions {
        target: Target::Dn,
        pad_z: Some(0),
        ..Default::default()
    };
    let otf = otf3d(&grid, &optics, &pair(src, 0.0), &oo, &Job::silent()).unwrap();
    let d = otf.apply(truth.view()).unwrap();
    let mut w = AcquisitionWriter::create(&dir, optics, grid.voxel_um()).unwrap();
    for (name, az, sign) in [("a", 0.0, 1.0f32), ("b", 180.0, -1.0)] {
        let s = d.mapv(|v| 1000.0 * (1.0 + sign * v));
        w.write_led(name, az, &Volume::new(grid, s).unwrap(), PixelFormat::F32)
            .unwrap();
    }
    match how {
        SourceIn::File => {
            src.write(&dir.join("source.tif")).unwrap();
            w.set_source_file("source.tif").unwrap();
        }
        SourceIn::Model => {
            w.set_source_model("tissue = \"grey_matter\"".parse().unwrap());
        }
        SourceIn::None => {}
    }
    w.finish().unwrap();
    dir
}

#[test]
fn the_source_comes_from_the_file_the_model_or_a_loud_default() {
    let optics = Optics::new(0.72, 1.533, 0.7).unwrap();
    let grid = Grid::new([8, 24, 24], [0.4, 0.12, 0.12]).unwrap();
    // Not the default lobe, so using the default instead would show.
    let src = qobm_optics::Source::lobe(&grid, &optics, 0.45, 0.0, 0.2).unwrap();
    let opts = ReconOptions {
        cache: None,
        alpha: Alpha::Relative(1e-3),
        ..Default::default()
    };
    let job = Job::silent();

    let file = folder_with_source("file", &src, SourceIn::File);
    let by_file = reconstruct(&file, &opts, &job).unwrap();
    assert!(by_file.source.ends_with("source.tif"), "{}", by_file.source);
    assert!(!by_file.warnings.iter().any(|w| w.contains("default lobe")));

    // [source] model: an error naming the field without a model source; with one, the
    // pipeline uses exactly what it returns.
    let model = folder_with_source("model", &src, SourceIn::Model);
    let acq = qobm_core::acquisition::Acquisition::read(&model).unwrap();
    assert_eq!(
        acq.source_model.as_ref().and_then(|m| m["tissue"].as_str()),
        Some("grey_matter")
    );
    assert!(acq.source_file.is_none());
    let e = reconstruct(&model, &opts, &job).unwrap_err().to_string();
    assert!(
        e.contains("source.model") && e.contains("grey_matter"),
        "{e}"
    );
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let resolve = |a: &qobm_core::acquisition::Acquisition, g: &Grid, _: &Job| {
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        assert!(a.source_model.is_some());
        // the same S as the file's (stored as f32), so the two runs must agree bit for bit
        let s = qobm_optics::Source::read(&file.join("source.tif"), g)?;
        Ok::<_, qobm_recon::pipeline::ModelSourceError>((s, "test model".into()))
    };
    let by_model =
        qobm_recon::pipeline::reconstruct_with(&model, &opts, Some(&resolve), &job).unwrap();
    assert_eq!(calls.load(std::sync::atomic::Ordering::Relaxed), 1);
    assert_eq!(by_model.source, "test model");
    assert_eq!(by_model.dn.view(), by_file.dn.view());
    let failing = |_: &qobm_core::acquisition::Acquisition, _: &Grid, _: &Job| {
        Err::<(qobm_optics::Source, String), _>("photon budget too small".into())
    };
    let e = qobm_recon::pipeline::reconstruct_with(&model, &opts, Some(&failing), &job)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("source.model") && e.contains("photon budget"),
        "{e}"
    );

    // Neither: the default lobe, said in the warnings and in the provenance.
    let none = folder_with_source("none", &src, SourceIn::None);
    let by_default = reconstruct(&none, &opts, &job).unwrap();
    assert_eq!(by_default.source, qobm_recon::pipeline::DEFAULT_SOURCE_NOTE);
    assert!(
        by_default
            .warnings
            .iter()
            .any(|w| w.contains("default lobe")),
        "{:?}",
        by_default.warnings
    );
    assert_ne!(by_default.dn.view(), by_file.dn.view());
    let out = none.join("out");
    write_outputs(&by_default, &none, &out, serde_json::json!({}), None).unwrap();
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(
        prov["source"].as_str(),
        Some("default lobe (no source in the acquisition)"),
        "{prov}"
    );

    // A listed source file that is missing is an error, not a silent default.
    std::fs::remove_file(file.join("source.tif")).unwrap();
    let e = reconstruct(&file, &opts, &job).unwrap_err().to_string();
    assert!(e.contains("source.tif"), "{e}");
    for d in [file, model, none] {
        let _ = std::fs::remove_dir_all(d);
    }
}
