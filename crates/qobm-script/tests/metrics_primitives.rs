//! The metrics primitives on analytic cases: a sphere (the script's and qobm-sim's) measured
//! against itself gives the ideal figures within derived voxel bounds (core Δn exact, rel.
//! RMSE 0, FWHM the diameter, centre/edge 1, projected path the analytic one), its line
//! profile (Δn inside the radius, 0 outside), CSV/PNG output, entropy per plane; bad calls
//! name the argument.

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

/// Grid and sphere of [`SETUP`]: shape, voxel (µm), radius (µm), Δn.
const SHAPE: [usize; 3] = [24, 40, 40];
const VOX: [f64; 3] = [0.4, 0.12, 0.12];
const R: f64 = 1.5;
const DN: f64 = 0.02;

/// FWHM of a binary sphere's line through its centre voxel when the centre sits on a
/// voxel: m = ⌊R/d⌋ voxels each side are inside, the interpolated half-maximum crossings
/// sit half-way to the first outside voxel, so FWHM = (2m + 1)·d, within d of 2R.
fn binary_fwhm(d: f64) -> f64 {
    (2.0 * (R / d).floor() + 1.0) * d
}

/// Mean over the voxel columns with r_xy ≤ R/2 of the analytic path 2Δn√(R² − r²), and the
/// bound on the binary sphere's deviation from it: each column counts whole voxels whose
/// centres lie inside, so its path is off by less than one voxel, dz·Δn.
fn column_path_reference(c: [f64; 3]) -> (f64, f64) {
    let (mut s, mut n) = (0.0, 0);
    for j in 0..SHAPE[1] {
        for i in 0..SHAPE[2] {
            let r2 = (j as f64 * VOX[1] - c[1]).powi(2) + (i as f64 * VOX[2] - c[2]).powi(2);
            if r2.sqrt() <= R / 2.0 {
                s += 2.0 * DN * (R * R - r2).sqrt();
                n += 1;
            }
        }
    }
    (s / n as f64, VOX[0] * DN)
}

/// The ideal figures of the script's binary sphere centred on a voxel at `centre` (µm),
/// measured against itself.
fn assert_ideal_binary_sphere(m: &Map, centre: [f64; 3]) {
    assert!((f(m, "core_dn") - DN).abs() < 1e-7, "{m:?}");
    assert!(f(m, "core_err_pct").abs() < 1e-3, "{m:?}");
    // The lines pass through the centre voxel: the binary profile's FWHM is exactly
    // (2⌊R/d⌋ + 1)·d, within a voxel of the diameter.
    for (key, d) in [("fwhm_x_um", VOX[2]), ("fwhm_z_um", VOX[0])] {
        assert!((f(m, key) - binary_fwhm(d)).abs() < 1e-6, "{key}: {m:?}");
    }
    assert!(
        (f(m, "fwhm_z_ratio") - 1.0).abs() <= VOX[0] / (2.0 * R),
        "{m:?}"
    );
    // In the centre plane every voxel with r⊥ ≤ R is inside: the profile is level.
    assert!((f(m, "centre_edge") - 1.0).abs() < 1e-6, "{m:?}");
    assert!(f(m, "opl_err_pct").abs() < 1e-9, "{m:?}");
    let (path, tol) = column_path_reference(centre);
    assert!(
        (f(m, "opl_um") - path).abs() <= tol,
        "{m:?} vs {path} ± {tol}"
    );
}

#[test]
fn bead_metrics_of_the_truth_itself() {
    let m: Map = eval("bead_metrics(b, #{ radius_um: 1.5, dn: 0.02, truth: b })").unwrap();
    assert_eq!(f(&m, "rel_rmse"), 0.0);
    // The default centre is voxel n/2 (DESIGN.md) for `sphere` and `bead_metrics` alike.
    assert_ideal_binary_sphere(&m, [12.0 * VOX[0], 20.0 * VOX[1], 20.0 * VOX[2]]);
    // No truth: rel_rmse is (), not NaN.
    let m: Map = eval("bead_metrics(b, #{ radius_um: 1.5, dn: 0.02 })").unwrap();
    assert!(m.get("rel_rmse").is_some_and(|v| v.is_unit()), "{m:?}");
    let e = eval::<Map>("bead_metrics(b, #{ dn: 0.02 })").unwrap_err();
    assert!(e.contains("radius_um"), "{e}");
    let e = eval::<Map>("bead_metrics(b, #{ radius_um: -1.0, dn: 0.02 })").unwrap_err();
    assert!(e.contains("radius_um"), "{e}");
}

#[test]
fn sphere_and_bead_metrics_agree_on_an_explicit_centre() {
    // Off the grid centre, on a voxel (z 7, y 15, x 22): the same ideal figures.
    let m: Map = eval(
        "let c = [2.8, 1.8, 2.64]; let s = sphere(g, #{ radius_um: 1.5, dn: 0.02, center_um: c }); \
         bead_metrics(s, #{ radius_um: 1.5, dn: 0.02, center_um: c, truth: s })",
    )
    .unwrap();
    assert_ideal_binary_sphere(&m, [2.8, 1.8, 2.64]);
}

#[test]
fn sim_phantoms_measured_against_themselves_give_the_ideal_figures() {
    use qobm_core::Grid;
    use qobm_recon::metrics::{bead_metrics, Bead};
    use qobm_sim::phantom::{center_of, sphere};
    for shape in [SHAPE, [25, 41, 39]] {
        let g = Grid::new(shape, VOX).unwrap();
        let c = center_of(&g);
        assert_eq!(c, g.centre_um());
        let v = sphere(&g, c, R, DN);
        let bead = Bead {
            center_um: c,
            radius_um: R,
            dn: DN,
        };
        let m = bead_metrics(v.view(), &g, &bead, None).unwrap();
        assert!(m.core_err_pct.abs() < 1e-3, "{shape:?}: {m:?}");
        assert!(
            (m.fwhm_x_um - 2.0 * R).abs() < VOX[2] / 2.0,
            "{shape:?}: {m:?}"
        );
        assert!(
            (m.fwhm_z_um - 2.0 * R).abs() < VOX[0] / 2.0,
            "{shape:?}: {m:?}"
        );
        // Centre plane: voxels with r⊥ ≤ R − h (h = half the voxel diagonal) are full, the
        // others in the edge annulus hold ≥ 0, so 1 ≤ centre/edge ≤ N / (N − N_partial).
        let h = 0.5 * VOX.iter().map(|d| d * d).sum::<f64>().sqrt();
        let (mut n, mut np) = (0usize, 0usize);
        for j in 0..shape[1] {
            for i in 0..shape[2] {
                let p = g.voxel_um_at([0, j, i]);
                let r = ((p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt();
                if r > R / 2.0 && r <= R {
                    n += 1;
                    np += usize::from(r > R - h);
                }
            }
        }
        let hi = n as f64 / (n - np) as f64;
        assert!(
            m.centre_edge >= 1.0 - 1e-6 && m.centre_edge <= hi,
            "{shape:?}: {m:?}, bound {hi}"
        );
        // Partial volume integrates the path exactly up to the supersampling of the two end
        // voxels: less than 2·dz/SUPERSAMPLE of the shortest central path, √3·R.
        let bound =
            100.0 * 2.0 * VOX[0] / qobm_sim::phantom::SUPERSAMPLE as f64 / (3f64.sqrt() * R);
        assert!(
            m.opl_err_pct.abs() < bound,
            "{shape:?}: {m:?}, bound {bound} %"
        );
    }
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
