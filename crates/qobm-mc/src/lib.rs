//! # qobm-mc
//!
//! Monte Carlo photon transport in layered tissue, MCML-grade, and the qOBM illumination
//! source S(u) it yields.
//!
//! * [`run_slab`] — the MCML pencil-beam validation mode (Wang, Jacques & Zheng 1995):
//!   layered slabs with a semi-infinite last layer option, Henyey–Greenstein scattering,
//!   hop/drop/spin, Russian roulette (threshold 1e-4, chance 0.1), Fresnel reflection decided
//!   by a random number with total internal reflection, specular reflectance at launch.
//!   Results carry standard errors from batch-to-batch variance.
//! * [`mc_source`] — the qOBM illumination source S(u) at the focal plane for an LED-coupled
//!   fibre beside the objective ([`Fibre`]) over layered tissue ([`Tissue`] presets at
//!   720 nm, optional coverslip layers), binned on a volume's lateral frequency grid into a
//!   `qobm_optics::Source` with per-cell standard errors. The default estimator is the exact
//!   adjoint (reciprocal) problem with rotation and mirror symmetry (derivation in
//!   [`source`]); [`McMethod::Forward`] is the plain reference. Adaptive stop on a
//!   relative-error target, content-addressed cache ([`cache_dir`]).
//!
//! Everything is `f64`, parallel over fixed-size photon batches with rayon; batch *b* draws
//! from its own xoshiro256++ stream seeded from (seed, b) and results are reduced in batch
//! order, so output is bitwise identical for any thread count.
//!
//! ```
//! use qobm_mc::{run_slab, SlabOptions, Stack};
//! let stack = Stack::parse("1.37,0.22,80,0.9,0.05", 1.0, 1.0).unwrap();
//! let r = run_slab(&stack, &SlabOptions { photons: 2000, seed: 1, batch_size: 100 },
//!                  &qobm_core::progress::Job::silent()).unwrap();
//! let total = r.specular.mean + r.diffuse_reflectance.mean + r.absorbed.mean
//!     + r.total_transmittance.mean - r.roulette_net.mean;
//! assert!((total - 1.0).abs() < 1e-9); // exact weight bookkeeping
//! ```
//!
//! Lengths: slab mode uses MCML's cm and 1/cm; the qOBM geometry takes µm where the rest of
//! qobm does (depths, field of view) and says so in each field name.

#![warn(missing_docs)]

mod cache;
mod error;
mod geometry;
mod medium;
pub mod model;
mod slab;
pub mod source;
mod stats;
mod transport;

pub use cache::{cache_dir, CODE_VERSION};
pub use error::{McError, Result};
pub use geometry::{Fibre, Tissue};
pub use medium::{Layer, Stack};
pub use model::model_source;
pub use slab::{run_slab, SlabOptions, SlabResult, SLAB_BATCH};
pub use source::{
    mc_source, McMethod, McSourceOptions, McSourceResult, McStats, StopReason, Visitation,
};
pub use stats::Estimate;
pub use transport::{ROULETTE_CHANCE, ROULETTE_THRESHOLD};

#[doc(hidden)]
pub mod __private {
    //! Internals exposed for the crate's own tests and benchmarks; not a stable API.
    pub use crate::transport::{fresnel, hg_cos, spin_stats};
}
