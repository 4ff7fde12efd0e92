//! `qobm bench tikhonov`: it runs, prints the table, writes table.md and tikhonov.json, and
//! its figures stay within the design's cost and memory budgets.

mod common;
use common::*;

/// Runs `qobm bench tikhonov --shape 8,32,32 --repeats 1 --out <tmp>/bt [extra]`; returns the
/// output and the temp dir (kept alive by the caller) holding `bt`.
fn run_tiny(extra: &[&str]) -> (std::process::Output, tempfile::TempDir) {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bt").display().to_string();
    let mut args = vec![
        "bench",
        "tikhonov",
        "--shape",
        "8,32,32",
        "--repeats",
        "1",
        "--out",
        &out,
    ];
    args.extend_from_slice(extra);
    (qobm(&args), tmp)
}

#[test]
fn bench_tikhonov_prints_the_cost_and_memory_table() {
    let (o, tmp) = run_tiny(&[]);
    let out = tmp.path().join("bt");
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    for row in [
        "| complex 3D FFT, padded (the unit) |",
        "| r2c + c2r pair, padded |",
        "| Tikhonov solve, fixed α |",
        "| Tikhonov solve, GCV |",
        "| fixed α |",
        "| GCV |",
        "B/padded voxel",
        "GCV α_rel = ",
    ] {
        assert!(s.contains(row), "missing {row:?} in\n{s}");
    }
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert_eq!(table, s);
    assert!(out.join("tikhonov.json").is_file());
}

/// The design's budgets (BENCHMARKS.md, acceptance): a Tikhonov solve with cached OTFs
/// costs ≤ 4 FFT-equivalents of the padded size and peaks at ≤ 40 B per voxel. At a test's
/// small shape on a shared machine the timing bound is loosened to the design goal of
/// 10 FFT-eq (the best of 3 runs of each, so a burst of load on one run does not count);
/// the resident plan + data are exact byte counts and must fit the budget with room for
/// the solve's transient (a plan holding full spectra or f64 would not).
#[test]
fn bench_tikhonov_stays_within_the_cost_and_memory_budget() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bt").display().to_string();
    let o = qobm(&[
        "bench",
        "tikhonov",
        "--shape",
        "16,64,64",
        "--repeats",
        "3",
        "--json",
        "--out",
        &out,
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let f = |k: &str| {
        j[k].as_f64()
            .unwrap_or_else(|| panic!("no number {k} in {j}"))
    };
    let pad: Vec<f64> = j["pad"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let np: f64 = pad.iter().product();
    let nd = 16.0 * 64.0 * 64.0;
    // per padded voxel: at a small shape the padding dwarfs the data grid
    let resident = (f("plan_bytes") + f("data_bytes")) / np;
    assert!(resident <= 30.0, "plan + data {resident:.1} B/padded voxel");
    assert!(f("data_bytes") / nd <= 8.0, "data: K = 2 f32 stacks");
    assert!(
        f("plan_bytes") / np <= 12.0,
        "plan {:.1} B/padded voxel (K = 2 half-spectrum C32 OTFs + Σ|T|²)",
        f("plan_bytes") / np
    );
    for m in j["memory"].as_array().unwrap() {
        let b = m["accounted_b_per_padded_voxel"].as_f64().unwrap();
        assert!(
            b <= 40.0,
            "plan + data + measured transient {b:.1} B/padded voxel: {m}"
        );
    }
    for k in ["solve_fixed_fft_eq_best", "solve_gcv_fft_eq_best"] {
        let v = f(k);
        assert!(v.is_finite() && v <= 10.0, "{k} = {v:.2} FFT-eq");
    }
}

#[test]
fn bench_tikhonov_rejects_a_two_axis_shape() {
    let o = qobm(&["bench", "tikhonov", "--shape", "8,32", "--repeats", "1"]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("Z,Y,X"), "{}", stderr(&o));
}
