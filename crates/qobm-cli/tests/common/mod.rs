//! Helpers shared by the CLI tests: run the built `qobm` binary.

#![allow(dead_code)]

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root (two levels above this crate).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Runs `qobm args...` with logs at error level, returns the output.
pub fn qobm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(args)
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

/// Writes a script file into `dir` and returns its path as a string.
pub fn script(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// Starts `qobm emulate <args>` and returns it with the port it printed.
pub fn emulate(args: &[&str]) -> (std::process::Child, String) {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_qobm"))
        .arg("emulate")
        .args(args)
        .env("RUST_LOG", "error")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line.trim().to_string();
    assert!(port.starts_with("/dev/"), "first line: {line:?}");
    (child, port)
}

/// Relative L2 difference of `a` from `b` over the volume less `border` voxels laterally.
pub fn rel_l2(a: ndarray::ArrayView3<f32>, b: ndarray::ArrayView3<f32>, border: usize) -> f64 {
    let (_, ny, nx) = a.dim();
    let r = ndarray::s![.., border..ny - border, border..nx - border];
    let (mut num, mut den) = (0f64, 0f64);
    ndarray::Zip::from(a.slice(r))
        .and(b.slice(r))
        .for_each(|&x, &y| {
            num += ((x - y) as f64).powi(2);
            den += (y as f64).powi(2);
        });
    (num / den).sqrt()
}
