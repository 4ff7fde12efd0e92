//! # qobm-optics
//!
//! The optics of epi-mode qOBM (DESIGN.md, "Source" and "3D OTF"):
//!
//! * [`Source`] — the angular intensity distribution S(u) of one LED on a volume's lateral
//!   frequency grid, with constructors (disc, annulus, half-disc, Gaussian lobe, ramp,
//!   flux histogram), rotation, mirroring and [`pair`] for opposed LEDs;
//! * [`Pupil`] — the binary NA disc;
//! * [`otf2d`] (seed Eq. 9) and [`otf3d`] (the non-paraxial first-Born 3D OTF, fast and
//!   reference evaluations) with [`Otf::apply`], the first-Born forward model;
//! * [`OtfCache`] / [`otf3d_cached`] — a content-addressed on-disk OTF cache;
//! * [`focal_shift`] — the in-sample focal step of a stage step across an index mismatch.
//!
//! ```
//! use qobm_core::{progress::Job, Grid, Optics};
//! use qobm_optics::{otf3d, pair, OtfOptions, Source};
//! let grid = Grid::new([16, 64, 64], [0.5, 0.108, 0.108]).unwrap();
//! let optics = Optics::new(0.72, 1.4, 0.7).unwrap();
//! let s = Source::lobe(&grid, &optics, 0.6, 0.0, 0.25).unwrap();
//! let otf = otf3d(&grid, &optics, &pair(&s, 0.0), &OtfOptions::default(), &Job::silent()).unwrap();
//! let dn = ndarray::Array3::<f32>::zeros((16, 64, 64));
//! let d = otf.apply(dn.view()).unwrap(); // predicted (I1 − I2)/(I1 + I2)
//! assert_eq!(d.dim(), (16, 64, 64));
//! ```
//!
//! Units: lengths in µm, frequencies in cycles/µm, arrays `[z, y, x]` (DESIGN.md).

#![warn(missing_docs)]

pub mod bench;
mod cache;
mod error;
mod focal;
mod otf;
mod pupil;
mod source;

pub use cache::{
    otf3d_cached, otf3d_half_cached, OtfCache, DEFAULT_MAX_ENTRY_BYTES, DEFAULT_MAX_TOTAL_BYTES,
    ENV_MAX_ENTRY, ENV_MAX_TOTAL, OTF_CODE_VERSION,
};
pub use error::{OpticsError, Result};
pub use focal::{focal_shift, FocalShift};
pub use otf::{
    depth_of_field_um, fold_plane, otf2d, otf2d_born, otf3d, otf3d_folded, otf3d_half,
    otf3d_support, padded_shape, HalfOtf, Method, Otf, OtfOptions, SupportOtf, Target,
};
pub use pupil::Pupil;
pub use source::{pair, Illumination, LobeShape, Source, SourcePoint, DEFAULT_LOBE};
