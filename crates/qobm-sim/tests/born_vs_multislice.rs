//! Multi-slice against first-Born (two independent codes: the split-step propagator here and
//! the 3D OTF of qobm-optics): they agree in the weak limit, differ by the Born error for the
//! weak beads, and disagree for the seed bead.

use ndarray::{Array2, Array3, Axis};
use qobm_core::{progress::Job, Grid, Optics, Volume};
use qobm_optics::Source;
use qobm_sim::born::born_stack;
use qobm_sim::multislice::{bin_source_points, multislice, MultisliceOptions};
use qobm_sim::phantom::{center_of, sphere};
use qobm_sim::simulate::{default_source, max_phase_delay_rad, named_scene_scaled};

struct Cmp {
    /// Relative L2 of the contrast I/I0 − 1 (multi-slice vs Born).
    rel: f64,
    /// The same with the Born stack flipped in z (wrong propagation direction).
    rel_flipped: f64,
    /// Peak |I/I0 − 1| of multi-slice.
    peak: f64,
}

fn compare(label: &str, dn: &Volume<f32>, o: &Optics, stride: usize) -> Cmp {
    let grid: Grid = *dn.grid();
    let src = default_source(&grid, o, 0.4, 0.5).unwrap();
    let pts = bin_source_points(&[src.weights()], &grid, o, stride).unwrap();
    // Both models see exactly the same (binned) source on the same lattice.
    let [_, ny, nx] = grid.shape();
    let mut w = Array2::<f64>::zeros((ny, nx));
    for p in &pts.points {
        w[[p.iy, p.ix]] = p.w[0];
    }
    let binned = Source::from_weights(&grid, w).unwrap();
    let ms = multislice(
        dn.view(),
        &grid,
        o,
        &pts,
        &MultisliceOptions::default(),
        &Job::silent(),
    )
    .unwrap();
    let m_ms: Array3<f64> = ms.stacks[0].mapv(|x| x as f64 / ms.i0[0] - 1.0);
    let m_born: Array3<f64> = born_stack(dn.view(), &grid, o, &binned, &Job::silent())
        .unwrap()
        .mapv(|x| x as f64 - 1.0);
    let rel = |b: &Array3<f64>| {
        let num: f64 = m_ms
            .iter()
            .zip(b.iter())
            .map(|(a, b)| (a - b).powi(2))
            .sum();
        let den: f64 = b.iter().map(|b| b * b).sum();
        (num / den).sqrt()
    };
    let mut flipped = m_born.clone();
    flipped.invert_axis(Axis(0));
    let c = Cmp {
        rel: rel(&m_born),
        rel_flipped: rel(&flipped),
        peak: m_ms.iter().fold(0.0f64, |m, &x| m.max(x.abs())),
    };
    println!(
        "{label} ({:?}, stride {stride}, {} points): rel L2 = {:.4} (z-flipped Born: {:.3}), peak |I/I0-1| = {:.4}, phi_max = {:.3} rad",
        grid.shape(),
        pts.points.len(),
        c.rel,
        c.rel_flipped,
        c.peak,
        max_phase_delay_rad(dn, o)
    );
    c
}

#[test]
fn weak_limit_multislice_and_first_born_agree_and_pin_the_z_direction() {
    // The weak-bead geometry with Δn = 0.001 (φ_max = 0.026 rad): Born's own error is ~0.5 %.
    let s = named_scene_scaled("weak-bead", 1.0).unwrap();
    let dn = sphere(s.dn.grid(), center_of(s.dn.grid()), 1.5, 0.001);
    let c = compare("weak limit", &dn, &s.optics, 3);
    assert!(c.peak > 1e-3, "the bead must make contrast ({})", c.peak);
    assert!(c.rel <= 0.015, "relative L2 {} > 1.5 %", c.rel);
    assert!(
        c.rel_flipped > 0.5,
        "a z-flipped Born stack must not fit ({})",
        c.rel_flipped
    );
}

#[test]
fn weak_bead_multislice_is_within_the_born_error_of_first_born() {
    // 3 µm, Δn 0.01, φ_max = 0.25 rad: the difference is Born's second-order error, which grows
    // linearly with Δn (0.6 % at Δn 0.001 above); measured 5.7 %.
    let s = named_scene_scaled("weak-bead", 1.0).unwrap();
    let c = compare("weak-bead", &s.dn, &s.optics, 3);
    assert!(c.peak > 0.01);
    assert!(c.rel <= 0.07, "relative L2 {} > 7 %", c.rel);
}

#[test]
fn half_contrast_weak_bead_meets_the_five_percent_bound() {
    // The bound (relative L2 <= 5 %) for a weak bead: 3 µm at Δn 0.005
    // (φ_max = 0.13 rad), where Born's second-order error is about half the Δn 0.01 case's.
    let s = named_scene_scaled("weak-bead", 1.0).unwrap();
    let dn = sphere(s.dn.grid(), center_of(s.dn.grid()), 1.5, 0.005);
    let c = compare("weak-bead dn 0.005", &dn, &s.optics, 3);
    eprintln!("weak-bead dn 0.005: relative L2 {:.4}", c.rel);
    assert!(c.peak > 5e-3, "the bead must make contrast ({})", c.peak);
    assert!(c.rel <= 0.05, "relative L2 {} > 5 %", c.rel);
}

#[test]
fn seed_bead_multislice_disagrees_with_first_born() {
    // The 10 µm bead (Δn 0.048, φ_max = 4.2 rad) on a half-size grid (32×128×128): it fits.
    let s = named_scene_scaled("seed-bead", 0.5).unwrap();
    let c = compare("seed-bead", &s.dn, &s.optics, 4);
    assert!(
        c.rel > 0.3,
        "first-Born should fail for the seed bead, rel L2 only {}",
        c.rel
    );
}
