//! The ASI MS-2000 xy driver against its emulator, byte by byte (MS-2000 Operation and
//! Programming Manual: ASCII commands ending in `\r`, replies in `\r\n`, 0.1 µm units).

use std::time::{Duration, Instant};

use qobm_hw::emulator::{AsiMs2000Model, Dir, Emulator, Fault};
use qobm_hw::serial::{AsiMs2000, MotionSettings, SerialSettings};
use qobm_hw::{HwError, XyStage};

const TIMEOUT_MS: u64 = 150;
const SLACK_MS: u64 = 400;

fn motion() -> MotionSettings {
    MotionSettings {
        move_timeout_ms: 3000,
        stall_ms: 150,
        poll_ms: 5,
    }
}

fn settings(emu: &Emulator<AsiMs2000Model>) -> SerialSettings {
    SerialSettings {
        port: emu.path().to_string(),
        baud: 9600,
        timeout_ms: TIMEOUT_MS,
    }
}

fn rig(speed: f64) -> (Emulator<AsiMs2000Model>, AsiMs2000) {
    let emu = Emulator::start(AsiMs2000Model::new(speed, 20)).unwrap();
    let xy = AsiMs2000::open(&settings(&emu), motion()).unwrap();
    emu.clear_log();
    (emu, xy)
}

/// The received commands, split at `\r`.
fn commands(emu: &Emulator<AsiMs2000Model>) -> Vec<String> {
    let rx = String::from_utf8(emu.received()).unwrap();
    assert!(rx.ends_with('\r'), "{rx:?}");
    rx.trim_end_matches('\r')
        .split('\r')
        .map(str::to_string)
        .collect()
}

#[test]
fn open_asks_the_status_once() {
    let emu = Emulator::start(AsiMs2000Model::new(1000.0, 0)).unwrap();
    let _xy = AsiMs2000::open(&settings(&emu), motion()).unwrap();
    assert_eq!(emu.received(), b"/\r");
    assert_eq!(emu.sent(), b"N\r\n");
}

#[test]
fn where_reply_is_parsed_in_tenths_of_a_micron() {
    let (emu, mut xy) = rig(1000.0);
    emu.state_mut(|m| m.stage_at_um([-12.3, 4567.8]));
    let p = xy.position_um().unwrap();
    assert_eq!(emu.received(), b"W X Y\r");
    assert_eq!(emu.sent(), b":A -123 45678\r\n");
    assert!(
        (p[0] + 12.3).abs() < 1e-9 && (p[1] - 4567.8).abs() < 1e-9,
        "{p:?}"
    );
}

#[test]
fn a_move_sends_m_then_polls_busy_and_where_until_there() {
    let (emu, mut xy) = rig(2000.0);
    xy.move_to_um([12.34, -4.5]).unwrap();
    let cmds = commands(&emu);
    assert_eq!(cmds[0], "M X=123 Y=-45");
    assert!(
        cmds[1..].iter().all(|c| c == "/" || c == "W X Y"),
        "{cmds:?}"
    );
    let replies: Vec<Vec<u8>> = emu
        .log()
        .into_iter()
        .filter(|e| e.dir == Dir::Sent)
        .map(|e| e.bytes)
        .collect();
    assert_eq!(replies[0], b":A\r\n");
    assert!(replies.iter().any(|r| r == b"B\r\n"), "busy never seen");
    let p = emu.state(|m| m.position_um());
    assert!(
        (p[0] - 12.3).abs() < 1e-9 && (p[1] + 4.5).abs() < 1e-9,
        "{p:?}"
    );
    assert!(!emu.state(|m| m.busy()));
}

#[test]
fn halt_stops_a_move_and_is_accepted_when_idle() {
    let (emu, mut xy) = rig(100.0);
    xy.stop().unwrap();
    assert_eq!(emu.received(), b"HALT\r");
    assert_eq!(emu.sent(), b":N-21\r\n");
    emu.state_mut(|m| m.start_move_um([1000.0, 0.0]));
    std::thread::sleep(Duration::from_millis(30));
    assert!(xy.busy().unwrap());
    xy.stop().unwrap();
    assert!(!xy.busy().unwrap());
    let x = xy.position_um().unwrap()[0];
    assert!(x > 0.0 && x < 100.0, "{x}");
}

#[test]
fn faults_are_typed_errors_within_the_timeout() {
    let emu = Emulator::start(AsiMs2000Model::new(1000.0, 0)).unwrap();
    for (fault, want) in [
        (Fault::NoReply, "no reply to /"),
        (Fault::Truncated, "no reply to /"),
        (Fault::Garbage, "expected \"B\" or \"N\""),
    ] {
        emu.set_fault(fault);
        let t0 = Instant::now();
        let e = AsiMs2000::open(&settings(&emu), motion()).err().unwrap();
        let ms = t0.elapsed().as_millis() as u64;
        assert!(ms < TIMEOUT_MS + SLACK_MS, "{fault:?}: {ms} ms");
        assert!(e.to_string().contains(want), "{fault:?}: {e}");
    }
    emu.set_fault(Fault::None);
    AsiMs2000::open(&settings(&emu), motion()).unwrap();
}

#[test]
fn a_stalled_stage_is_reported_and_halted() {
    let (emu, mut xy) = rig(2000.0);
    emu.set_fault(Fault::Stall);
    let t0 = Instant::now();
    let e = xy.move_to_um([0.0, 60.0]).unwrap_err();
    let ms = t0.elapsed().as_millis() as u64;
    let HwError::Stalled {
        target_um, at_um, ..
    } = e
    else {
        panic!("{e}")
    };
    assert!((150..150 + 10 + SLACK_MS).contains(&ms), "{ms} ms");
    assert_eq!(target_um, 60.0);
    assert!((at_um - 20.0).abs() < 0.2, "{at_um}");
    assert_eq!(commands(&emu).last().unwrap(), "HALT");
    emu.set_fault(Fault::None);
    xy.move_to_um([1.0, 1.0]).unwrap();
}

#[test]
fn a_disconnect_mid_move_then_a_fresh_stage_works() {
    let (emu, mut xy) = rig(1000.0);
    emu.set_fault(Fault::DisconnectMidMove);
    let e = xy.move_to_um([50.0, 50.0]).unwrap_err();
    assert!(matches!(e, HwError::Disconnected { .. }), "{e}");
    let (_emu2, mut xy2) = rig(2000.0);
    xy2.move_to_um([5.0, -5.0]).unwrap();
    let p = xy2.position_um().unwrap();
    assert!(
        (p[0] - 5.0).abs() < 0.11 && (p[1] + 5.0).abs() < 0.11,
        "{p:?}"
    );
}

#[test]
fn a_non_finite_target_is_refused_before_any_byte() {
    let (emu, mut xy) = rig(1000.0);
    let e = xy.move_to_um([f64::INFINITY, 0.0]).unwrap_err();
    assert!(matches!(e, HwError::Refused { .. }), "{e}");
    std::thread::sleep(Duration::from_millis(20));
    assert!(emu.received().is_empty());
}
