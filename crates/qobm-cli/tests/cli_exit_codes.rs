//! Exit codes 0/1/2, errors with file:line:column, --set values, --version.

mod common;
use common::*;

#[test]
fn version_names_the_commit() {
    let o = qobm(&["--version"]);
    assert_eq!(code(&o), 0);
    let v = stdout(&o);
    // "qobm 0.1.0 (abc1234)" or "(unknown)" outside git
    assert!(
        v.starts_with(&format!("qobm {} (", env!("CARGO_PKG_VERSION"))),
        "{v}"
    );
    let commit = v.trim().rsplit('(').next().unwrap().trim_end_matches(')');
    assert!(
        commit == "unknown" || (commit.len() >= 7 && commit.chars().all(|c| c.is_ascii_hexdigit())),
        "{v}"
    );
}

#[test]
fn usage_errors_exit_2() {
    for args in [
        &["frobnicate"][..],
        &[][..],
        &["run"][..],
        &["run", "x.rhai", "--set", "novalue"][..],
        &["run", "x.rhai", "--bogus"][..],
    ] {
        let o = qobm(args);
        assert_eq!(code(&o), 2, "qobm {args:?}: {}", stderr(&o));
    }
}

#[test]
fn a_failing_script_exits_1_with_file_line_column() {
    let tmp = tempfile::tempdir().unwrap();
    let s = script(tmp.path(), "fails.rhai", "let g = grid([4, 4, 4], [1.0, 1.0, 1.0]);\n\nlet v = sphere(g, #{ radius_um: 1.0, colour: 3 });\n");
    let o = qobm(&["run", &s]);
    assert_eq!(code(&o), 1);
    let e = stderr(&o);
    assert!(
        e.contains(&format!(
            "{s}:3:9: sphere: unknown option 'colour'; accepted options: radius_um, dn, center_um"
        )),
        "{e}"
    );

    let s = script(
        tmp.path(),
        "throws.rhai",
        "let x = 2;\nif x > 1 {\n  throw \"x too big\";\n}\n",
    );
    let o = qobm(&["run", &s]);
    assert_eq!(code(&o), 1);
    assert!(
        stderr(&o).contains(&format!("{s}:3:3: x too big")),
        "{}",
        stderr(&o)
    );

    let o = qobm(&[
        "run",
        &tmp.path().join("missing.rhai").display().to_string(),
    ]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("cannot read script"), "{}", stderr(&o));
}

#[test]
fn set_values_reach_the_script() {
    let tmp = tempfile::tempdir().unwrap();
    let s = script(
        tmp.path(),
        "sets.rhai",
        "if n + 1 != 8 { throw `n=${n}`; }\nif label != \"bead a\" { throw `label=${label}`; }\nif !on { throw \"on\"; }\nprint(`ok ${n} ${alpha * 2.0}`);\n",
    );
    let o = qobm(&[
        "run",
        &s,
        "--set",
        "n=7",
        "--set",
        "label=bead a",
        "--set",
        "on=true",
        "--set",
        "alpha=0.25",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(stdout(&o).trim(), "ok 7 0.5");
    let o = qobm(&[
        "run",
        &s,
        "--set",
        "n=6",
        "--set",
        "label=bead a",
        "--set",
        "on=true",
        "--set",
        "alpha=0.25",
    ]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("n=6"), "{}", stderr(&o));
}

#[test]
fn run_can_write_provenance() {
    let tmp = tempfile::tempdir().unwrap();
    let s = script(
        tmp.path(),
        "p.rhai",
        "let v = zeros(grid([2, 2, 2], [1.0, 1.0, 1.0]));\nnote(\"k\", 3);\n",
    );
    let p = tmp.path().join("prov.json");
    let o = qobm(&[
        "-q",
        "run",
        &s,
        "--set",
        "seed=11",
        "--provenance",
        &p.display().to_string(),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    assert_eq!(j["parameters"]["seed"], serde_json::json!(11));
    assert_eq!(j["parameters"]["k"], serde_json::json!(3));
    assert_eq!(j["script"]["path"], serde_json::json!(s));
    let commit = stdout(&qobm(&["--version"]));
    assert!(
        commit.contains(j["qobm_commit"].as_str().unwrap()),
        "{commit} vs {}",
        j["qobm_commit"]
    );
}

#[test]
fn a_closed_stdout_pipe_ends_the_run_quietly_without_a_panic() {
    use std::io::Read;
    use std::os::unix::process::ExitStatusExt;
    let tmp = tempfile::tempdir().unwrap();
    // 100k lines: far more than a pipe's buffer
    let s = script(
        tmp.path(),
        "many.rhai",
        "for i in 0..100000 { print(i); }\n",
    );
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(["run", &s])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // read one line's worth, then close the pipe as `| head -1` does
    let mut first = [0u8; 64];
    child.stdout.take().unwrap().read_exact(&mut first).unwrap();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let status = child.wait().unwrap();
    assert!(!err.contains("panicked"), "{err}");
    // the next write into the closed pipe raises SIGPIPE
    assert_eq!(status.signal(), Some(libc::SIGPIPE), "{status:?}: {err}");
}
