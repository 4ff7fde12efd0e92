//! `qobm bench <kind>`: benchmarks. `qobm bench recon` — speed against error of the
//! reconstruction methods on multi-slice data with camera noise.
//!
//! Scenes: 3 µm Δn 0.01 bead, 6 µm Δn 0.005 bead, the seed bead (3 µm polystyrene in
//! Meltmount, Δn = 1.581 − 1.533 = 0.048) on a 40×96×96 grid of 0.4×0.12×0.12 µm.
//! Camera: 20,000 e⁻ background, read noise 2 e⁻, 1 frame per plane (no averaging).
//! OTFs from otf3d with the same lobe source the simulation used. Times are wall-clock
//! in this process; "FFT-eq" divides by one complex 3D FFT of the padded size.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use ndarray::{Array2, Array3, ArrayView3};
use qobm_core::fft::{self, Direction, PadMode};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, Volume, C32};
use qobm_optics::{otf2d, pair};
use qobm_recon::metrics::{bead_metrics, Bead, BeadMetrics};
use qobm_recon::pipeline::default_source;
use qobm_recon::{
    effective_slice_um, stack2d, subtract, tv, Alpha, SubtractOptions, TikhonovPlan, TvOptions,
};
use qobm_sim::camera::{expose, Camera};
use qobm_sim::multislice::{bin_source_points, multislice, MultisliceOptions};

/// Arguments of `qobm bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Which benchmark.
    #[command(subcommand)]
    pub kind: Kind,
}

/// Benchmark kinds (others may add theirs here).
#[derive(clap::Subcommand, Debug)]
pub enum Kind {
    /// Reconstruction speed against error (multi-slice beads, camera noise)
    Recon {
        /// Output folder for table.md and error_vs_time.png.
        #[arg(long, default_value = "bench-recon")]
        out: PathBuf,
        /// Focus planes of the simulated stacks (0.4 µm apart, beads at the centre); the
        /// acceptance scenes have 40, deeper stacks show how the methods depend on depth.
        #[arg(long, default_value_t = 40)]
        planes: usize,
    },
    /// Cost (FFT-equivalents) and peak memory (bytes per voxel) of one Tikhonov solve
    Tikhonov(super::bench_tikhonov::Args),
    /// Fast otf3d against one complex 3D FFT of the same size, and fast vs reference accuracy
    Otf {
        /// Small sizes only (32×128×128; the default is 64×256×256 and 128×512×512).
        #[arg(long)]
        quick: bool,
        /// Repeats per size (the best is kept).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
}

/// Runs the chosen benchmark.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    match args.kind {
        Kind::Recon { out, planes } => bench_recon(&out, planes, &g.job),
        Kind::Tikhonov(a) => super::bench_tikhonov::run(a, &g.job),
        Kind::Otf { quick, repeats } => {
            let sizes: Vec<[usize; 3]> = if quick {
                vec![[32, 128, 128]]
            } else {
                vec![[64, 256, 256], [128, 512, 512]]
            };
            let rows = qobm_optics::bench::bench_otf(&sizes, Some([32, 64, 64]), repeats.max(1))?;
            println!("threads: {}", rayon::current_num_threads());
            print!("{}", qobm_optics::bench::bench_table(&rows));
            Ok(())
        }
    }
}

/// Median wall time of `n` runs of `f` (s).
fn median_secs(n: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
    let mut t = Vec::with_capacity(n);
    for _ in 0..n.max(1) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64());
    }
    Ok(super::bench_tikhonov::stats(t)[0])
}

struct Row {
    scene: String,
    method: String,
    secs: f64,
    m: Option<BeadMetrics>,
}

fn bench_recon(out_dir: &std::path::Path, planes: usize, job: &Job) -> anyhow::Result<()> {
    let job = job.clone();
    let optics = Optics::new(0.72, 1.533, 0.7)?;
    if planes < 16 {
        anyhow::bail!("--planes {planes}: the 6 µm bead needs at least 16 planes of 0.4 µm");
    }
    let grid = Grid::new([planes, 96, 96], [0.4, 0.12, 0.12])?;
    let v = grid.voxel_um();
    let c = qobm_sim::phantom::center_of(&grid);
    let src = default_source(&grid, &optics)?;
    let az = [0.0, 90.0, 180.0, 270.0];
    let weights: Vec<_> = az.iter().map(|&a| src.rotated(a)).collect();
    let wv: Vec<_> = weights.iter().map(|s| s.weights()).collect();
    let points = bin_source_points(&wv, &grid, &optics, 1)?;
    let cam = Camera {
        photons_bg: 20_000.0,
        read_noise_e: 2.0,
        frames: 1,
        seed: 3,
        ..Default::default()
    };
    // OTFs (two pairs) as the reconstruction pipeline builds them, and 2D OTFs.
    let t = Instant::now();
    let otfs = super::bench_tikhonov::pair_otfs(&grid, &optics, &job)?;
    let t_otf = t.elapsed().as_secs_f64();
    let pad = otfs[0].pad;
    let t2: Vec<Array2<C32>> = [0.0, 90.0]
        .iter()
        .map(|&a| otf2d(&grid, &optics, &pair(&src, a)))
        .collect::<Result<_, _>>()?;
    // One 3D FFT of the padded size (complex, in place), best of 3.
    let mut buf = Array3::<C32>::from_elem((pad[0], pad[1], pad[2]), C32::new(1.0, 0.5));
    let mut t_fft = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        fft::fft3(&mut buf, Direction::Forward);
        t_fft = t_fft.min(t.elapsed().as_secs_f64());
    }
    drop(buf);
    let ov: Vec<_> = otfs.iter().map(|o| o.data.view()).collect();
    let plan = TikhonovPlan::new(&ov, grid.shape(), PadMode::Zero)?;
    // stack2d's slice thickness, calibrated from the 3D OTF (seed Eq. 3's Δz).
    let dz_slice = effective_slice_um(&ov, v[0])?;
    drop(ov);
    drop(otfs);
    eprintln!(
        "grid {:?} padded {:?}; otf3d x2 {t_otf:.1} s; one 3D FFT {t_fft:.3} s; stack2d slice {dz_slice:.2} µm",
        grid.shape(),
        pad
    );
    let scenes = [
        ("3um_dn0.01", 1.5, 0.01),
        ("6um_dn0.005", 3.0, 0.005),
        ("seed_3um_dn0.048", 1.5, 0.048),
    ];
    let mut rows: Vec<Row> = Vec::new();
    let mut notes: Vec<String> = Vec::new();
    for (name, r, dn) in scenes {
        let truth = qobm_sim::phantom::sphere(&grid, c, r, dn);
        let bead = Bead {
            center_um: c,
            radius_um: r,
            dn,
        };
        let t = Instant::now();
        let ms = multislice(
            truth.view(),
            &grid,
            &optics,
            &points,
            &MultisliceOptions::default(),
            &job,
        )?;
        eprintln!(
            "{name}: multislice {:.1} s ({} source points)",
            t.elapsed().as_secs_f64(),
            ms.points
        );
        let mut frames: Vec<Volume<f32>> = Vec::new();
        for (l, st) in ms.stacks.iter().enumerate() {
            let (a, _) = expose(st.view(), ms.i0[l], &cam, l as u32)?;
            frames.push(Volume::new(grid, a)?);
        }
        let so = SubtractOptions {
            offset_adu: cam.offset_adu as f32,
            ..Default::default()
        };
        let t = Instant::now();
        let d0 = subtract(&frames[0], &frames[2], &so)?;
        let d1 = subtract(&frames[1], &frames[3], &so)?;
        rows.push(Row {
            scene: name.into(),
            method: "raw DPC (subtract)".into(),
            secs: t.elapsed().as_secs_f64(),
            m: None,
        });
        let views: [ArrayView3<f32>; 2] = [d0.view(), d1.view()];
        // line profiles through the bead centre (seed Fig. 2c–d), one per method of record
        let lp = |x: &Array3<f32>| -> anyhow::Result<qobm_recon::metrics::LineProfiles> {
            Ok(qobm_recon::metrics::line_profiles(x.view(), &grid, c)?)
        };
        let mut profiles = vec![(
            "truth",
            qobm_recon::metrics::line_profiles(truth.view(), &grid, c)?,
        )];
        let met = |x: &Array3<f32>| bead_metrics(x.view(), &grid, &bead, Some(truth.view())).ok();
        // stack2d: GCV and larger α (the seed's hollow bead is a loss of low frequencies;
        // here it appears only once α suppresses most of the low-frequency content)
        for (lab, rule) in [
            ("GCV", Alpha::Gcv),
            ("a_rel=1e-2", Alpha::Relative(1e-2)),
            ("a_rel=1e-1", Alpha::Relative(1e-1)),
            ("a_rel=0.3", Alpha::Relative(0.3)),
            ("a_rel=1", Alpha::Relative(1.0)),
            ("a_rel=3", Alpha::Relative(3.0)),
        ] {
            let t = Instant::now();
            let (x, _) = stack2d(
                &views,
                &[t2[0].view(), t2[1].view()],
                rule,
                optics.k0(),
                dz_slice,
                &job,
            )?;
            let secs = t.elapsed().as_secs_f64();
            if matches!(rule, Alpha::Gcv) {
                profiles.push(("stack2d", lp(&x)?));
            }
            rows.push(Row {
                scene: name.into(),
                method: format!("stack2d ({lab}, Δz {dz_slice:.2} µm)"),
                secs,
                m: met(&x),
            });
        }
        // Tikhonov: quarter-decade α sweep (the RMSE-best α), auto rules, TV.
        let mut sweep = Vec::new();
        for i in 0..=16 {
            let e = -5.0 + 0.25 * i as f64;
            let a = 10f64.powf(e);
            let (x, _) = plan.solve(&views, Alpha::Relative(a), &job)?;
            let m = met(&x);
            sweep.push((a, m.map_or(f64::NAN, |m| m.rel_rmse)));
            if i % 2 == 0 {
                let s = median_secs(3, || Ok(plan.solve(&views, Alpha::Relative(a), &job).map(|_| ())?))?;
                rows.push(Row {
                    scene: name.into(),
                    method: format!("tikhonov a_rel=1e{e}"),
                    secs: s,
                    m,
                });
            }
        }
        let best = sweep
            .iter()
            .cloned()
            .fold((f64::NAN, f64::INFINITY), |b, p| if p.1 < b.1 { p } else { b });
        let mut t_gcv = f64::NAN;
        for (lab, rule) in [
            ("tikhonov auto (GCV)", Alpha::Gcv),
            ("tikhonov discrepancy", Alpha::Discrepancy { tau: 1.0 }),
        ] {
            let (x, ch) = plan.solve(&views, rule, &job)?;
            let s = median_secs(3, || Ok(plan.solve(&views, rule, &job).map(|_| ())?))?;
            if rule == Alpha::Gcv {
                t_gcv = s;
                profiles.push(("tikhonov", lp(&x)?));
            }
            let ratio = ch.alpha_rel / best.0;
            notes.push(format!(
                "{name}: {lab} α_rel {:.2e}, RMSE-best α_rel {:.2e} (quarter-decade sweep): ratio {:.2} ({} a factor 3)",
                ch.alpha_rel,
                best.0,
                ratio,
                if (1.0 / 3.0..=3.0).contains(&ratio) { "within" } else { "NOT within" }
            ));
            rows.push(Row {
                scene: name.into(),
                method: format!("{lab} a_rel={:.1e}", ch.alpha_rel),
                secs: s,
                m: met(&x),
            });
        }
        let d = TvOptions::default();
        let tv_runs = [10, d.max_iter, 30, 60, 150]
            .map(|it| (it, d.z_weight))
            .into_iter()
            .chain([0.5, 0.25].map(|w| (d.max_iter, w)));
        for (it, z_weight) in tv_runs {
            let o = TvOptions {
                voxel_um: v,
                max_iter: it,
                tol: 0.0,
                z_weight,
                ..Default::default()
            };
            let default = it == d.max_iter && z_weight == d.z_weight;
            let t = Instant::now();
            let r = tv(&plan, &views, &o, &job)?;
            let mut s = t.elapsed().as_secs_f64();
            if default {
                profiles.push(("tv", lp(&r.x)?));
                // The cost ratio: 5 repeats, each a GCV Tikhonov solve timed right before a
                // TV run, the median of the per-repeat ratios (a solve takes milliseconds at
                // this size, so load changes between separate medians move the ratio).
                let (mut tt, mut ratios) = (Vec::new(), Vec::new());
                for _ in 0..5 {
                    let a = median_secs(1, || Ok(plan.solve(&views, Alpha::Gcv, &job).map(|_| ())?))?;
                    let b = median_secs(1, || Ok(tv(&plan, &views, &o, &job).map(|_| ())?))?;
                    tt.push(b);
                    ratios.push(b / a);
                }
                s = super::bench_tikhonov::stats(tt)[0];
                let [rm, rmin, rmax] = super::bench_tikhonov::stats(ratios);
                notes.push(format!(
                    "{name}: TV default ({it} it) {s:.3} s = {rm:.0}× a GCV Tikhonov solve (median of 5 back-to-back pairs, range {rmin:.0}–{rmax:.0}×; median solve {t_gcv:.3} s)"
                ));
            }
            rows.push(Row {
                scene: name.into(),
                method: format!(
                    "tv {it} it (λ {:.0e}, ridge {:.0e}, mean ridge {:.0e}, relax {}, warm GCV{}){}",
                    o.lambda,
                    o.ridge,
                    o.mean_ridge,
                    o.relax,
                    if z_weight == d.z_weight {
                        String::new()
                    } else {
                        format!(", z weight {z_weight}")
                    },
                    if default { " default" } else { "" }
                ),
                secs: s,
                m: met(&r.x),
            });
        }
        std::fs::create_dir_all(out_dir)?;
        let named: Vec<(&str, &qobm_recon::metrics::LineProfiles)> =
            profiles.iter().map(|(n, p)| (*n, p)).collect();
        qobm_recon::metrics::write_profiles(&out_dir.join(format!("profiles_{name}")), &named)?;
    }
    // Table.
    let mut out = String::new();
    out += &format!(
        "grid [z,y,x] = {:?} × [{}, {}, {}] µm, padded {:?}; one 3D FFT (complex, padded) = {:.3} s; otf3d ×2 = {:.1} s\n\n",
        grid.shape(), v[0], v[1], v[2], pad, t_fft, t_otf
    );
    out += "| scene | method | s | FFT-eq | rel. RMSE | core Δn err % | OPL err % | FWHM_x µm | FWHM_z/true | halo Δn | centre/edge |\n|---|---|---|---|---|---|---|---|---|---|---|\n";
    for r in &rows {
        let f = |v: f64, p: usize| {
            if v.is_finite() {
                format!("{v:.p$}")
            } else {
                "—".into()
            }
        };
        match r.m {
            Some(m) => {
                out += &format!(
                    "| {} | {} | {:.3} | {:.1} | {} | {} | {} | {} | {} | {} | {} |\n",
                    r.scene,
                    r.method,
                    r.secs,
                    r.secs / t_fft,
                    f(m.rel_rmse, 3),
                    f(m.core_err_pct, 1),
                    f(m.opl_err_pct, 1),
                    f(m.fwhm_x_um, 2),
                    f(m.fwhm_z_ratio, 2),
                    f(m.halo_dn, 4),
                    f(m.centre_edge, 2)
                )
            }
            None => {
                out += &format!(
                    "| {} | {} | {:.3} | {:.1} | — | — | — | — | — | — | — |\n",
                    r.scene,
                    r.method,
                    r.secs,
                    r.secs / t_fft
                )
            }
        }
    }
    out += "\n";
    for n in &notes {
        out += &format!("- {n}\n");
    }
    print!("{out}");
    let dir = out_dir;
    std::fs::create_dir_all(dir)?;
    std::fs::File::create(dir.join("table.md"))?.write_all(out.as_bytes())?;
    // Error against time (scene 1): one point per method, log axes.
    let plot = rows
        .iter()
        .filter(|r| r.scene == scenes[0].0)
        .filter_map(|r| r.m.map(|m| (r, m.rel_rmse)))
        .fold(
            qobm_core::plot::LinePlot::new("time (s)", "relative RMSE")
                .title(format!("error against time, {}", scenes[0].0))
                .log_x()
                .log_y(),
            |p, (r, e)| p.points(r.method.as_str(), &[r.secs], &[e]),
        );
    plot.write_png(&dir.join("error_vs_time.png"))?;
    eprintln!("wrote {}", dir.display());
    Ok(())
}
