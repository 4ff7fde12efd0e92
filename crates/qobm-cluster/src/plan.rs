//! The plan of a mosaic (what `qobm cluster plan` writes into the store's root group) and
//! the store's layout on disk: `zarr.json` (root group, `attributes["qobm"]` = the plan),
//! `fields/` (one OME-Zarr image per field), `tasks/` (per-task state), `logs/` (per-task
//! Slurm output) and the batch script `qobm-task.sbatch`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::mosaic::Mosaic;
use crate::{ClusterError, Result};
use qobm_core::acquisition::Acquisition;
use qobm_core::tiff::StackReader;
use qobm_recon::pipeline::Method;
use qobm_recon::tile::plan_tiling;

/// The plan's `format`.
pub const FORMAT: &str = "qobm-cluster/1";
/// The batch script's name inside the store.
pub const SBATCH: &str = "qobm-task.sbatch";
/// Memory added to the model's per-task peak in the `--mem` request (MiB): the process,
/// its stacks' readers and the OTF cache.
pub const MEM_BASE_MIB: u64 = 256;

/// One field of the plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldPlan {
    /// The field's name: its image is `fields/<name>`.
    pub name: String,
    /// Its acquisition folder (absolute).
    pub dir: PathBuf,
    /// Stage position `[x, y]` (µm).
    pub stage_um: [f64; 2],
    /// Shape `[z, y, x]` of its stacks (voxels).
    pub shape: [usize; 3],
    /// Voxel size `[dz, dy, dx]` (µm).
    pub voxel_um: [f64; 3],
    /// Its first voxel's place `[y, x]` in the mosaic (voxels from the smallest stage y and
    /// x of the mosaic, stage µm / voxel µm rounded).
    pub origin_yx: [i64; 2],
}

/// What the batch script asks Slurm for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlurmRequest {
    /// `--partition`, if given.
    pub partition: Option<String>,
    /// `--time`, if given (Slurm's syntax, e.g. `2:00:00`).
    pub time: Option<String>,
    /// `--cpus-per-task` (= the plan's threads).
    pub cpus_per_task: usize,
    /// `--mem` (MiB): the per-task budget the tiles are sized to fit (`--max-memory`,
    /// pinned at planning; for a protocol at least the memory model's untiled peak) plus
    /// [`MEM_BASE_MIB`].
    pub mem_mib: u64,
}

/// The plan of a mosaic; stored as `attributes["qobm"]` of the store's root group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// [`FORMAT`].
    pub format: String,
    /// The mosaic folder (absolute).
    pub mosaic: PathBuf,
    /// The fields, in `mosaic.toml` order.
    pub fields: Vec<FieldPlan>,
    /// The reconstruction flags every field is reconstructed with (`qobm reconstruct`'s
    /// flags, as given: a standalone `qobm reconstruct FIELD --format ome-zarr` with them
    /// writes the same Δn).
    pub recon_args: Vec<String>,
    /// The same options as parsed (every option with its value), for reading.
    pub recon: Value,
    /// Lateral tile core `[y, x]` (voxels) of the memory model's plan: the chunk pitch of
    /// every field image.
    pub tile_core: [usize; 2],
    /// Memory budget of one field's solve (bytes).
    pub budget_bytes: u64,
    /// Threads of every task (every run of the plan uses these, so its bytes never depend
    /// on the machine).
    pub threads: usize,
    /// Task → indices into `fields`.
    pub tasks: Vec<Vec<usize>>,
    /// What the batch script asks Slurm for.
    pub slurm: SlurmRequest,
    /// The qobm version and commit that planned it.
    pub qobm: Value,
    /// A Rhai protocol every field is processed by instead of the built-in tiled
    /// reconstruction (`qobm cluster plan --protocol`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub protocol: Option<ProtocolPlan>,
}

/// A protocol run on every field: `qobm run PATH --set acq=FIELD --set out=WORK --set K=V...`;
/// its `WORK/dn.tif` becomes the field's image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolPlan {
    /// The script (absolute).
    pub path: PathBuf,
    /// SHA-256 (hex) of its text when planned: a task refuses a script that changed since.
    pub sha256: String,
    /// Further `--set` values (`KEY=VALUE`), after `acq` and `out`.
    pub set: Vec<String>,
}

/// What [`make_plan`] needs beyond the mosaic.
#[derive(Debug, Clone)]
pub struct PlanRequest {
    /// The reconstruction flags (see [`Plan::recon_args`]).
    pub recon_args: Vec<String>,
    /// The parsed options (see [`Plan::recon`]).
    pub recon: Value,
    /// The method (for the memory model).
    pub method: Method,
    /// `pad_z` of the options.
    pub pad_z: Option<usize>,
    /// Memory budget (bytes) of one solve.
    pub budget: u64,
    /// A forced tile core, if any.
    pub core: Option<[usize; 2]>,
    /// Threads per task (≥ 1).
    pub threads: usize,
    /// Fields per task (≥ 1).
    pub fields_per_task: usize,
    /// Slurm partition.
    pub partition: Option<String>,
    /// Slurm time limit.
    pub time: Option<String>,
    /// `{"version": ..., "commit": ...}` of the planning binary.
    pub qobm: Value,
    /// The protocol every field is processed by, if not the built-in reconstruction.
    pub protocol: Option<ProtocolPlan>,
}

fn bad(path: &Path, reason: impl Into<String>) -> ClusterError {
    ClusterError::Invalid {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ClusterError + '_ {
    move |source| ClusterError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Reads the mosaic, checks every field's manifest and stacks (one shape and voxel size for
/// all), and plans the tiling (the memory model at `req.budget`, or the forced core).
/// Errors name `mosaic.toml` and the field.
pub fn make_plan(mosaic_dir: &Path, req: &PlanRequest) -> Result<Plan> {
    let mosaic = Mosaic::read(mosaic_dir)?;
    let mpath = mosaic.dir.join("mosaic.toml");
    if req.threads == 0 || req.fields_per_task == 0 {
        return Err(bad(
            &mpath,
            "threads and fields per task must be at least 1",
        ));
    }
    let mut fields = Vec::with_capacity(mosaic.fields.len());
    let mut first: Option<Acquisition> = None;
    for (i, f) in mosaic.fields.iter().enumerate() {
        let at = |r: String| bad(&mpath, format!("field {i} ({:?}): {r}", f.name));
        if !f.dir.is_dir() {
            return Err(at(format!("its folder {} does not exist", f.dir.display())));
        }
        let acq = Acquisition::read(&f.dir).map_err(|e| at(e.to_string()))?;
        if !acq.complete {
            return Err(at(format!(
                "{}: complete = false",
                f.dir.join("acquisition.toml").display()
            )));
        }
        let p = acq
            .led_path(0)
            .ok_or_else(|| at("the manifest lists no LED stack".into()))?;
        let shape = StackReader::open(&p)
            .map_err(|e| at(e.to_string()))?
            .header()
            .shape;
        if let Some(a) = &first {
            let s0: &FieldPlan = &fields[0];
            if shape != s0.shape || acq.voxel_um != s0.voxel_um || acq.optics != a.optics {
                return Err(at(format!(
                    "shape {shape:?}, voxel {:?} µm or optics differ from field 0's ({:?}, {:?} µm)",
                    acq.voxel_um, s0.shape, s0.voxel_um
                )));
            }
        }
        fields.push(FieldPlan {
            name: f.name.clone(),
            dir: f.dir.clone(),
            stage_um: [f.x_um, f.y_um],
            shape,
            voxel_um: acq.voxel_um,
            origin_yx: [0, 0],
        });
        if first.is_none() {
            first = Some(acq);
        }
    }
    let acq = first.ok_or_else(|| bad(&mpath, "no fields"))?;
    let (min_x, min_y) = fields.iter().fold((f64::INFINITY, f64::INFINITY), |m, f| {
        (m.0.min(f.stage_um[0]), m.1.min(f.stage_um[1]))
    });
    for f in &mut fields {
        f.origin_yx = [
            ((f.stage_um[1] - min_y) / f.voxel_um[1]).round() as i64,
            ((f.stage_um[0] - min_x) / f.voxel_um[2]).round() as i64,
        ];
    }
    let shape = fields[0].shape;
    let tiling = plan_tiling(
        shape,
        acq.voxel_um,
        &acq.optics,
        req.method,
        req.pad_z,
        req.budget,
        req.core,
        0,
        0.0,
    )
    .map_err(|e| bad(&mpath, format!("tiling the fields: {e}")))?;
    if !tiling.layout.is_tiled() {
        return Err(bad(
            &mpath,
            format!(
                "a {shape:?} field is solved whole within the budget ({} bytes): give a tile core (--tile Y,X, multiples of 64 smaller than the field) so every field streams into the store block by block",
                req.budget
            ),
        ));
    }
    let tasks: Vec<Vec<usize>> = (0..fields.len())
        .collect::<Vec<_>>()
        .chunks(req.fields_per_task)
        .map(<[usize]>::to_vec)
        .collect();
    // A task's tiles are sized on its own field's probe (the overlap is measured on the
    // data, so it is not known here) to fit the budget: the budget bounds its peak. A
    // protocol holds its field whole (the steps of `qobm reconstruct` in memory).
    let peak = if req.protocol.is_some() {
        req.budget.max(tiling.untiled_bytes)
    } else {
        req.budget
    };
    let mem_mib = peak.div_ceil(1 << 20) + MEM_BASE_MIB;
    Ok(Plan {
        format: FORMAT.into(),
        mosaic: mosaic.dir,
        fields,
        recon_args: req.recon_args.clone(),
        recon: req.recon.clone(),
        tile_core: tiling.layout.core(),
        budget_bytes: req.budget,
        threads: req.threads,
        tasks,
        slurm: SlurmRequest {
            partition: req.partition.clone(),
            time: req.time.clone(),
            cpus_per_task: req.threads,
            mem_mib,
        },
        qobm: req.qobm.clone(),
        protocol: req.protocol.clone(),
    })
}

/// Quotes `s` for a POSIX shell.
fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The Slurm batch script of `plan` in the store `store` (absolute), running `qobm` (the
/// absolute path of the binary): a job array of one task per entry of `plan.tasks`,
/// `--requeue`, the CPU and memory request, logs appended to `logs/task-%a.out`.
pub fn sbatch_script(plan: &Plan, store: &Path, qobm: &Path) -> String {
    let name = store
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "store".into());
    let s = &plan.slurm;
    let mut t = String::from("#!/bin/bash\n");
    let mut line = |l: String| {
        t.push_str("#SBATCH ");
        t.push_str(&l);
        t.push('\n');
    };
    line(format!(
        "--job-name=qobm-{}",
        name.replace(char::is_whitespace, "_")
    ));
    line(format!("--array=0-{}", plan.tasks.len().saturating_sub(1)));
    line("--requeue".into());
    line(format!("--cpus-per-task={}", s.cpus_per_task));
    line(format!("--mem={}M", s.mem_mib));
    line(format!(
        "--output={}",
        store.join("logs").join("task-%a.out").display()
    ));
    line("--open-mode=append".into());
    if let Some(p) = &s.partition {
        line(format!("--partition={p}"));
    }
    if let Some(tl) = &s.time {
        line(format!("--time={tl}"));
    }
    t.push_str(&format!(
        "# Written by qobm cluster plan: one task of the plan per array index; a requeued task\n\
         # resumes from its journals inside the store.\n\
         exec {} cluster run-task --store {}\n",
        sh_quote(&qobm.display().to_string()),
        sh_quote(&store.display().to_string())
    ));
    t
}

/// The plan stored in `store`'s root group; an error naming the store when it is not a
/// qobm-cluster store.
pub fn read_plan(store: &Path) -> Result<Plan> {
    let p = store.join("zarr.json");
    let text = std::fs::read_to_string(&p).map_err(|e| {
        bad(
            store,
            format!("not a qobm cluster store (cannot read zarr.json: {e})"),
        )
    })?;
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(&p, format!("not JSON: {e}")))?;
    let q = v
        .pointer("/attributes/qobm")
        .filter(|q| q.get("format").and_then(Value::as_str) == Some(FORMAT))
        .ok_or_else(|| {
            bad(
                &p,
                format!("not a qobm cluster store (no attributes.qobm of format {FORMAT:?})"),
            )
        })?;
    serde_json::from_value(q.clone()).map_err(|e| bad(&p, format!("attributes.qobm: {e}")))
}

/// Whether [`create_store`] made the store or found the same plan there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Created {
    /// A new store.
    New,
    /// The store already held this plan (nothing was changed).
    Existing,
}

fn group_json(attributes: Value) -> Vec<u8> {
    let v = json!({"zarr_format": 3, "node_type": "group", "attributes": attributes});
    let mut b = serde_json::to_vec_pretty(&v).unwrap_or_default();
    b.push(b'\n');
    b
}

/// Writes the store for `plan` at `store` (built under a temporary name, renamed into
/// place): the root group with the plan, the empty `fields/` group, `tasks/`, `logs/` and
/// the batch script `sbatch`. A store that holds the same plan is left as it is; one that
/// holds another plan (or is not a qobm store) is refused, saying what differs.
pub fn create_store(store: &Path, plan: &Plan, sbatch: &str) -> Result<Created> {
    if store.exists() {
        let old = read_plan(store)?;
        if &old == plan {
            return Ok(Created::Existing);
        }
        let (a, b) = (
            serde_json::to_value(&old).unwrap_or_default(),
            serde_json::to_value(plan).unwrap_or_default(),
        );
        let differ: Vec<String> = a
            .as_object()
            .into_iter()
            .flatten()
            .filter(|(k, v)| b.get(k.as_str()) != Some(v))
            .map(|(k, _)| k.clone())
            .collect();
        return Err(bad(
            store,
            format!(
                "the store holds another plan (it differs in: {}); plan into a new --out, or delete this store",
                differ.join(", ")
            ),
        ));
    }
    let tmp = qobm_core::atomic::temp_path(store);
    let build = || -> Result<()> {
        for d in ["fields", "tasks", "logs"] {
            std::fs::create_dir_all(tmp.join(d)).map_err(io(&tmp))?;
        }
        let attrs = json!({ "qobm": plan });
        qobm_core::atomic::write_bytes(&tmp.join("zarr.json"), &group_json(attrs))?;
        qobm_core::atomic::write_bytes(
            &tmp.join("fields").join("zarr.json"),
            &group_json(json!({})),
        )?;
        let sb = tmp.join(SBATCH);
        qobm_core::atomic::write_bytes(&sb, sbatch.as_bytes())?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&sb, std::fs::Permissions::from_mode(0o755))
                .map_err(io(&sb))?;
        }
        qobm_core::atomic::rename_synced(&tmp, store)?;
        Ok(())
    };
    let r = build();
    if r.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    r.map(|()| Created::New)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_batch_script_asks_for_the_plan_and_quotes_paths() {
        let plan = Plan {
            format: FORMAT.into(),
            mosaic: "/m".into(),
            fields: Vec::new(),
            recon_args: Vec::new(),
            recon: Value::Null,
            tile_core: [64, 64],
            budget_bytes: 1 << 30,
            threads: 3,
            tasks: vec![vec![0, 1], vec![2]],
            slurm: SlurmRequest {
                partition: Some("short".into()),
                time: Some("1:00:00".into()),
                cpus_per_task: 3,
                mem_mib: 700,
            },
            qobm: Value::Null,
            protocol: None,
        };
        let s = sbatch_script(&plan, Path::new("/data/it's.zarr"), Path::new("/opt/qobm"));
        for l in [
            "#SBATCH --array=0-1\n",
            "#SBATCH --requeue\n",
            "#SBATCH --cpus-per-task=3\n",
            "#SBATCH --mem=700M\n",
            "#SBATCH --output=/data/it's.zarr/logs/task-%a.out\n",
            "#SBATCH --partition=short\n",
            "#SBATCH --time=1:00:00\n",
            "exec '/opt/qobm' cluster run-task --store '/data/it'\\''s.zarr'\n",
        ] {
            assert!(s.contains(l), "{l:?} not in\n{s}");
        }
    }
}
