//! The acquire+reconstruct protocol on the emulated rig: the real serial drivers (MM-Ard
//! LEDs, MCM3000 focus, ASI MS-2000 xy) talk to `qobm emulate` processes on
//! pseudo-terminals, the camera is simulated. The stack must be complete and reconstruct.
#![cfg(unix)]

mod common;
use common::{code, emulate, qobm, repo_root, stderr};

use qobm_core::acquisition::Acquisition;

#[test]
fn acquire_reconstruct_protocol_runs_on_the_emulated_rig() {
    let (mut leds, leds_port) = emulate(&["arduino-led", "--speed-um-per-s", "20000"]);
    let (mut focus, focus_port) = emulate(&["mcm3001", "--speed-um-per-s", "20000"]);
    let (mut xy, xy_port) = emulate(&["xy", "--speed-um-per-s", "20000"]);
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let ex = |p: &str| repo_root().join("examples").join(p).display().to_string();
    let o = qobm(&[
        "-q",
        "run",
        &repo_root()
            .join("protocols/acquire_reconstruct.rhai")
            .display()
            .to_string(),
        "--set",
        &format!("rig={}", ex("rigs/emulated.toml")),
        "--set",
        &format!("plan={}", ex("plans/bead.toml")),
        "--set",
        &format!("out={}", out.display()),
        "--set",
        "planes=6",
        "--set",
        &format!(
            "overrides=sample.scale=0.25;leds.port={leds_port};focus.port={focus_port};xy.port={xy_port}"
        ),
    ]);
    for c in [&mut leds, &mut focus, &mut xy] {
        let _ = c.kill();
        let _ = c.wait();
    }
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let a = Acquisition::read(&out.join("acq")).unwrap();
    assert!(a.complete, "manifest says incomplete");
    assert_eq!(a.leds.len(), 4);
    let s = a.load_led(0).unwrap();
    assert_eq!(s.shape()[0], 6);
    let dn = qobm_core::tiff::read_volume(&out.join("recon/dn.tif")).unwrap();
    assert_eq!(dn.shape()[0], 6);
    assert!(dn.view().iter().all(|v| v.is_finite()));
}
