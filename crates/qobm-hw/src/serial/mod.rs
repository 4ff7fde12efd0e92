//! Serial drivers, byte-exact to the vendors' documents (each file names its source
//! beside the constants):
//!
//! - [`MmArduinoLeds`] — LEDs on an Arduino running Micro-Manager's `MM-Ard` firmware
//!   ([`Leds`](crate::Leds));
//! - [`Mcm3000`] — Thorlabs MCM3000/MCM3001 focus controller, e.g. with a ZFM2020
//!   ([`ZStage`](crate::ZStage));
//! - [`AsiMs2000`] — ASI MS-2000 xy stage ([`XyStage`](crate::XyStage)).
//!
//! Every driver opens its port 8N1, raw, without flow control, and fails with a typed
//! [`HwError`](crate::HwError) naming the device and port: `Timeout` when a reply does not
//! arrive (or arrives cut short) within `timeout_ms`, `Protocol` when it is not what the
//! document says (the bytes are quoted), `Disconnected` when the port goes away, `Stalled`
//! when a stage stops progressing. Each has an emulator in [`crate::emulator`].
//!
//! ```no_run
//! use qobm_hw::serial::{MmArduinoLeds, SerialSettings};
//! use qobm_hw::Leds;
//! let s = SerialSettings { port: "/dev/ttyACM0".into(), baud: 57600, timeout_ms: 500 };
//! let mut leds = MmArduinoLeds::open(&s, true, 2000)?; // MM's default: inverted logic
//! leds.set_pattern(0b0001)?;
//! leds.all_off()?;
//! # Ok::<(), qobm_hw::HwError>(())
//! ```

mod arduino;
mod asi;
mod mcm3000;
mod port;

pub use arduino::{MmArduinoLeds, MM_ARD_BAUD};
pub use asi::{AsiMs2000, ASI_DEFAULT_BAUD};
pub use mcm3000::{Mcm3000, Mcm3000Status, MCM3000_BAUD, ZFM2020_UM_PER_COUNT};

use std::time::{Duration, Instant};

use crate::Result;

/// Where and how to open a serial device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SerialSettings {
    /// The port: `/dev/ttyACM0`, `/dev/pts/7`, `COM3`.
    pub port: String,
    /// Baud rate (the protocols fix it: 57600 MM-Ard, 460800 MCM3000, 9600 or 115200 ASI).
    pub baud: u32,
    /// How long to wait for a complete reply, ms.
    pub timeout_ms: u64,
}

/// How a stage driver waits for a move to finish.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotionSettings {
    /// Longest a single move may take, ms; then the stage is stopped and `Timeout` returned.
    pub move_timeout_ms: u64,
    /// A move that brings the stage no closer to its target for this long is stopped and
    /// reported `Stalled`, ms.
    pub stall_ms: u64,
    /// Pause between position/status polls, ms.
    pub poll_ms: u64,
}

impl Default for MotionSettings {
    /// 10 s per move, stalled after 1 s without progress, polled every 20 ms.
    fn default() -> MotionSettings {
        MotionSettings {
            move_timeout_ms: 10_000,
            stall_ms: 1_000,
            poll_ms: 20,
        }
    }
}

/// One poll of a moving stage.
pub(crate) struct Probe {
    /// Distance to the target, in the device's units (counts, 0.1 µm).
    pub dist: f64,
    /// The device says it is still moving.
    pub busy: bool,
}

/// How a wait for arrival ended.
pub(crate) enum Arrival {
    /// Within tolerance and not busy.
    Arrived,
    /// No progress for `ms`; the last probe's distance.
    Stalled { ms: u64 },
    /// The move timeout passed.
    TimedOut { dist: f64, busy: bool },
}

/// Polls `probe` every `poll_ms` until the stage is within `tol` of its target and not
/// busy, or stalls, or the move times out. Errors from `probe` end the wait.
pub(crate) fn wait_for_arrival(
    m: &MotionSettings,
    tol: f64,
    mut probe: impl FnMut() -> Result<Probe>,
) -> Result<Arrival> {
    let t0 = Instant::now();
    let mut best = f64::INFINITY;
    let mut last_progress = t0;
    loop {
        let p = probe()?;
        let now = Instant::now();
        if p.dist <= tol {
            if !p.busy {
                return Ok(Arrival::Arrived);
            }
            // at the target but still settling: only the move timeout applies
            last_progress = now;
        } else if p.dist < best {
            best = p.dist;
            last_progress = now;
        } else if now - last_progress >= Duration::from_millis(m.stall_ms) {
            return Ok(Arrival::Stalled {
                ms: (now - last_progress).as_millis() as u64,
            });
        }
        if now - t0 >= Duration::from_millis(m.move_timeout_ms) {
            return Ok(Arrival::TimedOut {
                dist: p.dist,
                busy: p.busy,
            });
        }
        std::thread::sleep(Duration::from_millis(m.poll_ms));
    }
}
