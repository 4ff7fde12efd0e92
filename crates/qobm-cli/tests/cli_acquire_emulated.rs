//! The acquire+reconstruct protocol on the emulated rig: the real serial drivers (MM-Ard
//! LEDs, MCM3000 focus, ASI MS-2000 xy) talk to `qobm emulate` processes on
//! pseudo-terminals, the camera is simulated. The stack must be complete and reconstruct.
#![cfg(unix)]

mod common;
use common::{code, qobm, repo_root, stderr};

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

use qobm_core::acquisition::Acquisition;

/// Starts `qobm emulate <device>` and returns it with the port it printed first.
fn emulate(device: &str) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(["emulate", device, "--speed-um-per-s", "20000"])
        .env("RUST_LOG", "error")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line.trim().to_string();
    assert!(port.starts_with("/dev/"), "{device}: first line {line:?}");
    (child, port)
}

#[test]
fn acquire_reconstruct_protocol_runs_on_the_emulated_rig() {
    let (mut leds, leds_port) = emulate("arduino-led");
    let (mut focus, focus_port) = emulate("mcm3001");
    let (mut xy, xy_port) = emulate("xy");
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
