//! Options declared once: `qobm reconstruct` / `simulate` / `otf` flags come from the
//! primitives' declarations — typed α, enum choices listed in `--help`, ranges and
//! conflicts rejected as usage errors (exit 2) — and the `reconstruct` protocol takes a
//! numeric α from `--set`.

mod common;
use common::*;

/// A small first-Born acquisition (16 × 32 × 32, a 1.2 µm bead) written by the `simulate`
/// primitive into `dir/acq`.
fn small_acquisition(dir: &std::path::Path) -> String {
    let acq = dir.join("acq").display().to_string();
    let s = script(
        dir,
        "make.rhai",
        &format!(
            "let g = grid([16, 32, 32], [0.4, 0.15, 0.15]);\n\
             let o = optics(#{{ n0: 1.33, na: 0.7 }});\n\
             let dn = sphere(g, #{{ radius_um: 1.2, dn: 0.01 }});\n\
             simulate(dn, o, #{{ out: {acq:?}, model: \"born\", seed: 3 }});\n"
        ),
    );
    let o = qobm(&["-q", "run", &s]);
    assert_eq!(code(&o), 0, "simulate failed:\n{}", stderr(&o));
    acq
}

fn protocol() -> String {
    repo_root()
        .join("protocols/reconstruct.rhai")
        .display()
        .to_string()
}

fn provenance(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("provenance.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_reconstruct_protocol_takes_a_numeric_alpha() {
    let tmp = tempfile::tempdir().unwrap();
    let acq = small_acquisition(tmp.path());
    let out = tmp.path().join("r1");
    let o = qobm(&[
        "-q",
        "run",
        &protocol(),
        "--set",
        &format!("acq={acq}"),
        "--set",
        &format!("out={}", out.display()),
        "--set",
        "alpha=0.01",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    // The solver used exactly that α (the protocol records the α deconvolve used, not the
    // input, as `alpha_used`).
    let p = provenance(&out);
    assert_eq!(
        p["parameters"]["alpha_used"],
        serde_json::json!(0.01),
        "{p}"
    );
    assert_eq!(p["parameters"]["alpha"], serde_json::json!(0.01), "{p}");

    // A heavier α gives a flatter volume: the option changes the result.
    let out2 = tmp.path().join("r2");
    let o = qobm(&[
        "-q",
        "run",
        &protocol(),
        "--set",
        &format!("acq={acq}"),
        "--set",
        &format!("out={}", out2.display()),
        "--set",
        "alpha_rel=10",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let peak = |d: &std::path::Path| {
        let v = qobm_core::tiff::read_volume(&d.join("dn.tif")).unwrap();
        v.view().iter().fold(0f32, |m, x| m.max(x.abs()))
    };
    let (p1, p2) = (peak(&out), peak(&out2));
    assert!(p2 < p1, "alpha 0.01 vs alpha_rel 10: peaks {p1} vs {p2}");

    // A wrong type names the option, its declared type and the script line.
    let o = qobm(&[
        "-q",
        "run",
        &protocol(),
        "--set",
        &format!("acq={acq}"),
        "--set",
        &format!("out={}", tmp.path().join("r3").display()),
        "--set",
        "alpha=fast",
    ]);
    assert_eq!(code(&o), 1);
    let text = std::fs::read_to_string(protocol()).unwrap();
    let line = 1 + text
        .lines()
        .position(|l| l.starts_with("let dn = deconvolve("))
        .unwrap();
    let e = stderr(&o);
    assert!(
        e.contains(&format!("reconstruct.rhai:{line}:")),
        "line {line}: {e}"
    );
    assert!(
        e.contains(
            "deconvolve: option 'alpha' must be float|\"auto\"|\"gcv\"|\"discrepancy\", got string \"fast\""
        ),
        "{e}"
    );
    // A misspelt key lists the accepted ones.
    let o = qobm(&[
        "-q",
        "run",
        &protocol(),
        "--set",
        &format!("acq={acq}"),
        "--set",
        "tv_iters=3",
    ]);
    assert_eq!(code(&o), 1);
    assert!(
        stderr(&o).contains("unknown option 'tv_iters'; accepted options: method, alpha"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn conflicting_and_out_of_range_flags_are_usage_errors() {
    let base = ["reconstruct", "no-such-acq", "--out", "no-such-out"];
    let run = |extra: &[&str]| {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        qobm(&args)
    };
    let o = run(&["--alpha", "0.01", "--alpha-rel", "0.1"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("--alpha-rel") && e.contains("--alpha <"), "{e}");
    assert!(e.contains("cannot be used with"), "{e}");

    // Each bad value is exit 2 with a message naming the option and what it must be.
    for (args, want) in [
        (&["--tv-iter", "0"][..], "'tv_iter' = 0: must be >= 1"),
        (
            &["--tv-relax", "2"][..],
            "'tv_relax' = 2: must be in (0, 2)",
        ),
        (&["--alpha", "-1"][..], "'alpha' = -1: must be >= 0"),
        (&["--alpha", "fast"][..], "option 'alpha' must be float|"),
        (
            &["--method", "admm"][..],
            "[possible values: tikhonov, tv, stack2d]",
        ),
        (
            &["--profile-at", "1,2"][..],
            "option 'profile_at_um' must be [float, float, float]",
        ),
    ] {
        let o = run(args);
        assert_eq!(code(&o), 2, "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
    }

    // A relation between two options (NA below n0), checked by the `optics` declaration
    // before anything runs.
    let o = qobm(&[
        "otf",
        "--grid",
        "4,8,8",
        "--voxel",
        "0.5,0.2,0.2",
        "--n0",
        "1.33",
        "--na",
        "1.4",
        "--source",
        "disc:0.5",
        "--out",
        "no-such.tif",
    ]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(
        stderr(&o).contains("optics: option 'na' = 1.4 must be below 'n0' = 1.33"),
        "{}",
        stderr(&o)
    );
    let o = qobm(&[
        "simulate",
        "--scene",
        "weak-bead",
        "--out",
        "x",
        "--frames",
        "0",
    ]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(
        stderr(&o).contains("'frames' = 0: must be >= 1"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn help_lists_the_declared_choices_ranges_and_defaults() {
    let o = qobm(&["reconstruct", "--help"]);
    assert_eq!(code(&o), 0);
    let h = stdout(&o);
    for want in [
        "--method <NAME>",
        "[possible values: tikhonov, tv, stack2d]",
        "--pad <NAME>",
        "[possible values: zero, reflect]",
        "--alpha <NUM|NAME>",
        "one of: auto, gcv, discrepancy",
        "--alpha-rel <NUM>",
        "--tv-iter <INT>",
        "[>= 1]",
        "--tv-relax <NUM>",
        "[in (0, 2)]",
        "--profile-at-um <Z,Y,X>",
        "--flat <FLAT>",
    ] {
        assert!(h.contains(want), "{want:?} missing from:\n{h}");
    }
    let o = qobm(&["otf", "--help"]);
    let h = stdout(&o);
    for want in [
        "[possible values: dn, v]",
        "[possible values: fast, reference]",
        "--no-cache",
        "--wavelength-um <NUM>",
    ] {
        assert!(h.contains(want), "{want:?} missing from:\n{h}");
    }
    let o = qobm(&["simulate", "--help"]);
    let h = stdout(&o);
    assert!(
        h.contains("[possible values: auto, born, multislice]"),
        "{h}"
    );
}
