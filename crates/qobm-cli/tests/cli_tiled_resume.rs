//! A tiled `qobm reconstruct` SIGKILLed midway and restarted with `--resume`: the tiles its
//! journal verified are not solved again, and every output — `dn.tif`, `ri.tif`, the
//! previews and `entropy.csv`, which the resumed tiles enter by being read back from the
//! partial output — equals an uninterrupted run's byte for byte.

mod common;
use common::{code, qobm, stderr, stdout};

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn run(args: &[&str]) -> std::process::Output {
    let o = qobm(args);
    assert_eq!(code(&o), 0, "{args:?} failed:\n{}", stderr(&o));
    o
}

/// Journal lines of the partial `dn.tif` in `out` (blocks verified so far, plus a header).
fn journal_lines(out: &Path) -> usize {
    std::fs::read_to_string(out.join(".dn.tif.tmp-partial.journal"))
        .map(|t| t.matches('\n').count())
        .unwrap_or(0)
}

#[test]
fn a_killed_tiled_run_resumes_to_the_same_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let p = |n: &str| tmp.path().join(n).display().to_string();
    let mut script = String::from(
        "let g = grid([8, 512, 512], [0.5, 0.24, 0.24]);\nlet v = sphere(g, #{ radius_um: 2.0, dn: 0.004 });\n",
    );
    for (k, (y, x)) in [(15.4, 15.4), (40.0, 20.0), (90.0, 100.0), (61.0, 75.0)]
        .iter()
        .enumerate()
    {
        script += &format!(
            "v = v + sphere(g, #{{ radius_um: {}, dn: 0.004, center_um: [2.0, {y}, {x}] }});\n",
            1.2 + 0.3 * k as f64
        );
    }
    script += &format!("save(v, \"{}\");\n", p("dn.tif"));
    std::fs::write(tmp.path().join("mk.rhai"), script).unwrap();
    run(&["-q", "run", &p("mk.rhai")]);
    run(&[
        "-q",
        "simulate",
        "--scene",
        &p("dn.tif"),
        "--model",
        "born",
        "--out",
        &p("acq"),
        "--n0",
        "1.4",
    ]);
    let flags = ["--tile", "64,64", "--alpha-rel", "0.05"];
    let acq = p("acq");
    let mut args = vec!["-q", "reconstruct", &acq, "--out"];
    let whole = p("whole");
    let mut a = args.clone();
    a.push(&whole);
    a.extend_from_slice(&flags);
    run(&a);

    // Kill a run once its journal holds a few blocks and before it finishes (a run that wins
    // the race is retried in a fresh folder).
    let cut = p("cut");
    let out = Path::new(&cut);
    args.push(&cut);
    args.extend_from_slice(&flags);
    let mut killed_at = None;
    for _attempt in 0..5 {
        let _ = std::fs::remove_dir_all(out);
        let mut child = Command::new(env!("CARGO_BIN_EXE_qobm"))
            .args(&args)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        while journal_lines(out) < 4 && t0.elapsed() < Duration::from_secs(60) {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let _ = child.kill();
        let _ = child.wait();
        let n = journal_lines(out);
        if !out.join("dn.tif").exists() && n >= 2 {
            killed_at = Some(n);
            break;
        }
    }
    let n = killed_at.expect("could not kill the run between its first and last tile");
    for f in ["dn.tif", "ri.tif", "entropy.csv", "dn_mip.png"] {
        assert!(!out.join(f).exists(), "{f} looks complete after the kill");
    }

    let mut r = args.clone();
    r.push("--resume");
    r.remove(0); // without -q: the counts are printed
    let o = run(&r);
    let text = format!("{}{}", stdout(&o), stderr(&o));
    assert!(
        !text.contains("leave them out"),
        "resumed tiles must enter the previews: {text}"
    );
    // "tiled: W tiles written, S resumed"
    let counts: Vec<usize> = text
        .split("tiled: ")
        .nth(1)
        .map(|t| {
            t.split(|c: char| !c.is_ascii_digit())
                .filter(|d| !d.is_empty())
                .take(2)
                .filter_map(|d| d.parse().ok())
                .collect()
        })
        .unwrap_or_default();
    let [written, skipped] = counts[..] else {
        panic!("the resumed run reports the tiles it wrote and resumed: {text}");
    };
    assert_eq!(written + skipped, 64, "{text}");
    assert!(
        (1..64).contains(&skipped) && skipped + 1 >= n.saturating_sub(1),
        "{skipped} tiles skipped with {n} journal lines at the kill: {text}"
    );
    eprintln!("killed with {n} journal lines; the resumed run skipped {skipped} of 64 tiles");
    for f in [
        "dn.tif",
        "ri.tif",
        "entropy.csv",
        "dn_mip.png",
        "dn_ortho.png",
        "dn_fourier.png",
    ] {
        let a = std::fs::read(tmp.path().join("whole").join(f)).unwrap();
        let b = std::fs::read(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(
            a == b,
            "{f} of the resumed run differs from the uninterrupted run's"
        );
    }
}
