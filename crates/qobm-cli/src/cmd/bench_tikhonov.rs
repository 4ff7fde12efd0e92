//! `qobm bench tikhonov`: the cost of one Tikhonov solve with cached OTFs, in units of one
//! complex 3D FFT of the padded size ("FFT-equivalents"), and its memory in bytes per voxel.
//!
//! Setup (all in this process): two pair OTFs from otf3d exactly as `qobm bench recon`
//! builds them (the default lobe source, pairs at 0° and 90°, `Target::Dn`, `pad_z` =
//! `ReconOptions::default().otf_pad_z`, default lateral padding) on a grid of
//! 0.4 × 0.12 × 0.12 µm voxels at NA 0.7; the `TikhonovPlan`; the OTFs are then dropped.
//! Data: each OTF applied (first Born) to a seeded field of 3 µm Δn = 0.01 beads, plus
//! seeded Gaussian noise of σ = 0.005 (the shot noise of a normalised difference of two
//! 20,000 e⁻ images: √(2·20000)/40000 ≈ 0.0035, rounded up for read noise and flat-field
//! error), so GCV works on a realistic spectrum.
//!
//! Timing: one complex in-place 3D FFT of the padded shape and one r2c + c2r pair, then
//! the solve with a fixed α and with GCV and its three stages, each the median of
//! `--repeats` runs (min and max reported too), interleaved (see `run`); also the ratio of
//! the best solve to the best FFT (each the run least disturbed by other processes).
//!
//! Memory: `VmRSS` just before the solve is the baseline (the plan and the two data stacks
//! resident, plus the process itself); the high-water mark is then reset by writing "5" to
//! `/proc/self/clear_refs`, one solve runs, and `VmHWM` is read while its result is still
//! alive. Every volume-sized buffer of a solve is at least pz·py·(px/2+1)·8 bytes (67 MB at
//! 64×512×512), far above glibc's largest dynamic mmap threshold (32 MiB on 64-bit), so each
//! is a fresh mmap whose pages count in RSS only when touched, and is unmapped when freed:
//! peak − baseline is the solve's own transient. At tiny shapes (the CLI test) the buffers
//! may come from reused heap and the transient reads low; the table says so.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use ndarray::{Array3, ArrayView3};
use qobm_core::fft::{self, Direction, PadMode};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{otf3d, pair, Otf, OtfOptions, Target};
use qobm_recon::pipeline::{default_source, ReconOptions};
use qobm_recon::{tv, Alpha, TikhonovPlan, TvOptions};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Arguments of `qobm bench tikhonov`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Data grid `Z,Y,X` (voxels 0.4 × 0.12 × 0.12 µm).
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "Z,Y,X",
        default_value = "64,512,512"
    )]
    pub shape: Vec<usize>,
    /// Timed runs per figure (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Print the result as JSON on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also time TV-ADMM with its defaults (20 iterations, warm GCV) `--repeats` times and
    /// measure its peak memory: the TV/Tikhonov cost ratio at this size.
    #[arg(long)]
    pub tv: bool,
    /// TV over-relaxation for `--tv` (default: TvOptions' default).
    #[arg(long, default_value_t = TvOptions::default().relax)]
    pub tv_relax: f64,
    /// Output folder for table.md and tikhonov.json.
    #[arg(long, default_value = "bench-tikhonov")]
    pub out: PathBuf,
}

/// One `/proc/self/status` field in kB (`VmRSS`, `VmHWM`).
fn status_kb(field: &str) -> Option<u64> {
    qobm_recon::tile::process_status_bytes(field).map(|b| b / 1024)
}

/// (median, min, max) of a non-empty list.
pub(super) fn stats(mut t: Vec<f64>) -> [f64; 3] {
    t.sort_by(f64::total_cmp);
    [t[t.len() / 2], t[0], t[t.len() - 1]]
}

/// The two pair OTFs (0° and 90°) of the reconstruction benchmarks: the default lobe
/// source, `Target::Dn`, `pad_z` as the reconstruction pipeline (`ReconOptions::default()`),
/// default lateral padding — the OTFs `qobm bench recon` builds.
pub(super) fn pair_otfs(grid: &Grid, optics: &Optics, job: &Job) -> anyhow::Result<Vec<Otf>> {
    let src = default_source(grid, optics)?;
    let opts = OtfOptions {
        target: Target::Dn,
        pad_z: ReconOptions::default().otf_pad_z,
        ..Default::default()
    };
    Ok([0.0, 90.0]
        .iter()
        .map(|&a| otf3d(grid, optics, &pair(&src, a), &opts, job))
        .collect::<Result<_, _>>()?)
}

/// Memory of one solve (kB from /proc, bytes computed).
struct Mem {
    base_kb: u64,
    peak_kb: u64,
}

/// Runs the benchmark.
pub fn run(args: Args, job: &Job) -> anyhow::Result<()> {
    let &[nz, ny, nx] = args.shape.as_slice() else {
        anyhow::bail!("--shape needs three sizes Z,Y,X, got {:?}", args.shape);
    };
    let n = args.repeats.max(1);
    let optics = Optics::new(0.72, 1.533, 0.7)?;
    let grid = Grid::new([nz, ny, nx], [0.4, 0.12, 0.12])?;
    let t0 = Instant::now();
    let otfs = pair_otfs(&grid, &optics, job)?;
    let t_otf = t0.elapsed().as_secs_f64();
    let pad = otfs[0].pad;
    let plan = {
        let ov: Vec<_> = otfs.iter().map(|o| o.data.view()).collect();
        TikhonovPlan::new(&ov, grid.shape(), PadMode::Zero)?
    };
    // Data: first-Born images of a bead field plus seeded noise.
    let truth = qobm_sim::phantom::beads(&grid, 40, 1.5, 0.01, 0.5, 7);
    let mut g = Xoshiro256PlusPlus::seed_from_u64(11);
    let noise = Normal::new(0.0, 0.005)?;
    let data: Vec<Array3<f32>> = otfs
        .iter()
        .map(|o| {
            let mut d = o.apply(truth.view())?;
            d.iter_mut().for_each(|v| *v += noise.sample(&mut g) as f32);
            Ok(d)
        })
        .collect::<anyhow::Result<_>>()?;
    drop(truth);
    drop(otfs);
    let views: Vec<ArrayView3<f32>> = data.iter().map(|d| d.view()).collect();
    eprintln!(
        "grid {:?} padded {pad:?}; otf3d x2 {t_otf:.1} s; {n} repeats",
        grid.shape()
    );

    // Interleaved timing: every repeat times the reference transforms and then each solve
    // figure once, so a change in the machine's load between repeats hits numerator and
    // unit alike; FFT-eq is the median of the per-repeat ratios.
    let mut cbuf = Array3::<C32>::from_elem((pad[0], pad[1], pad[2]), C32::new(1.0, 0.5));
    let rbuf = Array3::<f32>::from_elem((pad[0], pad[1], pad[2]), 0.5);
    let mut spec = fft::rfft3(rbuf.view());
    let mut back = Array3::<f32>::zeros((pad[0], pad[1], pad[2]));
    fft::fft3(&mut cbuf, Direction::Forward); // plans + first touch
    fft::irfft3_into(&mut spec, &mut back);
    let a_fixed = 1e-2 * plan.s_max();
    plan.solve(&views, Alpha::Fixed(a_fixed), job)?; // warm-up
    let mut alpha_rel = f64::NAN;
    let mut t = [(); 7].map(|_| Vec::with_capacity(n));
    let clock = |f: &mut dyn FnMut() -> anyhow::Result<()>| -> anyhow::Result<f64> {
        let t0 = Instant::now();
        f()?;
        Ok(t0.elapsed().as_secs_f64())
    };
    for _ in 0..n {
        t[0].push(clock(&mut || {
            fft::fft3(&mut cbuf, Direction::Forward);
            Ok(())
        })?);
        t[1].push(clock(&mut || {
            fft::rfft3_into(rbuf.view(), &mut spec);
            fft::irfft3_into(&mut spec, &mut back);
            Ok(())
        })?);
        t[2].push(clock(&mut || {
            plan.solve(&views, Alpha::Fixed(a_fixed), job)?;
            Ok(())
        })?);
        t[3].push(clock(&mut || {
            alpha_rel = plan.solve(&views, Alpha::Gcv, job)?.1.alpha_rel;
            Ok(())
        })?);
        let mut sp = None;
        t[4].push(clock(&mut || {
            sp = Some(plan.spectra(&views, job)?);
            Ok(())
        })?);
        let sp = sp.context("spectra")?;
        t[5].push(clock(&mut || {
            plan.choose_alpha(&sp, Alpha::Gcv)?;
            Ok(())
        })?);
        let mut sp = Some(sp);
        t[6].push(clock(&mut || {
            if let Some(sp) = sp.take() {
                plan.solve_spectra(sp, a_fixed);
            }
            Ok(())
        })?);
    }
    drop((cbuf, rbuf, spec, back));
    let ratio = |k: usize| stats(t[k].iter().zip(&t[0]).map(|(a, b)| a / b).collect());
    let eq: Vec<[f64; 3]> = (0..7).map(ratio).collect();
    let [t_fft, t_rpair, t_fixed, t_gcv, t_spec, t_choose, t_inv] =
        [0, 1, 2, 3, 4, 5, 6].map(|k| stats(t[k].clone()));

    // Memory of one solve each (fixed α, GCV).
    let mut mem = Vec::new();
    for rule in [Alpha::Fixed(a_fixed), Alpha::Gcv] {
        let base_kb = status_kb("VmRSS").context("reading VmRSS from /proc/self/status")?;
        std::fs::write("/proc/self/clear_refs", "5")
            .context("resetting the RSS high-water mark (/proc/self/clear_refs)")?;
        let (x, _) = plan.solve(&views, rule, job)?;
        let peak_kb = status_kb("VmHWM").context("reading VmHWM")?;
        drop(x);
        mem.push(Mem { base_kb, peak_kb });
    }

    // TV-ADMM with its defaults: time (interleaved with the unit FFT) and memory.
    let tv_fig = if args.tv {
        let o = TvOptions {
            voxel_um: grid.voxel_um(),
            relax: args.tv_relax,
            ..Default::default()
        };
        let mut cbuf = Array3::<C32>::from_elem((pad[0], pad[1], pad[2]), C32::new(1.0, 0.5));
        let (mut tt, mut tf) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let mut iters = 0;
        for _ in 0..n {
            tf.push(clock(&mut || {
                fft::fft3(&mut cbuf, Direction::Forward);
                Ok(())
            })?);
            tt.push(clock(&mut || {
                iters = tv(&plan, &views, &o, job)?.iterations;
                Ok(())
            })?);
        }
        drop(cbuf);
        let eq = stats(tt.iter().zip(&tf).map(|(a, b)| a / b).collect());
        let base_kb = status_kb("VmRSS").context("reading VmRSS from /proc/self/status")?;
        std::fs::write("/proc/self/clear_refs", "5")
            .context("resetting the RSS high-water mark (/proc/self/clear_refs)")?;
        let r = tv(&plan, &views, &o, job)?;
        let peak_kb = status_kb("VmHWM").context("reading VmHWM")?;
        drop(r);
        Some((stats(tt), eq, iters, Mem { base_kb, peak_kb }))
    } else {
        None
    };

    // Report.
    let np = (pad[0] * pad[1] * pad[2]) as f64;
    let nd = grid.len() as f64;
    let nh = (pad[0] * pad[1] * (pad[2] / 2 + 1)) as f64;
    let plan_b = nh * (8.0 * plan.len() as f64 + 4.0);
    let data_b = nd * 4.0 * views.len() as f64;
    let mut out = String::new();
    out += &format!(
        "grid [z,y,x] = {:?} × [0.4, 0.12, 0.12] µm, padded {pad:?} ({:.3}× the data voxels); \
         K = {} stacks; {n} repeats (median [min, max]; FFT-eq = median of the per-repeat ratios to the FFT timed in the same repeat)\n\n",
        grid.shape(),
        np / nd,
        plan.len()
    );
    out += "| operation | s (median) | [min, max] s | FFT-eq (median) | FFT-eq [min, max] | FFT-eq best/best |\n|---|---|---|---|---|---|\n";
    let rows: [(&str, &[f64; 3]); 7] = [
        ("complex 3D FFT, padded (the unit)", &t_fft),
        ("r2c + c2r pair, padded", &t_rpair),
        ("Tikhonov solve, fixed α", &t_fixed),
        ("Tikhonov solve, GCV", &t_gcv),
        ("  stage: spectra (NaN scan, K r2c, back-project)", &t_spec),
        ("  stage: choose_alpha (GCV)", &t_choose),
        (
            "  stage: solve_spectra (divide, inverse to the cropped output)",
            &t_inv,
        ),
    ];
    for ((name, t), e) in rows.iter().zip(&eq) {
        out += &format!(
            "| {name} | {:.4} | [{:.4}, {:.4}] | {:.2} | [{:.2}, {:.2}] | {:.2} |\n",
            t[0],
            t[1],
            t[2],
            e[0],
            e[1],
            e[2],
            t[1] / t_fft[1]
        );
    }
    out += &format!("\nGCV α_rel = {alpha_rel:.3e}\n\n");
    out += &format!(
        "resident before each solve: plan {:.1} MB = {:.2} B/padded voxel (K half-spectrum OTFs + Σ|T|²), \
         data {:.1} MB = {:.2} B/data voxel (K f32 stacks)\n\n",
        plan_b / 1e6,
        plan_b / np,
        data_b / 1e6,
        data_b / nd
    );
    out += "| solve | VmRSS before MB | VmHWM during MB | peak − baseline MB | transient B/padded vox | transient B/data vox | peak B/padded vox | peak B/data vox | plan+data+transient B/padded vox | B/data vox |\n|---|---|---|---|---|---|---|---|---|---|\n";
    let mut json_mem = Vec::new();
    for (name, m) in ["fixed α", "GCV"].iter().zip(&mem) {
        let base = m.base_kb as f64 * 1024.0;
        let peak = m.peak_kb as f64 * 1024.0;
        let tr = (peak - base).max(0.0);
        let acct = plan_b + data_b + tr;
        out += &format!(
            "| {name} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            base / 1e6,
            peak / 1e6,
            tr / 1e6,
            tr / np,
            tr / nd,
            peak / np,
            peak / nd,
            acct / np,
            acct / nd
        );
        json_mem.push(serde_json::json!({
            "solve": name, "vmrss_before_bytes": base, "vmhwm_bytes": peak,
            "transient_bytes": tr, "transient_b_per_padded_voxel": tr / np,
            "transient_b_per_data_voxel": tr / nd, "peak_b_per_padded_voxel": peak / np,
            "peak_b_per_data_voxel": peak / nd, "accounted_b_per_padded_voxel": acct / np,
            "accounted_b_per_data_voxel": acct / nd,
        }));
    }
    if let Some(m) = mem.first() {
        let other = m.base_kb as f64 * 1024.0 - plan_b - data_b;
        out += &format!(
            "\nrest of the baseline (binary, libraries, thread stacks, allocator): {:.1} MB\n",
            other / 1e6
        );
    }
    let mut json_tv = serde_json::Value::Null;
    if let Some((t, eq, iters, m)) = &tv_fig {
        let (base, peak) = (m.base_kb as f64 * 1024.0, m.peak_kb as f64 * 1024.0);
        let tr = (peak - base).max(0.0);
        out += &format!(
            "\nTV-ADMM, defaults ({iters} iterations, warm start GCV): {:.3} s median [{:.3}, {:.3}], \
             {:.1} FFT-eq [{:.1}, {:.1}], {:.1}× the median GCV Tikhonov solve; \
             transient {:.1} MB = {:.2} B/padded voxel, peak {:.1} MB = {:.2} B/data voxel \
             (plan + data + TV transient: {:.2} B/data voxel)\n",
            t[0], t[1], t[2], eq[0], eq[1], eq[2], t[0] / t_gcv[0],
            tr / 1e6, tr / np, peak / 1e6, peak / nd, (plan_b + data_b + tr) / nd
        );
        json_tv = serde_json::json!({
            "iterations": iters, "seconds": t, "fft_eq": eq, "ratio_to_gcv_solve": t[0] / t_gcv[0],
            "vmrss_before_bytes": base, "vmhwm_bytes": peak, "transient_bytes": tr,
            "transient_b_per_padded_voxel": tr / np, "peak_b_per_data_voxel": peak / nd,
            "accounted_b_per_data_voxel": (plan_b + data_b + tr) / nd,
        });
    }
    if plan_b / 2.0 < 32.0 * 1024.0 * 1024.0 {
        out +=
            "\nnote: a half-spectrum volume is below glibc's 32 MiB mmap threshold at this shape, \
                so solve buffers may reuse freed heap and the transient can read low\n";
    }
    let json = serde_json::json!({
        "shape": grid.shape(), "pad": pad, "repeats": n, "k": plan.len(),
        "voxel_um": grid.voxel_um(), "otf3d_seconds": t_otf, "gcv_alpha_rel": alpha_rel,
        "fft3_seconds": t_fft, "r2c_c2r_seconds": t_rpair,
        "solve_fixed_seconds": t_fixed, "solve_gcv_seconds": t_gcv,
        "stage_spectra_seconds": t_spec, "stage_choose_alpha_gcv_seconds": t_choose,
        "stage_solve_spectra_seconds": t_inv,
        "solve_fixed_fft_eq": eq[2], "solve_gcv_fft_eq": eq[3],
        "solve_fixed_fft_eq_best": t_fixed[1] / t_fft[1], "solve_gcv_fft_eq_best": t_gcv[1] / t_fft[1], "r2c_c2r_fft_eq": eq[1],
        "stage_fft_eq": [eq[4], eq[5], eq[6]],
        "plan_bytes": plan_b, "data_bytes": data_b, "memory": json_mem, "tv": json_tv,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        print!("{out}");
    }
    let dir = &args.out;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::File::create(dir.join("table.md"))?.write_all(out.as_bytes())?;
    std::fs::write(
        dir.join("tikhonov.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    eprintln!("wrote {}", dir.display());
    Ok(())
}
