//! `simulate` end to end: the auto model choice, the acquisition folder it writes, and a
//! write cancelled midway.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use qobm_core::acquisition::Acquisition;
use qobm_core::progress::{Job, Progress};
use qobm_core::CoreError;
use qobm_optics::Source;
use qobm_sim::simulate::{
    named_scene_scaled, simulate, truth_path, write_acquisition, Model, SimOptions,
};
use qobm_sim::SimError;

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qobm-sim-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn auto_picks_born_for_a_weak_bead_and_multislice_for_the_seed_bead() {
    let weak = named_scene_scaled("weak-bead", 0.5).unwrap();
    let r = simulate(
        &weak,
        &SimOptions {
            camera_on: false,
            ..SimOptions::default()
        },
        &Job::silent(),
    )
    .unwrap();
    assert_eq!(r.model, Model::Born);
    assert!(
        r.max_phase_rad < 0.5 && r.max_phase_rad > 0.2,
        "{}",
        r.max_phase_rad
    );
    assert!(
        r.extra["model_reason"].contains("< 0.500 rad"),
        "{}",
        r.extra["model_reason"]
    );
    let seed = named_scene_scaled("seed-bead", 0.25).unwrap();
    let opts = SimOptions {
        camera_on: false,
        stride: 6,
        ..SimOptions::default()
    };
    let r = simulate(&seed, &opts, &Job::silent()).unwrap();
    assert_eq!(r.model, Model::Multislice);
    assert!(r.max_phase_rad > 2.0);
    assert!(r.extra["model_reason"].contains(">= 0.500 rad"));
    // Opposed LEDs see mirror images: I_a(x) vs I_c(−x) for a centred bead (x about n/2).
    let (a, c) = (r.stacks[0].view(), r.stacks[2].view());
    let [nz, ny, nx] = r.stacks[0].shape();
    let mut diff = 0.0f64;
    let mut norm = 0.0f64;
    for z in 0..nz {
        for y in 1..ny {
            for x in 1..nx {
                diff += (a[[z, y, x]] as f64 - c[[z, ny - y, nx - x]] as f64).powi(2);
                norm += (a[[z, y, x]] as f64 - 1.0).powi(2);
            }
        }
    }
    assert!(
        diff.sqrt() < 1e-3 * norm.sqrt(),
        "180° symmetry broken: {} vs {}",
        diff.sqrt(),
        norm.sqrt()
    );
}

#[test]
fn simulate_writes_a_complete_acquisition_folder_with_truth_beside_it() {
    let root = tmp("folder");
    let dir = root.join("acq");
    let scene = named_scene_scaled("weak-bead", 0.5).unwrap();
    let mut opts = SimOptions::default();
    opts.set("model", "born").unwrap();
    opts.set("photons", "20000").unwrap();
    opts.set("seed", "5").unwrap();
    let r = simulate(&scene, &opts, &Job::silent()).unwrap();
    let acq = write_acquisition(&r, &dir, &Job::silent()).unwrap();
    assert!(acq.complete);
    let back = Acquisition::read(&dir).unwrap();
    assert_eq!(back.leds.len(), 4);
    let az: Vec<f64> = back.leds.iter().map(|l| l.azimuth_deg).collect();
    assert_eq!(az, vec![0.0, 90.0, 180.0, 270.0]);
    assert_eq!(back.camera_offset_adu, Some(opts.camera.offset_adu));
    assert_eq!(back.extra["model"].as_str(), Some("born"));
    assert!(back.extra["source"]
        .as_str()
        .unwrap()
        .contains("Gaussian lobe"));
    assert_eq!(back.voxel_um, scene.dn.grid().voxel_um());
    // 16-bit integer ADU; the corner (far from the bead) sits at photons/gain after the offset.
    let raw = back.load_led_raw(0).unwrap();
    assert!(raw
        .view()
        .iter()
        .all(|&v| v == v.round() && (0.0..=65535.0).contains(&v)));
    let st = back.load_led(0).unwrap();
    let corner: Vec<f64> = st
        .view()
        .slice(ndarray::s![.., 0..4, 0..4])
        .iter()
        .map(|&v| v as f64)
        .collect();
    let mean = corner.iter().sum::<f64>() / corner.len() as f64;
    let expect = opts.camera.photons_bg / opts.camera.gain_e_per_adu;
    assert!((mean - expect).abs() < 0.01 * expect, "{mean} vs {expect}");
    // source.tif is the azimuth-0 source; the truth is inside the folder, not beside it.
    let s = Source::read(&back.source_path().unwrap(), scene.dn.grid()).unwrap();
    let diff: f64 = s
        .normalized()
        .weights()
        .iter()
        .zip(r.source.normalized().weights().iter())
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(diff < 1e-5, "{diff}");
    assert_eq!(truth_path(&dir), dir.join("truth_dn.tif"));
    assert!(truth_path(&dir).is_file() && !root.join("truth_dn.tif").exists());
    assert_eq!(back.extra["truth"].as_str(), Some("truth_dn.tif"));
    std::fs::remove_dir_all(&root).unwrap();
}

/// Cancels its job after `after` increments of the acquisition writer.
struct CancelAfter {
    after: u64,
    n: AtomicU64,
    flag: Arc<AtomicBool>,
}

impl Progress for CancelAfter {
    fn start(&self, _: &str, _: u64) {
        self.n.store(0, Ordering::Relaxed);
    }
    fn inc(&self, n: u64) {
        if self.n.fetch_add(n, Ordering::Relaxed) + n >= self.after {
            self.flag.store(true, Ordering::Relaxed);
        }
    }
    fn finish(&self) {}
}

#[test]
fn a_simulation_cancelled_midway_leaves_no_complete_manifest() {
    let root = tmp("cancel");
    let dir = root.join("acq");
    let scene = named_scene_scaled("weak-bead", 0.5).unwrap();
    let opts = SimOptions {
        model: Model::Born,
        ..SimOptions::default()
    };
    let r = simulate(&scene, &opts, &Job::silent()).unwrap();
    // A complete acquisition from an earlier run is in the folder.
    write_acquisition(&r, &dir, &Job::silent()).unwrap();
    assert!(Acquisition::read(&dir).is_ok());
    let flag = Arc::new(AtomicBool::new(false));
    let job = Job::new(
        flag.clone(),
        Arc::new(CancelAfter {
            after: 2,
            n: AtomicU64::new(0),
            flag: flag.clone(),
        }),
    );
    let err = write_acquisition(&r, &dir, &job).unwrap_err();
    assert!(matches!(err, SimError::Core(CoreError::Cancelled)), "{err}");
    let m = Acquisition::read_manifest(&dir).unwrap();
    assert!(!m.complete);
    assert_eq!(m.leds.len(), 2, "two LEDs were written before the cancel");
    assert!(Acquisition::read(&dir).is_err());
    std::fs::remove_dir_all(&root).unwrap();
}
