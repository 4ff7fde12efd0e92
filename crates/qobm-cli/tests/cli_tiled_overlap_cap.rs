//! A scene that fills the field (a lattice of beads) makes the Tikhonov estimator reach
//! farther than a small memory budget lets a tile overlap: `qobm reconstruct` then caps the
//! overlap at the largest the budget allows, warns with the tail's error estimate, and the
//! tile it plans fits the budget; a larger budget allows a larger overlap. The estimate the
//! warning gives is checked against the tiled result's measured difference from the untiled
//! solve: within a factor of ten below it and five above.

mod common;
use common::{code, qobm, rel_l2, script, stderr};

use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    let o = qobm(args);
    assert_eq!(code(&o), 0, "{args:?} failed:\n{}", stderr(&o));
    o
}

/// `qobm reconstruct` with warnings logged; returns stderr and the provenance's tiling.
fn reconstruct(acq: &str, out: &str, budget: &str) -> (String, serde_json::Value) {
    let o = Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(["-q", "reconstruct", acq, "--out", out])
        .args(["--tile", "128,128", "--max-memory", budget])
        .env("RUST_LOG", "warn")
        .env_remove("RAYON_NUM_THREADS")
        .output()
        .expect("cannot start the qobm binary");
    assert_eq!(code(&o), 0, "reconstruct failed:\n{}", stderr(&o));
    let prov: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(std::path::Path::new(out).join("provenance.json")).unwrap(),
    )
    .unwrap();
    (stderr(&o), prov["tiling"].clone())
}

#[test]
fn an_estimator_reaching_past_the_budget_gets_the_largest_overlap_that_fits_and_a_warning() {
    let tmp = tempfile::tempdir().unwrap();
    let p = |n: &str| tmp.path().join(n).display().to_string();
    // 4 × 4 beads on a 64-voxel lattice: the scene fills the 256² field
    let mut s =
        String::from("let g = grid([8, 256, 256], [0.5, 0.24, 0.24]);\nlet v = zeros(g);\n");
    for iy in 0..4 {
        for ix in 0..4 {
            let (y, x) = (7.68 + 15.36 * iy as f64, 7.68 + 15.36 * ix as f64);
            s += &format!(
                "v = v + sphere(g, #{{ radius_um: 2.5, dn: 0.004, center_um: [2.0, {y}, {x}] }});\n"
            );
        }
    }
    s += &format!("save(v, \"{}\");\n", p("dn.tif"));
    run(&["-q", "run", &script(tmp.path(), "mk.rhai", &s)]);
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
    let budget: u64 = 56 << 20;
    let (err, small) = reconstruct(&p("acq"), &p("small"), "56M");
    let ov = small["overlap_yx"][0]
        .as_u64()
        .expect("tiling overlap in the provenance");
    let peak = small["expected_peak_bytes"]
        .as_u64()
        .expect("expected peak");
    assert!(
        err.contains("does not fit the probe or the memory budget"),
        "no cap warning:\n{err}"
    );
    assert!(
        peak <= budget,
        "the capped tile is predicted at {peak} B, over {budget}"
    );
    assert!(ov > 0 && ov < 128, "capped overlap {ov}");
    // the warning's estimate is the size of the difference from the untiled solve
    let estimate: f64 = err
        .split("tail_error_estimate=")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|t| t.parse().ok())
        .expect("estimate in the warning");
    run(&["-q", "reconstruct", &p("acq"), "--out", &p("u")]);
    let read = |d: &str| qobm_core::tiff::read_volume(&tmp.path().join(d).join("dn.tif")).unwrap();
    let (u, t) = (read("u"), read("small"));
    let measured = rel_l2(t.view(), u.view(), ov as usize);
    eprintln!("capped overlap {ov}: estimate {estimate:.2e}, tiled vs untiled {measured:.2e}");
    // The estimate counts every datum beyond the overlap in every direction; a core voxel
    // misses only the data outside its tile, and is that close to them only at the core's
    // edge: the estimate runs high (measured/estimate 0.19 at overlap 48, 1.1-1.6 at 64-80
    // where the tiles' own OTF lattice adds its share, BENCHMARKS "Session 13").
    assert!(
        measured > 1e-3 && (0.1..5.0).contains(&(measured / estimate)),
        "estimate {estimate:.2e} vs measured {measured:.2e}"
    );
    // 72 MiB more: a larger overlap, still within it
    let (_, big) = reconstruct(&p("acq"), &p("big"), "128M");
    let ov_big = big["overlap_yx"][0].as_u64().unwrap();
    assert!(ov_big > ov, "overlap {ov_big} at 128M vs {ov} at 56M");
    assert!(big["expected_peak_bytes"].as_u64().unwrap() <= 128 << 20);
}
