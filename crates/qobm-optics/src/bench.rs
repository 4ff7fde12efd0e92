//! The OTF benchmark behind `examples/otf_bench.rs` (and `qobm bench otf` once wired).

use std::time::Instant;

use ndarray::Array3;
use qobm_core::fft::{self, Direction};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};

use crate::{otf3d, pair, Method, OtfOptions, Result, Source};

/// One measured row.
#[derive(Debug, Clone)]
pub struct BenchRow {
    /// What was timed.
    pub case: String,
    /// The (padded = requested, padding 0) shape `[nz, ny, nx]`.
    pub shape: [usize; 3],
    /// Best wall time of the timed repetitions (s).
    pub seconds: f64,
    /// Best wall time of one complex 3D FFT of the same shape, same process (s).
    pub fft3_seconds: f64,
    /// A free note (speed-up, agreement).
    pub note: String,
}

impl BenchRow {
    /// Cost in units of one 3D FFT of the same size.
    pub fn fft_equivalents(&self) -> f64 {
        self.seconds / self.fft3_seconds
    }
}

fn best<T>(reps: usize, mut f: impl FnMut() -> Result<T>) -> Result<(f64, T)> {
    let mut out = None;
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        let r = f()?;
        best = best.min(t.elapsed().as_secs_f64());
        out = Some(r);
    }
    // reps ≥ 1, so out is set
    out.map(|r| (best, r))
        .ok_or_else(|| crate::OpticsError::invalid("reps", reps, "must be >= 1"))
}

fn fft3_time(shape: [usize; 3], reps: usize) -> Result<f64> {
    let mut a = Array3::<C32>::from_elem((shape[0], shape[1], shape[2]), C32::new(1.0, 0.5));
    fft::fft3(&mut a, Direction::Forward); // plans + first touch
    let (t, _) = best(reps, || {
        fft::fft3(&mut a, Direction::Forward);
        Ok(())
    })?;
    Ok(t)
}

fn setup(shape: [usize; 3]) -> Result<(Grid, Optics, crate::Illumination)> {
    // DESIGN.md defaults: λ0 0.72 µm, n0 1.40, NA 0.7, 0.108 µm pixels; dz 0.5 µm
    let g = Grid::new(shape, [0.5, 0.108, 0.108])?;
    let o = Optics::new(0.72, 1.4, 0.7)?;
    let s = Source::lobe(&g, &o, 0.55, 0.0, 0.25)?;
    Ok((g, o, pair(&s, 0.0)))
}

/// Times the fast 3D OTF (padding 0, so the OTF grid is `shape`) against one complex 3D
/// FFT of the same shape for each of `sizes`, and — when `compare` is given — the fast
/// against the reference evaluation on that shape (with their q_z-projection agreement).
pub fn bench_otf(
    sizes: &[[usize; 3]],
    compare: Option<[usize; 3]>,
    reps: usize,
) -> Result<Vec<BenchRow>> {
    let mut rows = Vec::new();
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    if let Some(shape) = compare {
        let (g, o, il) = setup(shape)?;
        let fft3_seconds = fft3_time(shape, reps)?;
        let (tf, f) = best(reps, || otf3d(&g, &o, &il, &opts, &Job::silent()))?;
        let ropts = OtfOptions {
            method: Method::Reference,
            ..opts
        };
        let (tr, r) = best(reps, || otf3d(&g, &o, &il, &ropts, &Job::silent()))?;
        let (pf, pr) = (
            f.data.sum_axis(ndarray::Axis(0)),
            r.data.sum_axis(ndarray::Axis(0)),
        );
        let m = pr.iter().fold(0f32, |a, v| a.max(v.norm()));
        let e = pf
            .iter()
            .zip(pr.iter())
            .fold(0f32, |a, (x, y)| a.max((x - y).norm()))
            / m;
        rows.push(BenchRow {
            case: "otf3d reference".into(),
            shape,
            seconds: tr,
            fft3_seconds,
            note: String::new(),
        });
        // The reference's q_z binning needs 8× finer q_z sampling (pad_z = 7·nz) before its
        // forward images agree with the fast ones to < 1% (tests/otf_reference_vs_fast.rs).
        let fine = OtfOptions {
            pad_z: Some(7 * shape[0]),
            ..ropts
        };
        let (tfine, _) = best(reps, || otf3d(&g, &o, &il, &fine, &Job::silent()))?;
        let fine_shape = [8 * shape[0], shape[1], shape[2]];
        rows.push(BenchRow {
            case: format!("otf3d reference, pad_z {}", 7 * shape[0]),
            shape: fine_shape,
            seconds: tfine,
            fft3_seconds: fft3_time(fine_shape, reps)?,
            note: "q_z fine enough for < 1% forward-image agreement with fast".into(),
        });
        rows.push(BenchRow {
            case: "otf3d fast".into(),
            shape,
            seconds: tf,
            fft3_seconds,
            note: format!(
                "speed-up ×{:.0} vs reference; q_z-projections agree to {e:.1e} (max rel)",
                tr / tf
            ),
        });
    }
    for &shape in sizes {
        let (g, o, il) = setup(shape)?;
        let fft3_seconds = fft3_time(shape, reps)?;
        let _ = otf3d(&g, &o, &il, &opts, &Job::silent())?; // warm-up (plans)
        let (t, _) = best(reps, || otf3d(&g, &o, &il, &opts, &Job::silent()))?;
        rows.push(BenchRow {
            case: "otf3d fast".into(),
            shape,
            seconds: t,
            fft3_seconds,
            note: String::new(),
        });
    }
    Ok(rows)
}

/// The rows as a Markdown table.
pub fn bench_table(rows: &[BenchRow]) -> String {
    let mut s = String::from("| case | shape [z,y,x] | time (s) | one 3D FFT (s) | cost (3D-FFT equivalents) | note |\n|---|---|---|---|---|---|\n");
    for r in rows {
        s.push_str(&format!(
            "| {} | {}×{}×{} | {:.4} | {:.4} | {:.2} | {} |\n",
            r.case,
            r.shape[0],
            r.shape[1],
            r.shape[2],
            r.seconds,
            r.fft3_seconds,
            r.fft_equivalents(),
            r.note
        ));
    }
    s
}
