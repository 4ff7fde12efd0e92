//! Ctrl-C cancels a running script (exit 130, "cancelled"); -q silences logs, -v adds more.

mod common;
use common::*;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn sigint_cancels_a_running_script() {
    let tmp = tempfile::tempdir().unwrap();
    let s = script(
        tmp.path(),
        "spin.rhai",
        "print(\"started\");\nlet i = 0;\nloop { i += 1; }\n",
    );
    let mut child = Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(["run", &s])
        .env("RUST_LOG", "error")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // wait until the script runs (it prints first), then send SIGINT as Ctrl-C would
    let mut out = child.stdout.take().unwrap();
    let mut buf = [0u8; 8];
    std::io::Read::read_exact(&mut out, &mut buf).unwrap();
    assert_eq!(&buf, b"started\n");
    let t0 = Instant::now();
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let o = child.wait_with_output().unwrap();
    assert!(t0.elapsed() < Duration::from_secs(20));
    assert_eq!(
        o.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains(&format!("{s}:3:")) && e.contains("cancelled"),
        "{e}"
    );
}

#[test]
fn quiet_and_verbose_change_the_log_level() {
    let tmp = tempfile::tempdir().unwrap();
    let s = script(
        tmp.path(),
        "ok.rhai",
        "let g = grid([2, 2, 2], [1.0, 1.0, 1.0]);\ndebug(\"a debug line\");\n",
    );
    let run = |flags: &[&str]| {
        let mut args: Vec<&str> = flags.to_vec();
        args.extend(["run", &s]);
        Command::new(env!("CARGO_BIN_EXE_qobm"))
            .args(&args)
            .env_remove("RUST_LOG")
            .output()
            .unwrap()
    };
    let normal = run(&[]);
    assert_eq!(code(&normal), 0);
    assert!(stderr(&normal).contains("running"), "{}", stderr(&normal));
    assert!(!stderr(&normal).contains("a debug line"));
    let quiet = run(&["-q"]);
    assert_eq!(code(&quiet), 0);
    assert_eq!(stderr(&quiet), "");
    let verbose = run(&["-v"]);
    assert!(
        stderr(&verbose).contains("a debug line"),
        "{}",
        stderr(&verbose)
    );
    assert!(stdout(&verbose).is_empty(), "logs must go to stderr");
}
