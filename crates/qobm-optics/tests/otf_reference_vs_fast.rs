//! The fast and the reference evaluations agree: q_z-projections to ~1e-5, forward images
//! of a band-limited random object within the stated tolerance.

mod common;

use ndarray::{Array2, Axis};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{otf3d, pair, Illumination, Method, Otf, OtfOptions, Source, Target};

fn both(g: &Grid, o: &Optics, il: &Illumination, target: Target, pad: Option<usize>) -> (Otf, Otf) {
    let mk = |method| OtfOptions {
        target,
        method,
        pad_z: pad,
        pad_xy: Some(0),
    };
    let f = otf3d(g, o, il, &mk(Method::Fast), &Job::silent()).unwrap();
    let r = otf3d(g, o, il, &mk(Method::Reference), &Job::silent()).unwrap();
    (f, r)
}

fn proj(t: &Otf) -> Array2<C32> {
    t.data.sum_axis(Axis(0))
}

#[test]
fn projections_agree_single_and_pair() {
    let g = Grid::new([32, 64, 64], [0.3, 0.1, 0.1]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::lobe(&g, &o, 0.5, 0.0, 0.25).unwrap();
    for il in [Illumination::Single(s.clone()), pair(&s, 0.0)] {
        let (f, r) = both(&g, &o, &il, Target::V, Some(0));
        let e = common::rel_max_err_c(proj(&f).iter(), proj(&r).iter());
        assert!(e < 1e-4, "projection rel err {e}");
    }
}

#[test]
fn forward_images_agree_and_converge_with_qz_sampling() {
    let g = Grid::new([32, 64, 64], [0.3, 0.1, 0.1]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::lobe(&g, &o, 0.5, 0.0, 0.25).unwrap();
    let il = pair(&s, 0.0);
    // band-limited object: lateral |q| ≤ 2NA/λ0, axial |q_z| ≤ 0.6 cycles/µm
    let x = common::band_limited_object(&g, 2.0 * 0.7 / 0.72, 0.6, 7);
    let mut errs = Vec::new();
    for pad in [32, 96, 224] {
        let (f, r) = both(&g, &o, &il, Target::Dn, Some(pad));
        let yf = f.apply(x.view()).unwrap();
        let yr = r.apply(x.view()).unwrap();
        let e = common::rel_l2_err(&yr, &yf);
        eprintln!(
            "pad_z {pad}: reference vs fast forward image rel L2 {e:.4}, rel max {:.4}",
            common::rel_max_err(&yr, &yf)
        );
        errs.push(e);
    }
    // The reference's Kronecker binning error shrinks with Δq_z; the fast method is exact
    // for the sampled PSF (see otf_absolute_scale.rs).
    assert!(errs[2] < errs[1] && errs[1] < errs[0], "{errs:?}");
    assert!(errs[0] < 0.10 && errs[2] < 0.01, "{errs:?}");
}
