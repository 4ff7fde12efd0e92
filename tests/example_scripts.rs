//! Every example script in `examples/scripts/` runs through the built binary at its own
//! (small) size, writes only into `--set out=DIR`, and its outputs hold what the script says:
//! read back here with the TIFF reader and checked against the analytic truth.

mod common;
use common::*;

use std::path::{Path, PathBuf};

fn scripts() -> Vec<PathBuf> {
    let dir = repo_root().join("examples/scripts");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "rhai"))
        .collect();
    v.sort();
    v
}

/// Runs one example into `tmp/<stem>` and returns that folder.
fn run(tmp: &Path, script: &Path) -> PathBuf {
    let stem = script.file_stem().unwrap().to_string_lossy().into_owned();
    let out = tmp.join(&stem);
    ok(
        &run_script(script, &[("out", out.display().to_string())]),
        &script.display().to_string(),
    );
    out
}

#[test]
fn every_example_script_runs_and_its_outputs_hold_what_it_says() {
    let tmp = tempfile::tempdir().unwrap();
    let all = scripts();
    assert!(
        all.len() >= 4,
        "examples/scripts holds {} scripts",
        all.len()
    );
    let mut checked = 0;
    for s in &all {
        let out = run(tmp.path(), s);
        let n = std::fs::read_dir(&out).map(|d| d.count()).unwrap_or(0);
        assert!(n > 0, "{} wrote nothing into --set out", s.display());
        let name = s.file_stem().unwrap().to_string_lossy().into_owned();
        match name.as_str() {
            "crop_and_slice" => {
                let roi = qobm_core::tiff::read_volume(&out.join("roi.tif")).unwrap();
                assert_eq!(roi.shape(), [10, 24, 24]);
                let xz = qobm_core::tiff::read_volume(&out.join("xz.tif")).unwrap();
                assert_eq!(xz.shape(), [1, 10, 24], "xz: rows are z");
                let xy = qobm_core::tiff::read_volume(&out.join("xy.tif")).unwrap();
                let max = xy.view().iter().cloned().fold(f32::MIN, f32::max);
                assert!(
                    (max - 0.015).abs() < 1e-6,
                    "the bead's centre plane: max {max}"
                );
            }
            "fft_roundtrip" => {
                let st = qobm_core::tiff::read(&out.join("spectrum.tif")).unwrap();
                assert_eq!(st.channels.len(), 2, "real and imaginary channels");
                let (re, im) = (&st.channels[0], &st.channels[1]);
                assert_eq!(re.shape(), [24, 40, 60]);
                // a real volume's spectrum is Hermitian: F(-q) = conj F(q)
                let (a, b) = (re.view(), im.view());
                let mut worst = 0f32;
                for (k, j, i) in [(1, 2, 3), (5, 7, 11), (11, 19, 29)] {
                    let (k2, j2, i2) = ((24 - k) % 24, (40 - j) % 40, (60 - i) % 60);
                    worst = worst
                        .max((a[[k, j, i]] - a[[k2, j2, i2]]).abs())
                        .max((b[[k, j, i]] + b[[k2, j2, i2]]).abs());
                }
                let dc = a[[0, 0, 0]].abs().max(1e-6);
                assert!(
                    worst < 1e-4 * dc,
                    "Hermitian symmetry off by {worst} (DC {dc})"
                );
                assert!(
                    b[[0, 0, 0]].abs() < 1e-4 * dc,
                    "imaginary DC {}",
                    b[[0, 0, 0]]
                );
            }
            "forward_and_invert" => {
                let ri = qobm_core::tiff::read_volume(&out.join("ri.tif")).unwrap();
                let max = ri.view().iter().cloned().fold(f32::MIN, f32::max);
                assert!(
                    max > 1.402 && max < 1.42,
                    "peak n {max} for a 0.01 bead in 1.40"
                );
                let truth = csv_column(&out.join("profile_z.csv"), "truth");
                let tv = csv_column(&out.join("profile_z.csv"), "tv");
                let tmax = truth.iter().cloned().fold(f64::MIN, f64::max);
                assert!((tmax - 0.01).abs() < 1e-6, "truth profile peak {tmax}");
                let c = tv.len() / 2;
                assert!(tv[c] > 0.003, "TV Δn at the bead centre {}", tv[c]);
            }
            "synthetic_volume" => {
                let b = qobm_core::tiff::read_volume(&out.join("bead.tif")).unwrap();
                assert_eq!(b.grid().voxel_um(), [0.5, 0.1, 0.1]);
                // a 2 µm bead: volume 4/3 π r³ = 33.5 µm³ = 6702 voxels of 0.005 µm³
                let inside = b.view().iter().filter(|v| **v > 0.01).count() as f64;
                let expect = 4.0 / 3.0 * std::f64::consts::PI * 8.0 / (0.5 * 0.1 * 0.1);
                assert!(
                    (inside / expect - 1.0).abs() < 0.1,
                    "{inside} voxels inside, {expect:.0} expected"
                );
                let p: serde_json::Value = serde_json::from_str(
                    &std::fs::read_to_string(out.join("provenance.json")).unwrap(),
                )
                .unwrap();
                assert!(p.to_string().contains("radius_um"), "provenance: {p}");
            }
            _ => continue,
        }
        checked += 1;
    }
    assert_eq!(checked, 4, "every known example's content checked");
}
