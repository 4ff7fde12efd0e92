//! The real qOBM scene (grey matter, fibre 1 mm / NA 0.39 / 45° / 7 mm, focal plane 50 µm,
//! 100 µm field of view): adjoint vs forward efficiency, 1/(rel_err² × time).
//!
//! `cargo run --release -p qobm-mc --example mc_source_bench -- [n_grid] [adjoint_photons] [forward_photons] [tissue] [roulette] [rotation_samples]`

use qobm_core::{progress::Job, Grid, Optics};
use qobm_mc::{mc_source, McMethod, McSourceOptions, Tissue};

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let n: usize = a.first().and_then(|s| s.parse().ok()).unwrap_or(64);
    let adj: u64 = a.get(1).and_then(|s| s.parse().ok()).unwrap_or(200_000);
    let fwd: u64 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(200_000);
    let tissue =
        Tissue::preset(a.get(3).map(String::as_str).unwrap_or("grey_matter")).expect("preset");
    let roulette: f64 = a.get(4).and_then(|s| s.parse().ok()).unwrap_or(1e-4);
    let rot: u32 = a.get(5).and_then(|s| s.parse().ok()).unwrap_or(16);
    let grid = Grid::new([1, n, n], [1.0, 0.108, 0.108]).expect("grid");
    let optics = Optics::new(0.72, tissue.n, 0.7).expect("optics");
    for (method, photons) in [(McMethod::Adjoint, adj), (McMethod::Forward, fwd)] {
        if photons == 0 {
            continue;
        }
        let opts = McSourceOptions {
            tissue: tissue.clone(),
            method,
            max_photons: photons,
            batch_size: photons / 64,
            target_rel_err: 1e-9,
            cache: false,
            roulette_threshold: roulette,
            rotation_samples: rot,
            ..McSourceOptions::default()
        };
        let r = mc_source(&opts, &grid, &optics, &Job::silent()).expect("mc_source");
        let s = &r.stats;
        let rel_total = s.pupil_flux_err / s.pupil_flux;
        println!(
            "{method:?}: photons={} time={:.2}s events={} pupil_flux={:.4e}±{:.2e} (rel {:.3}) per-cell rel_err={:.3} eff_total=1/(rel²·t)={:.3e} eff_cells={:.3e} centroid={:?}",
            s.photons,
            s.seconds,
            s.events,
            s.pupil_flux,
            s.pupil_flux_err,
            rel_total,
            s.rel_err,
            1.0 / (rel_total * rel_total * s.seconds),
            1.0 / (s.rel_err * s.rel_err * s.seconds),
            r.source.centroid()
        );
    }
}
