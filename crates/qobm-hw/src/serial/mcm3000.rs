//! Thorlabs MCM3000 / MCM3001 motorised-stage controller (e.g. a ZFM2020 focus).
//!
//! Source of every byte: Thorlabs, "MCM3000 Direct Serial Communication" — 460800 baud,
//! 8N1, no flow control; APT-style messages, little-endian, a 6-byte header
//! (`id u16, then either two parameter bytes or a data length u16, then destination and
//! source bytes`), channels 0–2 (stage 1–3). Open-source drivers of the same document
//! (e.g. the `MCM3000` Python adapters) report that waiting for the exact encoder count
//! can hang, hence the ±1 count tolerance.

use super::port::{hex, Port};
use super::{wait_for_arrival, Arrival, MotionSettings, Probe, SerialSettings};
use crate::{DeviceId, HwError, Result, ZStage};

/// Controller baud rate.
pub const MCM3000_BAUD: u32 = 460_800;
/// ZFM2020 / ZFM2030 focus: µm of travel per encoder count.
pub const ZFM2020_UM_PER_COUNT: f64 = 0.2116667;
/// Move absolute: `53 04 06 00 00 00 <chan u16> <counts i32>`, no reply.
const MOVE_ABS: [u8; 6] = [0x53, 0x04, 0x06, 0x00, 0x00, 0x00];
/// Set the encoder counter: `09 04 06 00 00 00 <chan u16> <counts i32>`, no reply.
const SET_COUNTER: [u8; 6] = [0x09, 0x04, 0x06, 0x00, 0x00, 0x00];
/// Query position: `0A 04 <chan> 00 00 00`.
const REQ_POS: [u8; 2] = [0x0A, 0x04];
/// Position reply: `0B 04 06 00 00 00 <chan u16> <counts i32>` (12 bytes).
const GET_POS: [u8; 4] = [0x0B, 0x04, 0x06, 0x00];
const POS_REPLY_LEN: usize = 12;
/// Stop: `65 04 <chan> 01 00 00` (stop mode 1 = immediate).
const STOP: [u8; 2] = [0x65, 0x04];
const STOP_IMMEDIATE: u8 = 0x01;
/// Query motor status: `80 04 <chan> 00 00 00` → 6-byte header + 28 data bytes.
const REQ_STATUS: [u8; 2] = [0x80, 0x04];
const STATUS_REPLY_LEN: usize = 34;
/// Status: busy while `byte[16] & 0x30`; no motor on the axis while `byte[17] & 0x01`.
const STATUS_BUSY_BYTE: usize = 16;
const STATUS_BUSY_MASK: u8 = 0x30;
const STATUS_NO_MOTOR_BYTE: usize = 17;
const STATUS_NO_MOTOR_MASK: u8 = 0x01;
/// Arrival tolerance, counts.
const TOL_COUNTS: f64 = 1.0;

/// A motor status reply.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mcm3000Status {
    /// The 34 bytes as received.
    pub raw: Vec<u8>,
    /// `byte[16] & 0x30`: the axis is moving.
    pub busy: bool,
    /// `byte[17] & 0x01`: the channel is set to "no motor".
    pub no_motor: bool,
}

/// One channel of an MCM3000/MCM3001, used as a focus stage.
pub struct Mcm3000 {
    port: Port,
    channel: u16,
    um_per_count: f64,
    motion: MotionSettings,
}

impl Mcm3000 {
    /// Opens the controller and reads the channel's position once (so a missing or silent
    /// controller fails here). `channel` is 0–2; `um_per_count` the stage's scale
    /// ([`ZFM2020_UM_PER_COUNT`] for a ZFM2020).
    pub fn open(
        s: &SerialSettings,
        channel: u16,
        um_per_count: f64,
        motion: MotionSettings,
    ) -> Result<Self> {
        let port = Port::open(s, "focus", "mcm3000")?;
        if channel > 2 {
            return Err(HwError::Refused {
                device: port.id().clone(),
                command: "open".into(),
                reason: format!("channel {channel}: the MCM3000 has channels 0, 1 and 2"),
            });
        }
        if !(um_per_count.is_finite() && um_per_count > 0.0) {
            return Err(HwError::Refused {
                device: port.id().clone(),
                command: "open".into(),
                reason: format!("um_per_count = {um_per_count}: must be a positive number"),
            });
        }
        let mut m = Mcm3000 {
            port,
            channel,
            um_per_count,
            motion,
        };
        let counts = m.position_counts()?;
        tracing::debug!(device = %m.port.id(), channel, counts, "MCM3000 channel found");
        Ok(m)
    }

    /// The channel this driver moves.
    pub fn channel(&self) -> u16 {
        self.channel
    }

    /// The encoder position, counts (`0A 04` → `0B 04`).
    pub fn position_counts(&mut self) -> Result<i32> {
        let c = "0A 04 (query position)";
        let ch = self.channel.to_le_bytes();
        self.port.purge(c)?;
        self.port
            .send(c, &[REQ_POS[0], REQ_POS[1], ch[0], 0x00, 0x00, 0x00])?;
        let r = self.port.read_exact(c, POS_REPLY_LEN)?;
        if r[..4] != GET_POS || r[6..8] != ch {
            return Err(self.port.protocol(
                c,
                format!(
                    "expected 0b 04 06 00 .. .. {:02x} {:02x} <counts>, got {}",
                    ch[0],
                    ch[1],
                    hex(&r)
                ),
            ));
        }
        Ok(i32::from_le_bytes([r[8], r[9], r[10], r[11]]))
    }

    /// Sets the encoder counter to `counts` without moving (`09 04`, no reply).
    pub fn set_counter(&mut self, counts: i32) -> Result<()> {
        let cmd = self.with_counts(SET_COUNTER, counts);
        self.port.send("09 04 (set counter)", &cmd)
    }

    /// The motor status (`80 04` → 34 bytes).
    pub fn status(&mut self) -> Result<Mcm3000Status> {
        let c = "80 04 (query status)";
        let ch = self.channel.to_le_bytes();
        self.port.purge(c)?;
        self.port
            .send(c, &[REQ_STATUS[0], REQ_STATUS[1], ch[0], 0x00, 0x00, 0x00])?;
        let r = self.port.read_exact(c, STATUS_REPLY_LEN)?;
        // The document gives the reply's length and status bits; its data starts, like
        // every APT data packet, with the channel.
        if r[6..8] != ch {
            return Err(self.port.protocol(
                c,
                format!(
                    "expected channel {:02x} {:02x} at bytes 6-7, got {}",
                    ch[0],
                    ch[1],
                    hex(&r)
                ),
            ));
        }
        Ok(Mcm3000Status {
            busy: r[STATUS_BUSY_BYTE] & STATUS_BUSY_MASK != 0,
            no_motor: r[STATUS_NO_MOTOR_BYTE] & STATUS_NO_MOTOR_MASK != 0,
            raw: r,
        })
    }

    /// Starts a move to `counts` (`53 04`, no reply) without waiting.
    pub fn start_move_counts(&mut self, counts: i32) -> Result<()> {
        let cmd = self.with_counts(MOVE_ABS, counts);
        self.port.send("53 04 (move absolute)", &cmd)
    }

    /// A 12-byte message: `header`, the channel, `counts`.
    fn with_counts(&self, header: [u8; 6], counts: i32) -> [u8; 12] {
        let mut m = [0u8; 12];
        m[..6].copy_from_slice(&header);
        m[6..8].copy_from_slice(&self.channel.to_le_bytes());
        m[8..].copy_from_slice(&counts.to_le_bytes());
        m
    }

    fn um(&self, counts: f64) -> f64 {
        counts * self.um_per_count
    }
}

impl ZStage for Mcm3000 {
    fn id(&self) -> &DeviceId {
        self.port.id()
    }

    fn position_um(&mut self) -> Result<f64> {
        let c = self.position_counts()?;
        Ok(self.um(f64::from(c)))
    }

    /// Sends the move, then polls position and status until within ±1 count and not busy.
    /// A stall or the move timeout stops the stage (`65 04`) before the error is returned.
    fn move_to_um(&mut self, z_um: f64) -> Result<()> {
        let counts = (z_um / self.um_per_count).round();
        if !(counts.is_finite() && counts >= f64::from(i32::MIN) && counts <= f64::from(i32::MAX)) {
            return Err(HwError::Refused {
                device: self.port.id().clone(),
                command: "53 04 (move absolute)".into(),
                reason: format!("{z_um} µm is not a 32-bit encoder count"),
            });
        }
        let target = counts as i32;
        self.start_move_counts(target)?;
        let mut last = 0i32;
        let motion = self.motion;
        let outcome = wait_for_arrival(&motion, TOL_COUNTS, || {
            last = self.position_counts()?;
            let dist = (f64::from(target) - f64::from(last)).abs();
            // the status is only asked once the position is there
            let busy = dist > TOL_COUNTS || self.status()?.busy;
            Ok(Probe { dist, busy })
        })?;
        let at_um = self.um(f64::from(last));
        let err = match outcome {
            Arrival::Arrived => return Ok(()),
            Arrival::Stalled { ms } => HwError::Stalled {
                device: self.port.id().clone(),
                target_um: self.um(f64::from(target)),
                at_um,
                ms,
            },
            Arrival::TimedOut { dist, busy } => HwError::Timeout {
                device: self.port.id().clone(),
                command: format!("53 04 (move absolute to {target} counts)"),
                timeout_ms: motion.move_timeout_ms,
                got: format!(
                    "; at {last} counts ({at_um:.3} µm), {dist} counts away, {}",
                    if busy { "busy" } else { "not busy" }
                ),
            },
        };
        if let Err(e) = self.stop() {
            tracing::warn!(device = %self.port.id(), "stop after a failed move: {e}");
        }
        Err(err)
    }

    fn stop(&mut self) -> Result<()> {
        let ch = self.channel.to_le_bytes();
        self.port.send(
            "65 04 (stop)",
            &[STOP[0], STOP[1], ch[0], STOP_IMMEDIATE, 0x00, 0x00],
        )
    }
}
