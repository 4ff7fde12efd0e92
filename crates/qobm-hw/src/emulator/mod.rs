//! Emulators of the serial devices, each speaking its protocol's bytes on the master side
//! of a pseudo-terminal (serialport's [`TTYPort::pair`]), on its own thread. A driver opens
//! [`Emulator::path`] (the slave) as it would open the real device.
//!
//! Every emulator keeps a byte log of what it received and sent ([`Emulator::log`],
//! [`Emulator::received`]), so tests can assert byte-exact exchanges and that no byte
//! arrived; exposes its device state ([`Emulator::state`]); and takes injectable
//! [`Fault`]s at any time ([`Emulator::set_fault`]). Moves take simulated time at a given
//! speed, so a driver's busy and poll logic is really exercised.
//!
//! ```
//! use qobm_hw::emulator::{Emulator, MmArduino};
//! use qobm_hw::serial::{MmArduinoLeds, SerialSettings};
//! use qobm_hw::Leds;
//! let emu = Emulator::start(MmArduino::new())?;
//! let s = SerialSettings { port: emu.path().into(), baud: 57600, timeout_ms: 500 };
//! let mut leds = MmArduinoLeds::open(&s, false, 0)?;
//! leds.set_pattern(0b101)?;
//! assert_eq!(emu.state(|b| b.pins()), 0b101);
//! # Ok::<(), qobm_hw::HwError>(())
//! ```
#![cfg(unix)]

mod arduino;
mod asi;
mod mcm3000;
mod motion;

pub use arduino::MmArduino;
pub use asi::AsiMs2000Model;
pub use mcm3000::Mcm3000Model;

use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};

use crate::{DeviceId, HwError, Result};

/// How often the emulator thread looks at its port and its clock.
const TICK: Duration = Duration::from_millis(2);

/// A fault injected into an emulator; takes effect from the next byte it handles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Fault {
    /// Behave like the device.
    #[default]
    None,
    /// Carry out every command but never answer.
    NoReply,
    /// Answer with garbage of the right shape (every byte changed, line ends kept).
    Garbage,
    /// Send only the first half of each reply (at least one byte short).
    Truncated,
    /// Hang up the port (close the pseudo-terminal) as soon as a move is under way.
    DisconnectMidMove,
    /// Moves stop advancing at a third of the way and the stage stays busy.
    Stall,
    /// Moves run at a tenth of the set speed.
    Slow,
}

impl Fault {
    /// Every fault, with the name `qobm emulate --fault` takes.
    pub const ALL: [(&'static str, Fault); 7] = [
        ("none", Fault::None),
        ("no-reply", Fault::NoReply),
        ("garbage", Fault::Garbage),
        ("truncated", Fault::Truncated),
        ("disconnect", Fault::DisconnectMidMove),
        ("stall", Fault::Stall),
        ("slow", Fault::Slow),
    ];
}

impl Fault {
    /// The name `qobm emulate --fault` takes.
    pub fn name(self) -> &'static str {
        Fault::ALL
            .iter()
            .find(|(_, f)| *f == self)
            .map_or("none", |(n, _)| n)
    }
}

impl std::str::FromStr for Fault {
    type Err = String;
    /// A fault from its name (`no-reply`, `stall`, ...); the error lists the names.
    fn from_str(s: &str) -> std::result::Result<Fault, String> {
        Fault::ALL
            .iter()
            .find(|(n, _)| *n == s)
            .map(|(_, f)| *f)
            .ok_or_else(|| {
                let names: Vec<&str> = Fault::ALL.iter().map(|(n, _)| *n).collect();
                format!("unknown fault {s:?}; one of: {}", names.join(", "))
            })
    }
}

/// Which way bytes went, seen from the emulated device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dir {
    /// From the driver to the device.
    Received,
    /// From the device to the driver.
    Sent,
}

/// One chunk of bytes in an emulator's log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Exchange {
    /// Direction.
    pub dir: Dir,
    /// Time since [`Emulator::start`] was called.
    pub at: Duration,
    /// The bytes, as read or written in one call.
    pub bytes: Vec<u8>,
}

/// A device model: turns received bytes into replies and keeps the device's state.
pub trait Model: Send + 'static {
    /// Consumes every complete command at the front of `input` (leaving a partial one),
    /// carrying it out at time `now`; returns one reply per answered command.
    fn handle(&mut self, input: &mut Vec<u8>, now: Instant, fault: Fault) -> Vec<Vec<u8>>;
    /// Whether a move is under way at `now` (for [`Fault::DisconnectMidMove`]).
    fn moving(&self, _now: Instant) -> bool {
        false
    }
    /// The driver name used in errors (`mm-arduino`, `mcm3000`, `asi-ms2000`).
    fn driver(&self) -> &'static str;
}

struct Shared<M> {
    model: M,
    fault: Fault,
    log: Vec<Exchange>,
    connected: bool,
}

/// A running emulator of device model `M` on a pseudo-terminal.
pub struct Emulator<M: Model> {
    path: String,
    shared: Arc<Mutex<Shared<M>>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl<M: Model> Emulator<M> {
    /// Opens a pseudo-terminal pair and starts serving `model` on its master side.
    pub fn start(model: M) -> Result<Self> {
        let driver = model.driver();
        let (mut master, slave) = TTYPort::pair().map_err(|e| HwError::Open {
            device: DeviceId::new("emulator", driver, "-"),
            reason: format!("cannot open a pseudo-terminal pair: {e}"),
        })?;
        let path = slave.name().unwrap_or_default();
        master.set_timeout(TICK).map_err(|e| HwError::Open {
            device: DeviceId::new("emulator", driver, &path),
            reason: e.to_string(),
        })?;
        let shared = Arc::new(Mutex::new(Shared {
            model,
            fault: Fault::None,
            log: Vec::new(),
            connected: true,
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (sh, st) = (shared.clone(), stop.clone());
        let t0 = Instant::now();
        let thread = std::thread::Builder::new()
            .name(format!("emulator {driver} {path}"))
            .spawn(move || serve(master, slave, sh, st, t0))
            .map_err(|e| HwError::Open {
                device: DeviceId::new("emulator", driver, &path),
                reason: format!("cannot start the emulator thread: {e}"),
            })?;
        tracing::debug!(driver, path, "emulator started");
        Ok(Emulator {
            path,
            shared,
            stop,
            thread: Some(thread),
        })
    }

    /// The slave side's path (`/dev/pts/N`): what a driver opens.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Injects `fault` from now on ([`Fault::None`] clears it).
    pub fn set_fault(&self, fault: Fault) {
        self.lock().fault = fault;
    }

    /// Reads the device state: `emu.state(|m| m.pins())`.
    pub fn state<R>(&self, f: impl FnOnce(&M) -> R) -> R {
        f(&self.lock().model)
    }

    /// Changes the device state (e.g. moves it by hand, as a joystick would).
    pub fn state_mut<R>(&self, f: impl FnOnce(&mut M) -> R) -> R {
        f(&mut self.lock().model)
    }

    /// Everything received and sent so far, in order.
    pub fn log(&self) -> Vec<Exchange> {
        self.lock().log.clone()
    }

    /// All bytes received so far, concatenated.
    pub fn received(&self) -> Vec<u8> {
        self.bytes(Dir::Received)
    }

    /// All bytes sent so far, concatenated.
    pub fn sent(&self) -> Vec<u8> {
        self.bytes(Dir::Sent)
    }

    /// Empties the log.
    pub fn clear_log(&self) {
        self.lock().log.clear();
    }

    /// False once the emulator has hung up (after [`Fault::DisconnectMidMove`] or
    /// [`Emulator::stop`]).
    pub fn is_connected(&self) -> bool {
        self.lock().connected
    }

    /// Stops the thread and closes the pseudo-terminal (a driver still attached sees a
    /// hang-up). Also done on drop.
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    fn bytes(&self, dir: Dir) -> Vec<u8> {
        self.lock()
            .log
            .iter()
            .filter(|e| e.dir == dir)
            .flat_map(|e| e.bytes.iter().copied())
            .collect()
    }

    fn lock(&self) -> MutexGuard<'_, Shared<M>> {
        // a panic in the model thread must not hide the state from the test
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl<M: Model> Drop for Emulator<M> {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The emulator thread: reads, lets the model answer, applies the fault, writes.
/// Keeps the slave side open too, so the pseudo-terminal survives a driver closing and
/// reopening it (a reconnect).
fn serve<M: Model>(
    mut master: TTYPort,
    slave: TTYPort,
    shared: Arc<Mutex<Shared<M>>>,
    stop: Arc<AtomicBool>,
    t0: Instant,
) {
    let mut input = Vec::new();
    let mut buf = [0u8; 256];
    while !stop.load(Ordering::SeqCst) {
        let n = match master.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
            Err(e) => {
                tracing::debug!("emulator read: {e}");
                std::thread::sleep(TICK);
                0
            }
        };
        let now = Instant::now();
        let mut sh = shared.lock().unwrap_or_else(|p| p.into_inner());
        if n > 0 {
            sh.log.push(Exchange {
                dir: Dir::Received,
                at: now - t0,
                bytes: buf[..n].to_vec(),
            });
            input.extend_from_slice(&buf[..n]);
        }
        let fault = sh.fault;
        let replies = sh.model.handle(&mut input, now, fault);
        for r in replies {
            let out = match fault {
                Fault::NoReply => continue,
                Fault::Garbage => garble(&r),
                Fault::Truncated => r[..r.len() / 2].to_vec(),
                _ => r,
            };
            if out.is_empty() {
                continue;
            }
            if let Err(e) = master.write_all(&out) {
                tracing::debug!("emulator write: {e}");
            }
            sh.log.push(Exchange {
                dir: Dir::Sent,
                at: now - t0,
                bytes: out,
            });
        }
        if fault == Fault::DisconnectMidMove && sh.model.moving(now) {
            tracing::debug!("emulator: hanging up mid-move (injected fault)");
            break;
        }
    }
    shared.lock().unwrap_or_else(|p| p.into_inner()).connected = false;
    drop(slave);
    drop(master);
}

/// Every byte changed (xor 0x5a), a trailing `\r\n` or `\r` kept so that line protocols
/// still see a complete, wrong line.
fn garble(r: &[u8]) -> Vec<u8> {
    let keep = if r.ends_with(b"\r\n") {
        2
    } else if r.ends_with(b"\r") {
        1
    } else {
        0
    };
    let (body, tail) = r.split_at(r.len() - keep);
    body.iter()
        .map(|b| b ^ 0x5a)
        .chain(tail.iter().copied())
        .collect()
}
