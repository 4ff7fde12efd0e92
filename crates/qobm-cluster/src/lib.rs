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
//!   fields/.<name>.tmp-partial/  a field being written (its block journal
//!                        `qobm-journal.jsonl` inside, with the chunk checksums)
//!   tasks/task-N.jsonl   per-task state (started, field done, done, failed)
//!   tasks/slurm-jobs     job ids `--submit` got from sbatch
//!   tasks/work/<name>/   a protocol plan's output for a field until it is in the store
//!   logs/task-N.out      per-task log (Slurm's --output; run-local writes the same)
//!   qobm-task.sbatch     the job array's batch script
//!   mosaic/              the stitched OME-Zarr image with its pyramid (`stitch`)
//! ```
//!
//! * [`mosaic`] — `mosaic.toml`.
//! * [`plan`] — the plan, the store and the batch script.
//! * [`task`] — one task: its fields reconstructed into their images, idempotently.
//! * [`state`] — per-task state files and the status of every task.
//! * [`stitch`] — registration of neighbouring fields by cross-correlation of their
//!   overlaps and feathered blending into one image.

pub mod error;
pub mod mosaic;
pub mod plan;
pub mod state;
pub mod stitch;
pub mod task;

pub use error::{ClusterError, Result};
