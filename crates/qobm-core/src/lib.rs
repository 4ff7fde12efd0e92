//! # qobm-core
//!
//! The foundation every other qobm crate builds on:
//!
//! * [`Grid`] — the sampling of a volume: shape `[z, y, x]` and voxel size in µm,
//!   with the FFT frequency axes (cycles/µm) that go with it;
//! * [`Volume`] — an Arc-backed 3D array (`f32` or [`C32`]) carrying its grid, cheap to
//!   clone so a multi-GB volume can pass through many script calls without copying;
//! * [`Optics`] — vacuum wavelength, background index and NA, validated on construction;
//! * [`fft`] — the 3D FFT engine (rustfft + rayon, plan cache, smooth sizes, padding),
//!   deterministic whatever the thread count;
//! * [`tiff`] and [`preview`] — Fiji-compatible TIFF stacks and PNG previews.
//!
//! ```
//! use qobm_core::{Grid, Optics, Volume};
//! let grid = Grid::new([8, 16, 16], [0.5, 0.1, 0.1]).unwrap();
//! let optics = Optics::new(0.72, 1.33, 0.7).unwrap();
//! let v = Volume::<f32>::zeros(grid);
//! assert_eq!(v.grid().len(), 8 * 16 * 16);
//! assert!((optics.cutoff_freq() - 0.7 / 0.72).abs() < 1e-12);
//! ```
//!
//! Units: lengths in micrometres, spatial frequencies in cycles/µm, volumes `[z, y, x]`
//! with z increasing into the sample (see `DESIGN.md`).

#![warn(missing_docs)]

pub mod acquisition;
pub mod atomic;
pub mod blocks;
mod error;
pub mod fft;
mod grid;
pub mod import;
mod optics;
pub mod plot;
pub mod preview;
pub mod progress;
pub mod sink;
pub mod tiff;
mod volume;

pub use error::CoreError;
pub use grid::{fftfreq, Grid};
pub use optics::Optics;
pub use volume::{Volume, C32};

/// Result alias for this crate.
pub type Result<T, E = CoreError> = std::result::Result<T, E>;
