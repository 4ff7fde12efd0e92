//! `qobm import` end to end: a simulated acquisition written by this test in the LabVIEW
//! rig's raw format (tests/labview, written from the format's description) or as a
//! hyperstack by Python's `tifffile` imports to stacks identical, bit for bit, to the
//! original; bad sources fail naming the file.

mod common;
mod labview;
#[path = "../../qobm-core/tests/pyenv/mod.rs"]
mod pyenv;

use std::path::{Path, PathBuf};

use common::qobm;
use labview::{write_acq, Naming};
use qobm_core::acquisition::Acquisition;
use qobm_core::tiff::StackReader;

/// A simulated acquisition `dir/orig` (6 × 64 × 64, u16 stacks, dz 0.5 µm, dx 0.2 µm,
/// n0 1.4, NA 0.7, λ 0.72 µm).
fn original(dir: &Path) -> PathBuf {
    labview::simulated(dir, "orig", [6, 64, 64], 2.0)
}

/// Every imported LED stack equals the original LED at the same azimuth, bit for bit.
fn assert_same_stacks(orig: &Path, imported: &Path) {
    let a = Acquisition::read(orig).unwrap();
    let b = Acquisition::read(imported).unwrap();
    assert_eq!(b.leds.len(), 4);
    for (j, lb) in b.leds.iter().enumerate() {
        let i = a
            .leds
            .iter()
            .position(|l| (l.azimuth_deg - lb.azimuth_deg).rem_euclid(360.0) < 1e-9)
            .unwrap_or_else(|| panic!("no original LED at {}°", lb.azimuth_deg));
        let va = StackReader::open(&a.led_path(i).unwrap())
            .unwrap()
            .read_volume_u16(0)
            .unwrap();
        let mut rb = StackReader::open(&b.led_path(j).unwrap()).unwrap();
        assert_eq!(rb.header().sample, qobm_core::tiff::SampleType::U16);
        let vb = rb.read_volume_u16(0).unwrap();
        assert_eq!(va.shape(), vb.shape());
        assert!(
            va.view() == vb.view(),
            "LED {} differs from the original {}",
            lb.name,
            a.leds[i].name
        );
    }
    assert_eq!(a.optics, b.optics, "optics");
    for k in 1..3 {
        assert!((a.voxel_um[k] - b.voxel_um[k]).abs() < 1e-12, "dx, dy");
    }
}

fn import_args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "import",
        "labview-bin",
        "--width",
        "64",
        "--height",
        "64",
        "--wavelength-um",
        "0.72",
        "--na",
        "0.7",
        "--dx-um",
        "0.2",
    ];
    v.extend_from_slice(extra);
    v
}

#[test]
fn labview_big_endian_round_trip_is_bit_exact_with_the_focal_shift_applied() {
    let tmp = tempfile::tempdir().unwrap();
    let orig = original(tmp.path());
    let src = tmp.path().join("lv");
    // stage in nm; a dry objective into n0 = 1.4: each stage step moves the focus further
    let f = qobm_optics::focal_shift(1.0, 1.0, 1.4, 0.7).unwrap();
    let stage_step_nm = 500.0;
    write_acq(
        &orig,
        &src,
        "cell_7",
        Naming::ClockQ,
        true,
        100_000.0,
        stage_step_nm,
    );
    std::fs::write(src.join("cell_7_angles.txt"), "# LED1, LED3\n0, 90\n").unwrap();
    std::fs::write(src.join("notes.txt"), "lab notes").unwrap();
    let out = tmp.path().join("acq");
    let o = qobm(&import_args(&[
        src.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--n0",
        "1.4",
        "--n-immersion",
        "1.0",
        "--z-unit",
        "nm",
    ]));
    assert!(o.status.success(), "{}", common::stderr(&o));
    // the unmatched file is reported, on the terminal and in the manifest
    let e = common::stderr(&o);
    assert!(e.contains("warning") && e.contains("notes.txt"), "{e}");
    assert_same_stacks(&orig, &out);
    let b = Acquisition::read(&out).unwrap();
    let im = b.extra["import"].as_table().unwrap();
    assert_eq!(
        im["unmatched"].as_array().unwrap()[0].as_str(),
        Some("notes.txt")
    );
    assert_eq!(im["angles_file"].as_str(), Some("cell_7_angles.txt"));
    // dz = 0.5 µm stage × the least-squares ratio, which lies between the paraxial
    // (n0/n_imm) and marginal-ray closed forms
    let ratio = b.voxel_um[0] / (stage_step_nm * 1e-3);
    let paraxial = 1.4;
    let marginal = (1.4f64.powi(2) - 0.49).sqrt() / (1.0f64 - 0.49).sqrt();
    assert!(paraxial < ratio && ratio < marginal, "ratio {ratio}");
    assert!(
        (ratio - f.least_squares_um).abs() < 1e-12,
        "{ratio} vs {f:?}"
    );
    assert_eq!(im["focal_ratio"].as_float(), Some(f.least_squares_um));
    assert!(im["focal_shift_model"]
        .as_str()
        .unwrap()
        .contains("n_immersion 1"));
    assert_eq!(im["stage_step"].as_float(), Some(stage_step_nm));
    // importing again into the same folder never replaces it
    let o = qobm(&import_args(&[
        src.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--n0",
        "1.4",
    ]));
    assert_eq!(common::code(&o), 1);
    assert!(common::stderr(&o).contains("already holds an acquisition"));
}

#[test]
fn labview_little_endian_time_and_clock_variants_make_one_folder_per_id() {
    let tmp = tempfile::tempdir().unwrap();
    let orig = original(tmp.path());
    let src = tmp.path().join("lv");
    // matched immersion: no focal shift, dz = the stage step exactly
    write_acq(&orig, &src, "A", Naming::Time, false, -3.0, 0.5);
    write_acq(&orig, &src, "B_2", Naming::Clock, false, 10.0, -0.5);
    let out = tmp.path().join("acqs");
    let o = qobm(&import_args(&[
        src.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--n0",
        "1.4",
        "--n-immersion",
        "1.4",
        "--little-endian",
    ]));
    assert!(o.status.success(), "{}", common::stderr(&o));
    for id in ["A", "B_2"] {
        assert_same_stacks(&orig, &out.join(id));
        let b = Acquisition::read(&out.join(id)).unwrap();
        assert!(
            (b.voxel_um[0] - 0.5).abs() < 1e-9,
            "{id}: dz {}",
            b.voxel_um[0]
        );
    }
    // the wrong byte order gives other stacks (the flag matters)
    let be = tmp.path().join("be");
    let o = qobm(&import_args(&[
        src.to_str().unwrap(),
        "--out",
        be.to_str().unwrap(),
        "--n0",
        "1.4",
    ]));
    assert!(o.status.success(), "{}", common::stderr(&o));
    let a = StackReader::open(&out.join("A/led_1.tif"))
        .unwrap()
        .read_volume_u16(0)
        .unwrap();
    let b = StackReader::open(&be.join("A/led_1.tif"))
        .unwrap()
        .read_volume_u16(0)
        .unwrap();
    assert!(a.view() != b.view());
}

#[test]
fn bad_labview_sources_fail_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let orig = original(tmp.path());
    let base = tmp.path().join("base");
    let files = write_acq(&orig, &base, "s", Naming::Time, true, 0.0, 0.5);
    let name = |i: usize| files[i].file_name().unwrap().to_str().unwrap().to_string();
    let fresh = |tag: &str| {
        let d = tmp.path().join(tag);
        std::fs::create_dir_all(&d).unwrap();
        for f in &files {
            std::fs::copy(f, d.join(f.file_name().unwrap())).unwrap();
        }
        d
    };
    let run = |src: &Path, tag: &str| {
        let out = tmp.path().join(format!("out_{tag}"));
        let o = qobm(&import_args(&[
            src.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--n0",
            "1.4",
        ]));
        assert_eq!(common::code(&o), 1, "{tag}: {}", common::stderr(&o));
        assert!(
            !out.join("acquisition.toml").exists(),
            "{tag}: nothing written"
        );
        common::stderr(&o)
    };
    // a truncated frame
    let d = fresh("trunc");
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(d.join(name(9)))
        .unwrap();
    f.set_len(1000).unwrap();
    let e = run(&d, "trunc");
    assert!(e.contains(&name(9)) && e.contains("truncated"), "{e}");
    // a missing LED at focus position 2
    let d = fresh("missing");
    std::fs::remove_file(d.join(name(9))).unwrap();
    let e = run(&d, "missing");
    assert!(e.contains("missing LED"), "{e}");
    // a duplicate frame: the same N and time under another name (another X)
    let d = fresh("dup");
    std::fs::copy(&files[5], d.join(name(5).replace("__X0_", "__X1_"))).unwrap();
    let e = run(&d, "dup");
    assert!(e.contains("duplicate frame"), "{e}");
    // an inconsistent Z step: plane 3's four frames moved by 0.2
    let d = fresh("zstep");
    for i in 12..16 {
        let n = name(i);
        std::fs::rename(d.join(&n), d.join(n.replace("_Z1.5_", "_Z1.7_"))).unwrap();
    }
    let e = run(&d, "zstep");
    assert!(
        e.contains("inconsistent Z step") && e.contains("Z1.7"),
        "{e}"
    );
    // missing optics are named, every one
    let o = qobm(&[
        "import",
        "labview-bin",
        base.to_str().unwrap(),
        "--out",
        tmp.path().join("x").to_str().unwrap(),
        "--na",
        "0.7",
    ]);
    assert_eq!(common::code(&o), 1);
    let e = common::stderr(&o);
    for f in ["optics.wavelength_um", "optics.n0", "grid.dx_um"] {
        assert!(e.contains(f), "{f}: {e}");
    }
    assert!(!e.contains("optics.na"), "{e}");
    // only unmatched files: nothing to import, and they are listed
    let d = tmp.path().join("none");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("readme.md"), "x").unwrap();
    let e = run(&d, "none");
    assert!(e.contains("readme.md"), "{e}");
}

/// Python with `tifffile` and `numpy` (see crates/qobm-core/tests/tiff_roundtrip.rs):
/// Python with tifffile and numpy (qobm-core's `pyenv`: created when missing, never skipped).
fn tifffile_python() -> std::path::PathBuf {
    pyenv::python("tifffile, numpy")
}

#[test]
fn hyperstack_written_by_tifffile_imports_bit_exact() {
    let py = tifffile_python();
    let tmp = tempfile::tempdir().unwrap();
    let orig = original(tmp.path());
    let a = Acquisition::read(&orig).unwrap();
    // tifffile reads the original stacks (LEDs at 0, 180, 90, 270°) and writes them as one
    // ZCYX hyperstack and as one file per LED, spacing 0.5 µm, 5 pixels per µm
    let by_az: Vec<String> = [0.0, 180.0, 90.0, 270.0]
        .iter()
        .map(|az| {
            let l = a.leds.iter().find(|l| l.azimuth_deg == *az).unwrap();
            orig.join(&l.stack).display().to_string()
        })
        .collect();
    let hyper = tmp.path().join("hyper.tif");
    let per = tmp.path().join("per_led");
    std::fs::create_dir_all(&per).unwrap();
    let script = r#"
import sys, numpy, tifffile
out, per, files = sys.argv[1], sys.argv[2], sys.argv[3:]
st = [tifffile.imread(f) for f in files]
zcyx = numpy.stack(st, axis=1)
meta = {'spacing': 0.5, 'unit': 'um', 'axes': 'ZCYX'}
tifffile.imwrite(out, zcyx, imagej=True, resolution=(5.0, 5.0), metadata=meta)
for i, s in enumerate(st):
    tifffile.imwrite('%s/led%d.tif' % (per, i + 1), s, imagej=True, resolution=(5.0, 5.0),
                     metadata={'spacing': 0.5, 'unit': 'um', 'axes': 'ZYX'})
"#;
    let o = std::process::Command::new(&py)
        .args(["-c", script])
        .arg(&hyper)
        .arg(&per)
        .args(&by_az)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(per.join("README.txt"), "x").unwrap();
    for (src, tag) in [(&hyper, "hyper"), (&per, "per")] {
        let out = tmp.path().join(tag);
        let o = qobm(&[
            "import",
            "hyperstack",
            src.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--wavelength-um",
            "0.72",
            "--n0",
            "1.4",
            "--na",
            "0.7",
            "--n-immersion",
            "1.4",
        ]);
        assert!(o.status.success(), "{tag}: {}", common::stderr(&o));
        assert_same_stacks(&orig, &out);
        let b = Acquisition::read(&out).unwrap();
        // pixel pitch and z step from the file (no --dx-um, no --z-step)
        assert!(
            (b.voxel_um[0] - 0.5).abs() < 1e-9,
            "{tag}: {:?}",
            b.voxel_um
        );
        assert!(
            (b.voxel_um[2] - 0.2).abs() < 1e-9,
            "{tag}: {:?}",
            b.voxel_um
        );
        if tag == "per" {
            let im = b.extra["import"].as_table().unwrap();
            assert_eq!(
                im["unmatched"].as_array().unwrap()[0].as_str(),
                Some("README.txt")
            );
        }
    }
}
