//! One task of a plan: each of its fields reconstructed by the tiled streaming solve into
//! its OME-Zarr image `fields/<name>` (written under a temporary name, renamed into place
//! when complete; its block journal with chunk checksums inside it), idempotently.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use ndarray::ArrayView3;
use sha2::{Digest, Sha256};

use crate::plan::Plan;
use crate::state::{now_unix_s, read_events, Event, StateFile};
use crate::{ClusterError, Result};
use qobm_core::acquisition::Acquisition;
use qobm_core::blocks::{create_sink, BlockSink, OutputFormat, SinkSpec};
use qobm_core::progress::Job;
use qobm_core::Grid;
use qobm_recon::pipeline::{ModelSource, ReconOptions};
use qobm_recon::tile::run::{TileRequest, Tiled};

/// The image of field `name` in `store`.
pub fn field_path(store: &Path, name: &str) -> PathBuf {
    store.join("fields").join(name)
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ClusterError + '_ {
    move |source| ClusterError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn files_under(dir: &Path, rel: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let full = dir.join(rel);
    for e in std::fs::read_dir(&full).map_err(io(&full))? {
        let e = e.map_err(io(&full))?;
        let r = rel.join(e.file_name());
        if e.file_type().map_err(io(&full))?.is_dir() {
            files_under(dir, &r, out)?;
        } else {
            out.push(r);
        }
    }
    Ok(())
}

/// The files of a field image that hold its data and metadata (every chunk of every
/// level, every `zarr.json`), relative to it, sorted; the block journal is left out (it
/// records how the image was written, not what it holds).
pub fn image_files(image: &Path) -> Result<Vec<PathBuf>> {
    let mut v = Vec::new();
    files_under(image, Path::new(""), &mut v)?;
    v.retain(|p| p != Path::new(qobm_core::sink::zarr::JOURNAL));
    v.sort();
    Ok(v)
}

/// SHA-256 (hex) of a field image: over [`image_files`] in order, each as its relative
/// path, a NUL, its length (8 bytes little-endian) and its bytes.
pub fn field_digest(image: &Path) -> Result<String> {
    let mut h = Sha256::new();
    for r in image_files(image)? {
        let p = image.join(&r);
        let b = std::fs::read(&p).map_err(io(&p))?;
        h.update(r.to_string_lossy().as_bytes());
        h.update([0]);
        h.update((b.len() as u64).to_le_bytes());
        h.update(&b);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// The `ri` side of [`Tiled::run`], which the store does not keep (n = n0 + Δn is the
/// field image plus the manifest's n0): every block is dropped and counts as present, so a
/// resumed run decides on the Δn image's journal alone.
struct NoRi(Grid);

impl BlockSink for NoRi {
    fn grid(&self) -> &Grid {
        &self.0
    }
    fn write_block(&mut self, _: [usize; 3], _: ArrayView3<'_, f32>) -> qobm_core::Result<()> {
        Ok(())
    }
    fn has_block(&self, _: [usize; 3], _: [usize; 3]) -> qobm_core::Result<bool> {
        Ok(true)
    }
    fn finish(self: Box<Self>) -> qobm_core::Result<Vec<PathBuf>> {
        Ok(Vec::new())
    }
}

/// What one field of a task came to.
#[derive(Debug, Clone, PartialEq)]
pub enum FieldOutcome {
    /// Already complete and matching its recorded digest.
    Skipped,
    /// Reconstructed: tiles written now, tiles kept from an interrupted run.
    Done {
        /// Tiles solved and written.
        written: usize,
        /// Tiles resumed.
        resumed: usize,
    },
}

/// Host name (`/proc/sys/kernel/hostname`, `HOSTNAME`, or "unknown").
fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".into())
}

/// Runs task `task` of `plan` in `store`: every field of it whose image is not complete is
/// reconstructed with `opts` and `req` (resuming from its journal), the others checked
/// against the digest their task recorded and skipped. Appends started, field and done /
/// failed events to the task's state file. The caller sets the thread count (the plan's).
pub fn run_task(
    store: &Path,
    plan: &Plan,
    task: usize,
    opts: &ReconOptions,
    req: &TileRequest,
    model: Option<ModelSource<'_>>,
    job: &Job,
) -> Result<Vec<FieldOutcome>> {
    let mut req = req.clone();
    req.resume = true;
    run_task_with(store, plan, task, job, &mut |i| {
        reconstruct_field(store, plan, i, opts, &req, model, job)
    })
}

/// [`run_task`] with another way of producing a field's image: `produce(i)` writes field
/// `i`'s image ([`field_path`]), resuming what an interrupted run verified, and returns
/// (blocks written, blocks resumed). The skipping, digests and state events are
/// [`run_task`]'s.
pub fn run_task_with(
    store: &Path,
    plan: &Plan,
    task: usize,
    job: &Job,
    produce: &mut dyn FnMut(usize) -> Result<(usize, usize)>,
) -> Result<Vec<FieldOutcome>> {
    let fields = plan.tasks.get(task).ok_or_else(|| ClusterError::Invalid {
        path: store.to_path_buf(),
        reason: format!(
            "task {task} is out of range: the plan has {} tasks (0..={})",
            plan.tasks.len(),
            plan.tasks.len().saturating_sub(1)
        ),
    })?;
    let mut recorded: BTreeMap<String, String> = BTreeMap::new();
    for e in read_events(store, task)? {
        if let Event::FieldDone { field, sha256, .. } = e {
            recorded.insert(field, sha256);
        }
    }
    let mut state = StateFile::open(store, task)?;
    let env = |k: &str| std::env::var(k).ok();
    state.append(&Event::Started {
        host: host(),
        pid: std::process::id(),
        slurm_job_id: env("SLURM_JOB_ID"),
        slurm_array_job_id: env("SLURM_ARRAY_JOB_ID"),
        slurm_restart_count: env("SLURM_RESTART_COUNT").and_then(|s| s.parse().ok()),
        time_unix_s: now_unix_s(),
    })?;
    let mut run = || -> Result<Vec<FieldOutcome>> {
        let mut out = Vec::with_capacity(fields.len());
        for &i in fields {
            job.check()?;
            let f = &plan.fields[i];
            let image = field_path(store, &f.name);
            if image.is_dir() {
                let sha = field_digest(&image)?;
                match recorded.get(&f.name) {
                    Some(r) if *r != sha => {
                        return Err(ClusterError::Invalid {
                            path: image,
                            reason: format!(
                                "does not match the digest task {task} recorded when it wrote it ({r}, now {sha}): delete it to reconstruct the field again"
                            ),
                        })
                    }
                    Some(_) => {}
                    // Renamed into place (complete) but killed before the event: record it.
                    None => tracing::info!(field = %f.name, "complete image without its done event"),
                }
                state.append(&Event::FieldSkipped {
                    field: f.name.clone(),
                    sha256: sha,
                })?;
                out.push(FieldOutcome::Skipped);
                continue;
            }
            let t0 = Instant::now();
            let r = produce(i)?;
            let sha = field_digest(&image)?;
            tracing::info!(field = %f.name, tiles_written = r.0, tiles_resumed = r.1, "field done");
            state.append(&Event::FieldDone {
                field: f.name.clone(),
                sha256: sha,
                tiles_written: r.0,
                tiles_resumed: r.1,
                seconds: t0.elapsed().as_secs_f64(),
            })?;
            out.push(FieldOutcome::Done {
                written: r.0,
                resumed: r.1,
            });
        }
        Ok(out)
    };
    match run() {
        Ok(o) => {
            state.append(&Event::Done {
                time_unix_s: now_unix_s(),
            })?;
            Ok(o)
        }
        Err(e) => {
            let mut reason = e.to_string();
            let mut src = std::error::Error::source(&e);
            while let Some(s) = src {
                reason.push_str(&format!(": {s}"));
                src = s.source();
            }
            if let Err(w) = state.append(&Event::Failed {
                reason,
                time_unix_s: now_unix_s(),
            }) {
                tracing::error!("recording the failure of task {task}: {w}");
            }
            Err(e)
        }
    }
}

/// Reconstructs field `i` of `plan` into its image (tiles written, tiles resumed).
fn reconstruct_field(
    store: &Path,
    plan: &Plan,
    i: usize,
    opts: &ReconOptions,
    req: &TileRequest,
    model: Option<ModelSource<'_>>,
    job: &Job,
) -> Result<(usize, usize)> {
    let f = &plan.fields[i];
    let acq = Acquisition::read(&f.dir)?;
    let mut tiled = Tiled::prepare(&acq, opts, req, model, job)?.ok_or_else(|| {
        ClusterError::Invalid {
            path: f.dir.clone(),
            reason: "this field needs no tiling with the plan's options; the store holds tiled fields only".into(),
        }
    })?;
    let grid = *tiled.grid();
    if grid.shape() != f.shape || grid.voxel_um() != f.voxel_um {
        return Err(ClusterError::Invalid {
            path: f.dir.clone(),
            reason: format!(
                "the field is now {:?} voxels of {:?} µm; the plan has {:?} of {:?} µm (the acquisition changed since planning: plan again into a new store)",
                grid.shape(),
                grid.voxel_um(),
                f.shape,
                f.voxel_um
            ),
        });
    }
    let method = format!("{:?}", opts.method).to_lowercase();
    let spec = SinkSpec {
        path: field_path(store, &f.name),
        grid,
        format: OutputFormat::OmeZarr,
        chunk_yx: tiled.plan().layout.core(),
        resume: true,
        meta: [("quantity", "dn"), ("method", method.as_str())]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect(),
    };
    let mut dn = create_sink(&spec)?;
    let mut ri = NoRi(grid);
    let r = tiled.run(&mut *dn, &mut ri, None, job)?;
    job.check()?;
    dn.finish()?;
    Ok((r.tiles_written, r.tiles_skipped))
}

/// Writes `dn` (a Δn TIFF of field `i`'s shape, e.g. a protocol's `dn.tif`) into field
/// `i`'s image block by block on the plan's tile core, reading only each block's rows and
/// columns; blocks an interrupted import verified are kept. Returns (blocks written, blocks
/// resumed).
pub fn import_field(
    store: &Path,
    plan: &Plan,
    i: usize,
    dn: &Path,
    job: &Job,
) -> Result<(usize, usize)> {
    let f = &plan.fields[i];
    let mut r = qobm_core::tiff::StackReader::open(dn)?;
    let shape = r.header().shape;
    if shape != f.shape {
        return Err(ClusterError::Invalid {
            path: dn.to_path_buf(),
            reason: format!(
                "{shape:?} voxels; field {:?} of the plan is {:?} (the protocol must keep the field's grid)",
                f.name, f.shape
            ),
        });
    }
    let grid = Grid::new(f.shape, f.voxel_um)?;
    let [nz, ny, nx] = f.shape;
    let core = plan.tile_core;
    let spec = SinkSpec {
        path: field_path(store, &f.name),
        grid,
        format: OutputFormat::OmeZarr,
        chunk_yx: [core[0].min(ny), core[1].min(nx)],
        resume: true,
        meta: [("quantity", "dn"), ("method", "protocol")]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect(),
    };
    let mut sink = create_sink(&spec)?;
    let (mut written, mut resumed) = (0, 0);
    for y0 in (0..ny).step_by(spec.chunk_yx[0]) {
        for x0 in (0..nx).step_by(spec.chunk_yx[1]) {
            job.check()?;
            let (h, w) = (spec.chunk_yx[0].min(ny - y0), spec.chunk_yx[1].min(nx - x0));
            if sink.has_block([0, y0, x0], [nz, h, w])? {
                resumed += 1;
                continue;
            }
            let mut block = ndarray::Array3::<f32>::zeros((nz, h, w));
            for z in 0..nz {
                let plane = block
                    .index_axis_mut(ndarray::Axis(0), z)
                    .into_slice()
                    .ok_or_else(|| ClusterError::Invalid {
                        path: dn.to_path_buf(),
                        reason: "internal: a block plane is not contiguous".into(),
                    })?;
                r.read_region_into::<f32>(0, z, y0..y0 + h, x0..x0 + w, plane)?;
            }
            if let Some((k, v)) = block.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                let (z, rest) = (k / (h * w), k % (h * w));
                return Err(ClusterError::Invalid {
                    path: dn.to_path_buf(),
                    reason: format!(
                        "non-finite Δn {v} at z = {z}, y = {}, x = {}",
                        y0 + rest / w,
                        x0 + rest % w
                    ),
                });
            }
            sink.write_block([0, y0, x0], block.view())?;
            written += 1;
        }
    }
    sink.finish()?;
    Ok((written, resumed))
}

/// Level 0 of the OME-Zarr image at `image`, read back with zarrs: its shape `[z, y, x]`
/// and its voxels in C order.
pub fn read_level0(image: &Path) -> Result<(Vec<u64>, Vec<f32>)> {
    let zerr = |e: &dyn std::fmt::Display| ClusterError::Invalid {
        path: image.to_path_buf(),
        reason: format!("zarr: {e}"),
    };
    let store =
        std::sync::Arc::new(zarrs::filesystem::FilesystemStore::new(image).map_err(|e| zerr(&e))?);
    let a = zarrs::array::Array::open(store, "/0").map_err(|e| zerr(&e))?;
    let v: Vec<f32> = a
        .retrieve_array_subset(&a.subset_all())
        .map_err(|e| zerr(&e))?;
    Ok((a.shape().to_vec(), v))
}
