//! `otf3d_half` builds, bit for bit, the columns `..px/2 + 1` of `otf3d` — for even and odd
//! axes, pairs and single sources, both methods, the u-domain-padded (coarse) case — and
//! `otf3d_half_cached` gives the same values whether the entry fits the cache or not;
//! `otf3d_support` holds, bit for bit, the half spectrum's nonzero columns and no others.

use ndarray::s;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::{
    otf3d, otf3d_half, otf3d_half_cached, otf3d_support, pair, Illumination, Method, OtfCache,
    OtfOptions, Source,
};

fn check(g: &Grid, o: &Optics, il: &Illumination, opts: &OtfOptions) {
    let full = otf3d(g, o, il, opts, &Job::silent()).unwrap();
    let half = otf3d_half(g, o, il, opts, &Job::silent()).unwrap();
    let ph = full.pad[2] / 2 + 1;
    assert_eq!(half.pad, full.pad);
    assert_eq!(half.data.dim(), (full.pad[0], full.pad[1], ph));
    let want = full.data.slice(s![.., .., ..ph]);
    // bit for bit, and not trivially (the OTF carries signal in the half)
    let same = half
        .data
        .iter()
        .zip(want.iter())
        .all(|(a, b)| a.re.to_bits() == b.re.to_bits() && a.im.to_bits() == b.im.to_bits());
    assert!(
        same,
        "{g:?} {opts:?}: half spectrum differs from the full OTF's"
    );
    assert!(half.data.iter().any(|v| v.norm() > 0.0));
    let h = &half.head;
    assert_eq!(
        (h.pad, h.input_shape, h.i0, h.pair, h.target, h.method),
        (
            full.pad,
            full.input_shape,
            full.i0,
            full.pair,
            full.target,
            full.method
        )
    );
    assert_eq!(h.grid.shape(), full.grid.shape());
    check_support(g, o, il, opts, &half.data);
}

/// `otf3d_support` against the half spectrum: its columns are the half's at its slots bit
/// for bit, the half is 0 on every other column, and the slots lie inside |q⊥| ≤ 2 NA/λ0.
fn check_support(
    g: &Grid,
    o: &Optics,
    il: &Illumination,
    opts: &OtfOptions,
    half: &ndarray::Array3<qobm_core::C32>,
) {
    let sup = otf3d_support(g, o, il, opts, &Job::silent()).unwrap();
    let (pz, py, ph) = half.dim();
    assert_eq!(sup.data.len(), sup.slots.len() * pz);
    assert!(
        sup.slots.windows(2).all(|w| w[0] < w[1]),
        "slots not ascending"
    );
    let mut in_support = vec![false; py * ph];
    let v = g.voxel_um();
    let cut = 2.0 * o.na() / o.wavelength_um() * (1.0 + 1e-9);
    for (c, &slot) in sup.slots.iter().enumerate() {
        in_support[slot] = true;
        let (iy, ix) = (slot / ph, slot % ph);
        let fy = if iy < py.div_ceil(2) {
            iy as f64
        } else {
            iy as f64 - py as f64
        } / (py as f64 * v[1]);
        let fx = ix as f64 / (sup.pad[2] as f64 * v[2]);
        // Nyquist slots hold the ±N/2 aliases: allow the folded frequency
        let fy_alt = if py % 2 == 0 && iy == py / 2 {
            fy.abs()
        } else {
            fy
        };
        assert!(
            (fy_alt * fy_alt + fx * fx).sqrt() <= cut,
            "slot ({iy}, {ix}) outside the support"
        );
        for z in 0..pz {
            let (a, b) = (sup.data[c * pz + z], half[[z, iy, ix]]);
            assert!(
                a.re.to_bits() == b.re.to_bits() && a.im.to_bits() == b.im.to_bits(),
                "{opts:?}: column ({iy}, {ix}) plane {z}: {a} vs {b}"
            );
        }
    }
    for (slot, &inside) in in_support.iter().enumerate() {
        if !inside {
            let (iy, ix) = (slot / ph, slot % ph);
            assert!(
                (0..pz).all(|z| half[[z, iy, ix]].norm() == 0.0),
                "{opts:?}: the half spectrum is nonzero at ({iy}, {ix}) outside the slots"
            );
        }
    }
    assert!(sup.data.iter().any(|v| v.norm() > 0.0));
}

#[test]
fn half_spectrum_equals_the_full_otf_sliced() {
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let exact = |z, xy| OtfOptions {
        pad_z: Some(z),
        pad_xy: Some(xy),
        ..Default::default()
    };
    for (shape, voxel, opts) in [
        ([8, 32, 32], [0.4, 0.15, 0.15], exact(0, 0)), // even everywhere
        ([7, 33, 31], [0.4, 0.15, 0.15], exact(0, 0)), // odd everywhere
        ([6, 24, 40], [0.5, 0.12, 0.119], exact(3, 5)), // padded, odd x
        ([5, 16, 16], [0.5, 0.3, 0.3], exact(0, 0)),   // 1/dx < 4 NA/λ0: u-domain padding
        ([4, 20, 20], [0.4, 0.15, 0.15], OtfOptions::default()), // default padding
    ] {
        let g = Grid::new(shape, voxel).unwrap();
        let s = Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap();
        check(&g, &o, &pair(&s, 37.0), &opts);
        check(&g, &o, &Illumination::Single(s.rotated(101.0)), &opts);
    }
    let g = Grid::new([6, 16, 15], [0.4, 0.15, 0.15]).unwrap();
    let s = Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap();
    let opts = OtfOptions {
        method: Method::Reference,
        ..exact(0, 0)
    };
    check(&g, &o, &pair(&s, 90.0), &opts);
}

#[test]
fn cached_half_is_the_same_in_and_over_the_limit() {
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let g = Grid::new([6, 24, 24], [0.4, 0.15, 0.15]).unwrap();
    let il = pair(&Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap(), 12.5);
    let opts = OtfOptions::default();
    let dir = std::env::temp_dir().join(format!("qobm-otf-half-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let bytes = OtfCache::entry_bytes(&g, &o, &opts);
    let direct = otf3d_half(&g, &o, &il, &opts, &Job::silent()).unwrap();
    let big = OtfCache::at(&dir).with_limits(bytes, u64::MAX);
    let small = OtfCache::at(&dir).with_limits(bytes - 1, u64::MAX);
    let a = otf3d_half_cached(&g, &o, &il, &opts, Some(&big), &Job::silent()).unwrap();
    assert!(
        big.lookup(&g, &o, &il, &opts).is_some(),
        "stored in the limit"
    );
    let b = otf3d_half_cached(&g, &o, &il, &opts, Some(&big), &Job::silent()).unwrap();
    let c = otf3d_half_cached(&g, &o, &il, &opts, Some(&small), &Job::silent()).unwrap();
    let d = otf3d_half_cached(&g, &o, &il, &opts, None, &Job::silent()).unwrap();
    for x in [&a, &b, &c, &d] {
        assert_eq!(x.data, direct.data);
        assert_eq!(x.pad, direct.pad);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `otf3d_folded` against the full OTF: onto its own lateral size it is the half spectrum
/// (the fold is the identity); onto other sizes it is `fold_plane` applied to each q_z plane
/// of the full `otf3d` (folding is lateral and linear, so it commutes with the transform
/// along z that the folded evaluation applies last).
#[test]
fn folded_otf_is_the_full_otf_folded_plane_by_plane() {
    use qobm_optics::{fold_plane, otf3d_folded};
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let g = Grid::new([6, 40, 36], [0.4, 0.15, 0.15]).unwrap();
    let il = pair(&Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap(), 30.0);
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(8),
        ..Default::default()
    };
    let full = otf3d(&g, &o, &il, &opts, &Job::silent()).unwrap();
    let [pz, py, px] = full.pad;
    let peak = full.data.iter().fold(0f32, |m, v| m.max(v.norm()));
    for yx in [[py, px], [30, 28], [64, 50], [25, 33]] {
        let (f, leak) = otf3d_folded(&g, &o, &il, &opts, yx, &Job::silent()).unwrap();
        assert_eq!(f.pad, [pz, yx[0], yx[1]]);
        let th = yx[1] / 2 + 1;
        let mut worst = 0f32;
        for z in 0..pz {
            let plane = full.data.slice(s![z..z + 1, .., ..]).to_owned();
            let (want, _) = fold_plane(plane, yx);
            for y in 0..yx[0] {
                for x in 0..th {
                    worst = worst.max((f.data[[z, y, x]] - want[[0, y, x]]).norm());
                }
            }
        }
        assert!(worst <= 1e-5 * peak, "{yx:?}: max |diff| {worst} of {peak}");
        assert!(leak.is_finite() && leak < 1.0, "{yx:?}: leak {leak}");
    }
    // a grid more than twice the OTF's is refused
    assert!(otf3d_folded(&g, &o, &il, &opts, [2 * py + 1, px], &Job::silent()).is_err());
}
