//! Unattended runs are bounded: `qobm run --max-ops N` stops an endless loop after N
//! operations, `--timeout SECONDS` stops a loop and a long primitive (the reference
//! otf3d on a large lateral grid) within a second of the limit — both
//! exit 124. SIGINT and SIGTERM cancel a running primitive: exit 130, nothing written
//! under the output's final name. `qobm watch` passes the limits on to its runs.

mod common;
use common::*;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// An endless loop printing its counter every 1000 iterations.
const SPIN: &str = "let i = 0;\nloop {\n  i += 1;\n  if i % 1000 == 0 { print(i); }\n}\n";

/// The reference 3D OTF on a 16×768×768 grid, then a save that must never happen. It
/// runs about 12 s in the test profile on a 2-core machine: ten times the limits and
/// signal delays below, so a faster machine still cannot finish it inside them (the
/// 8×384×384 grid this had took 1.4 s here and finished inside a 1 s limit on CI).
const LONG: &str = r#"let g = grid([16, 768, 768], [0.2, 0.1, 0.1]);
let o = optics(#{ wavelength_um: 0.72, n0: 1.40, na: 0.7 });
let s = source_lobe(g, o, #{ centre_na: 0.4, width_na: 0.3 });
print("started");
let t = otf3d(g, o, pair(s, 0.0), #{ cache: false, method: "reference" });
save(sphere(g, #{ radius_um: 1.0, dn: 0.01 }), OUT + "/never.tif");
print("finished");
"#;

/// A Monte Carlo source asked for a precision it cannot reach quickly (minutes of photon
/// transport), uncached, then a save that must never happen.
const LONG_MC: &str = r#"let g = grid([1, 64, 64], [1.0, 0.1, 0.1]);
let o = optics(#{ wavelength_um: 0.72, n0: 1.40, na: 0.7 });
print("started");
let s = mc_source(g, o, #{ cache: false, target_rel_err: 1e-6, max_photons: 100000000000 });
save_source(s, OUT + "/never.tif");
print("finished");
"#;

fn last_count(stdout: &str) -> u64 {
    stdout
        .lines()
        .rev()
        .find_map(|l| l.trim().parse().ok())
        .unwrap_or(0)
}

#[test]
fn max_ops_stops_an_endless_loop_at_the_bound() {
    let tmp = tempfile::tempdir().unwrap();
    let s = script(tmp.path(), "spin.rhai", SPIN);
    let run = |n: u64| {
        let o = qobm(&["run", &s, "--max-ops", &n.to_string()]);
        assert_eq!(code(&o), 124, "{}", stderr(&o));
        assert!(stderr(&o).contains("--max-ops"), "{}", stderr(&o));
        assert!(
            stderr(&o).contains(&format!("{s}:")),
            "names the script line"
        );
        last_count(&stdout(&o))
    };
    let (a, b) = (run(200_000), run(400_000));
    assert!(a >= 1000, "the loop ran: reached {a}");
    // twice the operations, twice the iterations: the bound is what stopped it
    let ratio = b as f64 / a as f64;
    assert!((1.8..2.2).contains(&ratio), "{a} then {b} iterations");
    assert_eq!(
        code(&qobm(&["run", &s, "--max-ops", "0"])),
        2,
        "0 is a usage error"
    );
}

fn elapsed_of(args: &[&str]) -> (std::process::Output, Duration) {
    let t0 = Instant::now();
    let o = qobm(args);
    (o, t0.elapsed())
}

#[test]
fn timeout_stops_a_loop_and_a_long_primitive_within_a_second() {
    let tmp = tempfile::tempdir().unwrap();
    let spin = script(tmp.path(), "spin.rhai", SPIN);
    let (o, t) = elapsed_of(&["run", &spin, "--timeout", "1.5"]);
    assert_eq!(code(&o), 124, "{}", stderr(&o));
    assert!(stderr(&o).contains("--timeout"), "{}", stderr(&o));
    assert!(
        t >= Duration::from_millis(1500) && t < Duration::from_millis(2500),
        "loop stopped after {t:?}"
    );
    assert!(last_count(&stdout(&o)) > 0);

    let long = script(tmp.path(), "long.rhai", LONG);
    let out = tmp.path().display().to_string();
    let (o, t) = elapsed_of(&[
        "run",
        &long,
        "--set",
        &format!("OUT={out}"),
        "--timeout",
        "1",
    ]);
    assert_eq!(code(&o), 124, "{}", stderr(&o));
    assert!(
        t < Duration::from_secs(2),
        "primitive cancelled after {t:?}"
    );
    assert!(stdout(&o).contains("started") && !stdout(&o).contains("finished"));
    assert!(
        stderr(&o).contains("long.rhai:5:"),
        "the otf3d line: {}",
        stderr(&o)
    );
    assert!(!tmp.path().join("never.tif").exists());

    // Monte Carlo photon transport checks the job between batches, not per round.
    let mc = script(tmp.path(), "mc.rhai", LONG_MC);
    let (o, t) = elapsed_of(&["run", &mc, "--set", &format!("OUT={out}"), "--timeout", "1"]);
    assert_eq!(code(&o), 124, "{}", stderr(&o));
    assert!(
        t < Duration::from_secs(2),
        "mc_source cancelled after {t:?}"
    );
    assert!(stdout(&o).contains("started") && !stdout(&o).contains("finished"));
    assert!(!tmp.path().join("never.tif").exists());
}

fn spawn_until_started(args: &[&str]) -> (Child, Instant) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(args)
        .env("RUST_LOG", "error")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line, "started\n");
    (child, Instant::now())
}

fn signal(child: &Child, sig: &str) {
    let st = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
}

#[test]
fn sigint_and_sigterm_cancel_a_running_primitive_with_exit_130() {
    let tmp = tempfile::tempdir().unwrap();
    let long = script(tmp.path(), "long.rhai", LONG);
    let set = format!("OUT={}", tmp.path().display());
    for sig in ["-INT", "-TERM"] {
        let (child, t0) = spawn_until_started(&["run", &long, "--set", &set]);
        std::thread::sleep(Duration::from_millis(200)); // inside otf3d by now
        signal(&child, sig);
        let o = child.wait_with_output().unwrap();
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "{sig}: {:?}",
            t0.elapsed()
        );
        assert_eq!(o.status.code(), Some(130), "{sig}: {}", stderr(&o));
        assert!(stderr(&o).contains("cancelled"), "{}", stderr(&o));
    }
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !n.ends_with(".rhai"))
        .collect();
    assert!(left.is_empty(), "nothing written: {left:?}");
}

#[test]
fn a_failure_is_exit_1_not_130() {
    let tmp = tempfile::tempdir().unwrap();
    let s = script(tmp.path(), "bad.rhai", "let x = 1;\nthrow \"broken\";\n");
    let o = qobm(&["run", &s, "--timeout", "30", "--max-ops", "1000000"]);
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("broken"));
    let help = stdout(&qobm(&["run", "--help"]));
    assert!(help.contains("124") && help.contains("130"), "{help}");
}

#[test]
fn watch_passes_the_limits_to_its_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let inbox = tmp.path().join("in");
    let acq = inbox.join("a1");
    std::fs::create_dir_all(&acq).unwrap();
    // the watch waits for a complete acquisition: a manifest and its stacks
    let o = qobm(&[
        "-q",
        "simulate",
        "--scene",
        "weak-bead",
        "--out",
        &acq.display().to_string(),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let protocol = script(tmp.path(), "spin.rhai", SPIN);
    let out = tmp.path().join("out");
    let o = qobm(&[
        "watch",
        &inbox.display().to_string(),
        "--out",
        &out.display().to_string(),
        "--protocol",
        &protocol,
        "--once",
        "--settle",
        "0",
        "--max-ops",
        "5000",
    ]);
    assert_eq!(code(&o), 1, "the run fails: {}", stderr(&o));
    let log = std::fs::read_to_string(out.join("a1").join("run.log")).unwrap();
    assert!(log.contains("--max-ops"), "{log}");
    let journal = std::fs::read_to_string(out.join("journal.jsonl")).unwrap();
    assert!(journal.contains("failed"), "{journal}");
}
