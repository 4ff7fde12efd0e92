//! Typed device errors: each names the device (its role and driver) and its port.

use std::fmt;
use std::sync::Arc;

/// Which device an error comes from: its role in the rig (`leds`, `focus`, `xy`,
/// `camera`), its driver (`mm-arduino`, `mcm3000`, `sim`, ...) and its port (a serial
/// device path, a folder, or `-` for a simulated device).
/// Cheap to clone (shared), so errors stay small.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceId(Arc<Names>);

#[derive(Debug, PartialEq, Eq)]
struct Names {
    role: String,
    driver: String,
    port: String,
}

impl DeviceId {
    /// A device id from its role, driver and port.
    pub fn new(role: &str, driver: &str, port: &str) -> DeviceId {
        DeviceId(Arc::new(Names {
            role: role.to_string(),
            driver: driver.to_string(),
            port: port.to_string(),
        }))
    }
    /// Role in the rig file: `leds`, `focus`, `xy` or `camera`.
    pub fn role(&self) -> &str {
        &self.0.role
    }
    /// Driver name as written in the rig file.
    pub fn driver(&self) -> &str {
        &self.0.driver
    }
    /// Serial port path, folder, or `-`.
    pub fn port(&self) -> &str {
        &self.0.port
    }
}

impl fmt::Display for DeviceId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({} on {})", self.0.role, self.0.driver, self.0.port)
    }
}

/// Errors raised by devices, drivers, rig and plan files and the acquisition.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HwError {
    /// The port could not be opened or configured.
    #[error("{device}: cannot open the port: {reason}")]
    Open {
        /// The device.
        device: DeviceId,
        /// What the OS or the driver said.
        reason: String,
    },
    /// No (complete) reply within the timeout.
    #[error("{device}: no reply to {command} within {timeout_ms} ms{got}")]
    Timeout {
        /// The device.
        device: DeviceId,
        /// The command sent, as the protocol document names it (e.g. `30 (identify)`).
        command: String,
        /// The timeout that expired.
        timeout_ms: u64,
        /// What had arrived before the timeout (`""` or `"; got 3 of 12 bytes: ..."`).
        got: String,
    },
    /// A reply that does not follow the protocol.
    #[error("{device}: unexpected reply to {command}: {detail}")]
    Protocol {
        /// The device.
        device: DeviceId,
        /// The command sent.
        command: String,
        /// What was wrong with the reply (quote the bytes).
        detail: String,
    },
    /// The port went away (unplugged, closed by the peer).
    #[error("{device}: disconnected{during}")]
    Disconnected {
        /// The device.
        device: DeviceId,
        /// `""` or `" during <command>"`.
        during: String,
    },
    /// A stage stopped moving before reaching its target.
    #[error("{device}: stalled at {at_um:.3} µm on the way to {target_um:.3} µm (no progress for {ms} ms)")]
    Stalled {
        /// The device.
        device: DeviceId,
        /// The target of the move, µm.
        target_um: f64,
        /// Where the stage was when it stopped progressing, µm.
        at_um: f64,
        /// How long it made no progress, ms.
        ms: u64,
    },
    /// A move refused because it would leave the rig's soft limits or exceed the largest
    /// allowed single step. Nothing was sent to the device.
    #[error(
        "{device}: move refused, {what} = {value_um:.3} µm is outside {limit} (nothing was sent)"
    )]
    Limit {
        /// The device.
        device: DeviceId,
        /// What was checked, e.g. `target z` or `step`.
        what: String,
        /// The offending value, µm.
        value_um: f64,
        /// The limit it broke, e.g. `[min_um = -100, max_um = 100]` or `max_step_um = 50`.
        limit: String,
    },
    /// A request the device cannot carry out (a value its protocol cannot express, a
    /// channel it does not have). Nothing was sent.
    #[error("{device}: {command} refused: {reason} (nothing was sent)")]
    Refused {
        /// The device.
        device: DeviceId,
        /// The command that was not sent.
        command: String,
        /// Why, with the allowed values.
        reason: String,
    },
    /// An I/O error on the port or a file.
    #[error("{device}: {source}")]
    Io {
        /// The device.
        device: DeviceId,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A rig or plan file is invalid: names the file, the key and what was expected.
    #[error("{file}: {key}: {reason}")]
    Config {
        /// The file (or `--set` for a command-line override).
        file: String,
        /// The key, dotted (`focus.max_um`).
        key: String,
        /// What was wrong and what is allowed.
        reason: String,
    },
    /// The operation was cancelled (Ctrl-C or a caller's cancel flag).
    #[error("cancelled")]
    Cancelled,
    /// An error from qobm-core (a file being written, a volume).
    #[error(transparent)]
    Core(#[from] Box<qobm_core::CoreError>),
}

impl From<qobm_core::CoreError> for HwError {
    fn from(e: qobm_core::CoreError) -> HwError {
        HwError::Core(Box::new(e))
    }
}
