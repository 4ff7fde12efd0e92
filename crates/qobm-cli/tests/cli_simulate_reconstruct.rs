//! `qobm simulate` writes an acquisition folder another reader accepts (the manifest read
//! back through `qobm_core::acquisition`, four LEDs at 0/90/180/270°, the truth inside the
//! folder, the auto model choice recorded), and `qobm reconstruct` turns it into dn.tif /
//! ri.tif with the acquisition's voxel size; its options change the result in the expected
//! direction. Bad input is exit code 1 with the reason.

mod common;
use common::{code, qobm, stderr};

use qobm_core::acquisition::Acquisition;

#[test]
fn simulate_then_reconstruct_through_the_cli() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = tmp.path().join("acq");
    let o = qobm(&[
        "-q",
        "simulate",
        "--scene",
        "weak-bead",
        "--out",
        &acq.display().to_string(),
        "--model",
        "auto",
    ]);
    assert_eq!(code(&o), 0, "simulate failed:\n{}", stderr(&o));
    let a = Acquisition::read(&acq).expect("a complete acquisition folder");
    let az: Vec<f64> = a.leds.iter().map(|l| l.azimuth_deg).collect();
    assert_eq!(az, vec![0.0, 90.0, 180.0, 270.0]);
    assert!(
        acq.join("truth_dn.tif").is_file(),
        "truth inside the acquisition folder"
    );
    assert!(
        !tmp.path().join("truth_dn.tif").exists(),
        "nothing written beside the folder"
    );
    let extra = format!("{:?}", a.extra);
    assert!(
        extra.contains("born"),
        "auto picks first-Born for a weak bead: {extra}"
    );

    let out = tmp.path().join("recon");
    let o = qobm(&[
        "-q",
        "reconstruct",
        &acq.display().to_string(),
        "--out",
        &out.display().to_string(),
    ]);
    assert_eq!(code(&o), 0, "reconstruct failed:\n{}", stderr(&o));
    let dn = qobm_core::tiff::read_volume(&out.join("dn.tif")).unwrap();
    let ri = qobm_core::tiff::read_volume(&out.join("ri.tif")).unwrap();
    assert_eq!(dn.shape(), ri.shape());
    let v = dn.grid().voxel_um();
    assert!((v[0] - a.voxel_um[0]).abs() < 1e-6 && (v[2] - a.voxel_um[2]).abs() < 1e-6);
    // ri = n0 + Δn voxel for voxel.
    let n0 = a.optics.n0() as f32;
    let worst = dn
        .view()
        .iter()
        .zip(ri.view().iter())
        .map(|(d, r)| (r - n0 - d).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "ri − (n0 + Δn) up to {worst}");
    assert!(dn.view().iter().cloned().fold(f32::MIN, f32::max) > 0.001);
    assert!(out.join("provenance.json").is_file());

    // Options change the result, in the direction they should: a larger α gives a
    // smaller-norm Δn; a larger TV weight λ gives a Δn of smaller total variation — through
    // the CLI and through the `reconstruct` primitive. A bad value is exit code 1 naming it.
    let recon = |name: &str, extra: &[&str]| {
        let out = tmp.path().join(name);
        let mut args = vec![
            "-q".to_string(),
            "reconstruct".into(),
            acq.display().to_string(),
            "--out".into(),
            out.display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = qobm(&args);
        assert_eq!(code(&o), 0, "reconstruct {extra:?} failed:\n{}", stderr(&o));
        qobm_core::tiff::read_volume(&out.join("dn.tif")).unwrap()
    };
    let norm = |v: &qobm_core::Volume<f32>| {
        v.view()
            .iter()
            .map(|&x| (x as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let (weak, strong) = (
        recon("recon-a1", &["--alpha-rel", "1e-4"]),
        recon("recon-a2", &["--alpha-rel", "1e-1"]),
    );
    assert!(
        norm(&strong) < 0.8 * norm(&weak),
        "α_rel 1e-1: |Δn| {} vs α_rel 1e-4: {}",
        norm(&strong),
        norm(&weak)
    );
    // total variation Σ|∇Δn| (forward differences, voxel units)
    let tv_of = |v: &qobm_core::Volume<f32>| {
        let a = v.view();
        let (nz, ny, nx) = a.dim();
        let mut t = 0.0f64;
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let c = a[[z, y, x]] as f64;
                    let gz = if z + 1 < nz {
                        a[[z + 1, y, x]] as f64 - c
                    } else {
                        0.0
                    };
                    let gy = if y + 1 < ny {
                        a[[z, y + 1, x]] as f64 - c
                    } else {
                        0.0
                    };
                    let gx = if x + 1 < nx {
                        a[[z, y, x + 1]] as f64 - c
                    } else {
                        0.0
                    };
                    t += (gz * gz + gy * gy + gx * gx).sqrt();
                }
            }
        }
        t
    };
    let lam = qobm_recon::TvOptions::default().lambda;
    let (lo, hi) = (format!("{}", lam / 10.0), format!("{}", lam * 10.0));
    let tv_lo = recon(
        "recon-tv-lo",
        &["--method", "tv", "--tv-iter", "10", "--tv-lambda", &lo],
    );
    let tv_hi = recon(
        "recon-tv-hi",
        &["--method", "tv", "--tv-iter", "10", "--tv-lambda", &hi],
    );
    assert!(
        tv_of(&tv_hi) < tv_of(&tv_lo),
        "λ ×10: TV {} vs λ /10: {}",
        tv_of(&tv_hi),
        tv_of(&tv_lo)
    );
    let script = tmp.path().join("tv.rhai");
    let run = |name: &str, opts: &str| {
        std::fs::write(
            &script,
            format!(
                "reconstruct({:?}, {:?}, #{{ method: \"tv\", tv_iter: 10, {opts} }});",
                acq.display().to_string(),
                tmp.path().join(name).display().to_string()
            ),
        )
        .unwrap();
        qobm(&["-q", "run", &script.display().to_string()])
    };
    for (name, l) in [("recon-s-lo", &lo), ("recon-s-hi", &hi)] {
        let o = run(name, &format!("tv_lambda: {l}"));
        assert_eq!(code(&o), 0, "script reconstruct failed:\n{}", stderr(&o));
    }
    let read =
        |name: &str| qobm_core::tiff::read_volume(&tmp.path().join(name).join("dn.tif")).unwrap();
    let (s_lo, s_hi) = (read("recon-s-lo"), read("recon-s-hi"));
    assert!(
        tv_of(&s_hi) < tv_of(&s_lo),
        "script λ ×10: TV {} vs {}",
        tv_of(&s_hi),
        tv_of(&s_lo)
    );
    let o = run("recon-s-bad", "tv_mean_ridge: -1.0");
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("mean_ridge"), "{}", stderr(&o));

    // --flat: a missing file is exit 1 naming the option; a flat of the wrong lateral size
    // is exit 1 naming the flat field.
    let recon_with_flat = |flat: &std::path::Path| {
        qobm(&[
            "-q",
            "reconstruct",
            &acq.display().to_string(),
            "--out",
            &tmp.path().join("recon-flat").display().to_string(),
            "--flat",
            &flat.display().to_string(),
        ])
    };
    let o = recon_with_flat(&tmp.path().join("no-such-flat.tif"));
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("--flat"), "{}", stderr(&o));
    let small = tmp.path().join("small-flat.tif");
    let g = qobm_core::Grid::new([1, 5, 7], [1.0, 0.1, 0.1]).unwrap();
    let v = qobm_core::Volume::new(g, ndarray::Array3::from_elem((1, 5, 7), 1.0f32)).unwrap();
    qobm_core::tiff::write_f32(&small, &v).unwrap();
    let o = recon_with_flat(&small);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).to_lowercase().contains("flat"), "{}", stderr(&o));
}

#[test]
fn reconstruct_of_a_missing_folder_fails_with_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let o = qobm(&[
        "-q",
        "reconstruct",
        &missing.display().to_string(),
        "--out",
        &tmp.path().join("r").display().to_string(),
    ]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("acquisition.toml"), "{}", stderr(&o));
}
