//! `qobm bench <kind>`: benchmarks. `qobm bench recon` — speed against error of the
//! reconstruction methods on multi-slice data with camera noise.
//!
//! `--suite tuned` (default): the three scenes the TV defaults and the README headline were
//! tuned on — 3 µm Δn 0.01 bead, 6 µm Δn 0.005 bead, the seed bead (3 µm polystyrene in
//! Meltmount, Δn = 1.581 − 1.533 = 0.048) on a 40×96×96 grid of 0.4×0.12×0.12 µm.
//! `--suite held-out`: scenes used for no tuning and source-model mismatch
//! (`bench_heldout.rs`). Camera: 20,000 e⁻ background, read noise 2 e⁻, 1 frame per plane
//! (no averaging). OTFs from otf3d with the default lobe source; times are wall-clock in
//! this process; "FFT-eq" divides by one complex 3D FFT of the padded size.

#[path = "bench_wide.rs"]
pub mod bench_wide;
#[path = "bench_heldout.rs"]
mod heldout;
#[path = "bench_scenes.rs"]
mod scenes;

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
    effective_slice_um, stack2d, subtract, tv, Alpha, PlaneMeans, SubtractOptions, TikhonovPlan,
    TvOptions,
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
        /// Which scenes: the tuned ones, the held-out ones (with source mismatch), or both.
        #[arg(long, value_enum, default_value_t = Suite::Tuned)]
        suite: Suite,
        /// Held-out suite at small sizes (24 or 32 planes of 48×48, lengths halved,
        /// a short Monte Carlo run) for tests; ignored by the tuned suite.
        #[arg(long)]
        quick: bool,
    },
    /// Cost (FFT-equivalents) and peak memory (bytes per voxel) of one Tikhonov solve
    Tikhonov(super::bench_tikhonov::Args),
    /// The seed's field size end to end: a periodic-bead BigTIFF acquisition reconstructed tiled
    /// (or, with --auto, as `qobm reconstruct` chooses: the whole field on the OTF's band)
    Wide(bench_wide::Args),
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

/// The scene sets of `qobm bench recon`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Suite {
    /// The three scenes the defaults were tuned on.
    Tuned,
    /// Scenes and source models used for no tuning.
    HeldOut,
    /// Both.
    All,
}

/// Runs the chosen benchmark.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    match args.kind {
        Kind::Recon {
            out,
            planes,
            suite,
            quick,
        } => {
            if suite != Suite::HeldOut {
                bench_recon(&out, planes, &g.job)?;
            }
            if suite != Suite::Tuned {
                heldout::run(&out, quick, &g.job)?;
            }
            Ok(())
        }
        Kind::Tikhonov(a) => super::bench_tikhonov::run(a, &g.job),
        Kind::Wide(a) => bench_wide::run(a, g),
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

/// The row label of a TV run: iterations, the options and the plane-mean rule, the
/// settings that differ from the defaults spelled out.
pub(super) fn tv_label(o: &TvOptions, default: bool) -> String {
    let d = TvOptions::default();
    let pm = match o.plane_means {
        PlaneMeans::Ridge => "planes: ridge".to_string(),
        PlaneMeans::Background { rim_um, dn } if rim_um == 0.0 && dn == 0.0 => {
            "planes: bg pad".to_string()
        }
        PlaneMeans::Background { rim_um, dn } => format!("planes: bg {rim_um} µm rim, Δn {dn}"),
        _ => "planes: zero mean".to_string(),
    };
    format!(
        "tv {} it (λ {:.0e}, ridge {:.0e}, mean ridge {:.0e} {}, relax {}, warm GCV, {pm}{}){}",
        o.max_iter,
        o.lambda,
        o.ridge,
        o.mean_ridge,
        if o.mean_ridge_um.is_finite() {
            format!("over σ {} µm", o.mean_ridge_um)
        } else {
            "over planes".to_string()
        },
        o.relax,
        if o.z_weight == d.z_weight {
            String::new()
        } else {
            format!(", z weight {}", o.z_weight)
        },
        if default { " default" } else { "" }
    )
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

/// The bench camera: 20,000 e⁻ background, read noise 2 e⁻, 1 frame per plane.
pub(super) fn camera() -> Camera {
    Camera {
        photons_bg: 20_000.0,
        read_noise_e: 2.0,
        frames: 1,
        seed: 3,
        ..Default::default()
    }
}

/// What every reconstruction of one grid shares: the pair OTFs of the default lobe source
/// in a Tikhonov plan, the 2D OTFs, stack2d's calibrated slice, one timed 3D FFT.
pub(super) struct Rig {
    pub grid: Grid,
    pub optics: Optics,
    pub plan: TikhonovPlan,
    pub t2: Vec<Array2<C32>>,
    pub dz_slice: f64,
    pub t_fft: f64,
    pub t_otf: f64,
    pub pad: [usize; 3],
}

impl Rig {
    /// Builds the plan and 2D OTFs on `grid` for the default lobe source.
    pub(super) fn new(grid: Grid, optics: Optics, job: &Job) -> anyhow::Result<Rig> {
        let src = default_source(&grid, &optics)?;
        let t = Instant::now();
        let otfs = super::bench_tikhonov::pair_otfs(&grid, &optics, job)?;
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
        let dz_slice = effective_slice_um(&ov, grid.voxel_um()[0])?;
        eprintln!(
            "grid {:?} padded {:?}; otf3d x2 {t_otf:.1} s; one 3D FFT {t_fft:.3} s; stack2d slice {dz_slice:.2} µm",
            grid.shape(),
            pad
        );
        Ok(Rig {
            grid,
            optics,
            plan,
            t2,
            dz_slice,
            t_fft,
            t_otf,
            pad,
        })
    }

    /// stack2d of `views` with α by `rule`.
    pub(super) fn stack2d(
        &self,
        views: &[ArrayView3<f32>],
        rule: Alpha,
        job: &Job,
    ) -> anyhow::Result<(Array3<f32>, qobm_recon::AlphaChoice)> {
        Ok(stack2d(
            views,
            &[self.t2[0].view(), self.t2[1].view()],
            rule,
            self.optics.k0(),
            self.dz_slice,
            job,
        )?)
    }
}

/// Multi-slice stacks of `truth` under four LEDs (`src` rotated by 0/90/180/270°) with the
/// bench camera, as the two opposed-pair differences (0°−180°, 90°−270°), and the seconds
/// the two subtractions took.
pub(super) fn simulate(
    truth: ArrayView3<f32>,
    grid: &Grid,
    optics: &Optics,
    src: &qobm_optics::Source,
    job: &Job,
) -> anyhow::Result<([Array3<f32>; 2], f64)> {
    let cam = camera();
    let weights: Vec<_> = [0.0, 90.0, 180.0, 270.0]
        .iter()
        .map(|&a| src.rotated(a))
        .collect();
    let wv: Vec<_> = weights.iter().map(|s| s.weights()).collect();
    let points = bin_source_points(&wv, grid, optics, 1)?;
    let ms = multislice(
        truth,
        grid,
        optics,
        &points,
        &MultisliceOptions::default(),
        job,
    )?;
    let mut frames: Vec<Volume<f32>> = Vec::new();
    for (l, st) in ms.stacks.iter().enumerate() {
        let (a, _) = expose(st.view(), ms.i0[l], &cam, l as u32)?;
        frames.push(Volume::new(*grid, a)?);
    }
    let so = SubtractOptions {
        offset_adu: cam.offset_adu as f32,
        ..Default::default()
    };
    let t = Instant::now();
    let d0 = subtract(&frames[0], &frames[2], &so)?;
    let d1 = subtract(&frames[1], &frames[3], &so)?;
    let secs = t.elapsed().as_secs_f64();
    Ok(([d0.into_array(), d1.into_array()], secs))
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
    let rig = Rig::new(grid, optics, &job)?;
    let (plan, t_fft, t_otf, pad, dz_slice) = (&rig.plan, rig.t_fft, rig.t_otf, rig.pad, rig.dz_slice);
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
        let ([d0, d1], t_sub) = simulate(truth.view(), &grid, &optics, &src, &job)?;
        eprintln!("{name}: multislice {:.1} s", t.elapsed().as_secs_f64());
        rows.push(Row {
            scene: name.into(),
            method: "raw DPC (subtract)".into(),
            secs: t_sub,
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
        // stack2d: GCV, the seed authors' own fixed α (5e-3 on their background-normalised
        // 2D TF; 2e-2 for their paper phantoms — otf2d is that TF: (I1 − I2)/(I1 + I2) per rad
        // of phase, and α adds to Σ_k |T_k|² over the same two pairs) and larger relative α
        // (the seed's hollow bead is a loss of low frequencies)
        for (lab, rule) in [
            ("GCV", Alpha::Gcv),
            ("seed α=5e-3", Alpha::Fixed(5e-3)),
            ("seed α=2e-2", Alpha::Fixed(2e-2)),
            ("a_rel=1e-2", Alpha::Relative(1e-2)),
            ("a_rel=1e-1", Alpha::Relative(1e-1)),
            ("a_rel=0.3", Alpha::Relative(0.3)),
            ("a_rel=1", Alpha::Relative(1.0)),
            ("a_rel=3", Alpha::Relative(3.0)),
        ] {
            let t = Instant::now();
            let (x, ch) = rig.stack2d(&views, rule, &job)?;
            let secs = t.elapsed().as_secs_f64();
            if matches!(rule, Alpha::Gcv) {
                profiles.push(("stack2d", lp(&x)?));
            }
            let lab = match rule {
                Alpha::Fixed(_) => format!("{lab}, a_rel={:.1e}", ch.alpha_rel),
                _ => lab.to_string(),
            };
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
        // iterations, z weight, and the plane-mean rules: ridge only, the background region
        // (lateral padding) with and without the ridge (the default is skipped)
        let bg = PlaneMeans::Background {
            rim_um: 0.0,
            dn: 0.0,
        };
        let variants = [(PlaneMeans::Ridge, 1e-3), (bg, 1e-3), (bg, 0.0)];
        let w = d.mean_ridge_um;
        let tv_runs = [10, d.max_iter, 30, 60, 150]
            .map(|it| (it, d.z_weight, d.plane_means, d.mean_ridge, w))
            .into_iter()
            .chain([0.5, 0.25].map(|z| (d.max_iter, z, d.plane_means, d.mean_ridge, w)))
            .chain(
                variants
                    .into_iter()
                    .filter(|&(p, m)| (p, m) != (d.plane_means, d.mean_ridge))
                    .map(|(p, m)| (d.max_iter, d.z_weight, p, m, w)),
            )
            // the mean ridge on whole planes instead of local means
            .chain([(d.max_iter, d.z_weight, d.plane_means, d.mean_ridge, f64::INFINITY)]);
        for (it, z_weight, plane_means, mean_ridge, mean_ridge_um) in tv_runs {
            let o = TvOptions {
                voxel_um: v,
                max_iter: it,
                tol: 0.0,
                z_weight,
                plane_means,
                mean_ridge,
                mean_ridge_um,
                ..Default::default()
            };
            let default = it == d.max_iter
                && z_weight == d.z_weight
                && plane_means == d.plane_means
                && mean_ridge == d.mean_ridge
                && mean_ridge_um == d.mean_ridge_um;
            let t = Instant::now();
            let r = tv(plan, &views, &o, &job)?;
            let mut s = t.elapsed().as_secs_f64();
            if default {
                profiles.push(("tv", lp(&r.x)?));
                // The cost ratio: 5 repeats, each a GCV Tikhonov solve timed right before a
                // TV run, the median of the per-repeat ratios (a solve takes milliseconds at
                // this size, so load changes between separate medians move the ratio).
                let (mut tt, mut ratios) = (Vec::new(), Vec::new());
                for _ in 0..5 {
                    let a = median_secs(1, || Ok(plan.solve(&views, Alpha::Gcv, &job).map(|_| ())?))?;
                    let b = median_secs(1, || Ok(tv(plan, &views, &o, &job).map(|_| ())?))?;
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
                method: tv_label(&o, default),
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
    qobm_core::atomic::write_bytes(&dir.join("table.md"), out.as_bytes())?;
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
