//! A manifest's `[source] model` → Monte Carlo options → S(u) through the cache: the
//! table's keys map onto the options, bad keys are named, and `model_source` gives the
//! same source as a direct `mc_source` run, the second time from the cache.

use qobm_core::{progress::Job, Grid, Optics};
use qobm_mc::{mc_source, model_source, McSourceOptions};

fn table(s: &str) -> toml::Table {
    s.parse().unwrap()
}

#[test]
fn model_tables_map_onto_the_options_and_bad_keys_are_named() {
    let o = McSourceOptions::from_model(&table(
        "tissue = { n = 1.38, mua_per_cm = 1.0, mus_per_cm = 100.0, g = 0.8 }\n\
         fibre = { na = 0.22, cant_deg = 30.0 }\nseed = 9\nmax_photons = 1000",
    ))
    .unwrap();
    assert_eq!(o.tissue.name, "custom");
    assert_eq!((o.tissue.mus_per_cm, o.tissue.g), (100.0, 0.8));
    assert_eq!((o.fibre.na, o.fibre.cant_deg), (0.22, 30.0));
    assert_eq!(o.fibre.offset_mm, qobm_mc::Fibre::default().offset_mm);
    assert_eq!((o.seed, o.max_photons), (9, 1000));
    for (text, named) in [
        ("fibre = { offset_mm = 1.0 }", "tissue"),
        ("tissue = \"bone\"", "bone"),
        (
            "tissue = \"grey_matter\"\nfibre = { offset = 1.0 }",
            "offset",
        ),
        ("tissue = \"grey_matter\"\nphotons = 10", "photons"),
        ("tissue = \"grey_matter\"\nseed = \"one\"", "seed"),
        (
            "tissue = { n = 1.38, mua_per_cm = -1.0, mus_per_cm = 100.0, g = 0.8 }",
            "mua",
        ),
    ] {
        let e = McSourceOptions::from_model(&table(text))
            .unwrap_err()
            .to_string();
        assert!(e.contains(named), "{text:?}: {e}");
    }
}

#[test]
fn model_source_is_the_monte_carlo_source_and_is_cached() {
    let cache = std::env::temp_dir().join(format!("qobm-mc-model-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&cache);
    std::env::set_var("QOBM_CACHE", &cache);
    let grid = Grid::new([1, 16, 16], [1.0, 0.25, 0.25]).unwrap();
    let optics = Optics::new(0.72, 1.37, 0.7).unwrap();
    let m = table(
        "tissue = { n = 1.37, mua_per_cm = 1.0, mus_per_cm = 100.0, g = 0.8 }\n\
         fibre = { offset_mm = 1.0 }\nmax_photons = 8000",
    );
    let job = Job::silent();
    let a = model_source(&m, &grid, &optics, &job).unwrap();
    assert!(!a.stats.cache_hit);
    let direct = McSourceOptions {
        cache: false,
        ..McSourceOptions::from_model(&m).unwrap()
    };
    let b = mc_source(&direct, &grid, &optics, &job).unwrap();
    assert_eq!(a.source.weights(), b.source.weights());
    assert!(
        a.source.centroid()[1] > 0.0,
        "light from the −x fibre travels toward +x"
    );
    let again = model_source(&m, &grid, &optics, &job).unwrap();
    assert!(again.stats.cache_hit);
    assert_eq!(again.source.weights(), a.source.weights());
    let _ = std::fs::remove_dir_all(&cache);
}
