//! `qobm repl` driven as a real process: a script piped in (variables and functions
//! persist, `:help` lists and shows registry entries, errors keep the prompt, `:quit`
//! leaves), Ctrl-C cancels the running entry and the next one runs, and on a terminal
//! (a pseudo-terminal from util-linux `script`) the history lands in the data folder.

mod common;
use common::*;

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `qobm repl` with stdin, stdout and stderr piped.
fn spawn_repl() -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_qobm"))
        .arg("repl")
        .env("RUST_LOG", "error")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn repl(input: &str) -> std::process::Output {
    let mut child = spawn_repl();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

#[test]
fn piped_entries_share_one_session() {
    let o = repl(
        "let g = grid([4, 4, 4], [1.0, 1.0, 1.0]);\ng.len\n:help subtract\nnope(1)\n\
         fn twice(x) {\n  x * 2\n}\ntwice(21)\n:help nosuch\n:help\n:quit\nprint(\"after quit\");\n",
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let (out, err) = (stdout(&o), stderr(&o));
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.first(), Some(&"64"), "{out}");
    assert!(out.contains("subtract(a: Volume, b: Volume"), "{out}");
    assert!(lines.contains(&"42"), "a multi-line function: {out}");
    assert!(
        out.contains("  otf3d ") && out.contains("  deconvolve "),
        "{out}"
    );
    assert!(!out.contains("after quit"));
    assert!(err.contains("repl:1:1: Function not found: nope"), "{err}");
    assert!(err.contains("no primitive named 'nosuch'"), "{err}");
}

#[test]
fn ctrl_c_cancels_the_running_entry_not_the_repl() {
    let mut child = spawn_repl();
    let mut stdin = child.stdin.take().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    stdin
        .write_all(b"let n = 0;\nprint(\"go\"); loop { n += 1; }\n")
        .unwrap();
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    assert_eq!(line, "go\n");
    let t0 = Instant::now();
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    stdin.write_all(b"n > 0\n:quit\n").unwrap();
    drop(stdin);
    line.clear();
    out.read_line(&mut line).unwrap();
    assert_eq!(
        line, "true\n",
        "the session lives on, with the loop's variable"
    );
    let o = child.wait_with_output().unwrap();
    assert!(t0.elapsed() < Duration::from_secs(5));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("cancelled"), "{}", stderr(&o));
}

#[test]
fn on_a_terminal_the_history_goes_to_the_data_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let cmd = format!("{} repl", env!("CARGO_BIN_EXE_qobm"));
    let mut child = Command::new("script")
        .args(["-qec", &cmd, "/dev/null"])
        .env("XDG_DATA_HOME", tmp.path())
        .env("RUST_LOG", "error")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("util-linux `script` (a pseudo-terminal for the repl)");
    let mut stdin = child.stdin.take().unwrap();
    // typed, one line at a time, as a person would (Enter is \r on a terminal)
    for l in ["let a = 6 * 7;", "a", ":quit"] {
        std::thread::sleep(Duration::from_millis(400));
        stdin.write_all(format!("{l}\r").as_bytes()).unwrap();
        stdin.flush().unwrap();
    }
    std::thread::sleep(Duration::from_millis(400));
    drop(stdin);
    let o = child.wait_with_output().unwrap();
    let out = stdout(&o);
    assert!(out.contains("qobm> "), "a prompt: {out}");
    assert!(out.lines().any(|l| l.trim() == "42"), "{out}");
    let h = std::fs::read_to_string(tmp.path().join("qobm/repl_history")).unwrap();
    let entries: Vec<&str> = h.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(entries, ["let a = 6 * 7;", "a", ":quit"]);
}
