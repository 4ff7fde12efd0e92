//! # qobm-optics
//!
//! The optics of epi-mode qOBM (DESIGN.md, "Source" and "3D OTF"):
//!
//! * [`Source`] — the angular intensity distribution S(u) of one LED on a volume's lateral
//!   frequency grid, with constructors (disc, annulus, half-disc, Gaussian lobe, ramp,
//!   flux histogram), rotation, mirroring and [`pair`] for opposed LEDs.
//!
//! ```
//! use qobm_core::{Grid, Optics};
//! use qobm_optics::Source;
//! let grid = Grid::new([16, 64, 64], [0.5, 0.108, 0.108]).unwrap();
//! let optics = Optics::new(0.72, 1.4, 0.7).unwrap();
//! let s = Source::half_disc(&grid, &optics, 0.7, 0.0).unwrap();
//! assert!(s.centroid()[1] > 0.0);
//! ```
//!
//! Units: lengths in µm, frequencies in cycles/µm, arrays `[z, y, x]` (DESIGN.md).

#![warn(missing_docs)]

mod error;
mod source;

pub use error::{OpticsError, Result};
pub use source::{pair, Illumination, Source, SourcePoint};
