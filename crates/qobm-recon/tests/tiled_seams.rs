//! The seam metric ([`SeamMeter`]) fed core by core against the same ratio computed
//! directly on the whole volume; ≈ 1 on a seam-free field, far above 1 once each tile is
//! offset by a constant (a visible seam); `None` without borders; wrong shapes refused.

use ndarray::{s, Array3, ArrayView3};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use qobm_recon::tile::{SeamMeter, TileLayout};

/// A smooth field: a sum of random plane waves (periods 6–40 voxels), fixed seed.
fn smooth(shape: [usize; 3], seed: u64) -> Array3<f32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let waves: Vec<[f64; 4]> = (0..12)
        .map(|_| {
            let p = rng.gen_range(6.0..40.0);
            let a: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            [
                a.cos() / p,
                a.sin() / p,
                rng.gen_range(0.0..6.3),
                rng.gen_range(0.2..1.0),
            ]
        })
        .collect();
    Array3::from_shape_fn(shape, |(z, y, x)| {
        waves
            .iter()
            .map(|w| {
                w[3] * (std::f64::consts::TAU * (w[0] * y as f64 + w[1] * x as f64)
                    + w[2]
                    + z as f64)
                    .sin()
            })
            .sum::<f64>() as f32
    })
}

/// Mean |jump| across the lines `cuts` (index of the second voxel, both axes) over mean
/// |jump| between every other lateral neighbour pair, on the whole volume.
fn direct(v: ArrayView3<f32>, cuts: &[usize]) -> f64 {
    let (nz, ny, nx) = v.dim();
    let (mut on, mut n_on, mut off, mut n_off) = (0f64, 0u64, 0f64, 0u64);
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let mut add = |i: usize, d: f32| {
                    if cuts.contains(&i) {
                        on += d.abs() as f64;
                        n_on += 1;
                    } else {
                        off += d.abs() as f64;
                        n_off += 1;
                    }
                };
                if y > 0 {
                    add(y, v[[z, y, x]] - v[[z, y - 1, x]]);
                }
                if x > 0 {
                    add(x, v[[z, y, x]] - v[[z, y, x - 1]]);
                }
            }
        }
    }
    (on / n_on as f64) / (off / n_off as f64)
}

fn meter(l: &TileLayout, v: &Array3<f32>, skip: &[usize]) -> SeamMeter {
    let mut m = SeamMeter::new(l);
    for i in (0..l.count()).filter(|i| !skip.contains(i)) {
        let t = l.tile(i);
        let (y, x) = (t.core_origin[0], t.core_origin[1]);
        let core = v.slice(s![.., y..y + t.core_shape[0], x..x + t.core_shape[1]]);
        m.add(i, core).unwrap();
    }
    m
}

#[test]
fn seam_ratio_is_one_without_seams_and_large_with_them() {
    let l = TileLayout::new([4, 300, 300], [128, 128], [16, 16]).unwrap();
    let v = smooth([4, 300, 300], 7);
    let got = meter(&l, &v, &[]).ratio().unwrap();
    let want = direct(v.view(), &[128, 256]);
    eprintln!("seam-free: meter {got:.4}, direct {want:.4}");
    assert!((got - want).abs() < 1e-9 * want, "{got} vs {want}");
    assert!((0.9..1.1).contains(&got), "{got}");

    // each tile offset by a constant of the order of the mean jump: visible seams
    let mean_jump = {
        let d = &v.slice(s![.., .., 1..]) - &v.slice(s![.., .., ..-1]);
        d.iter().map(|x| x.abs() as f64).sum::<f64>() / d.len() as f64
    };
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
    let mut seamed = v.clone();
    for i in 0..l.count() {
        let t = l.tile(i);
        let c = (rng.gen_range(-2.0..2.0) * mean_jump) as f32;
        let (y, x) = (t.core_origin[0], t.core_origin[1]);
        seamed
            .slice_mut(s![.., y..y + t.core_shape[0], x..x + t.core_shape[1]])
            .mapv_inplace(|a| a + c);
    }
    let got = meter(&l, &seamed, &[]).ratio().unwrap();
    let want = direct(seamed.view(), &[128, 256]);
    eprintln!("seamed: meter {got:.4}, direct {want:.4}");
    assert!((got - want).abs() < 1e-9 * want, "{got} vs {want}");
    assert!(got > 1.5, "{got}");

    // tiles left out (resumed) drop their borders only
    let part = meter(&l, &v, &[4]).ratio().unwrap();
    assert!((0.9..1.1).contains(&part), "{part}");
}

#[test]
fn no_borders_give_none_and_a_wrong_core_is_refused() {
    let one = TileLayout::new([2, 100, 100], [128, 128], [8, 8]).unwrap();
    let v = smooth([2, 100, 100], 1);
    assert_eq!(meter(&one, &v, &[]).ratio(), None);
    let l = TileLayout::new([2, 256, 256], [128, 128], [8, 8]).unwrap();
    let v = smooth([2, 256, 256], 2);
    // only diagonal tiles: no shared border
    assert_eq!(meter(&l, &v, &[1, 2]).ratio(), None);
    let mut m = SeamMeter::new(&l);
    assert!(m.add(0, v.slice(s![.., ..100, ..128])).is_err());
    assert!(m.add(0, v.slice(s![..1, ..128, ..128])).is_err());
}

#[test]
fn the_per_plane_report_finds_the_one_plane_with_steps() {
    let l = TileLayout::new([5, 300, 300], [128, 128], [16, 16]).unwrap();
    let mut v = smooth([5, 300, 300], 11);
    // plane 3 nearly flat (an object-free plane of a deep stack), its tiles offset by
    // steps far below the volume's contrast but far above its own inside jumps
    v.slice_mut(s![3, .., ..]).mapv_inplace(|a| 1e-3 * a);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
    for i in 0..l.count() {
        let t = l.tile(i);
        let c = rng.gen_range(-0.05..0.05) as f32;
        let (y, x) = (t.core_origin[0], t.core_origin[1]);
        v.slice_mut(s![3, y..y + t.core_shape[0], x..x + t.core_shape[1]])
            .mapv_inplace(|a| a + c);
    }
    let r = meter(&l, &v, &[]).report().unwrap();
    let cuts = [128, 256];
    for z in 0..5 {
        let want = direct(v.slice(s![z..z + 1, .., ..]), &cuts);
        let got = r.plane_ratios[z].unwrap();
        eprintln!("plane {z}: meter {got:.4}, direct {want:.4}");
        assert!(
            (got - want).abs() < 1e-9 * want,
            "plane {z}: {got} vs {want}"
        );
        if z == 3 {
            assert!(got > 10.0, "plane 3: {got}");
        } else {
            // one plane's borders: 1200 pairs of a field with periods up to 40 voxels
            assert!((0.8..1.25).contains(&got), "plane {z}: {got}");
        }
    }
    assert_eq!(r.plane_ratio_max().unwrap().0, 3);
    let med = r.plane_ratio_median().unwrap();
    assert!((0.8..1.25).contains(&med), "median {med}");
    // the pooled ratio is what the meter has always reported, and close to the direct one
    let pooled = direct(v.view(), &cuts);
    assert!(
        (r.ratio - pooled).abs() < 1e-9 * pooled,
        "{} vs {pooled}",
        r.ratio
    );
    // plane 3's step against max |x|, by hand: every border pair of plane 3
    let max_abs = v.iter().fold(0f32, |m, &a| m.max(a.abs())) as f64;
    let (mut s3, mut n3) = (0f64, 0u64);
    for &c in &cuts {
        for k in 0..300 {
            s3 += (v[[3, c, k]] - v[[3, c - 1, k]]).abs() as f64
                + (v[[3, k, c]] - v[[3, k, c - 1]]).abs() as f64;
            n3 += 2;
        }
    }
    let want = s3 / n3 as f64 / max_abs;
    let got = r.worst_plane_jump_over_max();
    assert!((got - want).abs() < 1e-6 * want, "{got} vs {want}");
    assert!(got < 0.1, "steps are small against the contrast: {got}");
}
