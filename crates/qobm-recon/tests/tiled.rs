//! Tiled against untiled reconstruction on a field that fits both: the same α, the same
//! first-Born data of a bead field (16-bit stacks, read region by region), compared over
//! the volume less one overlap width of border; the seams measured against the untiled
//! volume's own jumps; α chosen on the central tile against α chosen on the whole field;
//! the untiled path unchanged when a tiling request leads to no tiling.

use std::path::{Path, PathBuf};

use ndarray::{s, Array3, ArrayView3, Zip};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use qobm_core::acquisition::{Acquisition, AcquisitionWriter};
use qobm_core::blocks::MemSink;
use qobm_core::progress::Job;
use qobm_core::tiff::PixelFormat;
use qobm_core::{Grid, Optics, Volume};
use qobm_optics::{otf3d, pair, OtfOptions, Target};
use qobm_recon::pipeline::{default_source, reconstruct, Method, ReconOptions};
use qobm_recon::tile::run::{TileRequest, Tiled};
use qobm_recon::{Alpha, TvOptions};
use qobm_sim::simulate::{simulate, write_acquisition as sim_write, Model, Scene, SimOptions};

const VOXEL: [f64; 3] = [0.5, 0.24, 0.24];

fn optics() -> Optics {
    Optics::new(0.72, 1.4, 0.7).unwrap()
}

/// Smooth-edged beads (Δn 0.01, radius 0.8–1.6 µm) at random places, the field densely
/// filled so jumps are alike everywhere (fixed seed).
fn bead_field(grid: &Grid, n: usize, seed: u64) -> Array3<f32> {
    let [nz, ny, nx] = grid.shape();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut a = Array3::<f32>::zeros((nz, ny, nx));
    for _ in 0..n {
        let r: f64 = rng.gen_range(0.8..1.6);
        let c = [
            rng.gen_range(0.3..0.7) * nz as f64 * VOXEL[0],
            rng.gen_range(0.0..1.0) * ny as f64 * VOXEL[1],
            rng.gen_range(0.0..1.0) * nx as f64 * VOXEL[2],
        ];
        let reach = r + 0.5;
        let lo = |ax: usize| ((c[ax] - reach) / VOXEL[ax]).floor().max(0.0) as usize;
        let hi = |ax: usize, n: usize| (((c[ax] + reach) / VOXEL[ax]).ceil() as usize).min(n);
        for z in lo(0)..hi(0, nz) {
            for y in lo(1)..hi(1, ny) {
                for x in lo(2)..hi(2, nx) {
                    let d = [z, y, x]
                        .iter()
                        .enumerate()
                        .map(|(ax, &i)| (i as f64 * VOXEL[ax] - c[ax]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    // edge of width ≈ 0.15 µm
                    a[[z, y, x]] += (0.01 / (1.0 + ((d - r) / 0.05).exp())) as f32;
                }
            }
        }
    }
    a
}

/// A four-LED 16-bit acquisition of first-Born data of `truth` (the full field's OTFs,
/// as the untiled pipeline builds them): I± = 100 + 20000 (1 ± d) + shot noise (Gaussian,
/// σ = √(20000 (1 ± d)), fixed seed).
fn write_acquisition(dir: &Path, truth: &Array3<f32>) -> PathBuf {
    let _ = std::fs::remove_dir_all(dir);
    let (nz, ny, nx) = truth.dim();
    let grid = Grid::new([nz, ny, nx], VOXEL).unwrap();
    let o = optics();
    let src = default_source(&grid, &o).unwrap();
    let oo = OtfOptions {
        target: Target::Dn,
        pad_z: Some(0),
        ..Default::default()
    };
    let mut w = AcquisitionWriter::create(dir, o, VOXEL).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(99);
    for (k, az) in [0.0, 90.0].into_iter().enumerate() {
        let t = otf3d(&grid, &o, &pair(&src, az), &oo, &Job::silent()).unwrap();
        let d = t.apply(truth.view()).unwrap();
        for (name, sign, a) in [("p", 1.0f32, az), ("m", -1.0, az + 180.0)] {
            let s = d.mapv(|v| {
                let i = 20000.0 * (1.0 + sign * v);
                let n: f32 = rng.sample(rand_distr::StandardNormal);
                100.0 + i + i.sqrt() * n
            });
            let v = Volume::new(grid, s).unwrap();
            w.write_led(&format!("{name}{k}"), a, &v, PixelFormat::U16)
                .unwrap();
        }
    }
    w.set_camera_offset(100.0).unwrap();
    w.finish().unwrap();
    dir.to_path_buf()
}

fn base_opts(method: Method, alpha: Alpha) -> ReconOptions {
    ReconOptions {
        method,
        alpha,
        cache: None,
        tv: TvOptions {
            tol: 0.0, // every tile and the untiled solve run the same iterations
            ..Default::default()
        },
        ..Default::default()
    }
}

fn forced(core: usize) -> TileRequest {
    TileRequest {
        core: Some([core, core]),
        ..TileRequest::with_budget(u64::MAX)
    }
}

/// ‖a − b‖ / ‖b‖ over the volume less `border` voxels laterally.
fn rel_l2(a: ArrayView3<f32>, b: ArrayView3<f32>, border: usize) -> f64 {
    let (_, ny, nx) = a.dim();
    let r = s![.., border..ny - border, border..nx - border];
    let (mut num, mut den) = (0f64, 0f64);
    Zip::from(a.slice(r)).and(b.slice(r)).for_each(|&x, &y| {
        num += ((x - y) as f64).powi(2);
        den += (y as f64).powi(2);
    });
    (num / den).sqrt()
}

/// [`rel_l2`] with each plane's mean difference over the region removed, and the plane
/// whose share of ‖a − b‖² is largest with that share: how much of a difference is per-plane
/// offsets (which the data do not see), and where it sits.
fn rel_l2_less_plane_means(
    a: ArrayView3<f32>,
    b: ArrayView3<f32>,
    border: usize,
) -> (f64, usize, f64) {
    let (_, ny, nx) = a.dim();
    let r = s![.., border..ny - border, border..nx - border];
    let (a, b) = (a.slice(r), b.slice(r));
    let (mut num, mut den, mut tot) = (0f64, 0f64, 0f64);
    let mut worst = (0, 0f64);
    for (z, (pa, pb)) in a.outer_iter().zip(b.outer_iter()).enumerate() {
        let n = pa.len() as f64;
        let m = Zip::from(&pa)
            .and(&pb)
            .fold(0f64, |s, &x, &y| s + (x - y) as f64)
            / n;
        let mut plane = 0f64;
        Zip::from(&pa).and(&pb).for_each(|&x, &y| {
            let d = (x - y) as f64;
            num += (d - m).powi(2);
            plane += d * d;
            den += (y as f64).powi(2);
        });
        tot += plane;
        if plane > worst.1 {
            worst = (z, plane);
        }
    }
    (
        (num / den).sqrt(),
        worst.0,
        worst.1 / tot.max(f64::MIN_POSITIVE),
    )
}

/// Mean |x(i) − x(i−1)| across the lateral lines `borders` (both axes) against the mean
/// over every other neighbour pair, in the volume less `border` voxels.
fn seam_ratio(x: ArrayView3<f32>, borders: &[usize], border: usize) -> f64 {
    let (nz, ny, nx) = x.dim();
    let (mut on, mut n_on, mut off, mut n_off) = (0f64, 0u64, 0f64, 0u64);
    for z in 0..nz {
        for y in border.max(1)..ny - border {
            for xi in border.max(1)..nx - border {
                let v = x[[z, y, xi]];
                for (i, j) in [(y, x[[z, y - 1, xi]]), (xi, x[[z, y, xi - 1]])] {
                    let d = (v - j).abs() as f64;
                    if borders.contains(&i) {
                        on += d;
                        n_on += 1;
                    } else {
                        off += d;
                        n_off += 1;
                    }
                }
            }
        }
    }
    (on / n_on as f64) / (off / n_off as f64)
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("qobm-tiled-{name}-{}", std::process::id()))
}

/// Tiled against the default untiled pipeline at the same α, the overlap from the
/// estimator's data-weighted tail at [`qobm_recon::tile::DEFAULT_TOLERANCE`], each tile
/// padded by at least the overlap and its OTFs the field's folded onto the tile grid (one
/// PSF for tiles and field): the difference is the tiles' truncation, which the overlap is
/// sized for, and is held to the tolerance. Half the overlap must do measurably worse.
#[test]
fn tiled_tikhonov_matches_untiled_and_less_overlap_matches_worse() {
    let grid = Grid::new([32, 512, 512], VOXEL).unwrap();
    let truth = bead_field(&grid, 320, 5);
    let dir = write_acquisition(&tmp("tik"), &truth);
    let job = Job::silent();
    let untiled = reconstruct(&dir, &base_opts(Method::Tikhonov, Alpha::Gcv), &job).unwrap();
    let alpha = untiled.alpha.0;
    let mut o = base_opts(Method::Tikhonov, Alpha::Fixed(alpha));
    o.tiling = Some(forced(128));
    let acq = Acquisition::read(&dir).unwrap();
    let mut t = Tiled::prepare(&acq, &o, &forced(128), None, &job)
        .unwrap()
        .unwrap();
    assert_eq!(t.plan().layout.counts(), [4, 4]);
    let (mut dn, mut ri) = (MemSink::new(grid), MemSink::new(grid));
    let res = t.run(&mut dn, &mut ri, None, &job).unwrap();
    let tiled_dn = dn.into_volume().unwrap();
    let tiled_ri = ri.into_volume().unwrap();
    let ov = t.plan().layout.overlap()[0];
    let (r_tail, r_energy) = t.overlap_radii();
    eprintln!(
        "overlap radius: data-weighted tail {r_tail:.1} px, energy criterion {r_energy:.1} px; tile {:?}",
        t.plan().layout.tile_shape()
    );
    assert!((32..256).contains(&ov), "{ov}");
    let err = rel_l2(tiled_dn.view(), untiled.dn.view(), ov);
    // the run's seam metric against the same ratio of the untiled volume (whole field)
    let borders = [128, 256, 384];
    let seam_u = seam_ratio(untiled.dn.view(), &borders, 0);
    let seam_t = res.seam_ratio().unwrap();
    let seam_direct = seam_ratio(tiled_dn.view(), &borders, 0);
    eprintln!(
        "Tikhonov 32x512x512, cores 128, overlap {ov}: rel L2 tiled vs untiled {err:.2e}; \
         vs truth: tiled {:.4e}, untiled {:.4e}; \
         seam ratio untiled {seam_u:.4}, tiled {seam_t:.4} (recomputed {seam_direct:.4})",
        rel_l2(tiled_dn.view(), truth.view(), 0),
        rel_l2(untiled.dn.view(), truth.view(), 0),
    );
    // (seam_ratio leaves out the pairs of the first row and column: close, not equal)
    assert!((seam_t - seam_direct).abs() < 2e-3 * seam_direct);
    let tol = qobm_recon::tile::DEFAULT_TOLERANCE;
    assert!(err <= tol, "{err}");
    assert!(seam_t <= 1.1 * seam_u, "{seam_t} vs {seam_u}");
    // tiles read the field as the untiled solve's FFTs see it (periodic on its padded grid),
    // so the edge tiles solve the untiled problem at the field's edges too: the whole field
    // agrees, its border included
    let whole = rel_l2(tiled_dn.view(), untiled.dn.view(), 0);
    eprintln!("whole field, border included: rel L2 tiled vs untiled {whole:.2e}");
    assert!(whole <= tol, "{whole}");
    // ri is n0 + dn, tile by tile
    let d = (tiled_ri.view()[[8, 200, 200]] - 1.4) - tiled_dn.view()[[8, 200, 200]];
    assert!(d.abs() < 1e-6);
    // the error is truncation: half the overlap raises it
    let less = ov / 2;
    o.tiling = Some(TileRequest {
        overlap: Some(less),
        ..forced(128)
    });
    let narrow = reconstruct(&dir, &o, &job).unwrap();
    let err_less = rel_l2(narrow.dn.view(), untiled.dn.view(), ov);
    eprintln!("overlap {less}: rel L2 {err_less:.2e}");
    assert!(err_less > 1.5 * err, "{err_less} vs {err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A multi-slice acquisition (qobm-sim, an independent forward model with camera noise,
/// its source in `source.tif`) of a bead field of `n` beads (seed `seed`) on `grid`.
fn multislice_acquisition(name: &str, grid: Grid, n: usize, seed: u64) -> PathBuf {
    let dir = tmp(name);
    let _ = std::fs::remove_dir_all(&dir);
    let scene = Scene {
        name: "beads".into(),
        dn: Volume::new(grid, bead_field(&grid, n, seed)).unwrap(),
        optics: optics(),
        description: format!("bead field, seed {seed}"),
    };
    let so = SimOptions {
        model: Model::Multislice,
        stride: 12,
        substeps: 1,
        ..SimOptions::default()
    };
    let job = Job::silent();
    let r = simulate(&scene, &so, &job).unwrap();
    sim_write(&r, &dir, &job).unwrap();
    dir
}

/// Tiled Tikhonov (cores `core`, the default overlap rule) against the default untiled
/// pipeline at its GCV α, over the volume less one overlap.
fn tiled_vs_untiled(dir: &Path, core: usize, what: &str) -> f64 {
    tiled_vs_untiled_by(dir, Method::Tikhonov, core, what).0
}

/// [`tiled_vs_untiled`] for `method`; also returns the seam ratios (untiled, tiled) across
/// the core borders, the overlap used and TV's overlap checks (overlap, difference). The
/// volumes are compared less a border of one overlap of the rule (TV's first overlap
/// checked; else the overlap used).
fn tiled_vs_untiled_by(
    dir: &Path,
    method: Method,
    core: usize,
    what: &str,
) -> (f64, f64, f64, usize, Vec<(usize, f64)>) {
    let req = forced(core);
    let job = Job::silent();
    let untiled = reconstruct(dir, &base_opts(method, Alpha::Gcv), &job).unwrap();
    let o = ReconOptions {
        tiling: Some(req.clone()),
        ..base_opts(method, Alpha::Fixed(untiled.alpha.0))
    };
    let acq = Acquisition::read(dir).unwrap();
    let t = Tiled::prepare(&acq, &o, &req, None, &job).unwrap().unwrap();
    let tiled = reconstruct(dir, &o, &job).unwrap();
    // an overlap grown by TV's check is compared over the rule's border: more volume
    let ov = t
        .tv_overlap_checks()
        .first()
        .map_or(t.plan().layout.overlap()[0], |c| c.0);
    let err = rel_l2(tiled.dn.view(), untiled.dn.view(), ov);
    let (less_means, worst_plane, worst_share) =
        rel_l2_less_plane_means(tiled.dn.view(), untiled.dn.view(), ov);
    eprintln!(
        "{what} ({method:?}): less each plane's mean difference {less_means:.2e}; plane {worst_plane} holds {:.0} % of the squared difference",
        100.0 * worst_share
    );
    let ny = tiled.dn.view().dim().1;
    let borders: Vec<usize> = (1..ny.div_ceil(core)).map(|i| i * core).collect();
    let seams = (
        seam_ratio(untiled.dn.view(), &borders, ov),
        seam_ratio(tiled.dn.view(), &borders, ov),
    );
    eprintln!(
        "{what} ({method:?}), cores {core}, tiles {}, tile {:?}, overlap {} (radii: tail, energy {:?}; TV checks (overlap, difference) {:?}), border {ov}: rel L2 tiled vs untiled {err:.2e}; seam ratio untiled {:.4}, tiled {:.4}",
        t.plan().layout.count(),
        t.plan().layout.tile_shape(),
        t.plan().layout.overlap()[0],
        t.overlap_radii(),
        t.tv_overlap_checks(),
        seams.0,
        seams.1
    );
    assert!(t.plan().layout.count() >= 4);
    // TV's check at the overlap used (one tile against the solve with twice its overlap,
    // over its core less the field's border): reported, and within the tolerance where the
    // whole-volume comparison is. An overlap grown to where the check's own region passes
    // what the field's OTFs fold onto has no check (the run logs it); one ran before it.
    if method == Method::Tv {
        let tol = qobm_recon::tile::DEFAULT_TOLERANCE;
        match t.tv_overlap_check() {
            Some(c) => assert!(
                c.is_finite() && (err > tol || c <= tol),
                "{what}: check {c:.2e}, tiled vs untiled {err:.2e}"
            ),
            None => assert!(
                !t.tv_overlap_checks().is_empty(),
                "{what}: no TV overlap check ran"
            ),
        }
    }
    (
        err,
        seams.0,
        seams.1,
        t.plan().layout.overlap()[0],
        t.tv_overlap_checks().to_vec(),
    )
}

/// Multi-slice data (qobm-sim, an independent forward model): the source comes from
/// `source.tif`, resampled onto the untiled solve's padded grid, whose OTFs the tiles fold;
/// tiled within the tolerance of the untiled solve.
#[test]
fn multislice_scene_tiled_tikhonov_matches_untiled() {
    let grid = Grid::new([8, 384, 384], VOXEL).unwrap();
    let dir = multislice_acquisition("ms", grid, 200, 77);
    let err = tiled_vs_untiled(&dir, 192, "multi-slice 8x384x384");
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "{err}");
    // TV on these data reaches farther than its warm start: the check of one tile against
    // the solve with twice its overlap sees it at the rule's overlap and grows the overlap
    let (err, seam_u, seam_t, used, checks) =
        tiled_vs_untiled_by(&dir, Method::Tv, 192, "multi-slice 8x384x384");
    assert!(checks.len() >= 2 && used > checks[0].0, "{checks:?}");
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "TV: {err}");
    assert!(seam_t <= 1.05 * seam_u, "TV: {seam_t} vs {seam_u}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A held-out scene (not looked at while choosing any rule, default or bound): first-Born
/// data of another bead field, tiled within the tolerance of the untiled solve.
#[test]
fn held_out_scene_tiled_tikhonov_matches_untiled() {
    let grid = Grid::new([12, 384, 384], VOXEL).unwrap();
    let truth = bead_field(&grid, 160, 4242);
    let dir = write_acquisition(&tmp("heldout"), &truth);
    let err = tiled_vs_untiled(&dir, 192, "held-out first-Born 12x384x384");
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "{err}");
    let (err, seam_u, seam_t, ..) =
        tiled_vs_untiled_by(&dir, Method::Tv, 192, "held-out first-Born 12x384x384");
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "TV: {err}");
    assert!(seam_t <= 1.05 * seam_u, "TV: {seam_t} vs {seam_u}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn alpha_on_the_central_region_agrees_with_alpha_on_the_whole_field() {
    let grid = Grid::new([12, 512, 512], VOXEL).unwrap();
    let truth = bead_field(&grid, 120, 21);
    let dir = write_acquisition(&tmp("alpha"), &truth);
    let job = Job::silent();
    let whole = reconstruct(&dir, &base_opts(Method::Tikhonov, Alpha::Gcv), &job).unwrap();
    let acq = Acquisition::read(&dir).unwrap();
    let o = base_opts(Method::Tikhonov, Alpha::Gcv);
    for side in [256, 384] {
        let req = TileRequest {
            probe_max: side,
            overlap: Some(32),
            ..forced(128)
        };
        let mut t = Tiled::prepare(&acq, &o, &req, None, &job).unwrap().unwrap();
        let (_, a) = t.solve_tile(0, Alpha::Gcv).unwrap();
        let ratio = t.alpha().0 / whole.alpha.0;
        eprintln!(
            "GCV alpha: central {side}² {:.4e}, whole field {:.4e} (ratio {ratio:.3}); corner tile's own GCV {a:.4e}",
            t.alpha().0, whole.alpha.0
        );
        // GCV on a smaller region picks a larger α (less data per unknown); within 2×
        assert!((0.5..2.0).contains(&ratio), "{ratio}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// stack2d is bounded at 1e-2, not the tolerance: its overlap comes from a one-plane
/// Tikhonov plan of its 2D OTFs on the middle plane, which does not weigh the other planes'
/// data.
#[test]
fn tiled_stack2d_matches_untiled() {
    let grid = Grid::new([16, 384, 384], VOXEL).unwrap();
    let truth = bead_field(&grid, 90, 11);
    let dir = write_acquisition(&tmp("s2d"), &truth);
    let (err, seam_u, seam_t, ..) = tiled_vs_untiled_by(&dir, Method::Stack2d, 128, "16x384x384");
    assert!(err <= 1e-2, "{err}");
    assert!(seam_t <= 1.1 * seam_u, "{seam_t} vs {seam_u}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// TV tiled within the tolerance of the untiled TV solve. Tiles and the untiled solve run
/// the same iterations (tol = 0), ρ and data scale (the probe's max Σ|T|², the field's
/// here); each tile pins only the voxels outside the field to the background
/// ([`qobm_recon::tile::FieldWindow`]), and the mean ridge acts on local means
/// ([`TvOptions::mean_ridge_um`]), so every tile solves the field's objective; tiles are
/// padded by the overlap and their OTFs are the field's folded onto the tile grid, as for
/// Tikhonov. The overlap is the warm start's tail radius, grown while TV's check of one tile
/// against the solve with twice its overlap exceeds half the tolerance.
#[test]
fn tiled_tv_matches_untiled() {
    let grid = Grid::new([16, 768, 768], VOXEL).unwrap();
    let truth = bead_field(&grid, 360, 11);
    let dir = write_acquisition(&tmp("tv"), &truth);
    let (err, seam_u, seam_t, ..) =
        tiled_vs_untiled_by(&dir, Method::Tv, 256, "first-Born 16x768x768");
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "{err}");
    assert!(seam_t <= 1.05 * seam_u, "{seam_t} vs {seam_u}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// TV at its default stopping tolerance (cap 40) on a field whose tiles converge apart
/// (beads on one side only): every tile runs the central tile's iteration count, so the
/// tiled volume is the untiled solve run for that count, within the tolerance.
#[test]
fn tiled_tv_at_the_default_tolerance_stops_every_tile_together() {
    let grid = Grid::new([12, 384, 384], VOXEL).unwrap();
    let mut truth = bead_field(&grid, 150, 606);
    truth.slice_mut(s![.., .., 128..]).fill(0.0);
    let dir = write_acquisition(&tmp("tv-tol"), &truth);
    let job = Job::silent();
    let tv = TvOptions {
        max_iter: 40,
        ..Default::default()
    };
    let at_tol = reconstruct(
        &dir,
        &ReconOptions {
            tv: tv.clone(),
            ..base_opts(Method::Tv, Alpha::Gcv)
        },
        &job,
    )
    .unwrap();
    let alpha = Alpha::Fixed(at_tol.alpha.0);
    let req = forced(128);
    let o = ReconOptions {
        tiling: Some(req.clone()),
        tv,
        ..base_opts(Method::Tv, alpha)
    };
    let acq = Acquisition::read(&dir).unwrap();
    let t = Tiled::prepare(&acq, &o, &req, None, &job).unwrap().unwrap();
    let tiled = reconstruct(&dir, &o, &job).unwrap();
    assert!(t.plan().layout.count() >= 4);
    assert!(tiled.iterations < 40, "the tolerance stopped nothing");
    // the untiled solve for the tiles' count (tol 0)
    let same_count = ReconOptions {
        tv: TvOptions {
            max_iter: tiled.iterations,
            tol: 0.0,
            ..Default::default()
        },
        ..base_opts(Method::Tv, alpha)
    };
    let untiled = reconstruct(&dir, &same_count, &job).unwrap();
    let ov = t
        .tv_overlap_checks()
        .first()
        .map_or(t.plan().layout.overlap()[0], |c| c.0);
    let err = rel_l2(tiled.dn.view(), untiled.dn.view(), ov);
    eprintln!(
        "TV at tol {:.0e}, cap 40: untiled {} iterations, tiles {} ({} tiles, overlap {}): rel L2 against the untiled solve of {} iterations {err:.2e} (border {ov}); against the untiled solve at the tolerance {:.2e}",
        o.tv.tol,
        at_tol.iterations,
        tiled.iterations,
        t.plan().layout.count(),
        t.plan().layout.overlap()[0],
        untiled.iterations,
        rel_l2(tiled.dn.view(), at_tol.dn.view(), ov)
    );
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_request_that_needs_no_tiling_leaves_the_untiled_output_bitwise_the_same() {
    let grid = Grid::new([8, 256, 256], VOXEL).unwrap();
    let truth = bead_field(&grid, 20, 3);
    let dir = write_acquisition(&tmp("same"), &truth);
    let job = Job::silent();
    let plain = reconstruct(&dir, &base_opts(Method::Tikhonov, Alpha::Gcv), &job).unwrap();
    let mut o = base_opts(Method::Tikhonov, Alpha::Gcv);
    o.tiling = Some(TileRequest::with_budget(u64::MAX));
    let same = reconstruct(&dir, &o, &job).unwrap();
    assert!(plain
        .dn
        .view()
        .iter()
        .zip(same.dn.view().iter())
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    // a budget too small for the untiled solve tiles it (cores a multiple of 64)
    o.tiling = Some(TileRequest {
        overlap: Some(16),
        ..TileRequest::with_budget(12 << 20)
    });
    let acq = Acquisition::read(&dir).unwrap();
    let t = Tiled::prepare(&acq, &o, o.tiling.as_ref().unwrap(), None, &job)
        .unwrap()
        .unwrap();
    assert!(t.plan().untiled_bytes > 12 << 20 && t.plan().tile_bytes <= 12 << 20);
    assert_eq!(t.plan().layout.core()[0] % 64, 0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The issue's example size, 64 × 1024², first-Born data of a bead field not used for any
/// rule or bound: tiled Tikhonov with 512² and 256² cores against the default untiled solve,
/// over the volume less one overlap. Heavy for the suite, so run on demand; BENCHMARKS
/// records its figures.
#[test]
#[ignore = "the issue's own example size: 314 s in release (measured, beside other tests), past the suite's CI time budget; run: cargo test --release -p qobm-recon --test tiled issue_size_tiled_tikhonov -- --ignored --nocapture"]
fn issue_size_tiled_tikhonov_matches_untiled() {
    let grid = Grid::new([64, 1024, 1024], VOXEL).unwrap();
    let truth = bead_field(&grid, 1500, 31337);
    let dir = write_acquisition(&tmp("issue-size"), &truth);
    for core in [512, 256] {
        let err = tiled_vs_untiled(&dir, core, "first-Born 64x1024x1024");
        assert!(
            err <= qobm_recon::tile::DEFAULT_TOLERANCE,
            "cores {core}: {err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The issue's example size for TV: first-Born data of the bead field above, tiled with
/// 512² cores against the default untiled TV solve, within the tolerance. The rule's overlap
/// (284) is grown by TV's check (BENCHMARKS session 11), so the tiles are 1364² and the run
/// peaks near 15 GB. (Multi-slice data of this size: `multislice_issue_size` below.) Heavy,
/// so run on demand.
#[test]
#[ignore = "the issue's own example size for TV: 785 s in release (measured, beside other tests), tiles of 1364² and a peak near 15 GB (session 11), past the suite's CI time budget; run: cargo test --release -p qobm-recon --test tiled issue_size_tv -- --ignored --nocapture"]
fn issue_size_tv_tiled_matches_untiled() {
    let grid = Grid::new([64, 1024, 1024], VOXEL).unwrap();
    let truth = bead_field(&grid, 1500, 31337);
    let dir = write_acquisition(&tmp("issue-size-tv"), &truth);
    let (err, seam_u, seam_t, ..) =
        tiled_vs_untiled_by(&dir, Method::Tv, 512, "first-Born 64x1024x1024");
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "{err}");
    assert!(seam_t <= 1.05 * seam_u, "{seam_t} vs {seam_u}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A multi-slice scene wide enough for interior tiles (qobm-sim, 8 × 768², 800 beads, seed
/// 5150, not used for any rule): TV tiled with 256² cores within the tolerance of the
/// untiled TV solve. The simulation alone takes about 2 minutes, so run on demand.
#[test]
#[ignore = "qobm-sim's multi-slice data of this size and the three TV solves take 94 s in release (measured), and the suite runs unoptimised with its CI run already near 20 minutes; run: cargo test --release -p qobm-recon --test tiled multislice_wide -- --ignored --nocapture"]
fn multislice_wide_scene_tiled_tv_matches_untiled() {
    let grid = Grid::new([8, 768, 768], VOXEL).unwrap();
    let dir = multislice_acquisition("ms-wide", grid, 800, 5150);
    let (err, seam_u, seam_t, ..) =
        tiled_vs_untiled_by(&dir, Method::Tv, 256, "multi-slice 8x768x768");
    assert!(err <= qobm_recon::tile::DEFAULT_TOLERANCE, "{err}");
    assert!(seam_t <= 1.05 * seam_u, "{seam_t} vs {seam_u}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A deep multi-slice scene on a narrow field (qobm-sim, 64 × 640², 600 beads, seed 2718,
/// not used for any rule): Tikhonov and TV tiled with 256² cores (nine tiles, one of them
/// interior) against the default untiled solves. Tikhonov within the tolerance. TV's check
/// asks for more overlap than this field allows (tiles of 746² already; the next overlap
/// passes what the field's OTFs fold onto), so the run warns, and the volume is held to the
/// warning's figure. The same data at the issue's width pass: below. BENCHMARKS records
/// the figures.
#[test]
#[ignore = "537 s in release (simulation 176 s, Tikhonov 35 s, TV 326 s; measured), past the suite's CI time budget; run: cargo test --release -p qobm-recon --test tiled multislice_deep -- --ignored --nocapture"]
fn multislice_deep_scene_tiled_matches_untiled() {
    let grid = Grid::new([64, 640, 640], VOXEL).unwrap();
    multislice_tiled_matches_untiled("ms-deep", grid, 600, 2718, true);
}

/// Multi-slice data of `grid` (`n` beads, `seed`), Tikhonov and TV tiled with 256² cores
/// against the default untiled solves: within the tolerance, seams within 5 % of the
/// untiled volume's; the time of each step printed. With `tv_may_stop_short`, TV's overlap
/// may stop growing before its check passes (the run warns so): then the volume is held to
/// what the warning says, the last check's difference times the check's margin.
fn multislice_tiled_matches_untiled(
    name: &str,
    grid: Grid,
    n: usize,
    seed: u64,
    tv_may_stop_short: bool,
) {
    let what = format!("multi-slice {:?}", grid.shape());
    let tol = qobm_recon::tile::DEFAULT_TOLERANCE;
    let margin = qobm_recon::tile::run::TV_CHECK_MARGIN;
    let t0 = std::time::Instant::now();
    let dir = multislice_acquisition(name, grid, n, seed);
    eprintln!("{what} simulated in {:.0} s", t0.elapsed().as_secs_f64());
    for method in [Method::Tikhonov, Method::Tv] {
        let t0 = std::time::Instant::now();
        let (err, seam_u, seam_t, _, checks) = tiled_vs_untiled_by(&dir, method, 256, &what);
        eprintln!("{method:?}: {:.0} s", t0.elapsed().as_secs_f64());
        let bound = match checks.last() {
            Some(&(_, c)) if tv_may_stop_short && c > tol / margin => margin * c,
            _ => tol,
        };
        assert!(err <= bound, "{method:?}: {err} (bound {bound:.2e})");
        assert!(seam_t <= 1.05 * seam_u, "{method:?}: {seam_t} vs {seam_u}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The issue's example size with multi-slice data (qobm-sim, 64 × 1024², 1500 beads, seed
/// 1618, not used for any rule): Tikhonov and TV tiled with 256² cores (sixteen tiles, four
/// interior; the field is wider than its tiles, so TV's check can grow the overlap) against
/// the default untiled solves, within the tolerance. BENCHMARKS records its figures.
#[test]
#[ignore = "3707 s in release (simulation 2092 s, Tikhonov 62 s, TV 1553 s; measured), past the suite's CI time budget; run: cargo test --release -p qobm-recon --test tiled multislice_issue_size -- --ignored --nocapture"]
fn multislice_issue_size_tiled_matches_untiled() {
    let grid = Grid::new([64, 1024, 1024], VOXEL).unwrap();
    multislice_tiled_matches_untiled("ms-issue", grid, 1500, 1618, false);
}
