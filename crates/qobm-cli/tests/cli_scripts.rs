//! Every example script in `examples/scripts/` runs through the built binary and writes into the
//! folder given by `--set out=DIR` (CI runs this, so a broken example fails CI).

mod common;
use common::*;

#[test]
fn every_script_in_scripts_runs_and_writes_into_out() {
    let dir = common::repo_root().join("examples/scripts");
    let mut scripts: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "rhai"))
        .collect();
    scripts.sort();
    assert!(
        scripts.len() >= 2,
        "expected at least two example scripts in {}",
        dir.display()
    );
    let tmp = tempfile::tempdir().unwrap();
    for s in &scripts {
        let name = s.file_stem().unwrap().to_string_lossy().into_owned();
        let out = tmp.path().join(&name);
        let o = qobm(&[
            "-q",
            "run",
            &s.display().to_string(),
            "--set",
            &format!("out={}", out.display()),
        ]);
        assert_eq!(code(&o), 0, "{} failed:\n{}", s.display(), stderr(&o));
        let written = std::fs::read_dir(&out).map(|d| d.count()).unwrap_or(0);
        assert!(
            written > 0,
            "{} wrote nothing into its --set out folder",
            s.display()
        );
    }
}

#[test]
fn synthetic_volume_writes_tiff_previews_and_provenance() {
    let tmp = tempfile::tempdir().unwrap();
    let s = common::repo_root().join("examples/scripts/synthetic_volume.rhai");
    let out = tmp.path().join("syn");
    let o = qobm(&[
        "-q",
        "run",
        &s.display().to_string(),
        "--set",
        &format!("out={}", out.display()),
        "--set",
        "radius_um=1.5",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    for f in [
        "bead.tif",
        "bead_u16.tif",
        "ortho.png",
        "mip.png",
        "fourier.png",
        "provenance.json",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    let v = qobm_core::tiff::read_volume(&out.join("bead.tif")).unwrap();
    assert_eq!(v.shape(), [32, 64, 64]);
    assert_eq!(v.grid().voxel_um(), [0.5, 0.1, 0.1]);
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov["parameters"]["radius_um"], serde_json::json!(1.5));
    assert_eq!(prov["outputs"].as_array().unwrap().len(), 5);
}
