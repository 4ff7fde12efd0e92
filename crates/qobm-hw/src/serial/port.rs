//! One serial port with deadlines: every read has the device's timeout, every failure is a
//! typed [`HwError`] naming the device, its port and the command being exchanged.

use std::io::{self, Read, Write};
use std::time::{Duration, Instant};

use serialport::{ClearBuffer, DataBits, FlowControl, Parity, SerialPort, StopBits};

use super::SerialSettings;
use crate::{DeviceId, HwError, Result};

/// How long one `read` call may block, so that deadlines are checked often.
const READ_SLICE: Duration = Duration::from_millis(20);

#[cfg(unix)]
type Native = serialport::TTYPort;
#[cfg(windows)]
type Native = serialport::COMPort;

/// An open 8N1 port without flow control (every protocol here uses that framing).
pub(crate) struct Port {
    port: Native,
    id: DeviceId,
    timeout: Duration,
}

impl Port {
    /// Opens `s.port` at `s.baud`, 8 data bits, no parity, 1 stop bit, no flow control, raw.
    pub(crate) fn open(s: &SerialSettings, role: &str, driver: &str) -> Result<Port> {
        let id = DeviceId::new(role, driver, &s.port);
        if s.timeout_ms == 0 {
            return Err(HwError::Open {
                device: id,
                reason: "timeout_ms must be at least 1".into(),
            });
        }
        // serialport sets the port raw (cfmakeraw): no echo, no CR/LF translation, no
        // XON/XOFF, no signals — bytes pass unchanged, which the binary protocols need.
        let port = serialport::new(&s.port, s.baud)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(FlowControl::None)
            .timeout(READ_SLICE)
            .open_native()
            .map_err(|e| HwError::Open {
                device: id.clone(),
                reason: e.to_string(),
            })?;
        Ok(Port {
            port,
            id,
            timeout: Duration::from_millis(s.timeout_ms),
        })
    }

    /// The device this port belongs to.
    pub(crate) fn id(&self) -> &DeviceId {
        &self.id
    }

    /// The reply timeout, ms.
    pub(crate) fn timeout_ms(&self) -> u64 {
        self.timeout.as_millis() as u64
    }

    /// Drops whatever arrived unasked (a late reply to an earlier, timed-out command), so
    /// that the next reply is parsed from its first byte.
    pub(crate) fn purge(&mut self, command: &str) -> Result<()> {
        // a read of what is waiting tells a hung-up port apart from an empty one
        match self.port.bytes_to_read() {
            Ok(0) => Ok(()),
            Ok(_) => self
                .port
                .clear(ClearBuffer::Input)
                .map_err(|e| self.io_error(command, e.into())),
            Err(e) => Err(self.io_error(command, e.into())),
        }
    }

    /// Writes all of `bytes` (one command) and waits until they have left.
    pub(crate) fn send(&mut self, command: &str, bytes: &[u8]) -> Result<()> {
        tracing::trace!(device = %self.id, command, bytes = %hex(bytes), "send");
        self.port
            .write_all(bytes)
            .and_then(|()| self.port.flush())
            .map_err(|e| self.io_error(command, e))
    }

    /// Reads exactly `n` bytes within the timeout.
    pub(crate) fn read_exact(&mut self, command: &str, n: usize) -> Result<Vec<u8>> {
        let deadline = Instant::now() + self.timeout;
        let mut got = Vec::with_capacity(n);
        let mut buf = [0u8; 64];
        while got.len() < n {
            let want = (n - got.len()).min(buf.len());
            match self.read_some(command, &mut buf[..want], deadline, &got, n)? {
                0 => continue,
                k => got.extend_from_slice(&buf[..k]),
            }
        }
        tracing::trace!(device = %self.id, command, bytes = %hex(&got), "recv");
        Ok(got)
    }

    /// Reads until the reply ends with `terminator` (returned without it), within the
    /// timeout; more than `max` bytes without a terminator is a protocol error.
    pub(crate) fn read_until(
        &mut self,
        command: &str,
        terminator: &[u8],
        max: usize,
    ) -> Result<Vec<u8>> {
        let deadline = Instant::now() + self.timeout;
        let mut got = Vec::new();
        let mut b = [0u8; 1];
        loop {
            if self.read_some(command, &mut b, deadline, &got, 0)? == 1 {
                got.push(b[0]);
                if got.ends_with(terminator) {
                    got.truncate(got.len() - terminator.len());
                    tracing::trace!(device = %self.id, command, bytes = %hex(&got), "recv");
                    return Ok(got);
                }
                if got.len() > max {
                    return Err(self.protocol(
                        command,
                        format!(
                            "no {} terminator within {max} bytes: {}",
                            quote(terminator),
                            quote(&got)
                        ),
                    ));
                }
            }
        }
    }

    /// One read of up to `buf.len()` bytes; a timeout error once `deadline` has passed.
    fn read_some(
        &mut self,
        command: &str,
        buf: &mut [u8],
        deadline: Instant,
        got: &[u8],
        expected: usize,
    ) -> Result<usize> {
        let now = Instant::now();
        if now >= deadline {
            let got = match (got.is_empty(), expected) {
                (true, _) => String::new(),
                (false, 0) => format!("; got {} bytes: {}", got.len(), quote(got)),
                (false, n) => format!("; got {} of {n} bytes: {}", got.len(), quote(got)),
            };
            return Err(HwError::Timeout {
                device: self.id.clone(),
                command: command.to_string(),
                timeout_ms: self.timeout_ms(),
                got,
            });
        }
        let slice = (deadline - now).min(READ_SLICE);
        if let Err(e) = self.port.set_timeout(slice) {
            return Err(self.io_error(command, e.into()));
        }
        match self.port.read(buf) {
            // a read of 0 bytes on a tty means the other end hung up
            Ok(0) => Err(self.disconnected(command)),
            Ok(k) => Ok(k),
            Err(e) if e.kind() == io::ErrorKind::TimedOut => Ok(0),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(self.io_error(command, e)),
        }
    }

    /// A protocol error for `command` with `detail`.
    pub(crate) fn protocol(&self, command: &str, detail: String) -> HwError {
        HwError::Protocol {
            device: self.id.clone(),
            command: command.to_string(),
            detail,
        }
    }

    fn disconnected(&self, command: &str) -> HwError {
        HwError::Disconnected {
            device: self.id.clone(),
            during: format!(" during {command}"),
        }
    }

    /// Hang-ups (EIO, broken pipe, device gone) become `Disconnected`, the rest `Io`.
    fn io_error(&self, command: &str, e: io::Error) -> HwError {
        const EIO: i32 = 5;
        const ENXIO: i32 = 6;
        const ENODEV: i32 = 19;
        let gone = matches!(
            e.kind(),
            io::ErrorKind::BrokenPipe | io::ErrorKind::UnexpectedEof | io::ErrorKind::NotConnected
        ) || matches!(e.raw_os_error(), Some(EIO | ENXIO | ENODEV))
            || {
                // serialport reports a hang-up seen by poll(2) as a bare EIO message, and
                // tcdrain(2) failing on a hung-up tty as "flush failed"
                let m = e.to_string();
                m.contains("I/O error") || m.contains("Input/output error") || m == "flush failed"
            };
        if gone {
            self.disconnected(command)
        } else {
            HwError::Io {
                device: self.id.clone(),
                source: e,
            }
        }
    }
}

impl Drop for Port {
    /// Gives up the exclusive claim (TIOCEXCL) before closing: on a pseudo-terminal whose
    /// other side stays open, the flag would otherwise outlive this port and refuse the
    /// next open to anyone but root.
    fn drop(&mut self) {
        #[cfg(unix)]
        if let Err(e) = self.port.set_exclusive(false) {
            tracing::debug!(device = %self.id, "releasing the port: {e}");
        }
    }
}

/// Bytes as hex, `0a 04 00`.
pub(crate) fn hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Bytes quoted for an error message: printable ASCII as text, the rest escaped
/// (`"MM-Ard\r\n"`, `"\x00\xff"`).
pub(crate) fn quote(bytes: &[u8]) -> String {
    format!("\"{}\"", bytes.escape_ascii())
}
