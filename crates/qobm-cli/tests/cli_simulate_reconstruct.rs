//! `qobm simulate` writes an acquisition folder another reader accepts (the manifest read
//! back through `qobm_core::acquisition`, four LEDs at 0/90/180/270°, truth beside the
//! folder, the auto model choice recorded), and `qobm reconstruct` turns it into dn.tif /
//! ri.tif with the acquisition's voxel size. Bad input is exit code 1 with the reason.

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
        tmp.path().join("truth_dn.tif").is_file(),
        "truth beside the folder"
    );
    assert!(
        !acq.join("truth_dn.tif").exists(),
        "truth not inside the folder"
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

    // TV through the CLI and through the `reconstruct` primitive: its options reach the
    // solver (recorded in provenance.json); a bad value is exit code 1 naming the field.
    let out_tv = tmp.path().join("recon-tv");
    let o = qobm(&[
        "-q",
        "reconstruct",
        &acq.display().to_string(),
        "--out",
        &out_tv.display().to_string(),
        "--method",
        "tv",
        "--tv-iter",
        "3",
        "--tv-z-weight",
        "0.5",
    ]);
    assert_eq!(
        code(&o),
        0,
        "reconstruct --method tv failed:\n{}",
        stderr(&o)
    );
    let prov = std::fs::read_to_string(out_tv.join("provenance.json")).unwrap();
    assert!(prov.contains("\"tv_z_weight\": 0.5"), "{prov}");
    let script = tmp.path().join("tv.rhai");
    let run = |opts: &str| {
        std::fs::write(
            &script,
            format!(
                "reconstruct({:?}, {:?}, #{{ method: \"tv\", tv_iter: 3, {opts} }});",
                acq.display().to_string(),
                tmp.path().join("recon-tv2").display().to_string()
            ),
        )
        .unwrap();
        qobm(&["-q", "run", &script.display().to_string()])
    };
    let o = run("tv_mean_ridge: 0.002");
    assert_eq!(code(&o), 0, "script reconstruct failed:\n{}", stderr(&o));
    let prov = std::fs::read_to_string(tmp.path().join("recon-tv2/provenance.json")).unwrap();
    assert!(prov.contains("\"tv_mean_ridge\": 0.002"), "{prov}");
    let o = run("tv_mean_ridge: -1.0");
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
