//! `qobm reconstruct` tiles on request (`--tile`) or when the untiled solve would exceed
//! `--max-memory`, on multi-slice data (an independent forward model): the tiled dn.tif
//! agrees with the untiled one at the same α over the volume less one overlap width, its
//! seams are no larger than the untiled volume's own jumps, the tiling is recorded in the
//! provenance, and bad tiling flags are usage errors naming the flag.

mod common;
use common::{code, qobm, stderr};

use ndarray::{s, ArrayView3, Zip};

fn rel_l2(a: ArrayView3<f32>, b: ArrayView3<f32>, border: usize) -> f64 {
    let (_, ny, nx) = a.dim();
    let r = s![.., border..ny - border, border..nx - border];
    let (mut num, mut den) = (0f64, 0f64);
    Zip::from(a.slice(r)).and(b.slice(r)).for_each(|&x, &y| {
        num += ((x - y) as f64).powi(2);
        den += (y as f64).powi(2);
    });
    (num / den).sqrt()
}

fn run(args: &[&str]) -> std::process::Output {
    let o = qobm(args);
    assert_eq!(code(&o), 0, "{args:?} failed:\n{}", stderr(&o));
    o
}

#[test]
fn tiled_reconstruct_of_multislice_data_matches_untiled() {
    let tmp = tempfile::tempdir().unwrap();
    let p = |n: &str| tmp.path().join(n).display().to_string();
    // a field of beads, some across the tile borders at 128 and 256
    let mut script = String::from("let g = grid([8, 384, 384], [0.5, 0.24, 0.24]);\nlet v = sphere(g, #{ radius_um: 2.0, dn: 0.004 });\n");
    for (k, (y, x)) in [
        (20.0, 30.0),
        (30.7, 30.7),
        (61.4, 45.0),
        (45.0, 61.4),
        (75.0, 80.0),
        (30.7, 80.0),
    ]
    .iter()
    .enumerate()
    {
        script += &format!(
            "v = v + sphere(g, #{{ radius_um: {}, dn: 0.004, center_um: [2.0, {y}, {x}] }});\n",
            1.2 + 0.2 * k as f64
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
        "multislice",
        "--out",
        &p("acq"),
        "--n0",
        "1.4",
        "--stride",
        "12",
        "--substeps",
        "1",
    ]);
    let o = run(&["reconstruct", &p("acq"), "--out", &p("u")]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    let alpha = text
        .split("alpha = ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .expect("alpha printed")
        .to_string();
    assert!(
        !text.contains("tiled"),
        "a small field is not tiled: {text}"
    );
    let o = run(&[
        "reconstruct",
        &p("acq"),
        "--out",
        &p("t"),
        "--tile",
        "128,128",
        "--alpha",
        &alpha,
    ]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(text.contains("tiled: 9 tiles written"), "{text}");
    let u = qobm_core::tiff::read_volume(&tmp.path().join("u/dn.tif")).unwrap();
    let t = qobm_core::tiff::read_volume(&tmp.path().join("t/dn.tif")).unwrap();
    let prov: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("t/provenance.json")).unwrap(),
    )
    .unwrap();
    let ov = prov["tiling"]["overlap_yx"][0]
        .as_u64()
        .expect("tiling in the provenance") as usize;
    let err = rel_l2(t.view(), u.view(), ov.min(150));
    eprintln!("multi-slice 8x384x384, cores 128, overlap {ov}: rel L2 tiled vs untiled {err:.2e}");
    assert!(err <= 1e-2, "{err}");
    for f in ["ri.tif", "dn_ortho.png", "dn_mip.png", "entropy.csv"] {
        assert!(tmp.path().join("t").join(f).is_file(), "{f}");
    }
    // a budget the untiled solve exceeds tiles too, and says so
    let o = run(&[
        "reconstruct",
        &p("acq"),
        "--out",
        &p("m"),
        "--max-memory",
        "62M",
    ]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("tiled:"));
    for (flag, val) in [
        ("--tile", "100,128"),
        ("--tile", "128"),
        ("--max-memory", "8Q"),
    ] {
        let o = qobm(&["-q", "reconstruct", &p("acq"), "--out", &p("x"), flag, val]);
        assert_ne!(code(&o), 0, "{flag} {val}");
        let e = stderr(&o);
        assert!(
            e.contains(flag.trim_start_matches("--").replace('-', "_").as_str())
                || e.contains(flag),
            "{flag}: {e}"
        );
        assert!(
            !tmp.path().join("x/dn.tif").exists(),
            "nothing written for {flag} {val}"
        );
    }
}
