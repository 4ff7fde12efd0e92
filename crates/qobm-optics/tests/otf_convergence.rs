//! Convergence under grid refinement: doubling the lateral field of view (halving the
//! frequency pitch of the source/pupil lattice) changes the q_z-projected OTF less and
//! less; the stated bound is on the finest step.

use ndarray::{Array2, Axis};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{otf3d, pair, OtfOptions, Source};

fn projected(n: usize) -> Array2<C32> {
    let g = Grid::new([4, n, n], [0.3, 0.12, 0.12]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let il = pair(&Source::lobe(&g, &o, 0.45, 0.0, 0.25).unwrap(), 0.0);
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    let t = otf3d(&g, &o, &il, &opts, &Job::silent()).unwrap();
    // Σ_kz T Δq_z = h(q, z = 0): independent of the z sampling
    let dqz = 1.0 / (4.0 * 0.3);
    t.data.sum_axis(Axis(0)).map(|v| v * dqz as f32)
}

/// max |fine − coarse| / max |coarse| at the coarse lattice points (fine index 2k).
fn step(coarse: &Array2<C32>, fine: &Array2<C32>) -> f64 {
    let n = coarse.dim().0;
    let m = 2 * n;
    let mx = coarse.iter().fold(0f32, |a, v| a.max(v.norm())) as f64;
    let mut e = 0f64;
    for y in 0..n {
        for x in 0..n {
            let sy = if y < n.div_ceil(2) {
                y as i64
            } else {
                y as i64 - n as i64
            };
            let sx = if x < n.div_ceil(2) {
                x as i64
            } else {
                x as i64 - n as i64
            };
            let (fy, fx) = (
                (2 * sy).rem_euclid(m as i64) as usize,
                (2 * sx).rem_euclid(m as i64) as usize,
            );
            e = e.max((fine[[fy, fx]] - coarse[[y, x]]).norm() as f64);
        }
    }
    e / mx
}

#[test]
fn projected_otf_converges_with_lateral_refinement() {
    let (a, b, c) = (projected(40), projected(80), projected(160));
    let (e1, e2) = (step(&a, &b), step(&b, &c));
    eprintln!("refinement 40→80: {e1:.4}, 80→160: {e2:.4}");
    assert!(e2 < e1, "not converging: {e1} then {e2}");
    assert!(e2 < 0.05, "finest step changes the projected OTF by {e2}");
}
