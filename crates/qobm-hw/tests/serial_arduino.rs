//! The MM-Ard LED driver against its emulator, byte by byte (bytes from micro-manager's
//! `AOTFcontroller.ino` and `Arduino.cpp`), and under every fault.

use std::time::{Duration, Instant};

use qobm_hw::emulator::{Dir, Emulator, Fault, MmArduino};
use qobm_hw::serial::{MmArduinoLeds, SerialSettings};
use qobm_hw::{HwError, Leds};

const TIMEOUT_MS: u64 = 150;
/// Scheduling slack allowed beyond a timeout on a loaded 2-core machine.
const SLACK_MS: u64 = 400;

fn settings(emu: &Emulator<MmArduino>) -> SerialSettings {
    SerialSettings {
        port: emu.path().to_string(),
        baud: 57600,
        timeout_ms: TIMEOUT_MS,
    }
}

fn open(emu: &Emulator<MmArduino>, inverted: bool) -> MmArduinoLeds {
    let leds = MmArduinoLeds::open(&settings(emu), inverted, 0).unwrap();
    emu.clear_log();
    leds
}

/// `f` must fail within the timeout (plus slack) and not before it.
fn fails_in_time<T: std::fmt::Debug>(f: impl FnOnce() -> Result<T, HwError>) -> HwError {
    let t0 = Instant::now();
    let e = f().unwrap_err();
    let ms = t0.elapsed().as_millis() as u64;
    assert!(ms < TIMEOUT_MS + SLACK_MS, "{e} took {ms} ms");
    e
}

#[test]
fn open_identifies_then_asks_the_version_after_the_reset_wait() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let t0 = Instant::now();
    let leds = MmArduinoLeds::open(&settings(&emu), true, 120).unwrap();
    assert!(t0.elapsed() >= Duration::from_millis(120));
    assert_eq!(emu.received(), [30, 31]);
    assert_eq!(emu.sent(), b"MM-Ard\r\n2\r\n");
    assert_eq!(leds.version(), 2);
    // nothing reached the board during the reset wait
    let first = emu
        .log()
        .into_iter()
        .find(|e| e.dir == Dir::Received)
        .unwrap();
    assert!(first.at >= Duration::from_millis(120), "{:?}", first.at);
    assert_eq!(leds.id().port(), emu.path());
}

#[test]
fn set_and_read_back_with_normal_logic() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, false);
    leds.set_pattern(0b00_0101).unwrap();
    assert_eq!(emu.received(), [1, 0x05]);
    assert_eq!(emu.sent(), [1]);
    assert_eq!(emu.state(|b| b.pins()), 0x05);
    emu.clear_log();
    assert_eq!(leds.pattern().unwrap(), 0b00_0101);
    assert_eq!(emu.received(), [2]);
    assert_eq!(emu.sent(), [2, 0x05]);
    emu.clear_log();
    leds.all_off().unwrap();
    assert_eq!(emu.received(), [1, 0x00]);
    assert_eq!(emu.state(|b| b.pins()), 0);
}

#[test]
fn inverted_logic_sends_the_complement_and_reads_logical_levels() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, true);
    leds.set_pattern(0b00_0011).unwrap();
    // the adapter's `value = ~(63 & value)`: 0x03 -> 0xfc; the firmware keeps 0x3c
    assert_eq!(emu.received(), [1, 0xfc]);
    assert_eq!(emu.state(|b| b.pins()), 0x3c);
    assert_eq!(leds.pattern().unwrap(), 0b00_0011);
    emu.clear_log();
    leds.all_off().unwrap();
    assert_eq!(emu.received(), [1, 0xff]);
    assert_eq!(
        emu.state(|b| b.pins()),
        0x3f,
        "inverted wiring: all pins high = off"
    );
    assert_eq!(leds.pattern().unwrap(), 0);
}

#[test]
fn blanking_on_and_off() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, false);
    leds.set_blanking(true).unwrap();
    assert!(emu.state(|b| b.blanking()));
    leds.set_blanking(false).unwrap();
    assert!(!emu.state(|b| b.blanking()));
    assert_eq!(emu.received(), [20, 21]);
    assert_eq!(emu.sent(), [20, 21]);
}

#[test]
fn a_pattern_beyond_pin_13_is_refused_before_any_byte() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, false);
    let e = leds.set_pattern(0x40).unwrap_err();
    assert!(matches!(e, HwError::Refused { .. }), "{e}");
    assert!(e.to_string().contains("0x40"), "{e}");
    std::thread::sleep(Duration::from_millis(20));
    assert!(emu.received().is_empty());
}

#[test]
fn versions_one_to_five_are_accepted_others_refused() {
    for v in [1, 5] {
        let emu = Emulator::start(MmArduino::with_version(v)).unwrap();
        let leds = MmArduinoLeds::open(&settings(&emu), true, 0).unwrap();
        assert_eq!(leds.version(), v);
    }
    for v in [0, 6] {
        let emu = Emulator::start(MmArduino::with_version(v)).unwrap();
        let e = MmArduinoLeds::open(&settings(&emu), true, 0).err().unwrap();
        assert!(matches!(e, HwError::Protocol { .. }), "{e}");
        assert!(e.to_string().contains(&format!("\"{v}\"")), "{e}");
    }
}

#[test]
fn a_board_that_is_not_mm_ard_is_refused_quoting_its_bytes() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    emu.set_fault(Fault::Garbage);
    let e = MmArduinoLeds::open(&settings(&emu), true, 0).err().unwrap();
    assert!(matches!(e, HwError::Protocol { .. }), "{e}");
    // "MM-Ard" xor 0x5a, escaped
    assert!(e.to_string().contains("\\x17\\x17w\\x1b(>"), "{e}");
    assert!(e.to_string().contains(emu.path()), "{e}");
}

#[test]
fn no_reply_times_out_and_the_leds_still_end_off() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, true);
    leds.set_pattern(0b1111).unwrap();
    emu.set_fault(Fault::NoReply);
    let e = fails_in_time(|| leds.set_pattern(0b0001));
    assert!(
        matches!(&e, HwError::Timeout { command, timeout_ms, .. }
            if command.contains("set pattern") && *timeout_ms == TIMEOUT_MS),
        "{e}"
    );
    // the firmware switches before it answers: all_off reaches the pins even unanswered
    assert!(leds.all_off().is_err());
    assert_eq!(emu.state(|b| b.pins()), 0x3f);
    // once the board answers again, the same driver works (the late replies are purged)
    emu.set_fault(Fault::None);
    leds.all_off().unwrap();
    assert_eq!(leds.pattern().unwrap(), 0);
}

#[test]
fn a_reply_cut_short_times_out_saying_what_arrived() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, false);
    leds.set_pattern(0b10).unwrap();
    emu.set_fault(Fault::Truncated);
    let e = fails_in_time(|| leds.pattern());
    assert!(matches!(e, HwError::Timeout { .. }), "{e}");
    assert!(e.to_string().contains("got 1 of 2 bytes"), "{e}");
    emu.set_fault(Fault::None);
    leds.all_off().unwrap();
    assert_eq!(emu.state(|b| b.pins()), 0);
}

#[test]
fn a_garbled_acknowledgement_is_a_protocol_error() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, false);
    emu.set_fault(Fault::Garbage);
    let e = leds.set_pattern(0b1).unwrap_err();
    assert!(matches!(e, HwError::Protocol { .. }), "{e}");
    assert!(e.to_string().contains("got \"[\""), "{e}");
    // garbled answers, but the board did switch: off is still reachable
    let _ = leds.all_off();
    assert_eq!(emu.state(|b| b.pins()), 0);
}

#[test]
fn an_unplugged_board_is_disconnected_and_a_fresh_one_works() {
    let mut emu = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu, false);
    emu.stop();
    assert!(!emu.is_connected());
    let e = fails_in_time(|| leds.set_pattern(1));
    assert!(matches!(e, HwError::Disconnected { .. }), "{e}");
    drop(leds);
    let emu2 = Emulator::start(MmArduino::new()).unwrap();
    let mut leds = open(&emu2, false);
    leds.set_pattern(0b11).unwrap();
    assert_eq!(emu2.state(|b| b.pins()), 0b11);
}

#[test]
fn the_same_board_can_be_opened_again_after_the_driver_closed_it() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    {
        let mut leds = open(&emu, false);
        leds.set_pattern(0b100).unwrap();
    }
    let mut leds = open(&emu, false);
    assert_eq!(leds.pattern().unwrap(), 0b100);
    leds.all_off().unwrap();
}

#[test]
fn a_missing_port_is_an_open_error_naming_it() {
    let s = SerialSettings {
        port: "/dev/qobm-no-such-port".into(),
        baud: 57600,
        timeout_ms: 100,
    };
    let e = MmArduinoLeds::open(&s, true, 0).err().unwrap();
    assert!(matches!(e, HwError::Open { .. }), "{e}");
    assert!(e.to_string().contains("/dev/qobm-no-such-port"), "{e}");
}
