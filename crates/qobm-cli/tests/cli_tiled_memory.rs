//! Memory scales with the tile, not the field: the real binary reconstructs a 1024² and a
//! 2048² field (8 planes, 16-bit BigTIFF acquisitions written by the project's writer)
//! with `--tile 256,256`, and each child's peak RSS (VmHWM of /proc/<pid>/status, polled
//! while it runs) differs by less than 20 %. The same two fields solved untiled show the
//! metric sees the field: their peaks differ by far more.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

use qobm_core::acquisition::AcquisitionWriter;
use qobm_core::tiff::PixelFormat;
use qobm_core::{Grid, Optics, Volume};

const PLANES: usize = 8;
const VOXEL: [f64; 3] = [0.5, 0.24, 0.24];

/// Four LEDs of shot-noise-limited intensity 20000 (1 ± 0.01 sin) plus a camera offset.
fn write_acquisition(dir: &Path, n: usize) {
    let grid = Grid::new([PLANES, n, n], VOXEL).unwrap();
    let mut w =
        AcquisitionWriter::create(dir, Optics::new(0.72, 1.4, 0.7).unwrap(), VOXEL).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(n as u64);
    let noise = Normal::new(0.0f32, 1.0).unwrap();
    for (name, az, sign) in [
        ("a", 0.0, 1.0f32),
        ("c", 180.0, -1.0),
        ("b", 90.0, 1.0),
        ("d", 270.0, -1.0),
    ] {
        let a = ndarray::Array3::from_shape_fn((PLANES, n, n), |(z, y, x)| {
            let d = 0.01 * ((y as f32 * 0.07 + z as f32).sin() * (x as f32 * 0.05).cos());
            let i = 20000.0 * (1.0 + sign * d);
            100.0 + i + i.sqrt() * noise.sample(&mut rng)
        });
        let v = Volume::new(grid, a).unwrap();
        w.write_led(name, az, &v, PixelFormat::U16).unwrap();
    }
    w.set_camera_offset(100.0).unwrap();
    w.finish().unwrap();
}

/// Peak RSS (kB) of `qobm args`, polled from /proc/<pid>/status until it exits.
fn peak_kb(args: &[&str]) -> u64 {
    let mut child = Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(args)
        .env("RUST_LOG", "error")
        .spawn()
        .expect("cannot start the qobm binary");
    let status = format!("/proc/{}/status", child.id());
    let mut peak = 0;
    loop {
        if let Ok(s) = std::fs::read_to_string(&status) {
            if let Some(kb) = s
                .lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<u64>().ok())
            {
                peak = peak.max(kb);
            }
        }
        if let Some(st) = child.try_wait().unwrap() {
            assert!(st.success(), "{args:?} failed: {st}");
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(peak > 0, "no VmHWM read for {args:?}");
    peak
}

#[test]
fn peak_memory_follows_the_tile_not_the_field() {
    let tmp = tempfile::tempdir().unwrap();
    let mut tiled = Vec::new();
    let mut untiled = Vec::new();
    for n in [1024usize, 2048] {
        let acq = tmp.path().join(format!("acq{n}"));
        write_acquisition(&acq, n);
        let out = tmp.path().join(format!("out{n}"));
        let (a, o) = (acq.display().to_string(), out.display().to_string());
        tiled.push(peak_kb(&[
            "-q",
            "reconstruct",
            &a,
            "--out",
            &o,
            "--tile",
            "256,256",
        ]));
        let ou = format!("{o}-untiled");
        untiled.push(peak_kb(&["-q", "reconstruct", &a, "--out", &ou]));
        std::fs::remove_dir_all(&acq).unwrap();
        std::fs::remove_dir_all(&out).unwrap();
        std::fs::remove_dir_all(&ou).unwrap();
    }
    let rt = tiled[1] as f64 / tiled[0] as f64;
    let ru = untiled[1] as f64 / untiled[0] as f64;
    eprintln!(
        "peak RSS, {PLANES} planes: tiled 256² cores {} MiB (1024²) {} MiB (2048²), ratio {rt:.3}; untiled {} MiB {} MiB, ratio {ru:.3}",
        tiled[0] / 1024,
        tiled[1] / 1024,
        untiled[0] / 1024,
        untiled[1] / 1024
    );
    assert!((rt - 1.0).abs() < 0.2, "tiled peaks {tiled:?}: ratio {rt}");
    // the untiled solve holds the field: four times the voxels, far more memory
    assert!(ru > 2.0, "untiled peaks {untiled:?}: ratio {ru}");
}

/// A run planned within `--max-memory` stays within it, measured: Tikhonov as chosen for an
/// over-budget field (on the field's band when that fits, else in tiles) and in forced
/// tiles, and TV in tiles, on a 1024² field whose untiled solves exceed the budget. The
/// plan counts what is held beside every solve (the streamed previews' accumulator) as well
/// as the solve; the probe's overlap estimator holds no more than the probe's solve, and the
/// binary fixes malloc's mmap threshold so that freed blocks leave the process.
#[test]
fn a_tiled_run_stays_within_its_memory_budget() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = tmp.path().join("acq");
    write_acquisition(&acq, 1024);
    let a = acq.display().to_string();
    let budget: u64 = 160 << 20;
    for (name, extra) in [
        ("auto", &[][..]),
        ("tiles", &["--tile", "256,256"][..]),
        ("tv", &["--method", "tv"][..]),
    ] {
        let o = tmp.path().join(name).display().to_string();
        let mut args = vec!["-q", "reconstruct", &a, "--out", &o, "--max-memory", "160M"];
        args.extend_from_slice(extra);
        let peak = peak_kb(&args) * 1024;
        let prov: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(Path::new(&o).join("provenance.json")).unwrap(),
        )
        .unwrap();
        let t = &prov["tiling"];
        eprintln!(
            "{name} (band: {}): peak RSS {} MiB, expected {} MiB (held beside the solve {} MiB), untiled {} MiB, budget {} MiB",
            t["whole_field_band_limited"],
            peak >> 20,
            t["expected_peak_bytes"].as_u64().unwrap() >> 20,
            t["held_bytes"].as_u64().unwrap() >> 20,
            t["untiled_peak_bytes"].as_u64().unwrap() >> 20,
            budget >> 20
        );
        assert!(
            t["untiled_peak_bytes"].as_u64().unwrap() > budget,
            "{name}: {t}"
        );
        assert!(
            peak <= budget,
            "{name}: peak {peak} B over the budget {budget} B"
        );
    }
}
