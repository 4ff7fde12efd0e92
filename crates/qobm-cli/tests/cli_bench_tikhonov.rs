//! `qobm bench tikhonov` at a tiny shape: it runs, prints the table, writes table.md and
//! tikhonov.json with consistent figures (no timing thresholds: those depend on the machine).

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
    // The unit row is 1.00 FFT-eq by definition; the solve rows carry a positive figure.
    let fft_eq = |name: &str| -> f64 {
        let line = s.lines().find(|l| l.starts_with(name)).unwrap();
        line.split('|').nth(4).unwrap().trim().parse().unwrap()
    };
    assert_eq!(fft_eq("| complex 3D FFT"), 1.0);
    assert!(fft_eq("| Tikhonov solve, GCV") > 0.0);
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert_eq!(table, s);
    assert!(out.join("tikhonov.json").is_file());
}

#[test]
fn bench_tikhonov_json_figures_are_consistent() {
    let (o, _tmp) = run_tiny(&["--json"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(j["shape"], serde_json::json!([8, 32, 32]));
    let pad: Vec<f64> = j["pad"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(pad[0] >= 8.0 && pad[1] >= 32.0 && pad[2] >= 32.0, "{pad:?}");
    // Plan: two half-spectrum C32 OTFs + Σ|T|² f32; data: two f32 stacks.
    let nh = pad[0] * pad[1] * ((pad[2] as usize / 2 + 1) as f64);
    assert_eq!(j["plan_bytes"].as_f64().unwrap(), nh * (2.0 * 8.0 + 4.0));
    assert_eq!(
        j["data_bytes"].as_f64().unwrap(),
        8.0 * 32.0 * 32.0 * 4.0 * 2.0
    );
    for k in ["solve_fixed_fft_eq", "solve_gcv_fft_eq"] {
        let v = j[k][0].as_f64().unwrap();
        assert!(v.is_finite() && v > 0.0, "{k} = {v}");
    }
    let mem = j["memory"].as_array().unwrap();
    assert_eq!(mem.len(), 2);
    for m in mem {
        let (b, p) = (
            m["vmrss_before_bytes"].as_f64().unwrap(),
            m["vmhwm_bytes"].as_f64().unwrap(),
        );
        assert!(b > 0.0 && p >= b, "{m}");
    }
    let a = j["gcv_alpha_rel"].as_f64().unwrap();
    assert!(a > 0.0 && a < 10.0, "GCV alpha_rel {a}");
}

#[test]
fn bench_tikhonov_rejects_a_two_axis_shape() {
    let o = qobm(&["bench", "tikhonov", "--shape", "8,32", "--repeats", "1"]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("Z,Y,X"), "{}", stderr(&o));
}
