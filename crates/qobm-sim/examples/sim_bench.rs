//! Simulation benchmark: multi-slice and first-Born times for the seed-bead scene
//! (64×256×256, 4 LEDs) and the error of the source stride against stride 1.
//!
//! ```text
//! cargo run --release -p qobm-sim --example sim_bench -- [STRIDE...]   # default: 1 2 3 4 6
//! ```
//! Prints Markdown table rows. The error is the relative L2 of LED a's contrast I/I0 − 1
//! against the stride-1 (every grid point of S) multi-slice stack.

use std::time::Instant;

use ndarray::{Array2, Array3};
use qobm_core::progress::Job;
use qobm_optics::Source;
use qobm_sim::born::born_stack;
use qobm_sim::multislice::{bin_source_points, multislice, MultisliceOptions};
use qobm_sim::simulate::{default_source, max_phase_delay_rad, named_scene};

/// CPU seconds (user + system, all threads) of this process so far, from /proc (Linux);
/// NaN elsewhere. Reported beside wall time because the benchmark machine is shared.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name: utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map(|x| x.1).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (ticks(11) + ticks(12)) / 100.0
}

fn rel_l2(a: &Array3<f64>, b: &Array3<f64>) -> f64 {
    let num: f64 = a.iter().zip(b.iter()).map(|(x, y)| (x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

fn main() {
    let mut strides: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|s| s.parse().ok())
        .collect();
    if strides.is_empty() {
        strides = vec![1, 2, 3, 4, 6];
    }
    strides.sort_unstable();
    let scene = named_scene("seed-bead").expect("scene");
    let grid = *scene.dn.grid();
    let o = scene.optics;
    let threads = rayon::current_num_threads();
    println!(
        "seed-bead {:?} voxel {:?} um, phi_max {:.2} rad, {threads} threads",
        grid.shape(),
        grid.voxel_um(),
        max_phase_delay_rad(&scene.dn, &o)
    );
    let src = default_source(&grid, &o, 0.4, 0.5).expect("source");
    let sources: Vec<Source> = [0.0, 90.0, 180.0, 270.0]
        .iter()
        .map(|&a| src.rotated(a))
        .collect();
    let w: Vec<_> = sources.iter().map(|s| s.weights()).collect();
    let job = Job::silent();
    let mut reference: Option<Array3<f64>> = None;
    println!(
        "| model | stride | source points | wall (s) | CPU (s) | rel. L2 of LED a's I/I0−1 vs stride {} |",
        strides[0]
    );
    println!("|---|---|---|---|---|---|");
    let mut at_default = None;
    for &s in &strides {
        let pts = bin_source_points(&w, &grid, &o, s).expect("points");
        let (t, c) = (Instant::now(), cpu_seconds());
        let out = multislice(
            scene.dn.view(),
            &grid,
            &o,
            &pts,
            &MultisliceOptions::default(),
            &job,
        )
        .expect("multislice");
        let (secs, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        let m: Array3<f64> = out.stacks[0].mapv(|x| x as f64 / out.i0[0] - 1.0);
        let err = match &reference {
            None => {
                reference = Some(m.clone());
                "reference".to_string()
            }
            Some(r) => format!("{:.4}", rel_l2(&m, r)),
        };
        println!(
            "| multi-slice (4 LEDs) | {s} | {} | {secs:.1} | {cpu:.1} | {err} |",
            pts.points.len()
        );
        if s == 3 {
            let [_, ny, nx] = grid.shape();
            let mut wa = Array2::<f64>::zeros((ny, nx));
            for p in &pts.points {
                wa[[p.iy, p.ix]] = p.w[0];
            }
            at_default = Some((m, Source::from_weights(&grid, wa).expect("source")));
        }
    }
    let (t, c) = (Instant::now(), cpu_seconds());
    let mut born_a = None;
    for (i, s) in sources.iter().enumerate() {
        let b = born_stack(scene.dn.view(), &grid, &o, s, &job).expect("born");
        if i == 0 {
            born_a = Some(b);
        }
    }
    let (secs, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
    println!("| first-Born (4 LEDs, 4 OTFs) | – | every point | {secs:.1} | {cpu:.1} | – |");
    if let (Some((m_ms, binned)), Some(_)) = (at_default, born_a) {
        // Same (stride-3 binned) source for both models.
        let b = born_stack(scene.dn.view(), &grid, &o, &binned, &job)
            .expect("born")
            .mapv(|x| x as f64 - 1.0);
        println!("seed bead, stride 3: rel. L2 of I/I0−1, multi-slice vs first-Born (same source) = {:.3}", rel_l2(&m_ms, &b));
    }
}
