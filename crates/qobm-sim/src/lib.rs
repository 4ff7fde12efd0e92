//! # qobm-sim
//!
//! Forward models of a qOBM acquisition, for tests, benchmarks and the simulated rig:
//!
//! * [`phantom`] — Δn volumes: anti-aliased spheres, bead sets, a cell, tissue texture;
//! * [`multislice`] — beam propagation (angular-spectrum split-step), independent of the OTF
//!   code, handles multiple scattering; light travels from deep to shallow (epi-mode);
//! * [`born`] — first-Born stacks from each LED's single-source 3D OTF (qobm-optics);
//! * [`camera`] — photons, exact Poisson shot noise, read noise, gain, offset, 16-bit clamp;
//! * [`simulate`] — named scenes, model choice (`auto`), four LED stacks, and the
//!   acquisition folder with `truth_dn.tif` inside it.
//!
//! ```
//! use qobm_core::{progress::Job, Grid, Optics};
//! use qobm_sim::multislice::{bin_source_points, multislice, MultisliceOptions};
//! use qobm_sim::phantom::{center_of, sphere};
//! let g = Grid::new([8, 32, 32], [0.5, 0.2, 0.2]).unwrap();
//! let o = Optics::new(0.72, 1.533, 0.7).unwrap();
//! let dn = sphere(&g, center_of(&g), 1.0, 0.01);
//! let mut s = ndarray::Array2::<f64>::zeros((32, 32));
//! s[[0, 1]] = 1.0; // one oblique plane wave
//! let pts = bin_source_points(&[s.view()], &g, &o, 1).unwrap();
//! let out = multislice(dn.view(), &g, &o, &pts, &MultisliceOptions::default(), &Job::silent()).unwrap();
//! assert_eq!(out.stacks[0].shape(), &[8, 32, 32]);
//! assert!((out.i0[0] - 1.0).abs() < 1e-12);
//! ```
//!
//! Units: µm, cycles/µm, volumes `[z, y, x]` with z increasing into the sample (DESIGN.md).

#![warn(missing_docs)]

pub mod born;
pub mod camera;
mod error;
mod fft2;
pub mod multislice;
pub mod phantom;
pub mod simulate;

pub use error::SimError;
pub use fft2::C64;

/// Result alias for this crate.
pub type Result<T, E = SimError> = std::result::Result<T, E>;
