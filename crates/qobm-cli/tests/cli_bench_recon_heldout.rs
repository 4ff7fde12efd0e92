//! `qobm bench recon --suite held-out --quick`: every held-out scene and source-mismatch row
//! is there with finite figures, and the figures are those of working reconstructions:
//! Tikhonov keeps each bead's projected path, TV's volume holds about the true Δn mass
//! with no floor in the empty planes, and the cell scene scores every granule. A
//! reconstruction that returned zeros, the data, or a lifted background fails these bounds.

mod common;
use common::*;

/// The cells of the markdown table rows whose first cell starts with `scene`.
fn rows<'a>(s: &'a str, scene: &str) -> Vec<Vec<&'a str>> {
    s.lines()
        .filter(|l| l.starts_with(&format!("| {scene}")))
        .map(|l| l.trim_matches('|').split(" | ").map(str::trim).collect())
        .collect()
}

fn num(c: &str) -> f64 {
    c.parse().unwrap_or_else(|_| panic!("not a number: {c:?}"))
}

#[test]
fn held_out_suite_has_every_row_with_bounded_figures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("b");
    let o = qobm(&[
        "-q",
        "bench",
        "recon",
        "--suite",
        "held-out",
        "--quick",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    let md = std::fs::read_to_string(out.join("heldout.md")).unwrap();
    assert_eq!(md, s, "heldout.md differs from stdout");
    let csv = std::fs::read_to_string(out.join("heldout_granules.csv")).unwrap();
    // bead scenes: scene | object | method | s | RMSE | core | path | FWHM_z | c/e | mass | floor
    let bead_scenes = [
        "2um_dn0.02",
        "4.5um_dn0.008",
        "offc_3um_dn0.015",
        "two_2.5um_dn0.01",
        "deep32_3um_dn0.012",
        "data: matched",
        "data: lobe centre 0.65",
        "data: lobe centre 0.45",
        "data: lobe width 0.325",
        "data: lobe width 0.175",
        "data: Monte Carlo",
    ];
    for sc in bead_scenes {
        let r = rows(&s, sc);
        assert!(!r.is_empty(), "no rows for {sc} in\n{s}");
        let tik: Vec<_> = r.iter().filter(|c| c[2].starts_with("tikhonov")).collect();
        let tvd: Vec<_> = r.iter().filter(|c| c[2].ends_with("default")).collect();
        let tvb: Vec<_> = r
            .iter()
            .filter(|c| c[2].contains("planes: bg pad"))
            .collect();
        assert!(
            !tik.is_empty() && !tvd.is_empty() && !tvb.is_empty(),
            "{sc}: methods missing"
        );
        for c in &r {
            for i in [3, 4, 5, 6, 9, 10] {
                assert!(
                    num(c[i]).is_finite(),
                    "{sc} {:?}: column {i} = {}",
                    c[2],
                    c[i]
                );
            }
        }
        // the Monte Carlo source is far from the lobe (its DPC contrast is a fraction of
        // the lobe's): only finite figures are required there
        if sc.contains("Monte Carlo") {
            continue;
        }
        for c in tik {
            // within ±35 % of the true projected path (zeros give −100 %)
            assert!(num(c[6]).abs() < 35.0, "{sc}: Tikhonov path {} %", c[6]);
        }
        // lobe mismatch: TV's path is bounded like Tikhonov's; the rest is the scenes' own
        if sc.starts_with("data: lobe") {
            for c in tvd {
                assert!(num(c[6]).abs() < 35.0, "{sc}: TV path {} %", c[6]);
            }
            continue;
        }
        // TV with the default (ridge) and with the background region: bounded core and
        // path, no lifted floor; the background region also keeps the Δn mass within 2× of
        // the truth's (positivity alone holds ≈ 4× at this size)
        for (c, mass_max) in tvd
            .iter()
            .map(|c| (c, 3.0))
            .chain(tvb.iter().map(|c| (c, 2.0)))
        {
            let (core, path, mass, floor) = (num(c[5]), num(c[6]), num(c[9]), num(c[10]));
            assert!(core > -70.0 && core < 100.0, "{sc}: TV core {core} %");
            assert!(path.abs() < 35.0, "{sc}: TV path {path} %");
            assert!(
                mass > 0.5 && mass < mass_max,
                "{sc} {:?}: TV mass ratio {mass}",
                c[2]
            );
            assert!(floor.abs() < 2e-4, "{sc}: TV floor {floor}");
        }
    }
    // two objects in the two-bead scene
    assert!(rows(&s, "two_2.5um_dn0.01")
        .iter()
        .any(|c| c[1].starts_with("bead 2")));
    // the cell scene: one summary row per method, granules in the CSV
    let cell = rows(&s, "cell");
    assert!(cell.len() >= 4, "cell rows: {cell:?}");
    let granules = csv.lines().filter(|l| l.contains(",granule ")).count();
    assert!(
        granules >= 3 * cell.len(),
        "{granules} granule lines for {} methods",
        cell.len()
    );
    for l in csv.lines().skip(1) {
        for v in l.split(',').skip(3) {
            assert!(num(v).is_finite(), "csv line {l}");
        }
    }
    let tvd = cell
        .iter()
        .find(|c| c[1].ends_with("default"))
        .expect("TV default row in the cell table");
    let mass = num(tvd[8]);
    assert!(mass > 0.5 && mass < 1.6, "cell: TV mass ratio {mass}");
}
