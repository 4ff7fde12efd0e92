//! The in-memory tiled solve (`tile::mem`): OTFs carried to the tile grid by folding their
//! PSFs agree with OTFs computed directly on the tile grid by `otf3d` (a second,
//! independent evaluation); a tiny budget tiles by itself; an OTF whose PSF does not fit
//! the tile grid is refused with a clear error (or solved untiled when that fits).

use ndarray::{Array3, ArrayView3};
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{otf3d, pair, Otf, OtfOptions, Source};
use qobm_recon::pipeline::Method;
use qobm_recon::tile::mem::{fold_otfs, mem_tiled, plan_mem_tiling, MemSolver, MemTileRequest};
use qobm_recon::Alpha;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn optics() -> Optics {
    Optics::new(0.72, 1.40, 0.7).unwrap()
}

fn pair_otf(grid: &Grid, az: f64, pad_xy: Option<usize>) -> Otf {
    let o = optics();
    let s = Source::lobe(grid, &o, 0.4, az, 0.3).unwrap();
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy,
        ..Default::default()
    };
    otf3d(grid, &o, &pair(&s, az), &opts, &Job::silent()).unwrap()
}

fn rel_l2(a: ArrayView3<C32>, b: ArrayView3<C32>) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b.iter())
        .map(|(x, y)| (x - y).norm_sqr() as f64)
        .sum();
    let den: f64 = b.iter().map(|y| y.norm_sqr() as f64).sum();
    (num / den).sqrt()
}

#[test]
fn folding_is_exact_decimation_and_agrees_with_otf3d_on_the_tile_grid() {
    let v = [0.5, 0.15, 0.15];
    let field = Grid::new([16, 192, 192], v).unwrap();
    // Field sizes that are multiples of the tile's: folding the PSF modulo the tile grid is
    // sampling T at every m-th frequency, exactly, whatever the PSF's extent.
    let t = pair_otf(&field, 30.0, Some(0));
    let f = fold_otfs(&[t.data.view()], [96, 64]).unwrap();
    let tmax = t.data.iter().map(|c| c.norm()).fold(0.0, f32::max);
    let mut worst = 0.0f32;
    for ((z, y, x), a) in f.data[0].indexed_iter() {
        worst = worst.max((a - t.data[[z, 2 * y, 3 * x]]).norm() / tmax);
    }
    assert!(worst < 1e-5, "decimation differs by {worst} of max |T|");
    // Onto a grid not dividing the field's: otf3d evaluated on the tile grid itself (the
    // second method) agrees to its own lattice discretisation (pupil edge sampled on
    // another lattice), far above the PSF leak.
    for (tile, az) in [([128, 128], 0.0), ([96, 160], 90.0)] {
        let t_field = pair_otf(&field, az, None);
        let f = fold_otfs(&[t_field.data.view()], tile).unwrap();
        let tg = Grid::new([16, tile[0], tile[1]], v).unwrap();
        let direct = pair_otf(&tg, az, Some(0));
        assert_eq!(direct.pad, [16, tile[0], tile[1]]);
        let d = rel_l2(f.data[0].view(), direct.data.view());
        eprintln!(
            "fold {tile:?} az {az}: relative L2 vs otf3d on the tile grid {d:.3e}, leak {:.3e}",
            f.leak
        );
        assert!(d < 3e-2, "{tile:?}: {d}");
        assert!(f.leak < 1e-3, "leak {}", f.leak);
    }
    // Onto a grid more than twice the OTF's: refused.
    assert!(fold_otfs(&[t.data.view()], [400, 64]).is_err());
}

/// A difference stack and its OTFs on a 16 × 384 × 384 field.
fn setup(rng: &mut Xoshiro256PlusPlus) -> (Vec<Array3<f32>>, Vec<Otf>, Grid) {
    let g = Grid::new([16, 384, 384], [0.5, 0.15, 0.15]).unwrap();
    let otfs = vec![pair_otf(&g, 0.0, None), pair_otf(&g, 90.0, None)];
    let obj = Array3::from_shape_fn((16, 384, 384), |(z, y, x)| {
        let r2 = (z as f32 - 8.0).powi(2)
            + ((y % 48) as f32 - 24.0).powi(2) / 36.0 * 0.25
            + ((x % 48) as f32 - 24.0).powi(2) / 36.0 * 0.25;
        if r2 < 9.0 {
            0.01
        } else {
            0.0
        }
    });
    let data = otfs
        .iter()
        .map(|t| {
            let mut d = t.apply(obj.view()).unwrap();
            d.mapv_inplace(|v| v + 2e-3 * (rng.gen::<f32>() - 0.5));
            d
        })
        .collect();
    (data, otfs, g)
}

#[test]
fn a_tiny_budget_tiles_and_an_otf_that_cannot_be_carried_is_refused() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    let (data, otfs, g) = setup(&mut rng);
    let views: Vec<_> = data.iter().map(|d| d.view()).collect();
    let refs: Vec<&Otf> = otfs.iter().collect();
    let job = Job::silent();
    let solve = |refs: &[&Otf], req: &MemTileRequest| {
        mem_tiled(
            &views,
            refs,
            g.voxel_um(),
            PadMode::Zero,
            &MemSolver::Tikhonov,
            Alpha::Relative(1e-2),
            req,
            &job,
        )
        .map_err(|e| e.to_string())
    };
    // Large budget: nothing to do (the caller solves untiled).
    assert!(solve(&refs, &MemTileRequest::with_budget(u64::MAX))
        .unwrap()
        .is_none());
    // Below the untiled prediction: it tiles by itself within the budget.
    let untiled = plan_mem_tiling(
        g.shape(),
        otfs[0].pad,
        Method::Tikhonov,
        u64::MAX,
        None,
        0,
        0.0,
    )
    .unwrap()
    .untiled_bytes;
    // The estimator's reach at the default tolerance (1e-3) is most of a 384 field, so no
    // tile would be smaller than the field; at 3e-2 it is short enough for tiles to pay.
    let req = MemTileRequest {
        tolerance: 3e-2,
        ..MemTileRequest::with_budget(untiled * 3 / 4)
    };
    let t = solve(&refs, &req).unwrap().expect("tiled");
    assert!(t.plan.layout.is_tiled());
    assert!(t.plan.untiled_bytes > req.budget && t.plan.tile_bytes <= req.budget);
    assert_eq!(t.x.dim(), (16, 384, 384));
    assert!(t.x.iter().all(|v| v.is_finite()));
    eprintln!(
        "budget 3/4 of untiled: {:?} tiles, core {:?}, overlap {:?}, expected peak {} of untiled {}",
        t.plan.layout.counts(),
        t.plan.layout.core(),
        t.plan.layout.overlap(),
        t.plan.tile_bytes,
        t.plan.untiled_bytes
    );

    // An OTF of white noise: its PSF fills the whole grid, so folding it is refused.
    let mut noise = otfs[0].clone();
    noise
        .data
        .mapv_inplace(|_| C32::new(rng.gen::<f32>() - 0.5, rng.gen::<f32>() - 0.5));
    let bad: Vec<&Otf> = vec![&noise, &otfs[1]];
    let err = solve(&bad, &req).unwrap_err();
    assert!(
        err.contains("max_memory") && err.contains("cannot be carried"),
        "{err}"
    );
    // Forced tiles but the untiled solve fits: solved untiled (None) with a warning.
    let forced = MemTileRequest {
        core: Some([64, 64]),
        ..MemTileRequest::with_budget(u64::MAX)
    };
    assert!(solve(&bad, &forced).unwrap().is_none());
    assert!(solve(&refs, &forced).unwrap().is_some());
}
