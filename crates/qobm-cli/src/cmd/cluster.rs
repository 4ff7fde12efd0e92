//! `qobm cluster plan | run-task | status | run-local | stitch`: a mosaic of fields
//! reconstructed into one OME-Zarr store, by a Slurm job array or by child processes on one
//! workstation, then stitched into one image (the store layout: [`qobm_cluster`]).
//!
//! The reconstruction flags are `qobm reconstruct`'s, given after `--` to `plan` and
//! stored in the plan; every task re-parses them, so a task on any node solves its fields
//! exactly as `qobm reconstruct FIELD --format ome-zarr <flags>` would.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context};
use clap::Parser;
use qobm_cluster::plan::{
    create_store, make_plan, read_plan, sbatch_script, Created, PlanRequest, ProtocolPlan, SBATCH,
};
use qobm_cluster::state::{self, TaskState};
use qobm_recon::pipeline::ReconOptions;
use qobm_recon::provenance::sha256_hex;
use qobm_recon::tile::run::TileRequest;
use qobm_script::prims::recon::{mc_model_source, recon_options};

use super::reconstruct::ReconstructSpec;
use super::spec_args::SpecArgs;

/// Arguments of `qobm cluster`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Subcommand, Debug)]
enum Cmd {
    /// Plan a mosaic: write the empty store (the plan in its root group) and the Slurm batch script
    Plan(PlanArgs),
    /// Run one task of a plan (what each Slurm array task runs)
    RunTask(RunTaskArgs),
    /// Per task: done, running, pending, failed (with the reason), remaining; and totals
    Status(StatusArgs),
    /// Run every task of a plan as child processes on this machine
    RunLocal(RunLocalArgs),
    /// Register neighbouring fields by their overlaps and blend them into STORE/mosaic
    Stitch(StitchArgs),
}

/// `qobm cluster stitch`.
#[derive(clap::Args, Debug)]
struct StitchArgs {
    /// The store (every field reconstructed).
    store: PathBuf,
    /// Place every field at its stage position (no cross-correlation of the overlaps).
    #[arg(long)]
    no_refine: bool,
    /// Largest correction of a stage offset accepted (µm); larger ones keep the stage's.
    #[arg(long, default_value_t = 20.0)]
    max_shift_um: f64,
    /// Lateral chunk Y,X of the mosaic image (voxels).
    #[arg(long, value_parser = parse_yx, default_value = "256,256")]
    chunk: [usize; 2],
    /// Keep the blocks an interrupted stitch with the same placement wrote.
    #[arg(long)]
    resume: bool,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

/// `qobm cluster plan`.
#[derive(clap::Args, Debug)]
struct PlanArgs {
    /// The mosaic folder (mosaic.toml + one acquisition folder per field).
    mosaic_dir: PathBuf,
    /// The store to create (a folder, e.g. mosaic.zarr).
    #[arg(long)]
    out: PathBuf,
    /// Slurm partition of the job array.
    #[arg(long)]
    partition: Option<String>,
    /// Slurm time limit of each task (e.g. 2:00:00).
    #[arg(long)]
    time: Option<String>,
    /// Fields per task (one array task reconstructs this many fields, one after the other).
    #[arg(long, default_value_t = 1)]
    fields_per_task: usize,
    /// Threads of each task (its --cpus-per-task; every run of the plan uses this many).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Submit the job array with sbatch and print its job id.
    #[arg(long)]
    submit: bool,
    /// Process every field with this Rhai protocol instead of the built-in tiled
    /// reconstruction: `qobm run FILE --set acq=FIELD --set out=WORK [--set ...]`, its
    /// `WORK/dn.tif` then written into the field's image (the reconstruction flags after
    /// `--` then only size the image's chunks and the memory request).
    #[arg(long, value_name = "FILE")]
    protocol: Option<PathBuf>,
    /// A constant for the protocol (`KEY=VALUE`, repeatable; `acq` and `out` are the task's).
    #[arg(long = "set", value_name = "KEY=VALUE", requires = "protocol")]
    set: Vec<String>,
    /// `qobm reconstruct`'s flags (after `--`), e.g. `-- --method tikhonov --tile 64,64`.
    #[arg(last = true)]
    recon: Vec<String>,
}

/// `qobm cluster run-task`.
#[derive(clap::Args, Debug)]
struct RunTaskArgs {
    /// The store.
    #[arg(long)]
    store: PathBuf,
    /// The task index (default: $SLURM_ARRAY_TASK_ID).
    #[arg(long)]
    task: Option<usize>,
}

/// `qobm cluster status`.
#[derive(clap::Args, Debug)]
struct StatusArgs {
    /// The store.
    store: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// `qobm cluster run-local`.
#[derive(clap::Args, Debug)]
struct RunLocalArgs {
    /// The store.
    store: PathBuf,
    /// Tasks run at once.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
}

/// The reconstruction flags alone, parsed as `qobm reconstruct` parses them.
#[derive(Parser, Debug)]
#[command(name = "reconstruction flags", no_binary_name = true)]
struct ReconFlags {
    #[command(flatten)]
    opts: SpecArgs<ReconstructSpec>,
}

/// The options and tiling request of stored flags.
fn parse_recon(flags: &[String]) -> anyhow::Result<(ReconOptions, TileRequest, serde_json::Value)> {
    let f = ReconFlags::try_parse_from(flags)
        .map_err(|e| anyhow::anyhow!("reconstruction flags {flags:?}: {e}"))?;
    let mut opts = recon_options(&f.opts).map_err(|e| anyhow::anyhow!("{e}"))?;
    let req = opts
        .tiling
        .take()
        .context("the reconstruction flags give no tiling request")?;
    Ok((opts, req, f.opts.to_json()))
}

/// Runs `qobm cluster ...`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    match args.cmd {
        Cmd::Plan(a) => plan(a, g),
        Cmd::RunTask(a) => run_task(a, g),
        Cmd::Status(a) => status(a),
        Cmd::RunLocal(a) => run_local(a, g),
        Cmd::Stitch(a) => stitch(a, g),
    }
}

/// `Y,X` (two positive integers).
fn parse_yx(s: &str) -> Result<[usize; 2], String> {
    let v: Vec<&str> = s.split(',').map(str::trim).collect();
    let p = |x: &str| match x.parse::<usize>() {
        Ok(n) if n > 0 => Ok(n),
        _ => Err(format!("{x:?} is not a positive integer")),
    };
    match v.as_slice() {
        [y, x] => Ok([p(y)?, p(x)?]),
        _ => Err(format!("expected Y,X, got {s:?}")),
    }
}

fn stitch(a: StitchArgs, g: &crate::Global) -> anyhow::Result<()> {
    use qobm_cluster::stitch::{stitch_fields, FieldImage, PairStatus, StitchOptions};
    let p = read_plan(&a.store)?;
    let mut fields = Vec::with_capacity(p.fields.len());
    for f in &p.fields {
        let path = qobm_cluster::task::field_path(&a.store, &f.name);
        if !path.is_dir() {
            bail!(
                "{}: field {:?} is not reconstructed yet (see `qobm cluster status {}`)",
                path.display(),
                f.name,
                a.store.display()
            );
        }
        // The stage gives [x, y] of the field's voxel [0, 0]; stitching works in [y, x].
        fields.push(FieldImage {
            name: f.name.clone(),
            path,
            origin_um: [f.stage_um[1], f.stage_um[0]],
        });
    }
    let mut o = StitchOptions::for_store(&a.store);
    o.refine = !a.no_refine;
    o.max_shift_um = a.max_shift_um;
    o.chunk_yx = a.chunk;
    o.resume = a.resume;
    let r = stitch_fields(&fields, &o, &g.job)?;
    let status = |s: PairStatus| match s {
        PairStatus::Accepted => "accepted",
        PairStatus::LowConfidence => "low confidence (stage kept)",
        PairStatus::BeyondMaxShift => "beyond --max-shift-um (stage kept)",
    };
    if a.json {
        let pairs: Vec<_> = r
            .pairs
            .iter()
            .map(|q| {
                serde_json::json!({
                    "a": p.fields[q.a].name, "b": p.fields[q.b].name,
                    "nominal_vox": q.nominal_vox, "measured_vox": q.measured_vox,
                    "confidence": q.confidence, "status": status(q.status),
                    "residual_vox": q.residual_vox,
                })
            })
            .collect();
        let j = serde_json::json!({
            "out": r.out, "shape": r.shape, "voxel_um": r.voxel_um, "origin_um": r.origin_um,
            "positions_um": r.positions_um, "pairs": pairs,
            "uncovered_voxels": r.uncovered_voxels, "blocks_written": r.blocks_written,
            "blocks_resumed": r.blocks_resumed,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    println!(
        "{}: {:?} voxels of {:?} µm, {} blocks written, {} resumed, {} voxels uncovered",
        r.out.display(),
        r.shape,
        r.voxel_um,
        r.blocks_written,
        r.blocks_resumed,
        r.uncovered_voxels
    );
    for q in &r.pairs {
        println!(
            "  {} – {}: measured {:+.2},{:+.2} vox against the stage's {:+.2},{:+.2}, confidence {:.2}, {}",
            p.fields[q.a].name,
            p.fields[q.b].name,
            q.measured_vox[0],
            q.measured_vox[1],
            q.nominal_vox[0],
            q.nominal_vox[1],
            q.confidence,
            status(q.status)
        );
    }
    Ok(())
}

fn plan(a: PlanArgs, g: &crate::Global) -> anyhow::Result<()> {
    for f in &a.recon {
        if ["--resume", "--format"].contains(&f.split('=').next().unwrap_or("")) {
            bail!("{f}: the store decides this (every field is an OME-Zarr image, always resumed); leave it out");
        }
    }
    let mut flags = a.recon.clone();
    let (opts, req, _) = parse_recon(&flags)?;
    // Pin the budget: a default budget is a fraction of the planning machine's memory, and
    // every node must tile the same way.
    if !flags.iter().any(|f| f.starts_with("--max-memory")) {
        flags.extend(["--max-memory".to_string(), req.budget.to_string()]);
    }
    let (opts2, req2, recon) = parse_recon(&flags)?;
    debug_assert_eq!(opts.method, opts2.method);
    let request = PlanRequest {
        recon_args: flags,
        recon,
        method: opts2.method,
        pad_z: opts2.otf_pad_z,
        budget: req2.budget,
        core: req2.core,
        threads: a.threads,
        fields_per_task: a.fields_per_task,
        partition: a.partition.clone(),
        time: a.time.clone(),
        qobm: serde_json::json!({"version": env!("CARGO_PKG_VERSION"), "commit": crate::GIT_COMMIT}),
        protocol: a.protocol.as_ref().map(|f| protocol_plan(f, &a.set)).transpose()?,
    };
    let p = make_plan(&a.mosaic_dir, &request)?;
    let store = std::path::absolute(&a.out).with_context(|| format!("{}", a.out.display()))?;
    let exe = std::env::current_exe().context("the path of the qobm binary")?;
    let script = sbatch_script(&p, &store, &exe);
    let created = create_store(&store, &p, &script)?;
    let sb = store.join(SBATCH);
    if !g.quiet {
        let what = match created {
            Created::New => "planned",
            Created::Existing => "already planned (same plan; nothing changed)",
        };
        println!(
            "{what}: {} fields in {} tasks, tile core {:?}, {} thread(s) and {} MiB per task -> {}",
            p.fields.len(),
            p.tasks.len(),
            p.tile_core,
            p.threads,
            p.slurm.mem_mib,
            store.display()
        );
    }
    println!("sbatch {}", sb.display());
    if a.submit {
        let o = Command::new("sbatch")
            .arg("--parsable")
            .arg(&sb)
            .output()
            .context("running sbatch (is Slurm's client installed and on PATH?)")?;
        if !o.status.success() {
            bail!(
                "sbatch {} failed ({}): {}",
                sb.display(),
                o.status,
                String::from_utf8_lossy(&o.stderr).trim()
            );
        }
        let out = String::from_utf8_lossy(&o.stdout);
        let id = out.trim().split(';').next().unwrap_or("").to_string();
        if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
            bail!("sbatch printed no job id: {out:?}");
        }
        state::record_job(&store, &id)?;
        println!("submitted job {id}");
    }
    Ok(())
}

/// The protocol of `plan --protocol FILE --set ...`: its absolute path and text digest.
fn protocol_plan(file: &Path, set: &[String]) -> anyhow::Result<ProtocolPlan> {
    let path = std::path::absolute(file).with_context(|| format!("{}", file.display()))?;
    let text = std::fs::read(&path).with_context(|| format!("--protocol {}", path.display()))?;
    for kv in set {
        match kv.split_once('=') {
            Some((k, _)) if k == "acq" || k == "out" => {
                bail!("--set {kv}: each task sets acq (the field) and out (its work folder)")
            }
            Some((k, _)) if !k.trim().is_empty() => {}
            _ => bail!("--set {kv:?}: expected KEY=VALUE"),
        }
    }
    Ok(ProtocolPlan {
        path,
        sha256: sha256_hex(&text),
        set: set.to_vec(),
    })
}

/// Field `i` of the plan through its protocol: `qobm run` in a child process (the plan's
/// thread count) writing `tasks/work/<field>`, unless an interrupted run left its complete
/// `dn.tif` there; then `dn.tif` into the field's image, and the work folder removed.
fn protocol_field(
    store: &Path,
    p: &qobm_cluster::plan::Plan,
    proto: &ProtocolPlan,
    i: usize,
    job: &qobm_core::progress::Job,
) -> qobm_cluster::Result<(usize, usize)> {
    let f = &p.fields[i];
    let work = store.join("tasks").join("work").join(&f.name);
    let dn = work.join("dn.tif");
    let fail = |reason: String| qobm_cluster::ClusterError::Invalid {
        path: proto.path.clone(),
        reason: format!("field {:?}: {reason}", f.name),
    };
    if !dn.is_file() {
        let exe = std::env::current_exe().map_err(|e| fail(format!("the qobm binary: {e}")))?;
        let mut cmd = Command::new(exe);
        cmd.arg("-q")
            .arg("run")
            .arg(&proto.path)
            .arg("--set")
            .arg(format!("acq={}", f.dir.display()))
            .arg("--set")
            .arg(format!("out={}", work.display()));
        for kv in &proto.set {
            cmd.arg("--set").arg(kv);
        }
        let o = cmd
            .env("RAYON_NUM_THREADS", p.threads.to_string())
            .stdin(Stdio::null())
            .output()
            .map_err(|e| fail(format!("starting qobm run: {e}")))?;
        if !o.status.success() {
            let err = String::from_utf8_lossy(&o.stderr);
            let last: Vec<&str> = err.lines().rev().take(3).collect();
            let last: Vec<&str> = last.into_iter().rev().collect();
            return Err(fail(format!(
                "the protocol failed ({}): {}",
                o.status,
                last.join(" | ")
            )));
        }
        if !dn.is_file() {
            return Err(fail(format!(
                "the protocol ran but wrote no {} (it must save Δn as dn.tif in `out`)",
                dn.display()
            )));
        }
    }
    job.check()?;
    let r = qobm_cluster::task::import_field(store, p, i, &dn, job)?;
    if let Err(e) = std::fs::remove_dir_all(&work) {
        tracing::warn!(dir = %work.display(), "removing the protocol's work folder: {e}");
    }
    Ok(r)
}

fn run_task(a: RunTaskArgs, g: &crate::Global) -> anyhow::Result<()> {
    let task = match a.task {
        Some(t) => t,
        None => match std::env::var("SLURM_ARRAY_TASK_ID") {
            Ok(s) => s
                .trim()
                .parse()
                .with_context(|| format!("SLURM_ARRAY_TASK_ID={s:?} is not a task index"))?,
            Err(_) => bail!("no task: give --task N, or run it as a Slurm array task (SLURM_ARRAY_TASK_ID unset)"),
        },
    };
    let p = read_plan(&a.store)?;
    let (opts, req, _) = parse_recon(&p.recon_args)
        .with_context(|| format!("{}: the plan's reconstruction flags", a.store.display()))?;
    if let Ok(c) = std::env::var("SLURM_CPUS_PER_TASK") {
        if c.trim() != p.threads.to_string() {
            tracing::warn!(slurm_cpus = %c, threads = p.threads, "running with the plan's thread count, not SLURM_CPUS_PER_TASK");
        }
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(p.threads)
        .build()
        .context("starting the task's threads")?;
    if let Some(proto) = &p.protocol {
        let text = std::fs::read(&proto.path)
            .with_context(|| format!("the plan's protocol {}", proto.path.display()))?;
        if sha256_hex(&text) != proto.sha256 {
            bail!(
                "{}: the protocol changed since the plan was made (SHA-256 {} planned): plan again into a new store",
                proto.path.display(),
                proto.sha256
            );
        }
    }
    let out = pool.install(|| match &p.protocol {
        None => {
            qobm_cluster::task::run_task(&a.store, &p, task, &opts, &req, Some(&mc_model_source), &g.job)
        }
        Some(proto) => qobm_cluster::task::run_task_with(&a.store, &p, task, &g.job, &mut |i| {
            protocol_field(&a.store, &p, proto, i, &g.job)
        }),
    })
    .with_context(|| format!("task {task} of {}", a.store.display()))?;
    if !g.quiet {
        for (o, &i) in out.iter().zip(&p.tasks[task]) {
            println!("{}: {o:?}", p.fields[i].name);
        }
        println!("task {task} done");
    }
    Ok(())
}

/// The queue's view of the store's recorded jobs, when `squeue` is on PATH.
fn queue(store: &Path) -> state::Queue {
    let jobs = state::recorded_jobs(store);
    if jobs.is_empty() {
        return None;
    }
    let o = Command::new("squeue")
        .args(["-h", "-r", "-o", "%i %T", "-j", &jobs.join(",")])
        .output()
        .ok()?;
    // squeue fails once the jobs have left the queue: then nothing of them is queued.
    Some(state::parse_squeue(&String::from_utf8_lossy(&o.stdout), &jobs))
}

fn status(a: StatusArgs) -> anyhow::Result<()> {
    let p = read_plan(&a.store)?;
    let q = queue(&a.store);
    let st = state::status(&a.store, &p, &q)?;
    let count = |f: &dyn Fn(&TaskState) -> bool| st.iter().filter(|s| f(&s.state)).count();
    let totals = serde_json::json!({
        "tasks": st.len(),
        "done": count(&|s| matches!(s, TaskState::Done)),
        "running": count(&|s| matches!(s, TaskState::Running)),
        "started": count(&|s| matches!(s, TaskState::Started)),
        "pending": count(&|s| matches!(s, TaskState::Pending)),
        "failed": count(&|s| matches!(s, TaskState::Failed { .. })),
        "remaining": count(&|s| matches!(s, TaskState::Remaining)),
        "fields": p.fields.len(),
        "fields_done": st.iter().map(|s| s.fields_done).sum::<usize>(),
        "queue": q.is_some(),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({"tasks": st, "totals": totals}))?);
        return Ok(());
    }
    for s in &st {
        let what = match &s.state {
            TaskState::Done => "done".to_string(),
            TaskState::Running => "running".to_string(),
            // Without a queue to ask, a task that started and did not finish is "started".
            TaskState::Started if q.is_none() => "started".to_string(),
            TaskState::Started => "started (not in the queue)".to_string(),
            TaskState::Pending => "pending".to_string(),
            TaskState::Remaining => "remaining".to_string(),
            TaskState::Failed { reason, log } => match log {
                Some(l) => format!("failed: {reason} (log: {l})"),
                None => format!("failed: {reason}"),
            },
        };
        println!(
            "task {:>4}  {}/{} fields  {} start(s)  {what}",
            s.task,
            s.fields_done,
            s.fields.len(),
            s.starts
        );
    }
    println!(
        "{} tasks: {} done, {} running, {} started, {} pending, {} failed, {} remaining",
        totals["tasks"], totals["done"], totals["running"], totals["started"], totals["pending"], totals["failed"], totals["remaining"]
    );
    Ok(())
}

/// Starts `qobm cluster run-task --task T` with its output appended to the task's log.
fn spawn_task(store: &Path, task: usize) -> anyhow::Result<Child> {
    let log = state::log_path(store, task);
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("opening {}", log.display()))?;
    let f2 = f.try_clone().with_context(|| log.display().to_string())?;
    let exe = std::env::current_exe().context("the path of the qobm binary")?;
    Command::new(exe)
        .args(["-q", "cluster", "run-task", "--store"])
        .arg(store)
        .args(["--task", &task.to_string()])
        .stdin(Stdio::null())
        .stdout(f)
        .stderr(f2)
        .spawn()
        .with_context(|| format!("starting task {task}"))
}

fn run_local(a: RunLocalArgs, g: &crate::Global) -> anyhow::Result<()> {
    let p = read_plan(&a.store)?;
    if a.jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    let n = p.tasks.len();
    g.job.start("tasks", n as u64);
    let mut next = 0;
    let mut running: Vec<(usize, Child)> = Vec::new();
    let mut failed: Vec<usize> = Vec::new();
    while next < n || !running.is_empty() {
        if g.job.check().is_err() {
            for (t, c) in &mut running {
                // SIGTERM: the task records "failed: cancelled" and leaves its journal.
                // SAFETY: kill(2) on a child's pid, which we have not reaped yet.
                unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
                let _ = c.wait();
                tracing::warn!(task = *t, "stopped");
            }
            bail!("cancelled: {} of {n} tasks not finished; run-local again resumes", n - next + running.len());
        }
        while running.len() < a.jobs && next < n {
            running.push((next, spawn_task(&a.store, next)?));
            next += 1;
        }
        let mut i = 0;
        while i < running.len() {
            match running[i].1.try_wait().context("waiting for a task")? {
                Some(st) => {
                    let (t, _) = running.swap_remove(i);
                    if !st.success() {
                        let why = state::last_error_line(&state::log_path(&a.store, t)).unwrap_or_default();
                        tracing::error!(task = t, status = %st, "{why}");
                        failed.push(t);
                    }
                    g.job.inc(1);
                }
                None => i += 1,
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    g.job.finish();
    failed.sort_unstable();
    if !failed.is_empty() {
        bail!(
            "{} of {n} tasks failed: {:?} (see {}/logs/task-N.out; run-local again resumes them)",
            failed.len(),
            failed,
            a.store.display()
        );
    }
    if !g.quiet {
        println!("{n} tasks done");
        let _ = std::io::stdout().flush();
    }
    Ok(())
}
