//! ASI MS-2000 xy stage controller.
//!
//! Why this protocol rather than Märzhäuser Tango's: every MS-2000 command is answered
//! (`:A...` on success, `:N-<code>` on error), so a lost or refused command is seen at
//! once instead of through a separate `?err` poll, and its busy query is one byte. A Tango
//! driver is a small addition beside this one: the same line exchange
//! (`!dim 1 1`, `!moa x y`, `?pos`, `?statusaxis`, `?err`, replies ending in `\r`) and the
//! same [`wait_for_arrival`] loop.
//!
//! Source of every byte: ASI, "MS-2000 Operation and Programming Manual" and the
//! command quick start (asiimaging.com/docs/command_quick_start): commands are ASCII
//! ending in `\r`, replies end in `\r\n`; positions are in tenths of a micron.
//! `M X=<x> Y=<y>` → `:A` (absolute move), `W X Y` → `:A <x> <y>` (where),
//! `/` → `B` (busy) or `N` (not busy), `HALT` → `:A` (or `:N-21` when nothing moved).
//! Micro-Manager's `DeviceAdapters/ASIStage/ASIXYStage.cpp` parses the same replies.

use super::port::{quote, Port};
use super::{wait_for_arrival, Arrival, MotionSettings, Probe, SerialSettings};
use crate::{DeviceId, HwError, Result, XyStage};

/// The MS-2000's factory baud rate (switchable to 19200, 28800 or 115200 on the board).
pub const ASI_DEFAULT_BAUD: u32 = 9600;
/// Positions on the wire are tenths of a micron.
const UNITS_PER_UM: f64 = 10.0;
/// Arrival tolerance, wire units (0.1 µm).
const TOL_UNITS: f64 = 1.0;
/// Longest reply line accepted.
const MAX_LINE: usize = 128;
/// `HALT` when nothing was moving: "HALT command received" error, not a failure.
const HALT_IDLE: &str = ":N-21";

/// An ASI MS-2000 (or RM-2000) xy stage.
pub struct AsiMs2000 {
    port: Port,
    motion: MotionSettings,
}

impl AsiMs2000 {
    /// Opens the controller and asks its status (`/`) once, so that a missing or silent
    /// controller fails here.
    pub fn open(s: &SerialSettings, motion: MotionSettings) -> Result<Self> {
        let port = Port::open(s, "xy", "asi-ms2000")?;
        let mut m = AsiMs2000 { port, motion };
        m.busy()?;
        Ok(m)
    }

    /// `/` → `B` or `N`: whether a motor is moving.
    pub fn busy(&mut self) -> Result<bool> {
        let r = self.line("/")?;
        match r.as_str() {
            "B" => Ok(true),
            "N" => Ok(false),
            _ => Err(self
                .port
                .protocol("/ (status)", format!("expected \"B\" or \"N\", got {r:?}"))),
        }
    }

    /// Position in wire units (0.1 µm): `W X Y` → `:A <x> <y>`.
    fn where_units(&mut self) -> Result<[f64; 2]> {
        let c = "W X Y";
        let r = self.ok_line(c)?;
        let mut it = r.split_whitespace().map(str::parse::<f64>);
        match (it.next(), it.next(), it.next()) {
            (Some(Ok(x)), Some(Ok(y)), None) if x.is_finite() && y.is_finite() => Ok([x, y]),
            _ => Err(self.port.protocol(
                c,
                format!("expected \":A <x> <y>\", got {:?}", format!(":A{r}")),
            )),
        }
    }

    /// Sends `cmd` + `\r`, returns the reply line without `\r\n`.
    fn line(&mut self, cmd: &str) -> Result<String> {
        self.port.purge(cmd)?;
        let mut b = Vec::with_capacity(cmd.len() + 1);
        b.extend_from_slice(cmd.as_bytes());
        b.push(b'\r');
        self.port.send(cmd, &b)?;
        let r = self.port.read_until(cmd, b"\r\n", MAX_LINE)?;
        String::from_utf8(r).map_err(|e| {
            self.port
                .protocol(cmd, format!("not ASCII: {}", quote(e.as_bytes())))
        })
    }

    /// Sends `cmd`, expects `:A...`; returns what follows `:A`. `:N-<code>` is a protocol
    /// error quoting the code.
    fn ok_line(&mut self, cmd: &str) -> Result<String> {
        let r = self.line(cmd)?;
        if let Some(rest) = r.strip_prefix(":A") {
            return Ok(rest.to_string());
        }
        let detail = if r.starts_with(":N") {
            format!("controller error {r:?} (see the manual's error codes)")
        } else {
            format!("expected \":A...\", got {r:?}")
        };
        Err(self.port.protocol(cmd, detail))
    }
}

impl XyStage for AsiMs2000 {
    fn id(&self) -> &DeviceId {
        self.port.id()
    }

    fn position_um(&mut self) -> Result<[f64; 2]> {
        let [x, y] = self.where_units()?;
        Ok([x / UNITS_PER_UM, y / UNITS_PER_UM])
    }

    /// `M X=<x> Y=<y>` in whole tenths of a micron, then polls `/` and `W X Y` until not
    /// busy and within 0.1 µm on both axes. A stall or the move timeout sends `HALT`.
    fn move_to_um(&mut self, xy_um: [f64; 2]) -> Result<()> {
        let t = xy_um.map(|v| (v * UNITS_PER_UM).round());
        if t.iter().any(|v| !v.is_finite() || v.abs() > 1e12) {
            return Err(HwError::Refused {
                device: self.port.id().clone(),
                command: "M (move)".into(),
                reason: format!("target {xy_um:?} µm is not a finite position"),
            });
        }
        let cmd = format!("M X={} Y={}", t[0] as i64, t[1] as i64);
        self.ok_line(&cmd)?;
        let mut last = [0.0; 2];
        let motion = self.motion;
        let outcome = wait_for_arrival(&motion, TOL_UNITS, || {
            let busy = self.busy()?;
            last = self.where_units()?;
            let dist = (t[0] - last[0]).abs().max((t[1] - last[1]).abs());
            Ok(Probe { dist, busy })
        })?;
        let err = match outcome {
            Arrival::Arrived => return Ok(()),
            Arrival::Stalled { ms } => {
                // the error type is one-dimensional: report the axis farther from its goal
                let k = usize::from((t[1] - last[1]).abs() > (t[0] - last[0]).abs());
                HwError::Stalled {
                    device: self.port.id().clone(),
                    target_um: t[k] / UNITS_PER_UM,
                    at_um: last[k] / UNITS_PER_UM,
                    ms,
                }
            }
            Arrival::TimedOut { dist, busy } => HwError::Timeout {
                device: self.port.id().clone(),
                command: cmd.clone(),
                timeout_ms: motion.move_timeout_ms,
                got: format!(
                    "; at ({:.1}, {:.1}) µm, {:.1} µm away, {}",
                    last[0] / UNITS_PER_UM,
                    last[1] / UNITS_PER_UM,
                    dist / UNITS_PER_UM,
                    if busy { "busy" } else { "not busy" }
                ),
            },
        };
        if let Err(e) = self.stop() {
            tracing::warn!(device = %self.port.id(), "HALT after a failed move: {e}");
        }
        Err(err)
    }

    fn stop(&mut self) -> Result<()> {
        let r = self.line("HALT")?;
        if r.starts_with(":A") || r == HALT_IDLE {
            Ok(())
        } else {
            Err(self
                .port
                .protocol("HALT", format!("expected \":A\" or \":N-21\", got {r:?}")))
        }
    }
}
