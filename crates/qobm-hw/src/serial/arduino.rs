//! LEDs on an Arduino running Micro-Manager's `MM-Ard` firmware.
//!
//! Source of every byte: micro-manager `mmCoreAndDevices`, `DeviceAdapters/Arduino/`:
//! the firmware `AOTFcontroller/AOTFcontroller.ino` (its `loop()` reads one raw command
//! byte and answers with raw bytes; `Serial.println` ends lines with `\r\n`) and the
//! adapter `Arduino.cpp` (`CArduinoHub::GetControllerVersion`, `CArduinoSwitch::WriteToPort`).
//! Commands are raw bytes, not ASCII digits.

use std::time::Duration;

use super::port::{quote, Port};
use super::SerialSettings;
use crate::{DeviceId, HwError, Leds, Result};

/// Firmware baud rate (`Serial.begin(57600)` in the firmware's `setup()`).
pub const MM_ARD_BAUD: u32 = 57600;
/// `1 p` → `1`: set the digital output pattern `p` (bit 0 = pin 8 ... bit 5 = pin 13).
const CMD_SET: u8 = 1;
/// `2` → `2 p`: read the pattern back (the raw `PORTB` register).
const CMD_GET: u8 = 2;
/// `20` → `20`: start blanking mode (outputs follow the TTL on pin 2).
const CMD_BLANK_ON: u8 = 20;
/// `21` → `21`: stop blanking mode.
const CMD_BLANK_OFF: u8 = 21;
/// `30` → `MM-Ard\r\n`: identification (ASCII).
const CMD_ID: u8 = 30;
/// `31` → `<version>\r\n`: firmware version (ASCII number).
const CMD_VERSION: u8 = 31;
/// The identification line, without its `\r\n`.
const ID: &[u8] = b"MM-Ard";
/// The firmware drives pins 8–13 only: `currentPattern_ & B00111111`.
const PATTERN_MASK: u8 = 0x3F;
/// Firmware versions accepted (the adapter's `g_Min_MMVersion`..`g_Max_MMVersion` across
/// Micro-Manager releases).
const VERSIONS: std::ops::RangeInclusive<u32> = 1..=5;

/// An `MM-Ard` board switching up to 6 LEDs (pins 8–13).
///
/// `inverted` mirrors the adapter's "Logic" property (default "Inverted"): the adapter
/// sends `~(value & 63)`, so a board wired active-low lights the LEDs asked for. Patterns
/// given to and returned by this driver are always logical (bit set = LED lit).
pub struct MmArduinoLeds {
    port: Port,
    inverted: bool,
    version: u32,
}

impl MmArduinoLeds {
    /// Opens the board, waits `reset_wait_ms` (opening the port resets an Arduino, whose
    /// boot loader listens for ~2 s; the MM adapter sleeps 2000 ms), identifies it (`30` →
    /// `MM-Ard`) and checks its version (`31`, 1–5). Anything else is a `Protocol` error
    /// quoting the bytes.
    pub fn open(s: &SerialSettings, inverted: bool, reset_wait_ms: u64) -> Result<Self> {
        let mut port = Port::open(s, "leds", "mm-arduino")?;
        std::thread::sleep(Duration::from_millis(reset_wait_ms));
        let c = "30 (identify)";
        port.purge(c)?;
        port.send(c, &[CMD_ID])?;
        let id = port.read_until(c, b"\r\n", 64)?;
        if id != ID {
            return Err(port.protocol(c, format!("expected \"MM-Ard\\r\\n\", got {}", quote(&id))));
        }
        let c = "31 (version)";
        port.send(c, &[CMD_VERSION])?;
        let v = port.read_until(c, b"\r\n", 64)?;
        let version = std::str::from_utf8(&v)
            .ok()
            .and_then(|t| t.trim().parse::<u32>().ok())
            .filter(|n| VERSIONS.contains(n))
            .ok_or_else(|| {
                port.protocol(
                    c,
                    format!(
                        "expected a firmware version {}..={}, got {}",
                        VERSIONS.start(),
                        VERSIONS.end(),
                        quote(&v)
                    ),
                )
            })?;
        tracing::debug!(device = %port.id(), version, inverted, "MM-Ard board found");
        Ok(MmArduinoLeds {
            port,
            inverted,
            version,
        })
    }

    /// The firmware version the board reported.
    pub fn version(&self) -> u32 {
        self.version
    }

    /// Whether the wire carries the complement of the logical pattern.
    pub fn inverted(&self) -> bool {
        self.inverted
    }

    /// Blanking mode on (`20`) or off (`21`): while on, the firmware gates the outputs
    /// with the TTL on pin 2 (a camera's exposure signal).
    pub fn set_blanking(&mut self, on: bool) -> Result<()> {
        let (cmd, c) = if on {
            (CMD_BLANK_ON, "20 (blanking on)")
        } else {
            (CMD_BLANK_OFF, "21 (blanking off)")
        };
        self.exchange_ack(c, &[cmd], cmd)
    }

    /// The byte on the wire for a logical pattern.
    fn wire(&self, logical: u8) -> u8 {
        let v = logical & PATTERN_MASK;
        if self.inverted {
            !v
        } else {
            v
        }
    }

    /// Sends `cmd`, expects the one-byte acknowledgement `ack`.
    fn exchange_ack(&mut self, c: &str, cmd: &[u8], ack: u8) -> Result<()> {
        self.port.purge(c)?;
        self.port.send(c, cmd)?;
        let r = self.port.read_exact(c, 1)?;
        if r[0] != ack {
            return Err(self
                .port
                .protocol(c, format!("expected {}, got {}", quote(&[ack]), quote(&r))));
        }
        Ok(())
    }
}

impl Leds for MmArduinoLeds {
    fn id(&self) -> &DeviceId {
        self.port.id()
    }

    /// `1 p` → `1`. Bits 6–7 are refused: the firmware has no pins for them.
    fn set_pattern(&mut self, mask: u8) -> Result<()> {
        let c = "1 (set pattern)";
        if mask & !PATTERN_MASK != 0 {
            return Err(HwError::Refused {
                device: self.port.id().clone(),
                command: c.into(),
                reason: format!(
                    "pattern {mask:#04x} uses bits 6-7; MM-Ard drives pins 8-13 only (mask 0x3f)"
                ),
            });
        }
        let w = self.wire(mask);
        self.exchange_ack(c, &[CMD_SET, w], CMD_SET)
    }

    /// `2` → `2 p`, `p` converted back to logical level.
    fn pattern(&mut self) -> Result<u8> {
        let c = "2 (get pattern)";
        self.port.purge(c)?;
        self.port.send(c, &[CMD_GET])?;
        let r = self.port.read_exact(c, 2)?;
        if r[0] != CMD_GET {
            return Err(self.port.protocol(
                c,
                format!("expected \"\\x02\" then the pattern, got {}", quote(&r)),
            ));
        }
        Ok(self.wire(r[1]) & PATTERN_MASK)
    }
}
