//! `qobm acquire` end to end on the sim rig: dry run, typed errors for bad overrides and
//! plans outside the soft limits, a mosaic, the acquire+reconstruct protocol, and the peak
//! memory of long stacks (frames stream to disk: 200 planes cost no more than 50).

mod common;
use common::{code, qobm, repo_root, stderr, stdout};

use qobm_core::acquisition::Acquisition;

fn ex(p: &str) -> String {
    repo_root().join("examples").join(p).display().to_string()
}

#[test]
fn dry_run_touches_nothing_and_bad_input_names_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("acq");
    let o = qobm(&[
        "acquire",
        "--rig",
        &ex("rigs/sim.toml"),
        "--plan",
        &ex("plans/bead.toml"),
        "--out",
        &out.display().to_string(),
        "--dry-run",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    assert!(
        s.contains("z -> 0.2972 um"),
        "the stage step of a 0.5 um focal step: {s}"
    );
    assert!(s.contains("dry run: 64 frames"), "{s}");
    assert!(!out.exists(), "a dry run writes nothing");

    let o = qobm(&[
        "acquire",
        "--rig",
        &ex("rigs/sim.toml"),
        "--plan",
        &ex("plans/bead.toml"),
        "--dry-run",
        "--set",
        "focus.max_stepp_um=3",
    ]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("focus.max_stepp_um"), "{}", stderr(&o));
    let o = qobm(&[
        "acquire",
        "--rig",
        &ex("rigs/sim.toml"),
        "--plan",
        &ex("plans/bead.toml"),
        "--dry-run",
        "--set",
        "optics.na=1.7",
    ]);
    assert_eq!(code(&o), 1);
    assert!(
        stderr(&o).contains("optics.na") && stderr(&o).contains("range"),
        "{}",
        stderr(&o)
    );
    let o = qobm(&[
        "acquire",
        "--rig",
        &ex("rigs/sim.toml"),
        "--plan",
        &ex("plans/bead.toml"),
        "--out",
        &out.display().to_string(),
        "--set",
        "plan.z.planes=400",
    ]);
    assert_eq!(code(&o), 1);
    assert!(
        stderr(&o).contains("max_um = 50") && stderr(&o).contains("nothing was sent"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

#[test]
fn mosaic_writes_one_folder_per_field_and_mosaic_toml_last() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("mosaic");
    let o = qobm(&[
        "-q",
        "acquire",
        "--rig",
        &ex("rigs/sim.toml"),
        "--plan",
        &ex("plans/mosaic.toml"),
        "--out",
        &out.display().to_string(),
        "--set",
        "sample.scale=0.25",
        "--set",
        "camera.real_time=false",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let m: toml::Table = std::fs::read_to_string(out.join("mosaic.toml"))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(m["complete"].as_bool(), Some(true));
    let fields = m["fields"].as_array().unwrap();
    assert_eq!(fields.len(), 4);
    let size = m["field_size_um"].as_array().unwrap()[0]
        .as_float()
        .unwrap();
    assert!((size - 32.0 * 0.15).abs() < 1e-9, "{size}");
    let ov = m["overlap"].as_array().unwrap()[0].as_float().unwrap();
    assert!((ov - (4.8 - 8.0f64).max(0.0) / 4.8).abs() < 1e-9, "{ov}");
    for f in fields {
        let dir = out.join(f["dir"].as_str().unwrap());
        let a = Acquisition::read(&dir).unwrap();
        assert_eq!(a.load_led(0).unwrap().shape()[0], 8);
        let x = a.raw["acquire"]["stage_x_um"].as_float().unwrap();
        assert_eq!(x, f["x_um"].as_float().unwrap());
    }
    assert!(out.join("x+8.0_y+8.0").is_dir());
}

#[test]
fn acquire_reconstruct_protocol_runs_on_the_sim_rig() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = qobm(&[
        "-q",
        "run",
        &repo_root()
            .join("protocols/acquire_reconstruct.rhai")
            .display()
            .to_string(),
        "--set",
        &format!("rig={}", ex("rigs/sim.toml")),
        "--set",
        &format!("plan={}", ex("plans/bead.toml")),
        "--set",
        &format!("out={}", out.display()),
        "--set",
        "planes=8",
        "--set",
        "overrides=sample.scale=0.25;camera.real_time=false",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let a = Acquisition::read(&out.join("acq")).unwrap();
    assert_eq!(a.load_led(0).unwrap().shape(), [8, 32, 32]);
    let dn = qobm_core::tiff::read_volume(&out.join("recon/dn.tif")).unwrap();
    assert_eq!(dn.shape(), [8, 32, 32]);
    assert!(out.join("recon/provenance.json").is_file());
}

fn peak_mib(planes: usize, dir: &std::path::Path) -> f64 {
    let o = qobm(&[
        "-q",
        "acquire",
        "--rig",
        &ex("rigs/sim.toml"),
        "--plan",
        &ex("plans/bead.toml"),
        "--out",
        &dir.join(format!("p{planes}")).display().to_string(),
        "--set",
        "sample.scale=1",
        "--set",
        "camera.real_time=false",
        "--set",
        "focus.max_um=200",
        "--set",
        &format!("plan.z.planes={planes}"),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    let v: f64 = s
        .split("peak RSS ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|x| x.parse().ok())
        .unwrap_or_else(|| panic!("no peak RSS in {s}"));
    eprintln!("{planes} planes: {s}");
    v
}

#[test]
fn peak_memory_does_not_grow_with_the_number_of_planes() {
    if !std::path::Path::new("/proc/self/status").exists() {
        eprintln!("no /proc: peak RSS cannot be measured here");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (peak_mib(50, tmp.path()), peak_mib(200, tmp.path()));
    // One LED's 200-plane stack of 128 x 128 16-bit frames: 6.25 MiB; four LEDs: 25 MiB.
    let stack = 200.0 * 128.0 * 128.0 * 2.0 / (1024.0 * 1024.0);
    assert!(
        b - a < 0.25 * stack,
        "50 planes: {a} MiB, 200 planes: {b} MiB (one stack {stack} MiB)"
    );
    let s = qobm_core::tiff::read_volume(&tmp.path().join("p200/led_d.tif")).unwrap();
    assert_eq!(s.shape(), [200, 128, 128]);
}
