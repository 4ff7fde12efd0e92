//! A manifest whose `[source]` names a Monte Carlo model instead of a file: `qobm
//! reconstruct` computes the source with `mc_source` (through its cache), records it in the
//! provenance, and its result differs from the default lobe's; a bad model key is an error
//! naming `source.model`; with no source at all the default lobe is used and said so.

mod common;
use common::{code, qobm, script, stderr};

/// A small first-Born acquisition written by the `simulate` primitive into `dir/acq`.
fn small_acquisition(dir: &std::path::Path) -> std::path::PathBuf {
    let acq = dir.join("acq");
    let s = script(
        dir,
        "make.rhai",
        &format!(
            "let g = grid([8, 32, 32], [0.4, 0.15, 0.15]);\n\
             let o = optics(#{{ n0: 1.33, na: 0.7 }});\n\
             let dn = sphere(g, #{{ radius_um: 1.0, dn: 0.01 }});\n\
             simulate(dn, o, #{{ out: {:?}, model: \"born\", seed: 3 }});\n",
            acq.display().to_string()
        ),
    );
    let o = qobm(&["-q", "run", &s]);
    assert_eq!(code(&o), 0, "simulate failed:\n{}", stderr(&o));
    acq
}

/// Rewrites the manifest's `[source]` table (`None` removes it).
fn set_source(acq: &std::path::Path, source: Option<&str>) {
    let p = acq.join("acquisition.toml");
    let mut t: toml::Table = std::fs::read_to_string(&p).unwrap().parse().unwrap();
    t.remove("source");
    if let Some(s) = source {
        t.insert("source".into(), toml::Value::Table(s.parse().unwrap()));
    }
    std::fs::write(&p, toml::to_string(&t).unwrap()).unwrap();
}

fn reconstruct(acq: &std::path::Path, out: &std::path::Path) -> (std::process::Output, String) {
    let o = qobm(&[
        "-q",
        "reconstruct",
        &acq.display().to_string(),
        "--out",
        &out.display().to_string(),
    ]);
    let prov = std::fs::read_to_string(out.join("provenance.json")).unwrap_or_default();
    (o, prov)
}

#[test]
fn a_monte_carlo_model_in_the_manifest_is_computed_and_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    std::env::set_var("QOBM_CACHE", tmp.path().join("cache"));
    let acq = small_acquisition(tmp.path());

    set_source(
        &acq,
        Some("model = { tissue = \"grey_matter\", max_photons = 20000, seed = 1 }"),
    );
    let (o, prov) = reconstruct(&acq, &tmp.path().join("mc"));
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(prov.contains("Monte Carlo source"), "{prov}");
    let mc = qobm_core::tiff::read_volume(&tmp.path().join("mc/dn.tif")).unwrap();

    set_source(&acq, None);
    let (o, prov) = reconstruct(&acq, &tmp.path().join("lobe"));
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(prov.contains("default lobe"), "{prov}");
    let lobe = qobm_core::tiff::read_volume(&tmp.path().join("lobe/dn.tif")).unwrap();
    let diff: f64 = mc
        .view()
        .iter()
        .zip(lobe.view().iter())
        .map(|(a, b)| f64::from((a - b).abs()))
        .sum();
    assert!(diff > 0.0, "the model source changed nothing");

    set_source(
        &acq,
        Some("model = { tissue = \"grey_matter\", depth = 80.0 }"),
    );
    let (o, _) = reconstruct(&acq, &tmp.path().join("bad"));
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("source.model"), "{}", stderr(&o));
}
