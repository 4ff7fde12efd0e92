//! `qobm watch` end to end: real file-system events, real child processes, real SIGKILL.
//! Acquisitions are tiny simulated ones (8 × 32 × 32, 4 LEDs) copied with a varied n0; one
//! arrives as the LabVIEW rig writes it (a folder of `.bin` frames, no manifest) and is
//! imported by the same watcher (`--import labview-bin`): a lab keeps one watcher, one
//! journal and one output folder for its rig's raw folders and qobm's own acquisitions,
//! which always carry a manifest (written first, `complete = false`) and so are never
//! mistaken for a raw folder.

mod common;
mod labview;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::qobm;
use serde_json::Value;

const SETTLE: &str = "0.3";

fn qobm_bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_qobm"));
    c.env("RUST_LOG", "info").env_remove("RAYON_NUM_THREADS");
    c
}

/// A simulated acquisition folder `dir/template` (8 × 32 × 32, first Born, camera noise).
fn template(dir: &Path) -> PathBuf {
    labview::simulated(dir, "template", [8, 32, 32], 1.0)
}

/// Copies the template to `in_dir/name` like an acquiring program: stacks first, then
/// the manifest (n0 varied by `k`) written under a temporary name and renamed.
fn drop_acq(template: &Path, in_dir: &Path, name: &str, k: usize) -> PathBuf {
    let d = in_dir.join(name);
    std::fs::create_dir_all(&d).unwrap();
    for e in std::fs::read_dir(template).unwrap() {
        let e = e.unwrap();
        if e.file_name() != "acquisition.toml" {
            std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
        }
    }
    write_manifest(template, &d, k, true);
    d
}

fn write_manifest(template: &Path, d: &Path, k: usize, complete: bool) {
    let text = std::fs::read_to_string(template.join("acquisition.toml")).unwrap();
    let text = text
        .replace("n0 = 1.4\n", &format!("n0 = {}\n", 1.4 + 0.001 * k as f64))
        .replace("complete = true", &format!("complete = {complete}"));
    qobm_core::atomic::write_bytes(&d.join("acquisition.toml"), text.as_bytes()).unwrap();
}

fn journal(out: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(out.join("journal.jsonl")).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Records of `acq` in `state`.
fn records<'a>(j: &'a [Value], acq: &str, state: &str) -> Vec<&'a Value> {
    j.iter()
        .filter(|r| r["acquisition"] == acq && r["state"] == state)
        .collect()
}

/// Waits until every name in `done` has a done record and every name in `failed` a
/// failed one.
fn wait_for(out: &Path, done: &[String], failed: &[&str], timeout: Duration) -> Vec<Value> {
    let t = Instant::now();
    loop {
        let j = journal(out);
        let ok = done.iter().all(|a| !records(&j, a, "done").is_empty())
            && failed.iter().all(|a| !records(&j, a, "failed").is_empty());
        if ok {
            return j;
        }
        if t.elapsed() > timeout {
            panic!(
                "timed out; journal:\n{}\nwatch.log:\n{}",
                std::fs::read_to_string(out.join("journal.jsonl")).unwrap_or_default(),
                std::fs::read_to_string(out.join("watch.log")).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// `qobm watch IN --out OUT --settle SETTLE`.
fn watch_cmd(in_dir: &Path, out: &Path, settle: &str) -> Command {
    let mut c = qobm_bin();
    c.arg("watch")
        .arg(in_dir)
        .arg("--out")
        .arg(out)
        .args(["--settle", settle]);
    c
}

fn start_watch(in_dir: &Path, out: &Path, extra: &[&str]) -> Child {
    watch_cmd(in_dir, out, SETTLE)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn sigterm(child: &Child) {
    let st = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
}

/// No temporary names anywhere under `dir`.
fn assert_no_debris(dir: &Path) {
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        assert!(
            !qobm_core::atomic::is_temp_name(&name),
            "debris {}",
            e.path().display()
        );
        if e.path().is_dir() {
            assert_no_debris(&e.path());
        }
    }
}

/// Drops 20 acquisitions (3 corrupt, one written slowly, one as LabVIEW frames) at varied times, SIGKILLs the
/// watcher midway, restarts it, and checks every acquisition is processed exactly once.
fn scenario(extra: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let (in_dir, out) = (tmp.path().join("in"), tmp.path().join("out"));
    std::fs::create_dir_all(&in_dir).unwrap();
    let t = template(tmp.path());
    // the rig's optics for the importer, as a lab keeps them (matched immersion: the
    // stage step is the focal step)
    let lab = tmp.path().join("lab_optics.toml");
    std::fs::write(
        &lab,
        "[optics]\nwavelength_um = 0.72\nn0 = 1.4\nna = 0.7\nn_immersion = 1.4\n[grid]\ndx_um = 0.2\n",
    )
    .unwrap();
    let import_args = [
        "--import".to_string(),
        "labview-bin".to_string(),
        format!("--import-arg=--optics={}", lab.display()),
        "--import-arg=--width=32".to_string(),
        "--import-arg=--height=32".to_string(),
    ];
    let mut args: Vec<&str> = extra.to_vec();
    args.extend(import_args.iter().map(String::as_str));
    let extra = &args[..];
    let good: Vec<String> = (0..15).map(|k| format!("acq{k:02}")).collect();
    // present before the start (catch-up)
    for (k, n) in good.iter().enumerate().take(3) {
        drop_acq(&t, &in_dir, n, k);
    }
    let mut w = start_watch(&in_dir, &out, extra);
    // corrupt ones, made in a staging folder and renamed in whole: a truncated stack, a
    // missing stack, a manifest without optics.na
    let stage = tmp.path().join("stage");
    let d = drop_acq(&t, &stage, "bad_truncated", 20);
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(d.join("led_b.tif"))
        .unwrap();
    f.set_len(5000).unwrap();
    let d = drop_acq(&t, &stage, "bad_missing", 21);
    std::fs::remove_file(d.join("led_c.tif")).unwrap();
    let d = drop_acq(&t, &stage, "bad_manifest", 22);
    let m = std::fs::read_to_string(d.join("acquisition.toml")).unwrap();
    std::fs::write(d.join("acquisition.toml"), m.replace("na = 0.7\n", "")).unwrap();
    for n in ["bad_truncated", "bad_missing", "bad_manifest"] {
        std::fs::rename(stage.join(n), in_dir.join(n)).unwrap();
    }
    // the LabVIEW rig writes its frames one by one into a new folder
    labview::write_acq(
        &t,
        &in_dir.join("lv01"),
        "lv01",
        labview::Naming::ClockQ,
        true,
        50.0,
        0.5,
    );
    for (k, n) in good.iter().enumerate().skip(3).take(4) {
        drop_acq(&t, &in_dir, n, k);
        std::thread::sleep(Duration::from_millis(150));
    }
    // kill -9 once a few are done (others queued or running)
    wait_for(&out, &good[..3], &[], Duration::from_secs(120));
    w.kill().unwrap();
    w.wait().unwrap();
    // the slow one: complete = false, stacks one by one, then the complete manifest
    let slow = in_dir.join("slow");
    std::fs::create_dir_all(&slow).unwrap();
    write_manifest(&t, &slow, 30, false);
    let mut w = start_watch(&in_dir, &out, extra);
    for s in [
        "led_a.tif",
        "led_b.tif",
        "led_c.tif",
        "led_d.tif",
        "source.tif",
    ] {
        std::fs::copy(t.join(s), slow.join(s)).unwrap();
        std::thread::sleep(Duration::from_millis(250));
    }
    write_manifest(&t, &slow, 30, true);
    for (k, n) in good.iter().enumerate().skip(7) {
        drop_acq(&t, &in_dir, n, k);
        std::thread::sleep(Duration::from_millis(100 * (k as u64 % 3)));
    }
    let mut all_good = good.clone();
    all_good.push("slow".into());
    all_good.push("lv01".into());
    let bad = ["bad_truncated", "bad_missing", "bad_manifest"];
    let j = wait_for(&out, &all_good, &bad, Duration::from_secs(120));
    assert!(
        w.try_wait().unwrap().is_none(),
        "the watcher must still be running"
    );

    for a in &all_good {
        let done = records(&j, a, "done");
        assert_eq!(done.len(), 1, "{a}: exactly one done: {done:?}");
        assert!(records(&j, a, "failed").is_empty(), "{a} failed: {j:?}");
        let dir = out.join(a);
        let want = qobm_script::watch::ready::tree_sha256(&dir, &["watch.json"]).unwrap();
        assert_eq!(
            done[0]["outputs_sha256"],
            want.as_str(),
            "{a}: outputs hash"
        );
        for f in ["dn.tif", "ri.tif", "provenance.json", "run.log"] {
            assert!(dir.join(f).is_file(), "{a}: {f} missing");
        }
        assert!(!dir.join("error.txt").exists());
    }
    for (a, why) in [
        ("bad_truncated", "past the end of the file"),
        ("bad_missing", "led_c.tif"),
        ("bad_manifest", "optics.na"),
    ] {
        let f = records(&j, a, "failed");
        assert_eq!(f.len(), 1, "{a}: {f:?}");
        let e = f[0]["error"].as_str().unwrap();
        assert!(e.contains(why), "{a}: {e}");
        let txt = std::fs::read_to_string(out.join(a).join("error.txt")).unwrap();
        assert!(txt.contains(why), "{a}: {txt}");
        assert!(records(&j, a, "done").is_empty());
        assert!(!out.join(a).join("dn.tif").exists(), "{a}: no half result");
    }
    // every record well formed; attempts count per version
    let mut attempts: BTreeMap<(String, String), u64> = BTreeMap::new();
    for r in &j {
        assert!(r["time"].as_str().unwrap().ends_with('Z'));
        assert_eq!(r["inputs_sha256"].as_str().unwrap().len(), 64);
        let k = (r["acquisition"].to_string(), r["inputs_sha256"].to_string());
        let a = r["attempt"].as_u64().unwrap();
        assert!(a >= *attempts.get(&k).unwrap_or(&1));
        attempts.insert(k, a);
    }

    // the watch result equals a run of the protocol by hand
    let by_hand = tmp.path().join("by_hand");
    let proto = common::repo_root().join("protocols/watch_reconstruct.rhai");
    let o = qobm(&[
        "run",
        proto.to_str().unwrap(),
        "--set",
        &format!("ACQ={}", in_dir.join("acq05").display()),
        "--set",
        &format!("OUT={}", by_hand.display()),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let a = std::fs::read(out.join("acq05/dn.tif")).unwrap();
    assert_eq!(
        a,
        std::fs::read(by_hand.join("dn.tif")).unwrap(),
        "dn.tif differs from a manual run"
    );

    // the imported one: what the import said is kept, and the result equals an import and
    // a run by hand
    let imported = std::fs::read_to_string(out.join("lv01/imported_acquisition.toml")).unwrap();
    assert!(imported.contains("labview-bin"), "{imported}");
    let by_hand_acq = tmp.path().join("lv01_by_hand");
    let o = qobm(&[
        "import",
        "labview-bin",
        in_dir.join("lv01").to_str().unwrap(),
        "--out",
        by_hand_acq.to_str().unwrap(),
        "--optics",
        lab.to_str().unwrap(),
        "--width",
        "32",
        "--height",
        "32",
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let by_hand_lv = tmp.path().join("lv01_by_hand_out");
    let o = qobm(&[
        "run",
        proto.to_str().unwrap(),
        "--set",
        &format!("ACQ={}", by_hand_acq.display()),
        "--set",
        &format!("OUT={}", by_hand_lv.display()),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert_eq!(
        std::fs::read(out.join("lv01/dn.tif")).unwrap(),
        std::fs::read(by_hand_lv.join("dn.tif")).unwrap(),
        "lv01: dn.tif differs from an import and a run by hand"
    );
    assert!(
        !std::fs::read_dir(&out).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with(".tmp-import")),
        "no staging folder left"
    );

    sigterm(&w);
    let st = w.wait().unwrap();
    assert_eq!(st.code(), Some(0), "clean exit on SIGTERM");
    assert_no_debris(&out);
    assert_no_debris(&in_dir);
}

#[test]
fn watch_with_events_survives_sigkill_and_processes_each_acquisition_once() {
    scenario(&["--jobs", "2"]);
}

#[test]
fn watch_by_polling_survives_sigkill_and_processes_each_acquisition_once() {
    scenario(&["--poll", "0.3"]);
}

fn once(in_dir: &Path, out: &Path) -> std::process::Output {
    watch_cmd(in_dir, out, "0.1")
        .arg("--once")
        .output()
        .unwrap()
}

#[test]
fn torn_journal_line_is_ignored_and_nothing_done_is_redone() {
    let tmp = tempfile::tempdir().unwrap();
    let (in_dir, out) = (tmp.path().join("in"), tmp.path().join("out"));
    let t = template(tmp.path());
    drop_acq(&t, &in_dir, "a", 0);
    assert!(once(&in_dir, &out).status.success());
    // a crash mid-write: half a record, no newline
    let mut text = std::fs::read_to_string(out.join("journal.jsonl")).unwrap();
    text.push_str(r#"{"acquisition":"a","state":"runn"#);
    std::fs::write(out.join("journal.jsonl"), &text).unwrap();
    drop_acq(&t, &in_dir, "b", 1);
    let o = once(&in_dir, &out);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(
        common::stderr(&o).contains("torn"),
        "{}",
        common::stderr(&o)
    );
    let after = std::fs::read_to_string(out.join("journal.jsonl")).unwrap();
    assert!(after.starts_with(&text), "append-only");
    let lines: Vec<&str> = after.lines().collect();
    let torn = lines
        .iter()
        .filter(|l| serde_json::from_str::<Value>(l).is_err())
        .count();
    assert_eq!(torn, 1, "only the fragment is unreadable:\n{after}");
    let j = journal(&out);
    assert_eq!(records(&j, "a", "done").len(), 1);
    assert_eq!(records(&j, "b", "done").len(), 1);
    // and again: the fragment, now in the middle, is still tolerated
    assert!(once(&in_dir, &out).status.success());
    assert_eq!(journal(&out).len(), j.len(), "nothing new to do");
}

#[test]
fn changed_inputs_are_processed_again_as_a_new_version() {
    let tmp = tempfile::tempdir().unwrap();
    let (in_dir, out) = (tmp.path().join("in"), tmp.path().join("out"));
    let t = template(tmp.path());
    let d = drop_acq(&t, &in_dir, "a", 0);
    assert!(once(&in_dir, &out).status.success());
    let v1 = journal(&out);
    let h1 = records(&v1, "a", "done")[0]["inputs_sha256"]
        .as_str()
        .unwrap()
        .to_string();
    let dn1 = std::fs::read(out.join("a/dn.tif")).unwrap();
    write_manifest(&t, &d, 40, true);
    assert!(once(&in_dir, &out).status.success());
    let j = journal(&out);
    let done = records(&j, "a", "done");
    assert_eq!(done.len(), 2);
    let h2 = done[1]["inputs_sha256"].as_str().unwrap();
    assert_ne!(h1, h2, "a new version");
    // the old version's outputs moved aside, intact
    let aside = out.join(format!("a.old-{}-a1", &h1[..12]));
    assert_eq!(std::fs::read(aside.join("dn.tif")).unwrap(), dn1);
    let w: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("a/watch.json")).unwrap()).unwrap();
    assert_eq!(w["inputs_sha256"], h2);
    // unchanged since: nothing more
    assert!(once(&in_dir, &out).status.success());
    assert_eq!(journal(&out).len(), j.len());
}

#[test]
fn a_failing_or_killed_protocol_run_fails_only_its_acquisition() {
    let tmp = tempfile::tempdir().unwrap();
    let (in_dir, out) = (tmp.path().join("in"), tmp.path().join("out"));
    let t = template(tmp.path());
    let proto = common::script(
        tmp.path(),
        "p.rhai",
        r#"let v = zeros(grid([2, 4, 4], [1.0, 1.0, 1.0]));
if ACQ.ends_with("nan") { v = scale(v, sqrt(-1.0)); }
if ACQ.ends_with("throw") { throw "bad parameter in the protocol"; }
if ACQ.ends_with("hang") { loop { } }
save(v, `${OUT}/x.tif`);"#,
    );
    for (k, n) in ["ok", "nan", "throw", "hang"].iter().enumerate() {
        drop_acq(&t, &in_dir, n, k);
    }
    let mut w = watch_cmd(&in_dir, &out, "0.1")
        .args(["--once", "--jobs", "2", "--protocol", &proto])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // the hanging run stands for an abort or an OOM kill: kill it from outside
    let t0 = Instant::now();
    let pid = loop {
        let log = std::fs::read_to_string(out.join("watch.log")).unwrap_or_default();
        if let Some(l) = log.lines().find(|l| l.contains("hang: running")) {
            break l
                .rsplit("pid ")
                .next()
                .unwrap()
                .trim_end_matches(')')
                .to_string();
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "{log}");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(Command::new("kill")
        .args(["-KILL", &pid])
        .status()
        .unwrap()
        .success());
    let st = w.wait().unwrap();
    assert_eq!(st.code(), Some(1), "--once reports failures");
    let j = journal(&out);
    assert_eq!(records(&j, "ok", "done").len(), 1);
    for (a, why) in [
        ("nan", "NaN"),
        ("throw", "bad parameter in the protocol"),
        ("hang", "signal 9"),
    ] {
        let f = records(&j, a, "failed");
        assert_eq!(f.len(), 1, "{a}: {j:?}");
        assert!(
            f[0]["error"].as_str().unwrap().contains(why),
            "{a}: {}",
            f[0]["error"]
        );
        assert!(!out.join(a).join("x.tif").exists(), "{a}: no output kept");
    }
    // --retry-failed re-queues the failures, once per start
    std::fs::remove_dir_all(in_dir.join("hang")).unwrap();
    let o = watch_cmd(&in_dir, &out, "0.1")
        .args(["--once", "--retry-failed", "--protocol", &proto])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", common::stderr(&o));
    let j = journal(&out);
    for a in ["nan", "throw"] {
        let f = records(&j, a, "failed");
        assert_eq!(f.len(), 2, "{a}: {j:?}");
        assert_eq!(f[1]["attempt"], 2);
    }
    assert_eq!(records(&j, "ok", "done").len(), 1, "done is never redone");
    assert_no_debris(&out);
}

#[test]
fn raw_sources_that_cannot_be_imported_fail_with_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let (in_dir, out) = (tmp.path().join("in"), tmp.path().join("out"));
    let t = template(tmp.path());
    use labview::{write_acq, Naming};
    write_acq(&t, &in_dir.join("ok"), "s", Naming::Time, true, 0.0, 0.5);
    let files = write_acq(&t, &in_dir.join("trunc"), "s", Naming::Time, true, 0.0, 0.5);
    std::fs::OpenOptions::new()
        .write(true)
        .open(&files[6])
        .unwrap()
        .set_len(100)
        .unwrap();
    write_acq(&t, &in_dir.join("two"), "s", Naming::Time, true, 0.0, 0.5);
    write_acq(&t, &in_dir.join("two"), "u", Naming::Time, true, 0.0, 0.5);
    let o = watch_cmd(&in_dir, &out, "0.1")
        .args(["--once", "--import", "labview-bin"])
        .args(["--import-arg=--width=32", "--import-arg=--height=32"])
        .args(["--import-arg=--n0=1.4", "--import-arg=--na=0.7"])
        .args([
            "--import-arg=--wavelength-um=0.72",
            "--import-arg=--dx-um=0.2",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", common::stderr(&o));
    let j = journal(&out);
    assert_eq!(records(&j, "ok", "done").len(), 1, "{j:?}");
    let trunc = files[6].file_name().unwrap().to_str().unwrap();
    for (a, why) in [("trunc", trunc), ("two", "IDs: s, u")] {
        let f = records(&j, a, "failed");
        assert_eq!(f.len(), 1, "{a}: {j:?}");
        let e = f[0]["error"].as_str().unwrap();
        assert!(e.contains(why), "{a}: {e}");
    }
    assert!(out.join("ok/imported_acquisition.toml").is_file());
    assert_no_debris(&out);
    let staging = std::fs::read_dir(&out)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with(".tmp")
        })
        .count();
    assert_eq!(staging, 0, "no staging or temporary folder left");
}
