//! # qobm-recon
//!
//! Reconstruction for epi-mode qOBM (seed §3): from opposed-pair difference stacks and
//! their 3D OTFs to refractive index.
//!
//! * [`subtract`] — (a − b)/(a + b) after the camera offset, guarded where a + b ≈ 0;
//! * [`TikhonovPlan`] — direct inversion (seed Eq. 17) over any number of stacks, α fixed
//!   or automatic ([`Alpha::Gcv`], the default, or [`Alpha::Discrepancy`]);
//! * [`BandedPlan`] — the same solve for a whole field streamed plane by plane, on the
//!   OTF's lateral band only (exact, a fraction of the memory);
//! * [`tv`] — TV-regularised, sign-constrained ADMM, warm-started from Tikhonov; the plane
//!   means, which difference data do not see, are fixed by an explicit rule
//!   ([`PlaneMeans`]), logged and returned with the result;
//! * [`stack2d`] — per-plane 2D deconvolution with the 2D phase TF (seed Eq. 9), phase → Δn
//!   with the slice thickness (seed Eq. 3): the 2D baseline. α has the seed authors'
//!   normalisation (see [`stack2d`]). On simulated beads its xy cross-section through the
//!   centre is peaked (centre above edge), not hollow, at the GCV α and at the seed authors'
//!   fixed α; a hollow cross-section appears only at α that suppress most of the low lateral
//!   frequencies, with most of the bead's Δn lost (BENCHMARKS.md, "Reconstruction");
//! * [`to_ri`] — n from Δn or from V (exact inverse of seed Eq. 11);
//! * [`metrics`] — RMSE, bead core Δn, FWHM, halo, projected optical path, entropy.
//!
//! ```
//! use ndarray::Array3;
//! use qobm_core::{fft::PadMode, progress::Job, C32};
//! use qobm_recon::{Alpha, TikhonovPlan};
//! // A flat OTF of 1 on a 4×4×4 grid is the identity: Tikhonov with α = 0 returns the data.
//! let otf = Array3::from_elem((4, 4, 4), C32::new(1.0, 0.0));
//! let plan = TikhonovPlan::new(&[otf.view()], [4, 4, 4], PadMode::Zero).unwrap();
//! let d = Array3::from_shape_fn((4, 4, 4), |(z, y, x)| (z + 2 * y + 3 * x) as f32);
//! let (x, _) = plan.solve(&[d.view()], Alpha::Fixed(0.0), &Job::silent()).unwrap();
//! assert!((x[[1, 2, 3]] - 14.0).abs() < 1e-4);
//! ```
//!
//! Conventions: volumes `[z, y, x]`, lengths in µm, OTFs in FFT order on the padded grid,
//! forward model d = F⁻¹{T · F{x}} (DESIGN.md). Data are zero-padded to the OTF's padded
//! grid by default (the normalised difference has zero background) and cropped back.

#![warn(missing_docs)]

pub mod azimuth;
mod banded;
mod error;
pub mod metrics;
pub mod pipeline;
pub mod provenance;
mod ri;
mod stack2d;
mod subtract;
mod tikhonov;
pub mod tile;
mod tv;
mod util;

pub use banded::{BandedPlan, BandedSpectra, PlaneFill, PLANE_BATCH};
pub use error::{source_name, ReconError};
pub use ri::{born_warnings, dn_from_v, to_ri, v_from_n, Quantity, BORN_PHASE_LIMIT_RAD};
pub use stack2d::{effective_slice_um, stack2d};
pub use subtract::{subtract, SubtractMode, SubtractOptions};
pub use tikhonov::{Alpha, AlphaChoice, Spectra, TikhonovPlan, FLOOR_REL, SUPPORT_REL};
pub use tv::{tv, Constraint, PlaneMeans, TvOptions, TvResult};

/// Result alias for this crate.
pub type Result<T, E = ReconError> = std::result::Result<T, E>;
