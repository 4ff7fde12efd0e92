//! `qobm demo [--out DIR]`: simulate a bead acquisition (multi-slice, camera noise) and
//! reconstruct it end to end.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use qobm_core::acquisition::AcquisitionWriter;
use qobm_core::progress::Job;
use qobm_core::tiff::PixelFormat;
use qobm_core::{Grid, Optics, Volume};
use qobm_recon::metrics::{bead_metrics, Bead};
use qobm_recon::pipeline::{default_source, reconstruct, write_outputs, Method, ReconOptions};
use qobm_sim::camera::{expose, Camera};
use qobm_sim::multislice::{bin_source_points, multislice, MultisliceOptions};

/// Arguments of `qobm demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (created): acq/ (the simulated acquisition) and recon/ (the result).
    #[arg(long, default_value = "qobm-demo")]
    pub out: PathBuf,
    /// Bead radius in µm.
    #[arg(long, default_value_t = 1.5)]
    pub radius_um: f64,
    /// Bead index contrast Δn.
    #[arg(long, default_value_t = 0.01)]
    pub dn: f64,
    /// Camera noise seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// A simulated bead scene.
pub struct SimScene {
    /// Grid of the stacks and of the truth.
    pub grid: Grid,
    /// The bead.
    pub bead: Bead,
    /// Truth Δn.
    pub truth: Volume<f32>,
}

/// Simulates a 4-LED acquisition of one bead with the multi-slice model and sCMOS noise
/// (20,000 e⁻ background, read noise 2 e⁻, 1 frame per plane) into `dir`.
pub fn simulate_bead(
    dir: &Path,
    radius_um: f64,
    dn: f64,
    seed: u64,
    job: &Job,
) -> anyhow::Result<SimScene> {
    let optics = Optics::new(0.72, 1.533, 0.7)?;
    let grid = Grid::new([32, 80, 80], [0.4, 0.12, 0.12])?;
    let [_, ny, nx] = grid.shape();
    let v = grid.voxel_um();
    let c = qobm_sim::phantom::center_of(&grid);
    let truth = qobm_sim::phantom::sphere(&grid, c, radius_um, dn);
    let src = default_source(&grid, &optics)?;
    let azimuths = [0.0, 90.0, 180.0, 270.0];
    let rotated: Vec<_> = azimuths.iter().map(|&a| src.rotated(a)).collect();
    let weights: Vec<_> = rotated.iter().map(|s| s.weights()).collect();
    let points = bin_source_points(&weights, &grid, &optics, 1)?;
    let ms = multislice(
        truth.view(),
        &grid,
        &optics,
        &points,
        &MultisliceOptions::default(),
        job,
    )?;
    let cam = Camera {
        photons_bg: 20_000.0,
        read_noise_e: 2.0,
        frames: 1,
        seed,
        ..Default::default()
    };
    let mut w = AcquisitionWriter::create(dir, optics, v)?;
    for (l, (&az, stack)) in azimuths.iter().zip(&ms.stacks).enumerate() {
        let (adu, _) = expose(stack.view(), ms.i0[l], &cam, l as u32)?;
        let vol = Volume::new(grid, adu)?;
        w.write_led(["a", "b", "c", "d"][l], az, &vol, PixelFormat::U16)?;
    }
    w.set_camera_offset(cam.offset_adu)?;
    let shifted = qobm_core::fft::fftshift(src.weights().insert_axis(ndarray::Axis(0)));
    let sgrid = Grid::new([1, ny, nx], [1.0, v[1], v[2]])?;
    w.write_source(&Volume::new(sgrid, shifted.mapv(|x| x as f32))?)?;
    w.extra_mut()
        .insert("sim_model".into(), "multislice".into());
    w.finish()?;
    qobm_core::tiff::write_f32(&qobm_sim::simulate::truth_path(dir), &truth)?;
    Ok(SimScene {
        grid,
        bead: Bead {
            center_um: c,
            radius_um,
            dn,
        },
        truth,
    })
}

/// Simulates, reconstructs with Tikhonov (auto α) into `recon/` and with TV (warm-started
/// from it) into `recon-tv/`, and prints a summary of both against the truth.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let acq = args.out.join("acq");
    let t = Instant::now();
    let scene = simulate_bead(&acq, args.radius_um, args.dn, args.seed, &g.job)
        .context("simulating the bead acquisition")?;
    let t_sim = t.elapsed().as_secs_f64();
    println!(
        "qobm demo: {:.1} µm bead, Δn {} (multi-slice, 20,000 e⁻, read noise 2 e⁻, 1 frame)",
        2.0 * args.radius_um,
        args.dn
    );
    println!("  simulate    {t_sim:6.1} s");
    let mut dirs = Vec::new();
    // Line profiles through the bead centre (seed Fig. 2c–d): truth and each method.
    let c = scene.bead.center_um;
    let truth_lp = qobm_recon::metrics::line_profiles(scene.truth.view(), &scene.grid, c)?;
    let mut lps = Vec::new();
    for (method, name, sub) in [
        (Method::Tikhonov, "tikhonov", "recon"),
        (Method::Tv, "tv", "recon-tv"),
    ] {
        let out = args.out.join(sub);
        let t = Instant::now();
        let opts = ReconOptions {
            method,
            ..Default::default()
        };
        let rec = reconstruct(&acq, &opts, &g.job)
            .with_context(|| format!("reconstructing ({name})"))?;
        let t_rec = t.elapsed().as_secs_f64();
        write_outputs(
            &rec,
            &acq,
            &out,
            serde_json::json!({"demo": true, "method": name, "alpha": "auto"}),
            Some(c),
        )?;
        lps.push((
            name,
            qobm_recon::metrics::line_profiles(rec.dn.view(), &scene.grid, c)?,
        ));
        let m = bead_metrics(
            rec.dn.view(),
            &scene.grid,
            &scene.bead,
            Some(scene.truth.view()),
        )?;
        println!(
            "  {name:<9} {t_rec:6.1} s  core Δn {:.5} ({:+.1} %), ∫Δn dz {:+.1} %, FWHM_x {:.2} µm, FWHM_z/true {:.2}, rel. RMSE {:.2} (alpha/max|T|² = {:.2e})",
            m.core_dn, m.core_err_pct, m.opl_err_pct, m.fwhm_x_um, m.fwhm_z_ratio, m.rel_rmse, rec.alpha.1
        );
        for w in &rec.warnings {
            println!("  warning ({name}): {w}");
        }
        dirs.push(out.display().to_string());
    }
    let named: Vec<(&str, &qobm_recon::metrics::LineProfiles)> = std::iter::once(("truth", &truth_lp))
        .chain(lps.iter().map(|(n, p)| (*n, p)))
        .collect();
    qobm_recon::metrics::write_profiles(&args.out.join("profiles"), &named)?;
    println!(
        "  wrote {}, {}; line profiles through the bead centre: {}",
        acq.display(),
        dirs.join(" and "),
        args.out.join("profiles_{x,z}.{csv,png}").display()
    );
    Ok(())
}
