//! Bad input to a protocol through the binary: a missing acquisition, a corrupt stack, a
//! misspelt or mistyped `--set` — each exit code 1 with a message naming what was wrong
//! and where, never a panic, and no output that looks complete.

mod common;
use common::*;

fn protocol() -> std::path::PathBuf {
    repo_root().join("protocols/reconstruct.rhai")
}

fn assert_clean_failure(o: &std::process::Output, what: &str, needles: &[&str]) {
    let e = stderr(o);
    assert_eq!(code(o), 1, "{what}: exit code {:?}\n{e}", o.status.code());
    assert!(!e.contains("panicked"), "{what}: a panic\n{e}");
    for n in needles {
        assert!(e.contains(n), "{what}: stderr does not name {n:?}:\n{e}");
    }
}

#[test]
fn a_missing_acquisition_names_the_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no_such_acq");
    let out = tmp.path().join("out");
    let o = run_script(
        &protocol(),
        &[
            ("acq", missing.display().to_string()),
            ("out", out.display().to_string()),
        ],
    );
    assert_clean_failure(
        &o,
        "missing acquisition",
        &["no_such_acq", "reconstruct.rhai:"],
    );
    assert!(
        !out.join("dn.tif").exists(),
        "dn.tif written for a missing acquisition"
    );
}

#[test]
fn a_corrupt_stack_and_a_bad_set_are_typed_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = tmp.path().join("acq");
    simulate("weak-bead", &acq, &[]);
    let good = acq.display().to_string();
    let out = tmp.path().join("out");

    // a misspelt option and a value of the wrong type, before anything is computed
    for (k, v, needles) in [
        ("tv_itre", "5", &["tv_itre", "tv_iter"][..]),
        ("method", "tvx", &["method", "tikhonov"][..]),
        ("alpha", "lots", &["alpha"][..]),
    ] {
        let o = run_script(
            &protocol(),
            &[
                ("acq", good.clone()),
                ("out", out.display().to_string()),
                (k, v.into()),
            ],
        );
        assert_clean_failure(&o, &format!("--set {k}={v}"), needles);
        assert!(
            !out.join("dn.tif").exists(),
            "--set {k}={v}: dn.tif written"
        );
    }
    let o = qobm(&[
        "-q",
        "run",
        &protocol().display().to_string(),
        "--set",
        "acq",
    ]);
    assert_eq!(
        code(&o),
        2,
        "--set without '=' is a usage error:\n{}",
        stderr(&o)
    );

    // a stack cut in half: the reader's error names the file
    let led = acq.join("led_b.tif");
    let bytes = std::fs::read(&led).unwrap();
    std::fs::write(&led, &bytes[..bytes.len() / 2]).unwrap();
    let o = run_script(
        &protocol(),
        &[("acq", good), ("out", out.display().to_string())],
    );
    assert_clean_failure(&o, "truncated led_b.tif", &["led_b.tif"]);
    assert!(
        !out.join("dn.tif").exists(),
        "dn.tif written from a corrupt stack"
    );
}
