//! Helpers of the end-to-end tests: find the built `qobm` binary, run it, read its outputs.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root (this crate lives in `<root>/tests`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// The `qobm` binary of the profile this test was built with: the test executable is
/// `target/<profile>/deps/<name>-<hash>`, the binary `target/<profile>/qobm` (built by
/// `cargo test --workspace`, or `cargo build -p qobm-cli` for this crate alone).
pub fn qobm_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable's path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("the test executable sits in target/<profile>/deps");
    let bin = profile_dir.join(format!("qobm{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.is_file(),
        "the qobm binary is not at {}: run `cargo test --workspace` (which builds it) or \
         `cargo build -p qobm-cli` with the same profile before `cargo test -p qobm-e2e`",
        bin.display()
    );
    bin
}

/// The OTF and Monte Carlo cache of this test process (`QOBM_CACHE`): a temporary folder,
/// so runs neither read nor fill the user's cache.
pub fn cache_dir() -> &'static Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir().expect("a temporary cache folder"))
        .path()
}

/// Runs `qobm args...` (logs at error level, one rayon pool size from the machine).
pub fn qobm(args: &[&str]) -> Output {
    Command::new(qobm_bin())
        .args(args)
        .env("QOBM_CACHE", cache_dir())
        .env("RUST_LOG", "error")
        .env_remove("RAYON_NUM_THREADS")
        .output()
        .expect("cannot start the qobm binary")
}

/// Runs `qobm -q run <script> --set k=v ...` from the repository root.
pub fn run_script(script: &Path, sets: &[(&str, String)]) -> Output {
    let mut args = vec!["-q".to_string(), "run".into(), script.display().to_string()];
    for (k, v) in sets {
        args.push("--set".into());
        args.push(format!("{k}={v}"));
    }
    Command::new(qobm_bin())
        .args(&args)
        .current_dir(repo_root())
        .env("QOBM_CACHE", cache_dir())
        .env("RUST_LOG", "error")
        .env_remove("RAYON_NUM_THREADS")
        .output()
        .expect("cannot start the qobm binary")
}

/// Exit code (panics if killed by a signal).
pub fn code(o: &Output) -> i32 {
    o.status.code().expect("qobm was killed by a signal")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts a zero exit code, printing stdout and stderr otherwise.
pub fn ok(o: &Output, what: &str) {
    assert_eq!(
        code(o),
        0,
        "{what} failed\nstdout:\n{}\nstderr:\n{}",
        stdout(o),
        stderr(o)
    );
}

/// `qobm -q simulate --scene <scene> --out <dir> <extra...>`, asserting success.
pub fn simulate(scene: &str, dir: &Path, extra: &[&str]) {
    let d = dir.display().to_string();
    let mut args = vec!["-q", "simulate", "--scene", scene, "--out", &d];
    args.extend_from_slice(extra);
    ok(&qobm(&args), &format!("simulate {scene}"));
}

/// A CSV written by qobm: its header and its columns as numbers.
pub fn read_csv(p: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap_or_default()
        .split(',')
        .map(str::to_string)
        .collect();
    let mut cols = vec![Vec::new(); header.len()];
    for l in lines.filter(|l| !l.trim().is_empty()) {
        for (c, v) in l.split(',').enumerate() {
            let v: f64 = v
                .trim()
                .parse()
                .unwrap_or_else(|_| panic!("{}: not a number {v:?} in {l:?}", p.display()));
            cols[c].push(v);
        }
    }
    (header, cols)
}

/// The column `name` of a CSV.
pub fn csv_column(p: &Path, name: &str) -> Vec<f64> {
    let (h, cols) = read_csv(p);
    let i = h
        .iter()
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("{}: no column {name:?} in {h:?}", p.display()));
    cols[i].clone()
}
