//! Mosaics of fields reconstructed into one OME-Zarr store, on a Slurm cluster or on one
//! workstation (issue 16).
//!
//! A mosaic acquisition (`mosaic.toml`, DESIGN.md "Rig, plan and mosaic") holds one
//! acquisition folder per field and the stage position of each. A *plan* turns it into an
//! OME-Zarr store laid out so that no two tasks ever write the same chunk (zarrs does no
//! locking across processes):
//!
//! ```text
//! STORE.zarr/
//!   zarr.json            root group; attributes["qobm"] = the plan (format "qobm-cluster/1")
//!   fields/zarr.json     group
//!   fields/<name>/       one OME-Zarr image per field (Δn), written by its task through
//!                        qobm_core::blocks::create_sink: level 0 chunks = tile cores
//!   tasks/               per-task state and journals
//!   mosaic/              the stitched OME-Zarr image with its pyramid (`stitch`)
//! ```
//!
//! * [`stitch`] — registration of neighbouring fields by cross-correlation of their
//!   overlaps and feathered blending into one image.

pub mod error;
pub mod stitch;

pub use error::{ClusterError, Result};
