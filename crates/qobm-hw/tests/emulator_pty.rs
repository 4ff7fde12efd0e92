//! The emulators themselves, seen through a plain serial port (no qobm driver): the
//! pseudo-terminal is raw in both directions, moves take the time their speed implies,
//! and a stopped emulator hangs up.

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use qobm_hw::emulator::{Emulator, Mcm3000Model, MmArduino};
use serialport::SerialPort;

fn open(path: &str) -> Box<dyn SerialPort> {
    serialport::new(path, 57600)
        .timeout(Duration::from_millis(300))
        .open()
        .unwrap()
}

fn read_n(p: &mut Box<dyn SerialPort>, n: usize) -> Vec<u8> {
    let mut b = vec![0u8; n];
    p.read_exact(&mut b).unwrap();
    b
}

#[test]
fn every_byte_value_reaches_the_emulator_unchanged_and_unechoed() {
    let emu = Emulator::start(MmArduino::new()).unwrap();
    let mut p = open(emu.path());
    // all 256 values except the MM-Ard commands that answer (1, 2, 20, 21, 30, 31),
    // then a 30 whose answer marks the end; no echo, no \r -> \n, no ^C, no XON/XOFF
    let mut all: Vec<u8> = (0..=255u8)
        .filter(|b| ![1, 2, 20, 21, 30, 31].contains(b))
        .collect();
    all.push(30);
    p.write_all(&all).unwrap();
    assert_eq!(read_n(&mut p, 8), b"MM-Ard\r\n");
    assert_eq!(emu.received(), all);
    assert_eq!(emu.sent(), b"MM-Ard\r\n");
    assert_eq!(emu.state(|b| b.pins()), 0, "no command 1 was seen");
}

#[test]
fn replies_reach_the_port_unchanged() {
    // MCM3000 position reply carrying \n, \r, ^C, XON: a cooked tty would alter them
    let emu = Emulator::start(Mcm3000Model::new(1.0, 1000.0, 0)).unwrap();
    let counts = i32::from_le_bytes([0x0a, 0x0d, 0x03, 0x11]);
    emu.state_mut(|m| m.set_counts(1, counts));
    let mut p = open(emu.path());
    p.write_all(&[0x0a, 0x04, 0x01, 0x00, 0x00, 0x00]).unwrap();
    let r = read_n(&mut p, 12);
    assert_eq!(
        r,
        [0x0b, 0x04, 0x06, 0x00, 0x00, 0x00, 0x01, 0x00, 0x0a, 0x0d, 0x03, 0x11]
    );
    // and nothing more: no echo of the query came back
    std::thread::sleep(Duration::from_millis(30));
    assert_eq!(p.bytes_to_read().unwrap(), 0);
}

#[test]
fn a_move_is_busy_for_its_travel_time() {
    // 1000 counts at 10 000 counts/s (µm/count = 1): 100 ms, then settled at once
    let emu = Emulator::start(Mcm3000Model::new(1.0, 10_000.0, 0).exact()).unwrap();
    let mut p = open(emu.path());
    let mut mv = vec![0x53, 0x04, 0x06, 0x00, 0x00, 0x00, 0x00, 0x00];
    mv.extend_from_slice(&1000i32.to_le_bytes());
    let t0 = Instant::now();
    p.write_all(&mv).unwrap();
    std::thread::sleep(Duration::from_millis(40));
    let status = |p: &mut Box<dyn SerialPort>| {
        p.write_all(&[0x80, 0x04, 0x00, 0x00, 0x00, 0x00]).unwrap();
        read_n(p, 34)
    };
    let s = status(&mut p);
    let mid = i32::from_le_bytes([s[8], s[9], s[10], s[11]]);
    let at_ms = t0.elapsed().as_secs_f64() * 1e3;
    assert_eq!(s[16] & 0x30, 0x10, "moving forward at {at_ms} ms");
    // 10 counts per ms since the emulator read the move: ≈ 400 at 40 ms, never more than
    // the time since the command was written allows; the lower bound leaves 30 ms for the
    // emulator thread to be scheduled on a loaded machine
    assert!(
        mid >= 100 && f64::from(mid) <= at_ms * 10.0 + 10.0,
        "{mid} at {at_ms}"
    );
    while t0.elapsed() < Duration::from_millis(200) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = status(&mut p);
    assert_eq!(s[16] & 0x30, 0, "still busy after the travel time");
    assert_eq!(i32::from_le_bytes([s[8], s[9], s[10], s[11]]), 1000);
}

#[test]
fn a_stopped_emulator_hangs_up_its_port() {
    let mut emu = Emulator::start(MmArduino::new()).unwrap();
    let mut p = open(emu.path());
    emu.stop();
    let mut b = [0u8; 1];
    let r = p.read(&mut b);
    assert!(
        matches!(&r, Ok(0)) || matches!(&r, Err(e) if e.kind() != std::io::ErrorKind::TimedOut),
        "{r:?}"
    );
}
