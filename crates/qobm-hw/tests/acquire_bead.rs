//! A sim-rig acquisition of a 3 µm bead (Δn 0.01), reconstructed with Tikhonov, gives the
//! bead's projected optical path within 10 % — the same accuracy as `qobm simulate` data.
//! The chain under test: plan depths → stage steps (focal-shift model) → the sim camera's
//! focus → the LED lit → the page order of each streamed stack → the manifest → recon.

use std::path::Path;

use qobm_core::acquisition::Acquisition;
use qobm_core::progress::Job;
use qobm_hw::plan::Plan;
use qobm_hw::rig::RigFile;
use qobm_recon::metrics::{bead_metrics, Bead};
use qobm_recon::pipeline::{reconstruct, ReconOptions};

#[test]
fn bead_from_the_sim_rig_reconstructs_to_the_right_optical_path() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples");
    let rig = RigFile::load(
        &root.join("rigs/sim.toml"),
        &["camera.real_time=false".into()],
    )
    .unwrap();
    let plan = Plan::load(&root.join("plans/bead.toml"), &[]).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("acq");
    qobm_hw::acquire::acquire(&rig, &plan, &dir, &Job::silent()).unwrap();
    let acq = Acquisition::read(&dir).unwrap();
    let a = acq.raw["acquire"].as_table().unwrap();
    // The stage step that realises the 0.5 µm focal step: 0.5 / ratio, ratio > n0/n_imm·0.9.
    let ratio = a["focal_ratio"].as_float().unwrap();
    let stage = a["stage_step_um"].as_float().unwrap();
    assert!(
        (stage * ratio - 0.5).abs() < 1e-12 && ratio > 1.4 && ratio < 1.8,
        "{ratio}"
    );

    let opts = ReconOptions {
        cache: None,
        ..ReconOptions::default()
    };
    let r = reconstruct(&dir, &opts, &Job::silent()).unwrap();
    let truth = qobm_sim::simulate::named_scene_scaled("weak-bead", 0.5)
        .unwrap()
        .dn;
    assert_eq!(
        truth.shape(),
        r.dn.shape(),
        "the stack covers the sample plane for plane"
    );
    let g = *truth.grid();
    let [nz, ny, nx] = g.shape();
    let [dz, dy, dx] = g.voxel_um();
    let bead = Bead {
        center_um: [
            (nz / 2) as f64 * dz,
            (ny / 2) as f64 * dy,
            (nx / 2) as f64 * dx,
        ],
        radius_um: 1.5,
        dn: 0.01,
    };
    let m = bead_metrics(r.dn.view(), &g, &bead, Some(truth.view())).unwrap();
    eprintln!("bead metrics: {m:?}");
    assert!(
        m.opl_err_pct.abs() < 10.0,
        "projected optical path off by {:.1} %: {m:?}",
        m.opl_err_pct
    );
    assert!(m.core_dn > 0.003, "{m:?}");
}
