//! `qobm emulate`: prints its port first, the real drivers work against it, Ctrl-C and
//! SIGTERM end it.
#![cfg(unix)]

mod common;
use common::emulate;

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use qobm_hw::serial::{
    AsiMs2000, Mcm3000, MmArduinoLeds, MotionSettings, SerialSettings, ZFM2020_UM_PER_COUNT,
};
use qobm_hw::{HwError, Leds, XyStage, ZStage};

/// Sends `sig` and waits (bounded) for the exit; returns the exit code.
fn kill(child: Child, sig: &str) -> Option<i32> {
    let st = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let t0 = Instant::now();
    let o = child.wait_with_output().unwrap();
    assert!(t0.elapsed() < Duration::from_secs(10));
    o.status.code()
}

fn settings(port: &str, baud: u32) -> SerialSettings {
    SerialSettings {
        port: port.to_string(),
        baud,
        timeout_ms: 500,
    }
}

#[test]
fn arduino_led_emulator_serves_the_driver_until_ctrl_c() {
    let (child, port) = emulate(&["arduino-led"]);
    let mut leds = MmArduinoLeds::open(&settings(&port, 57600), true, 0).unwrap();
    leds.set_pattern(0b1001).unwrap();
    assert_eq!(leds.pattern().unwrap(), 0b1001);
    leds.all_off().unwrap();
    assert_eq!(kill(child, "-INT"), Some(0));
    // the port went with the process
    assert!(matches!(leds.pattern(), Err(HwError::Disconnected { .. })));
}

#[test]
fn mcm3001_emulator_moves_at_the_given_speed_and_sigterm_ends_it() {
    let (child, port) = emulate(&["mcm3001", "--speed-um-per-s", "500"]);
    let mut z = Mcm3000::open(
        &settings(&port, 460_800),
        0,
        ZFM2020_UM_PER_COUNT,
        MotionSettings::default(),
    )
    .unwrap();
    let t0 = Instant::now();
    z.move_to_um(50.0).unwrap(); // 100 ms at 500 µm/s
    assert!(
        t0.elapsed() >= Duration::from_millis(95),
        "{:?}",
        t0.elapsed()
    );
    assert!((z.position_um().unwrap() - 50.0).abs() <= 1.5 * ZFM2020_UM_PER_COUNT);
    // SIGTERM is handled like Ctrl-C (ctrlc's termination feature): a clean exit
    assert_eq!(kill(child, "-TERM"), Some(0));
}

#[test]
fn xy_emulator_with_a_stall_fault_stalls_the_driver() {
    let (child, port) = emulate(&["xy", "--fault", "stall", "--speed-um-per-s", "2000"]);
    let motion = MotionSettings {
        move_timeout_ms: 3000,
        stall_ms: 200,
        poll_ms: 10,
    };
    let mut xy = AsiMs2000::open(&settings(&port, 9600), motion).unwrap();
    let e = xy.move_to_um([30.0, 0.0]).unwrap_err();
    assert!(matches!(e, HwError::Stalled { .. }), "{e}");
    assert_eq!(kill(child, "-INT"), Some(0));
}

#[test]
fn an_unknown_fault_is_a_usage_error_listing_the_names() {
    let o = Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(["emulate", "xy", "--fault", "fire"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("no-reply") && e.contains("stall"), "{e}");
}
