//! The MCM3000 focus driver against its emulator, byte by byte (bytes from Thorlabs'
//! "MCM3000 Direct Serial Communication"), moves with simulated travel time, and faults.

use std::time::{Duration, Instant};

use qobm_hw::emulator::{Dir, Emulator, Fault, Mcm3000Model};
use qobm_hw::serial::{Mcm3000, MotionSettings, SerialSettings, ZFM2020_UM_PER_COUNT};
use qobm_hw::{HwError, ZStage};

const TIMEOUT_MS: u64 = 150;
const SLACK_MS: u64 = 400;
const UPC: f64 = ZFM2020_UM_PER_COUNT;

fn motion() -> MotionSettings {
    MotionSettings {
        move_timeout_ms: 3000,
        stall_ms: 150,
        poll_ms: 5,
    }
}

/// An emulator at `speed` µm/s settling 30 ms, and a driver on `channel` (log cleared).
fn rig(speed: f64, channel: u16) -> (Emulator<Mcm3000Model>, Mcm3000) {
    let emu = Emulator::start(Mcm3000Model::new(UPC, speed, 30)).unwrap();
    let z = Mcm3000::open(&settings(&emu), channel, UPC, motion()).unwrap();
    emu.clear_log();
    (emu, z)
}

fn settings(emu: &Emulator<Mcm3000Model>) -> SerialSettings {
    SerialSettings {
        port: emu.path().to_string(),
        baud: 460_800,
        timeout_ms: TIMEOUT_MS,
    }
}

/// What the emulator received, once at least `n` bytes have arrived (or 300 ms passed):
/// commands without a reply may still be in flight when the driver returns.
fn rx_soon(emu: &Emulator<Mcm3000Model>, n: usize) -> Vec<u8> {
    let t0 = Instant::now();
    loop {
        let rx = emu.received();
        if rx.len() >= n || t0.elapsed() > Duration::from_millis(300) {
            return rx;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The last message the emulator received, once the bytes in flight have arrived.
fn last_message_soon(emu: &Emulator<Mcm3000Model>, want: &[u8]) -> Vec<u8> {
    let t0 = Instant::now();
    loop {
        let last = messages(&emu.received()).pop().unwrap_or_default();
        if last == want || t0.elapsed() > Duration::from_millis(300) {
            return last;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The received bytes cut into messages: 12 bytes for 53 04 / 09 04, else 6.
fn messages(rx: &[u8]) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < rx.len() {
        let n = if rx[i] == 0x53 || rx[i] == 0x09 {
            12
        } else {
            6
        };
        out.push(rx[i..(i + n).min(rx.len())].to_vec());
        i += n;
    }
    out
}

#[test]
fn open_queries_the_position_of_its_channel() {
    let emu = Emulator::start(Mcm3000Model::new(UPC, 1000.0, 0)).unwrap();
    emu.state_mut(|m| m.set_counts(2, -1234));
    let mut z = Mcm3000::open(&settings(&emu), 2, UPC, motion()).unwrap();
    assert_eq!(emu.received(), [0x0a, 0x04, 0x02, 0x00, 0x00, 0x00]);
    let c = (-1234i32).to_le_bytes();
    assert_eq!(
        emu.sent(),
        [0x0b, 0x04, 0x06, 0x00, 0x00, 0x00, 0x02, 0x00, c[0], c[1], c[2], c[3]]
    );
    assert_eq!(z.position_counts().unwrap(), -1234);
    let um = z.position_um().unwrap();
    assert!((um - (-1234.0 * 0.2116667)).abs() < 1e-9, "{um}");
}

#[test]
fn a_move_sends_53_04_then_polls_until_within_one_count_and_not_busy() {
    let (emu, mut z) = rig(2000.0, 0);
    // 50 µm = 236.2 counts -> 236 = 0xec
    z.move_to_um(50.0).unwrap();
    let msgs = messages(&emu.received());
    assert_eq!(
        msgs[0],
        [0x53, 0x04, 0x06, 0x00, 0x00, 0x00, 0x00, 0x00, 0xec, 0x00, 0x00, 0x00]
    );
    // then only position and status queries of channel 0
    for m in &msgs[1..] {
        assert!(
            m == &[0x0a, 0x04, 0, 0, 0, 0] || m == &[0x80, 0x04, 0, 0, 0, 0],
            "{m:02x?}"
        );
    }
    // the emulator stops one count short, as the real controller may: accepted
    assert_eq!(emu.state(|m| m.counts(0)), 235);
    assert!(!emu.state(|m| m.busy(0)));
    // the busy bit was seen set (settling at the target) before the driver returned
    let status: Vec<Vec<u8>> = emu
        .log()
        .into_iter()
        .filter(|e| e.dir == Dir::Sent && e.bytes.len() == 34)
        .map(|e| e.bytes)
        .collect();
    assert!(status.iter().any(|r| r[16] & 0x30 != 0), "never busy");
    assert_eq!(status.last().unwrap()[16] & 0x30, 0);
    let um = z.position_um().unwrap();
    assert!((um - 50.0).abs() <= UPC * 1.5, "{um}");
}

#[test]
fn a_move_takes_the_simulated_travel_time() {
    // 100 µm at 1000 µm/s: at least 100 ms, and not much more
    let (_emu, mut z) = rig(1000.0, 1);
    let t0 = Instant::now();
    z.move_to_um(100.0).unwrap();
    let ms = t0.elapsed().as_millis();
    assert!((100..100 + 30 + SLACK_MS as u128).contains(&ms), "{ms} ms");
}

#[test]
fn set_counter_and_stop_bytes() {
    let (emu, mut z) = rig(1000.0, 1);
    z.set_counter(-5).unwrap();
    assert_eq!(
        rx_soon(&emu, 12),
        [0x09, 0x04, 0x06, 0x00, 0x00, 0x00, 0x01, 0x00, 0xfb, 0xff, 0xff, 0xff]
    );
    assert_eq!(z.position_counts().unwrap(), -5);
    emu.clear_log();
    z.stop().unwrap();
    assert_eq!(rx_soon(&emu, 6), [0x65, 0x04, 0x01, 0x01, 0x00, 0x00]);
}

#[test]
fn stop_halts_a_move_midway() {
    let (emu, mut z) = rig(500.0, 0);
    z.start_move_counts(10_000).unwrap(); // 2.1 mm: 4 s at 500 µm/s
    std::thread::sleep(Duration::from_millis(60));
    assert!(z.status().unwrap().busy);
    z.stop().unwrap();
    std::thread::sleep(Duration::from_millis(10));
    let st = z.status().unwrap();
    assert!(!st.busy && !st.no_motor, "{st:?}");
    let c = z.position_counts().unwrap();
    assert!(c > 0 && c < 10_000, "{c}");
    assert_eq!(emu.state(|m| m.counts(0)), c);
}

#[test]
fn status_reply_is_34_bytes_with_the_busy_bits() {
    let (emu, mut z) = rig(500.0, 2);
    let st = z.status().unwrap();
    assert_eq!(emu.received(), [0x80, 0x04, 0x02, 0x00, 0x00, 0x00]);
    assert_eq!(st.raw.len(), 34);
    assert_eq!(st.raw, emu.sent());
    assert!(!st.busy);
    z.start_move_counts(-2000).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    let st = z.status().unwrap();
    assert!(st.busy);
    assert_eq!(st.raw[16] & 0x30, 0x20, "moving in reverse");
}

#[test]
fn control_bytes_pass_the_pseudo_terminal_unchanged() {
    // counts whose bytes a cooked tty would translate or act on: \n \r ^C XON XOFF DEL ^D
    let (emu, mut z) = rig(1000.0, 0);
    for b in [[0x0a, 0x0d, 0x03, 0x11], [0x13, 0x7f, 0x04, 0x1c]] {
        emu.clear_log();
        let counts = i32::from_le_bytes(b);
        z.set_counter(counts).unwrap();
        assert_eq!(rx_soon(&emu, 12)[8..], b);
        assert_eq!(z.position_counts().unwrap(), counts);
        assert_eq!(emu.sent()[8..], b);
    }
}

#[test]
fn a_stalled_stage_is_reported_stopped_and_within_the_stall_time() {
    let (emu, mut z) = rig(2000.0, 0);
    emu.set_fault(Fault::Stall);
    let t0 = Instant::now();
    let e = z.move_to_um(100.0).unwrap_err();
    let ms = t0.elapsed().as_millis() as u64;
    let HwError::Stalled {
        target_um, at_um, ..
    } = e
    else {
        panic!("{e}")
    };
    // stalls a third of the way (≈ 33 µm, reached in ≈ 17 ms), then 150 ms without progress
    assert!((150..150 + 17 + SLACK_MS).contains(&ms), "{ms} ms");
    assert!((target_um - 100.0).abs() < UPC, "{target_um}");
    assert!((at_um - 100.0 / 3.0).abs() < 1.0, "{at_um}");
    // the driver stopped the stage after giving up
    let stop = [0x65, 0x04, 0x00, 0x01, 0x00, 0x00];
    assert_eq!(last_message_soon(&emu, &stop), stop);
    assert!(!emu.state(|m| m.busy(0)));
    // the next move works once the fault is gone
    emu.set_fault(Fault::None);
    z.move_to_um(10.0).unwrap();
}

#[test]
fn a_slow_stage_arrives_late_or_times_out_and_is_stopped() {
    // 200 µm/s slowed tenfold: 2 µm takes 100 ms — within a 3 s move timeout
    let (emu, mut z) = rig(200.0, 0);
    emu.set_fault(Fault::Slow);
    let t0 = Instant::now();
    z.move_to_um(2.0).unwrap();
    assert!(
        t0.elapsed() >= Duration::from_millis(90),
        "{:?}",
        t0.elapsed()
    );
    // 50 µm would take 2.5 s: a 200 ms move timeout gives up and stops the stage
    let emu_path = emu.path().to_string();
    let mut m = motion();
    m.move_timeout_ms = 200;
    m.stall_ms = 5000;
    let s = SerialSettings {
        port: emu_path,
        baud: 460_800,
        timeout_ms: TIMEOUT_MS,
    };
    drop(z);
    let mut z = Mcm3000::open(&s, 0, UPC, m).unwrap();
    emu.clear_log();
    let t0 = Instant::now();
    let e = z.move_to_um(52.0).unwrap_err();
    let ms = t0.elapsed().as_millis() as u64;
    assert!(
        matches!(
            &e,
            HwError::Timeout {
                timeout_ms: 200,
                ..
            }
        ),
        "{e}"
    );
    assert!((200..200 + SLACK_MS).contains(&ms), "{ms} ms");
    let stop = [0x65, 0x04, 0x00, 0x01, 0x00, 0x00];
    assert_eq!(last_message_soon(&emu, &stop), stop);
}

#[test]
fn no_reply_garbage_and_a_short_reply_are_typed_errors_in_time() {
    let emu = Emulator::start(Mcm3000Model::new(UPC, 1000.0, 0)).unwrap();
    let s = settings(&emu);
    for (fault, want) in [
        (Fault::NoReply, "no reply"),
        (Fault::Truncated, "got 6 of 12 bytes"),
        (Fault::Garbage, "unexpected reply"),
    ] {
        emu.set_fault(fault);
        let t0 = Instant::now();
        let e = Mcm3000::open(&s, 0, UPC, motion()).err().unwrap();
        let ms = t0.elapsed().as_millis() as u64;
        assert!(ms < TIMEOUT_MS + SLACK_MS, "{fault:?}: {ms} ms");
        let text = e.to_string();
        assert!(
            text.contains(want) && text.contains(emu.path()),
            "{fault:?}: {e}"
        );
        match fault {
            Fault::Garbage => assert!(matches!(e, HwError::Protocol { .. }), "{e}"),
            _ => assert!(matches!(e, HwError::Timeout { .. }), "{e}"),
        }
    }
    emu.set_fault(Fault::None);
    Mcm3000::open(&s, 0, UPC, motion()).unwrap();
}

#[test]
fn a_disconnect_mid_move_is_reported_and_a_fresh_controller_works() {
    let (emu, mut z) = rig(1000.0, 0);
    emu.set_fault(Fault::DisconnectMidMove);
    let t0 = Instant::now();
    let e = z.move_to_um(100.0).unwrap_err();
    assert!(
        t0.elapsed() < Duration::from_millis(TIMEOUT_MS + SLACK_MS),
        "{:?}",
        t0.elapsed()
    );
    assert!(matches!(e, HwError::Disconnected { .. }), "{e}");
    assert!(!emu.is_connected());
    drop(z);
    let (emu2, mut z2) = rig(2000.0, 0);
    z2.move_to_um(20.0).unwrap();
    assert!((emu2.state(|m| m.counts(0)) - 94).abs() <= 1);
}

#[test]
fn bad_channel_or_scale_is_refused_before_any_byte() {
    let emu = Emulator::start(Mcm3000Model::new(UPC, 1000.0, 0)).unwrap();
    let e = Mcm3000::open(&settings(&emu), 3, UPC, motion())
        .err()
        .unwrap();
    assert!(matches!(e, HwError::Refused { .. }), "{e}");
    let e = Mcm3000::open(&settings(&emu), 0, 0.0, motion())
        .err()
        .unwrap();
    assert!(matches!(e, HwError::Refused { .. }), "{e}");
    let mut z = Mcm3000::open(&settings(&emu), 0, UPC, motion()).unwrap();
    emu.clear_log();
    let e = z.move_to_um(f64::NAN).unwrap_err();
    assert!(matches!(e, HwError::Refused { .. }), "{e}");
    std::thread::sleep(Duration::from_millis(20));
    assert!(emu.received().is_empty());
}
