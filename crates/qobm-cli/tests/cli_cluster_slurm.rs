//! `qobm cluster` on a real Slurm cluster (`.ci/slurm-up` starts a one-node one): the 3 × 2
//! mosaic planned and submitted as a job array of three tasks; one task `scancel`led once
//! its journal holds a block and requeued (`scontrol requeue`); the store then equals a
//! `run-local` of the same plan bit for bit, every field was completed once, the requeued
//! task reused what it had verified, and `status` reports six fields done.
//!
//! Without a running cluster the test starts one with `.ci/slurm-up` (as root) and stops it
//! at the end; when it cannot, it fails saying why (it never skips).

mod cli_cluster_util;

use std::process::Command;
use std::time::{Duration, Instant};

use cli_cluster_util::*;
use qobm_cluster::state::Event;

fn run(cmd: &str, args: &[&str]) -> (bool, String) {
    match Command::new(cmd).args(args).output() {
        Ok(o) => (
            o.status.success(),
            format!(
                "{}{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            ),
        ),
        Err(e) => (false, format!("cannot run {cmd}: {e}")),
    }
}

/// Whether a Slurm controller answers with a usable node and sbatch is on PATH.
fn slurm_usable() -> Result<(), String> {
    let (ok, out) = run("sinfo", &["-h", "-o", "%T"]);
    if !ok {
        return Err(format!("sinfo: {out}"));
    }
    if !out
        .lines()
        .any(|l| ["idle", "mix", "alloc"].iter().any(|s| l.starts_with(s)))
    {
        return Err(format!("no usable node: sinfo says {out:?}"));
    }
    if !run("sbatch", &["--version"]).0 {
        return Err("no sbatch on PATH".into());
    }
    Ok(())
}

/// Stops the cluster this test started (`.ci/slurm-down`) when dropped; a cluster that was
/// already running is left alone.
struct Cluster {
    started: bool,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if self.started {
            let down = concat!(env!("CARGO_MANIFEST_DIR"), "/../../.ci/slurm-down");
            let _ = Command::new(down).status();
        }
    }
}

/// A running Slurm cluster: the one already up, or a one-node cluster started with
/// `.ci/slurm-up` (which installs Debian's slurm and munge when missing and needs root);
/// panics saying why when neither works.
fn require_slurm() -> Cluster {
    if slurm_usable().is_ok() {
        return Cluster { started: false };
    }
    let up = concat!(env!("CARGO_MANIFEST_DIR"), "/../../.ci/slurm-up");
    let (ok, out) = run(up, &[]);
    let cluster = Cluster { started: true };
    assert!(
        ok,
        "this test needs a Slurm cluster and could not start one with {up} (it must run as \
         root: it installs slurmctld, slurmd, slurm-client and munge and starts a one-node \
         cluster):\n{out}"
    );
    if let Err(e) = slurm_usable() {
        panic!("{up} ran but Slurm is not usable: {e}\n{out}");
    }
    cluster
}

/// The Slurm state of `job_task` (`""` once it left the queue).
fn slurm_state(job_task: &str) -> String {
    run("squeue", &["-h", "-j", job_task, "-o", "%T"])
        .1
        .trim()
        .to_string()
}

#[test]
fn a_job_array_with_a_cancelled_and_requeued_task_equals_run_local() {
    let _cluster = require_slurm();
    let tmp = tempfile::tempdir().unwrap();
    let m = mosaic(tmp.path());
    let s = tmp.path().join("slurm.zarr");
    let out = ok(
        &plan(&m, &s, &["--fields-per-task", "2", "--submit"]),
        "plan --submit",
    );
    let job = out
        .lines()
        .find_map(|l| l.strip_prefix("submitted job "))
        .unwrap_or_else(|| panic!("no job id in {out:?}"))
        .trim()
        .to_string();
    let names = fields(&s);
    let task1: Vec<String> = names[2..4].to_vec();
    wait_for(180, "a journaled block of task 1", || {
        task1.iter().any(|n| journal_blocks(&s, n) >= 1)
            || task1
                .iter()
                .any(|n| qobm_cluster::task::field_path(&s, n).is_dir())
    });
    let jt = format!("{job}_1");
    let (c, o) = run("scancel", &[&jt]);
    assert!(c, "scancel {jt}: {o}");
    wait_for(60, "the cancelled task to leave the queue", || {
        let st = slurm_state(&jt);
        !st.contains("RUNNING") && !st.contains("COMPLETING")
    });
    let before = field_states(&s, &task1);
    let n1 = events(&s, 1).len();
    let (c, o) = run("scontrol", &["requeue", &jt]);
    assert!(c, "scontrol requeue {jt}: {o}");
    // Slurm makes a requeued job eligible only after a delay (its begin time, about two
    // minutes on). Release it now so the test stays quick.
    let (c, o) = run(
        "scontrol",
        &["update", &format!("JobId={jt}"), "StartTime=now"],
    );
    assert!(c, "scontrol update {jt} StartTime=now: {o}");

    let t0 = Instant::now();
    loop {
        let done: Vec<bool> = (0..3)
            .map(|t| matches!(events(&s, t).last(), Some(Event::Done { .. })))
            .collect();
        // The requeued task must have started again (its first run ended cancelled).
        if done.iter().all(|&d| d) && events(&s, 1).len() > n1 {
            break;
        }
        if t0.elapsed() > Duration::from_secs(300) {
            let st = q(&["cluster", "status", &s.display().to_string()]);
            panic!(
                "timed out after 300 s; tasks done {done:?}\nstatus:\n{}\nsqueue:\n{}",
                String::from_utf8_lossy(&st.stdout),
                run("squeue", &["-r"]).1
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }

    // The requeued task reused every block it had verified and redid no field.
    let ev1 = events(&s, 1);
    let restart = &ev1[n1..];
    assert!(
        matches!(restart.first(), Some(Event::Started { slurm_restart_count: Some(r), .. }) if *r >= 1),
        "{restart:?}"
    );
    assert_restart_reused(restart, &before);
    // Every task finished once; every field was reconstructed once.
    for t in 0..3 {
        let ev = events(&s, t);
        assert_eq!(
            ev.iter()
                .filter(|e| matches!(e, Event::Done { .. }))
                .count(),
            1,
            "task {t}: {ev:?}"
        );
    }
    for n in &names {
        let times: usize = (0..3)
            .flat_map(|t| events(&s, t))
            .filter(|e| matches!(e, Event::FieldDone { field, .. } if field == n))
            .count();
        assert_eq!(times, 1, "{n} completed {times} times");
    }
    let st: serde_json::Value = serde_json::from_str(&ok(
        &q(&["cluster", "status", &s.display().to_string(), "--json"]),
        "status",
    ))
    .unwrap();
    assert_eq!(st["totals"]["done"], 3, "{st}");
    assert_eq!(st["totals"]["fields_done"], 6, "{st}");

    // The same plan on this machine gives the same store.
    let l = tmp.path().join("local.zarr");
    ok(&plan(&m, &l, &["--fields-per-task", "2"]), "plan local");
    ok(
        &q(&[
            "-q",
            "cluster",
            "run-local",
            &l.display().to_string(),
            "--jobs",
            "2",
        ]),
        "run-local",
    );
    assert_same_fields(&s, &l);
}
