//! # qobm-hw
//!
//! The devices of a qOBM rig behind small blocking traits — [`Leds`], [`ZStage`],
//! [`XyStage`], [`Camera`] — with typed errors ([`HwError`]) that name the device and
//! its port. Serial drivers speak the vendors' documented bytes; every one has an
//! emulator on a pseudo-terminal that tests drive byte by byte.
//!
//! - [`serial`]: the serial drivers (Micro-Manager `MM-Ard` LEDs, Thorlabs MCM3000 focus,
//!   ASI MS-2000 xy stage), byte-exact to the documents they cite.
//! - [`emulator`]: each serial device's emulator on a pseudo-terminal, with a byte log and
//!   injectable faults (Unix only).
//!
//! Depends on qobm-core and qobm-sim (the simulated rig renders frames with the forward
//! model), never the reverse.

#![warn(missing_docs)]

pub mod emulator;
mod error;
pub mod serial;
mod traits;

pub use error::{DeviceId, HwError};
pub use traits::{Camera, Frame, Leds, XyStage, ZStage};

/// Result alias for this crate.
pub type Result<T, E = HwError> = std::result::Result<T, E>;
