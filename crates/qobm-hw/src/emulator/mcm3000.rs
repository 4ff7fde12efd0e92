//! A Thorlabs MCM3000/MCM3001 ("MCM3000 Direct Serial Communication"): three channels,
//! move absolute, query position, set counter, stop, query status. Moves run at a set
//! speed and, like the real controller, may end one count short of the target.

use std::time::{Duration, Instant};

use super::motion::Axis;
use super::{Fault, Model};

const MOVE_ABS: u16 = 0x0453;
const SET_COUNTER: u16 = 0x0409;
const REQ_POS: u16 = 0x040A;
const GET_POS: u16 = 0x040B;
const STOP: u16 = 0x0465;
const REQ_STATUS: u16 = 0x0480;
/// The status reply's id: the APT "get status update" that answers 0x0480.
const GET_STATUS: u16 = 0x0481;
/// Data bytes after the status reply's 6-byte header.
const STATUS_DATA_LEN: u16 = 28;
/// Status bits in byte 16: 0x10 moving forward, 0x20 moving in reverse.
const MOVING_FWD: u8 = 0x10;
const MOVING_REV: u8 = 0x20;

/// The emulated controller's three channels.
#[derive(Debug, Clone)]
pub struct Mcm3000Model {
    axes: [Axis; 3],
    counts_per_s: f64,
    settle: Duration,
    one_short: bool,
}

impl Mcm3000Model {
    /// A controller at position 0 on every channel, moving at `speed_um_per_s` for a stage
    /// of `um_per_count`, busy for `settle_ms` after arriving.
    pub fn new(um_per_count: f64, speed_um_per_s: f64, settle_ms: u64) -> Mcm3000Model {
        Mcm3000Model {
            axes: [Axis::new(0.0), Axis::new(0.0), Axis::new(0.0)],
            counts_per_s: (speed_um_per_s / um_per_count).max(1.0),
            settle: Duration::from_millis(settle_ms),
            one_short: true,
        }
    }

    /// Moves end exactly on target instead of one count short.
    pub fn exact(mut self) -> Mcm3000Model {
        self.one_short = false;
        self
    }

    /// Encoder count of `channel` now.
    pub fn counts(&self, channel: usize) -> i32 {
        self.axes[channel].position(Instant::now()).round() as i32
    }

    /// Target of the last move on `channel`, counts.
    pub fn target(&self, channel: usize) -> i32 {
        self.axes[channel].target().round() as i32
    }

    /// Whether `channel` is moving (or settling, or stalled).
    pub fn busy(&self, channel: usize) -> bool {
        self.axes[channel].busy(Instant::now())
    }

    /// Moves `channel` to `counts` at once (a hand on the knob).
    pub fn set_counts(&mut self, channel: usize, counts: i32) {
        self.axes[channel].set(f64::from(counts));
    }

    fn status_reply(&self, ch: u16, now: Instant) -> Vec<u8> {
        let a = &self.axes[usize::from(ch)];
        let pos = a.position(now).round() as i32;
        let mut r = vec![0u8; 6 + usize::from(STATUS_DATA_LEN)];
        r[..2].copy_from_slice(&GET_STATUS.to_le_bytes());
        r[2..4].copy_from_slice(&STATUS_DATA_LEN.to_le_bytes());
        r[6..8].copy_from_slice(&ch.to_le_bytes());
        r[8..12].copy_from_slice(&pos.to_le_bytes());
        r[12..16].copy_from_slice(&pos.to_le_bytes());
        if a.busy(now) {
            r[16] = if a.target() >= a.position(now) {
                MOVING_FWD
            } else {
                MOVING_REV
            };
        }
        r
    }
}

impl Model for Mcm3000Model {
    fn handle(&mut self, input: &mut Vec<u8>, now: Instant, fault: Fault) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut i = 0;
        while input.len() - i >= 6 {
            let h = &input[i..i + 6];
            let id = u16::from_le_bytes([h[0], h[1]]);
            // a data packet (bytes 2-3 = its length) for the two 12-byte commands, or when
            // the APT "data follows" flag is set in the destination byte
            let len = if id == MOVE_ABS || id == SET_COUNTER || h[4] & 0x80 != 0 {
                6 + usize::from(u16::from_le_bytes([h[2], h[3]]))
            } else {
                6
            };
            if input.len() - i < len {
                break;
            }
            let m = &input[i..i + len];
            let ch_short = u16::from(m[2]);
            match id {
                MOVE_ABS | SET_COUNTER if len == 12 => {
                    let ch = u16::from_le_bytes([m[6], m[7]]);
                    let counts = i32::from_le_bytes([m[8], m[9], m[10], m[11]]);
                    if let Some(a) = self.axes.get_mut(usize::from(ch)) {
                        if id == SET_COUNTER {
                            a.set(f64::from(counts));
                        } else {
                            let to = f64::from(counts);
                            let from = a.position(now);
                            let end = if self.one_short && (to - from).abs() >= 2.0 {
                                to - (to - from).signum()
                            } else {
                                to
                            };
                            a.start(now, to, end, self.counts_per_s, self.settle, fault);
                        }
                    }
                }
                REQ_POS if ch_short < 3 => {
                    let pos = self.axes[usize::from(ch_short)].position(now).round() as i32;
                    let mut r = Vec::with_capacity(12);
                    r.extend_from_slice(&GET_POS.to_le_bytes());
                    r.extend_from_slice(&[0x06, 0x00, 0x00, 0x00]);
                    r.extend_from_slice(&ch_short.to_le_bytes());
                    r.extend_from_slice(&pos.to_le_bytes());
                    out.push(r);
                }
                REQ_STATUS if ch_short < 3 => out.push(self.status_reply(ch_short, now)),
                STOP if ch_short < 3 => self.axes[usize::from(ch_short)].stop(now),
                _ => tracing::debug!("mcm3000 emulator: ignored message {m:02x?}"),
            }
            i += len;
        }
        input.drain(..i);
        out
    }

    fn moving(&self, now: Instant) -> bool {
        self.axes.iter().any(|a| a.busy(now))
    }

    fn driver(&self) -> &'static str {
        "mcm3000"
    }
}
