//! # qobm-hw
//!
//! The devices of a qOBM rig behind small blocking traits — [`Leds`], [`ZStage`],
//! [`XyStage`], [`Camera`] — with typed errors ([`HwError`]) that name the device and
//! its port. Serial drivers speak the vendors' documented bytes; every one has an
//! emulator on a pseudo-terminal that tests drive byte by byte.
//!
//! Depends on qobm-core and qobm-sim (the simulated rig renders frames with the forward
//! model), never the reverse.

#![warn(missing_docs)]

mod error;
mod traits;

pub use error::{DeviceId, HwError};
pub use traits::{Camera, Frame, Leds, XyStage, ZStage};

/// Result alias for this crate.
pub type Result<T, E = HwError> = std::result::Result<T, E>;
