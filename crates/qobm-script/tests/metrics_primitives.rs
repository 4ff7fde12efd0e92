//! The metrics primitives on analytic cases: a sphere measured against itself (core Δn
//! exact, rel. RMSE 0, FWHM ≈ the diameter, centre/edge 1), its line profile (Δn inside
//! the radius, 0 outside), CSV/PNG output, entropy per plane; bad calls name the argument.

use qobm_script::Runtime;
use rhai::{Array, Map};

const SETUP: &str = r#"
    let g = grid([24, 40, 40], [0.4, 0.12, 0.12]);
    let b = sphere(g, #{ radius_um: 1.5, dn: 0.02 });
"#;

fn eval<T: Clone + Send + Sync + 'static>(body: &str) -> Result<T, String> {
    Runtime::new()
        .engine()
        .eval::<T>(&format!("{SETUP}\n{body}"))
        .map_err(|e| e.to_string())
}

fn f(m: &Map, k: &str) -> f64 {
    m.get(k).and_then(|v| v.as_float().ok()).unwrap_or(f64::NAN)
}

#[test]
fn bead_metrics_of_the_truth_itself() {
    let m: Map = eval("bead_metrics(b, #{ radius_um: 1.5, dn: 0.02, truth: b })").unwrap();
    assert!((f(&m, "core_dn") - 0.02).abs() < 1e-7, "{m:?}");
    assert!(f(&m, "core_err_pct").abs() < 1e-3);
    assert_eq!(f(&m, "rel_rmse"), 0.0);
    // within about a voxel (0.12 µm) of the diameter: the lines pass through the voxel
    // nearest the centre, and the anti-aliased edge is sampled once per voxel
    assert!((f(&m, "fwhm_x_um") - 3.0).abs() < 0.15, "{m:?}");
    assert!((f(&m, "fwhm_z_ratio") - 1.0).abs() < 0.15, "{m:?}");
    // the R/2 < r ≤ R shell includes the partial voxels of the anti-aliased edge
    assert!((f(&m, "centre_edge") - 1.0).abs() < 0.1, "{m:?}");
    assert!(f(&m, "opl_err_pct").abs() < 5.0, "{m:?}");
    // No truth: rel_rmse is (), not NaN.
    let m: Map = eval("bead_metrics(b, #{ radius_um: 1.5, dn: 0.02 })").unwrap();
    assert!(m.get("rel_rmse").is_some_and(|v| v.is_unit()), "{m:?}");
    let e = eval::<Map>("bead_metrics(b, #{ dn: 0.02 })").unwrap_err();
    assert!(e.contains("radius_um"), "{e}");
    let e = eval::<Map>("bead_metrics(b, #{ radius_um: -1.0, dn: 0.02 })").unwrap_err();
    assert!(e.contains("radius_um"), "{e}");
}

#[test]
fn profile_save_profile_and_entropy() {
    let p: Array = eval("profile(b, \"x\", [4.6, 2.34, 2.34])").unwrap();
    assert_eq!(p.len(), 40);
    for (i, v) in p.iter().enumerate() {
        let r = (i as f64 * 0.12 - 2.4).abs();
        let v = v.as_float().unwrap();
        if r < 1.3 {
            assert!((v - 0.02).abs() < 1e-6, "inside at {i}: {v}");
        } else if r > 1.7 {
            assert_eq!(v, 0.0, "outside at {i}");
        }
    }
    let pz: Array = eval("profile(b, \"z\", [4.6, 2.34, 2.34])").unwrap();
    assert_eq!(pz.len(), 24);
    let py: Array = eval("profile(b, \"y\", [4.6, 2.34, 2.34])").unwrap();
    assert_eq!(py.len(), 40);
    let e = eval::<Array>("profile(b, \"w\", [4.6, 2.34, 2.34])").unwrap_err();
    assert!(e.contains("axis"), "{e}");
    let e = eval::<Array>("profile(b, \"x\", [4.6, 2.34, 99.0])").unwrap_err();
    assert!(e.contains("profile point"), "{e}");

    let dir = std::env::temp_dir().join(format!("qobm-metrics-prim-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let stem = dir.join("px");
    let files: Array = eval(&format!(
        "let p = profile(b, \"x\", [4.6, 2.34, 2.34]); let x = []; \
         for i in 0..40 {{ x.push(i * 0.12); }} \
         save_profile({:?}, \"x\", x, #{{ truth: p, half: p.map(|v| v * 0.5) }})",
        stem.display().to_string()
    ))
    .unwrap();
    assert_eq!(files.len(), 2);
    let csv = std::fs::read_to_string(dir.join("px.csv")).unwrap();
    assert_eq!(csv.lines().next(), Some("x_um,half,truth"));
    assert_eq!(csv.lines().count(), 41);
    assert!(dir.join("px.png").is_file());
    let e = eval::<Array>(&format!(
        "save_profile({:?}, \"x\", [0.0, 1.0], #{{ a: [1.0] }})",
        stem.display().to_string()
    ))
    .unwrap_err();
    assert!(e.contains("\"a\""), "{e}");
    let _ = std::fs::remove_dir_all(&dir);

    let ent: Array = eval("entropy(b)").unwrap();
    assert_eq!(ent.len(), 24);
    // The planes outside the bead hold one value: 0 bits; the central plane more.
    assert_eq!(ent[0].as_float().unwrap(), 0.0);
    assert!(ent[12].as_float().unwrap() > 0.1);
}
