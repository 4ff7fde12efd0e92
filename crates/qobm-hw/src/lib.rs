//! # qobm-hw
//!
//! The devices of a qOBM rig behind small blocking traits — [`Leds`], [`ZStage`],
//! [`XyStage`], [`Camera`] — with typed errors ([`HwError`]) that name the device and
//! its port; the rig and plan files ([`rig`], [`plan`]); soft-limit guards on every stage
//! ([`guard`]); the simulated rig ([`sim`]: LEDs, stages and a camera that renders frames
//! with qobm-sim's forward model of a virtual sample); the `folder` camera ([`folder`]);
//! and [`acquire()`](acquire::acquire), which writes the acquisition folder of DESIGN.md
//! with frames streamed to disk.
//!
//! - [`serial`]: the serial drivers (Micro-Manager `MM-Ard` LEDs, Thorlabs MCM3000 focus,
//!   ASI MS-2000 xy stage), byte-exact to the documents they cite.
//! - [`emulator`]: each serial device's emulator on a pseudo-terminal, with a byte log and
//!   injectable faults (Unix only).
//!
//! ```no_run
//! use qobm_hw::{acquire, plan::Plan, rig::RigFile};
//! let rig = RigFile::load("examples/rigs/sim.toml".as_ref(), &[]).unwrap();
//! let plan = Plan::load("examples/plans/bead.toml".as_ref(), &[]).unwrap();
//! let dry = acquire::dry_run(&rig, &plan).unwrap();
//! println!("{} frames, {:.1} s", dry.frames, dry.seconds);
//! acquire::acquire(&rig, &plan, "acq".as_ref(), &qobm_core::progress::Job::silent()).unwrap();
//! ```
//!
//! Depends on qobm-core, qobm-optics and qobm-sim, never the reverse.

#![warn(missing_docs)]

pub mod acquire;
pub mod emulator;
mod error;
pub mod folder;
pub mod guard;
pub mod plan;
pub mod rig;
pub mod serial;
pub mod sim;
mod traits;

pub use error::{DeviceId, HwError};
pub use traits::{Camera, Frame, Leds, XyStage, ZStage};

/// Result alias for this crate.
pub type Result<T, E = HwError> = std::result::Result<T, E>;
