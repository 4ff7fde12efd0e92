//! The acquisition folder: required fields, unknown fields, atomicity of the manifest.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use qobm_core::acquisition::{Acquisition, AcquisitionWriter, MANIFEST};
use qobm_core::tiff::PixelFormat;
use qobm_core::{Grid, Optics, Volume};

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qobm-acq-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

const GOOD: &str = r#"
format = "qobm-acquisition/1"
complete = true
future_top_level = "kept"
[optics]
wavelength_um = 0.72
n0 = 1.40
na = 0.7
lens = "60x"
[grid]
dx_um = 0.108
dy_um = 0.108
dz_um = 0.5
[[leds]]
name = "a"
azimuth_deg = 0.0
stack = "led_a.tif"
[[leds]]
name = "b"
azimuth_deg = 180
stack = "led_b.tif"
[source]
file = "source.tif"
[camera]
offset_adu = 100.0
[extra]
model = "multislice"
"#;

#[test]
fn parses_the_design_example_and_keeps_unknown_fields() {
    let a = Acquisition::parse(GOOD, std::path::Path::new("/x")).unwrap();
    assert!(a.complete);
    assert_eq!(a.voxel_um, [0.5, 0.108, 0.108]);
    assert_eq!(a.leds[1].azimuth_deg, 180.0);
    assert_eq!(a.source_path().unwrap(), PathBuf::from("/x/source.tif"));
    assert_eq!(a.camera_offset_adu, Some(100.0));
    assert_eq!(a.extra["model"].as_str(), Some("multislice"));
    assert_eq!(a.raw["future_top_level"].as_str(), Some("kept"));
    assert_eq!(a.raw["optics"]["lens"].as_str(), Some("60x"));
    // Round trip through the writer's text.
    let b = Acquisition::parse(&a.to_toml(), std::path::Path::new("/x")).unwrap();
    assert_eq!(b.leds, a.leds);
    assert_eq!(b.optics, a.optics);
}

#[test]
fn a_missing_required_field_is_named() {
    let cases = [
        ("format = \"qobm-acquisition/1\"\n", "format"),
        ("complete = true\n", "complete"),
        ("na = 0.7\n", "optics.na"),
        ("n0 = 1.40\n", "optics.n0"),
        ("wavelength_um = 0.72\n", "optics.wavelength_um"),
        ("dz_um = 0.5\n", "grid.dz_um"),
        ("dx_um = 0.108\n", "grid.dx_um"),
        ("stack = \"led_b.tif\"\n", "leds[1].stack"),
        ("azimuth_deg = 0.0\n", "leds[0].azimuth_deg"),
    ];
    for (line, field) in cases {
        assert!(GOOD.contains(line), "{line}");
        let text = GOOD.replacen(line, "", 1);
        let err = Acquisition::parse(&text, std::path::Path::new("/x"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("`{field}`")),
            "removing {line:?}: {err}"
        );
    }
    let err = Acquisition::parse(
        &GOOD.replace("na = 0.7", "na = \"high\""),
        std::path::Path::new("/x"),
    )
    .unwrap_err();
    assert!(err.to_string().contains("optics.na"), "{err}");
    let err = Acquisition::parse(
        &GOOD.replace("led_a.tif", "../escape.tif"),
        std::path::Path::new("/x"),
    )
    .unwrap_err();
    assert!(err.to_string().contains("leds[0].stack"), "{err}");
}

fn stack(g: Grid, v: f32) -> Volume<f32> {
    Volume::from_vec(g, vec![v; g.len()]).unwrap()
}

#[test]
fn an_interrupted_writer_leaves_no_complete_manifest() {
    let dir = tmpdir("interrupted");
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let g = Grid::new([3, 8, 8], [0.5, 0.1, 0.1]).unwrap();
    // A first, complete acquisition in the folder.
    let mut w = AcquisitionWriter::create(&dir, o, g.voxel_um()).unwrap();
    for (n, az) in [("a", 0.0), ("b", 180.0)] {
        w.write_led(n, az, &stack(g, 1.0), PixelFormat::F32)
            .unwrap();
    }
    w.finish().unwrap();
    assert!(Acquisition::read(&dir).is_ok());
    // A new writer over it: the old complete manifest is invalidated before any stack is
    // touched, and a writer dropped after two of four LEDs (a failure midway) stays incomplete.
    let mut w = AcquisitionWriter::create(&dir, o, g.voxel_um()).unwrap();
    assert!(
        Acquisition::read(&dir).is_err(),
        "old manifest must not survive create()"
    );
    w.write_led("a", 0.0, &stack(g, 2.0), PixelFormat::U16)
        .unwrap();
    w.write_led("b", 90.0, &stack(g, 2.0), PixelFormat::U16)
        .unwrap();
    // An injected failure: a stack of the wrong shape.
    let bad = Grid::new([3, 8, 9], [0.5, 0.1, 0.1]).unwrap();
    assert!(w
        .write_led("c", 180.0, &stack(bad, 2.0), PixelFormat::U16)
        .is_err());
    drop(w);
    let err = Acquisition::read(&dir).unwrap_err().to_string();
    assert!(err.contains("complete = false"), "{err}");
    let m = Acquisition::read_manifest(&dir).unwrap();
    assert!(!m.complete);
    assert_eq!(m.leds.len(), 2);
    // finish() refuses an acquisition with 3 LEDs.
    let mut w = AcquisitionWriter::create(&dir, o, g.voxel_um()).unwrap();
    for (n, az) in [("a", 0.0), ("b", 90.0), ("c", 180.0)] {
        w.write_led(n, az, &stack(g, 3.0), PixelFormat::F32)
            .unwrap();
    }
    assert!(w.finish().is_err());
    assert!(Acquisition::read(&dir).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_concurrent_reader_never_sees_complete_without_every_stack() {
    let dir = tmpdir("concurrent");
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let g = Grid::new([4, 48, 48], [0.5, 0.1, 0.1]).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let reader = {
        let (dir, done) = (dir.clone(), done.clone());
        std::thread::spawn(move || {
            let (mut seen_complete, mut polls) = (0, 0);
            // Poll until the writer is done, then once more on the finished folder.
            let mut last = false;
            while !last {
                last = done.load(Ordering::Relaxed);
                polls += 1;
                if let Ok(a) = Acquisition::read(&dir) {
                    let run = a.extra.get("run").and_then(|v| v.as_integer()).unwrap();
                    let all = match a.load_all() {
                        Ok(all) => all,
                        // The writer started the next run while we read: detected, not mixed.
                        Err(e) if e.to_string().contains("rewritten while") => continue,
                        Err(e) => panic!("complete manifest but a stack is missing: {e}"),
                    };
                    assert_eq!(all.len(), 4);
                    for v in &all {
                        // Every stack belongs to the run the manifest names.
                        assert_eq!(v.view()[[0, 0, 0]], run as f32);
                    }
                    seen_complete += 1;
                }
            }
            (seen_complete, polls)
        })
    };
    for run in 1..=6 {
        let mut w = AcquisitionWriter::create(&dir, o, g.voxel_um()).unwrap();
        for (n, az) in [("a", 0.0), ("b", 90.0), ("c", 180.0), ("d", 270.0)] {
            w.write_led(n, az, &stack(g, run as f32), PixelFormat::U16)
                .unwrap();
        }
        w.extra_mut().insert("run".into(), (run as i64).into());
        w.finish().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    done.store(true, Ordering::Relaxed);
    let (seen, polls) = reader.join().unwrap();
    assert!(polls > 10, "reader polled {polls} times");
    assert!(
        seen > 0,
        "the reader saw a complete acquisition at least once, after the writer finished at the latest ({polls} polls)"
    );
    assert!(dir.join(MANIFEST).is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn load_led_subtracts_the_camera_offset() {
    let dir = tmpdir("offset");
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let g = Grid::new([2, 4, 4], [0.5, 0.2, 0.2]).unwrap();
    let mut w = AcquisitionWriter::create(&dir, o, g.voxel_um()).unwrap();
    w.write_led("a", 0.0, &stack(g, 1100.0), PixelFormat::U16)
        .unwrap();
    w.write_led("b", 180.0, &stack(g, 900.0), PixelFormat::U16)
        .unwrap();
    w.set_camera_offset(100.0).unwrap();
    let src = Volume::from_vec(
        Grid::new([1, 4, 4], [1.0, 1.0, 1.0]).unwrap(),
        vec![1.0; 16],
    )
    .unwrap();
    w.write_source(&src).unwrap();
    let a = w.finish().unwrap();
    assert_eq!(a.load_led(0).unwrap().view()[[1, 2, 3]], 1000.0);
    assert_eq!(a.load_led_raw(1).unwrap().view()[[1, 2, 3]], 900.0);
    assert_eq!(a.load_led(1).unwrap().grid().voxel_um(), [0.5, 0.2, 0.2]);
    assert!(a.source_path().unwrap().is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn source_is_a_file_or_a_monte_carlo_model_never_both() {
    let x = std::path::Path::new("/x");
    let model = GOOD.replace(
        "[source]\nfile = \"source.tif\"",
        "[source]\nmodel = { tissue = \"grey_matter\", fibre = { offset_mm = 3.0 } }",
    );
    assert_ne!(model, GOOD);
    let a = Acquisition::parse(&model, x).unwrap();
    assert!(a.source_file.is_none() && a.source_path().is_none());
    let m = a.source_model.as_ref().unwrap();
    assert_eq!(m["tissue"].as_str(), Some("grey_matter"));
    assert_eq!(m["fibre"]["offset_mm"].as_float(), Some(3.0));
    // The writer's text keeps it.
    let b = Acquisition::parse(&a.to_toml(), x).unwrap();
    assert_eq!(b.source_model, a.source_model);
    // Both, or a model that is not a table: an error naming the field.
    let both = GOOD.replace(
        "file = \"source.tif\"",
        "file = \"source.tif\"\nmodel = { tissue = \"grey_matter\" }",
    );
    let e = Acquisition::parse(&both, x).unwrap_err().to_string();
    assert!(e.contains("file") && e.contains("model"), "{e}");
    let scalar = GOOD.replace("file = \"source.tif\"", "model = \"grey_matter\"");
    let e = Acquisition::parse(&scalar, x).unwrap_err().to_string();
    assert!(e.contains("source.model"), "{e}");
    // An acquisition written with a model reads back with it.
    let dir = tmpdir("model");
    let g = Grid::new([2, 4, 4], [0.5, 0.1, 0.1]).unwrap();
    let mut w = AcquisitionWriter::create(&dir, Optics::new(0.72, 1.4, 0.7).unwrap(), g.voxel_um())
        .unwrap();
    for (n, az) in [("a", 0.0), ("b", 180.0)] {
        w.write_led(n, az, &stack(g, 1.0), PixelFormat::F32)
            .unwrap();
    }
    w.set_source_model(m.clone());
    let back = w.finish().unwrap();
    assert_eq!(back.source_model.as_ref(), Some(m));
    std::fs::remove_dir_all(&dir).unwrap();
}
