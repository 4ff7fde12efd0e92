//! The adjoint (reciprocal) estimator with rotation and mirror symmetry against plain forward
//! Monte Carlo, on a scene small enough for both: absolute flux per fibre photon, cell by cell.

use qobm_core::{progress::Job, Grid, Optics};
use qobm_mc::{mc_source, Fibre, McMethod, McSourceOptions, McSourceResult, Tissue};

fn scene(method: McMethod, photons: u64, seed: u64, coverslip_um: f64) -> McSourceResult {
    let grid = Grid::new([1, 8, 8], [1.0, 0.5, 0.5]).unwrap();
    let optics = Optics::new(0.72, 1.37, 0.7).unwrap();
    let opts = McSourceOptions {
        tissue: Tissue::custom(1.37, 1.0, 100.0, 0.8).unwrap(),
        tissue_thickness_cm: 0.05,
        cover_layers: if coverslip_um > 0.0 {
            vec![qobm_mc::Layer::new(1.52, 0.0, 0.0, 0.0, coverslip_um * 1e-4).unwrap()]
        } else {
            vec![]
        },
        depth_um: 50.0,
        fov_radius_um: 200.0,
        fibre: Fibre {
            offset_mm: 0.5,
            ..Fibre::default()
        },
        target_rel_err: 1e-9, // run the whole budget
        max_photons: photons,
        batch_size: photons / 40,
        seed,
        method,
        cache: false,
        ..McSourceOptions::default()
    };
    mc_source(&opts, &grid, &optics, &Job::silent()).unwrap()
}

#[test]
fn adjoint_agrees_with_forward() {
    compare(0.0);
}

/// With a 170 µm glass coverslip between air and tissue (two more Fresnel interfaces).
#[test]
fn adjoint_agrees_with_forward_under_a_coverslip() {
    compare(170.0);
}

fn compare(coverslip_um: f64) {
    let f = scene(McMethod::Forward, 400_000, 1, coverslip_um);
    let a = scene(McMethod::Adjoint, 40_000, 2, coverslip_um);
    println!("forward: {:?}\nadjoint: {:?}", f.stats, a.stats);
    // total flux into the pupil within the field of view
    let z = (f.stats.pupil_flux - a.stats.pupil_flux)
        / f.stats.pupil_flux_err.hypot(a.stats.pupil_flux_err);
    println!("pupil flux z = {z:.2}");
    assert!(f.stats.pupil_flux > 0.0 && a.stats.pupil_flux > 0.0);
    assert!(
        z.abs() < 4.0,
        "pupil flux: forward {} ± {}, adjoint {} ± {}",
        f.stats.pupil_flux,
        f.stats.pupil_flux_err,
        a.stats.pupil_flux,
        a.stats.pupil_flux_err
    );
    // cell by cell: chi-square of the differences
    let (mut chi2, mut dof) = (0.0, 0);
    for ((ff, fe), (aa, ae)) in f
        .flux
        .iter()
        .zip(f.flux_err.iter())
        .zip(a.flux.iter().zip(a.flux_err.iter()))
    {
        if *fe > 0.0 && *ae > 0.0 {
            chi2 += (ff - aa).powi(2) / (fe * fe + ae * ae);
            dof += 1;
        }
    }
    println!("chi2 = {chi2:.1} over {dof} cells");
    assert!(dof >= 20, "{dof}");
    // mirror-paired cells are counted twice; the bound stays generous but catches a factor error
    assert!(
        chi2 < 2.0 * dof as f64 + 20.0,
        "chi2 {chi2} for {dof} cells"
    );
}
