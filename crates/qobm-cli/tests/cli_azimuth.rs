//! `qobm reconstruct --azimuth manifest|estimate` on an acquisition whose manifest puts the
//! LED ring 20° off the truth: the default run warns (provenance) and keeps the manifest,
//! `--azimuth estimate` uses the estimates (within their uncertainty of the truth) and the
//! projected path comes out right; a bad value is a usage error. The `estimate_azimuth`
//! primitive gives the same estimate from a script.

mod common;
use common::{code, qobm, script, stderr, stdout};

use qobm_core::acquisition::Acquisition;
use qobm_core::progress::Job;
use qobm_recon::azimuth::{wrap_deg, AZIMUTH_WARN_DEG};
use qobm_recon::metrics::{projected_opl, Bead};
use qobm_sim::simulate::{named_scene_scaled, simulate, write_acquisition, Model, SimOptions};

/// A simulated weak bead under LEDs at 30/120/210/300° whose manifest says 10/100/190/280°.
fn rotated_acquisition(dir: &std::path::Path) -> qobm_sim::simulate::SimResult {
    rotated_acquisition_scaled(dir, 0.5)
}

/// [`rotated_acquisition`] of the weak bead scaled by `scale`.
fn rotated_acquisition_scaled(dir: &std::path::Path, scale: f64) -> qobm_sim::simulate::SimResult {
    let sc = named_scene_scaled("weak-bead", scale).unwrap();
    let o = SimOptions {
        model: Model::Born,
        azimuths_deg: vec![30.0, 120.0, 210.0, 300.0],
        stride: 1,
        ..SimOptions::default()
    };
    let r = simulate(&sc, &o, &Job::silent()).unwrap();
    write_acquisition(&r, dir, &Job::silent()).unwrap();
    let man = dir.join("acquisition.toml");
    let text = std::fs::read_to_string(&man).unwrap();
    let edited: String = text
        .lines()
        .map(|l| match l.trim().strip_prefix("azimuth_deg = ") {
            Some(v) => format!("azimuth_deg = {:.1}\n", v.parse::<f64>().unwrap() - 20.0),
            None => format!("{l}\n"),
        })
        .collect();
    assert_ne!(edited, text, "the manifest has azimuth_deg lines");
    std::fs::write(&man, edited).unwrap();
    r
}

fn provenance(out: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("provenance.json")).unwrap()).unwrap()
}

/// Each pair's estimate in the provenance is within 3σ of the truth (the manifest's + 20°),
/// and the azimuth used is the estimate with `--azimuth estimate`, else the manifest's.
fn check_azimuths(p: &serde_json::Value, mode: &str) {
    let az = p["azimuths"]
        .as_array()
        .expect("azimuths in the provenance");
    assert_eq!(az.len(), 2);
    for a in az {
        let (m, e, s, u) = (
            a["manifest_deg"].as_f64().unwrap(),
            a["estimate_deg"].as_f64().unwrap(),
            a["sigma_deg"].as_f64().unwrap(),
            a["used_deg"].as_f64().unwrap(),
        );
        assert!(wrap_deg(e - (m + 20.0)).abs() <= 3.0 * s, "{a}");
        assert_eq!(u, if mode == "estimate" { e } else { m }, "{a}");
    }
}

/// The relative projected-path error of the central bead (radius 1.5 µm, Δn 0.01) of a
/// reconstruction's `dn.tif` in folder `out`, against `truth`.
fn path_error_against(truth: &qobm_core::Volume<f32>) -> impl Fn(&std::path::Path) -> f64 {
    let g = *truth.grid();
    let bead = Bead {
        center_um: qobm_sim::phantom::center_of(&g),
        radius_um: 1.5,
        dn: 0.01,
    };
    let want = projected_opl(truth.view(), &g, &bead);
    move |out| {
        let dn = qobm_core::tiff::read_volume(&out.join("dn.tif")).unwrap();
        (projected_opl(dn.view(), &g, &bead) - want).abs() / want
    }
}

#[test]
fn reconstruct_warns_about_a_wrong_manifest_and_estimate_fixes_it() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = tmp.path().join("acq");
    let r = rotated_acquisition(&acq);
    let path_error = path_error_against(&r.truth);
    let mut path_err = Vec::new();
    for mode in ["manifest", "estimate"] {
        let out = tmp.path().join(mode);
        let o = qobm(&[
            "-q",
            "reconstruct",
            &acq.display().to_string(),
            "--out",
            &out.display().to_string(),
            "--azimuth",
            mode,
        ]);
        assert_eq!(code(&o), 0, "{mode}: {}", stderr(&o));
        let p = provenance(&out);
        let warnings = p["warnings"].to_string();
        assert!(
            warnings.contains("manifest azimuth")
                && warnings.contains(&format!("> {AZIMUTH_WARN_DEG}°")),
            "{mode}: {warnings}"
        );
        check_azimuths(&p, mode);
        assert_eq!(p["parameters"]["azimuth"], mode, "{}", p["parameters"]);
        path_err.push(path_error(&out));
    }
    eprintln!(
        "projected path error: manifest {:.1} %, estimate {:.1} %",
        100.0 * path_err[0],
        100.0 * path_err[1]
    );
    assert!(
        path_err[1] < 0.1 && path_err[1] < 0.3 * path_err[0],
        "{path_err:?}"
    );
}

#[test]
fn a_tiled_run_estimates_the_azimuths_on_its_probe_and_uses_them() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = tmp.path().join("acq");
    let r = rotated_acquisition_scaled(&acq, 1.0);
    let g = *r.truth.grid();
    assert!(
        g.shape()[1] > 64,
        "the field is wider than one tile: {:?}",
        g.shape()
    );
    let path_error = path_error_against(&r.truth);
    let mut path_err = Vec::new();
    for mode in ["manifest", "estimate"] {
        let out = tmp.path().join(mode);
        let o = qobm(&[
            "reconstruct",
            &acq.display().to_string(),
            "--out",
            &out.display().to_string(),
            "--tile",
            "64,64",
            "--azimuth",
            mode,
        ]);
        assert_eq!(code(&o), 0, "{mode}: {}", stderr(&o));
        assert!(stdout(&o).contains("tiled:"), "{mode}: {}", stdout(&o));
        let p = provenance(&out);
        assert!(
            p["warnings"].to_string().contains("manifest azimuth"),
            "{mode}: the tiled run warns too: {}",
            p["warnings"]
        );
        check_azimuths(&p, mode);
        path_err.push(path_error(&out));
    }
    eprintln!(
        "tiled: projected path error: manifest {:.1} %, estimate {:.1} %",
        100.0 * path_err[0],
        100.0 * path_err[1]
    );
    assert!(
        path_err[1] < 0.1 && path_err[1] < 0.3 * path_err[0],
        "{path_err:?}"
    );
}

#[test]
fn bad_azimuth_value_is_a_usage_error_and_the_flag_is_documented() {
    let o = qobm(&["reconstruct", "x", "--out", "y", "--azimuth", "guess"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(
        stderr(&o).contains("manifest") && stderr(&o).contains("estimate"),
        "{}",
        stderr(&o)
    );
    let o = qobm(&["primitives"]);
    assert!(stdout(&o).contains("estimate_azimuth"), "{}", stdout(&o));
    assert!(
        stdout(&o).contains(&format!("beyond {AZIMUTH_WARN_DEG}°")),
        "the option doc states the threshold"
    );
}

#[test]
fn estimate_azimuth_primitive_from_a_script() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = tmp.path().join("acq");
    rotated_acquisition(&acq);
    let a = Acquisition::read(&acq).unwrap();
    let (i, j) = (
        0,
        a.leds
            .iter()
            .position(|l| (l.azimuth_deg - a.leds[0].azimuth_deg - 180.0).abs() < 1.0)
            .unwrap(),
    );
    let off = a.camera_offset_adu.unwrap_or(0.0);
    let s = script(
        tmp.path(),
        "az.rhai",
        &format!(
            "let e = estimate_azimuth(open({:?}), open({:?}), #{{ offset_adu: {off:?}, na: 0.7 }});\nprint(`${{e.azimuth_deg}} ${{e.sigma_deg}}`);\n",
            a.led_path(i).unwrap().display().to_string(),
            a.led_path(j).unwrap().display().to_string()
        ),
    );
    let o = qobm(&["-q", "run", &s]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out = stdout(&o);
    let v: Vec<f64> = out.split_whitespace().map(|t| t.parse().unwrap()).collect();
    assert_eq!(v.len(), 2, "{out}");
    assert!(
        wrap_deg(v[0] - 30.0).abs() <= 3.0 * v[1] && v[1] < 3.0,
        "{out}"
    );
    // a bad option names itself
    let s = script(
        tmp.path(),
        "bad.rhai",
        &format!(
            "estimate_azimuth(open({:?}), open({:?}), #{{ bands: 1 }});",
            a.led_path(i).unwrap().display().to_string(),
            a.led_path(j).unwrap().display().to_string()
        ),
    );
    let o = qobm(&["-q", "run", &s]);
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("bands"), "{}", stderr(&o));
}
