//! Symmetries of the 3D OTF: Hermitian and purely imaginary, a centro-symmetric source has
//! no difference TF, rotating the source rotates the TF, the pair TF is odd along the shear
//! axis and even in q_z.

mod common;

use ndarray::Array3;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{otf3d, pair, Illumination, Method, OtfOptions, Source};

fn neg(i: usize, n: usize) -> usize {
    (n - i) % n
}

fn otf(g: &Grid, o: &Optics, il: &Illumination, method: Method) -> Array3<C32> {
    let opts = OtfOptions {
        method,
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    otf3d(g, o, il, &opts, &Job::silent()).unwrap().data
}

fn maxabs(t: &Array3<C32>) -> f32 {
    t.iter().fold(0f32, |m, v| m.max(v.norm()))
}

#[test]
fn hermitian_and_imaginary_for_even_odd_prime_sizes() {
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    for shape in [[16, 32, 32], [7, 31, 29], [8, 30, 17]] {
        let g = Grid::new(shape, [0.3, 0.11, 0.13]).unwrap();
        let s = Source::lobe(&g, &o, 0.5, 35.0, 0.2).unwrap();
        for il in [Illumination::Single(s.clone()), pair(&s, 10.0)] {
            for m in [Method::Fast, Method::Reference] {
                let t = otf(&g, &o, &il, m);
                let mx = maxabs(&t);
                assert!(mx > 0.0);
                let [nz, ny, nx] = shape;
                for ((z, y, x), v) in t.indexed_iter() {
                    let w = t[[neg(z, nz), neg(y, ny), neg(x, nx)]];
                    assert!(
                        (v - w.conj()).norm() <= 2e-5 * mx,
                        "{shape:?} {m:?} not Hermitian at {z},{y},{x}"
                    );
                    assert!(
                        v.re.abs() <= 2e-5 * mx,
                        "{shape:?} {m:?} real part {} at {z},{y},{x}",
                        v.re
                    );
                }
            }
        }
    }
}

#[test]
fn centrosymmetric_source_has_no_difference_tf() {
    let g = Grid::new([8, 32, 32], [0.3, 0.12, 0.12]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    // two opposed lobes: S(−u) = S(u) exactly (index permutation)
    let l = Source::lobe(&g, &o, 0.5, 20.0, 0.15).unwrap();
    let w = &l.weights() + &l.rotated(180.0).weights();
    let s = Source::from_weights(&g, w).unwrap();
    let t = otf(&g, &o, &pair(&s, 0.0), Method::Fast);
    assert_eq!(maxabs(&t), 0.0);
    let single = otf(&g, &o, &Illumination::Single(s), Method::Fast);
    assert!(maxabs(&single) > 0.0);
}

#[test]
fn rotating_the_source_rotates_the_tf() {
    let g = Grid::new([8, 36, 36], [0.3, 0.12, 0.12]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::lobe(&g, &o, 0.5, 20.0, 0.2).unwrap();
    for m in [Method::Fast, Method::Reference] {
        let t = otf(&g, &o, &pair(&s, 0.0), m);
        let r = otf(&g, &o, &pair(&s, 90.0), m);
        let mx = maxabs(&t);
        // T'(q_x, q_y) = T(R(−90°)q) = T(q_y, −q_x): row −q_x, column q_y
        for ((z, y, x), v) in r.indexed_iter() {
            let w = t[[z, neg(x, 36), y]];
            assert!(
                (v - w).norm() <= 2e-5 * mx,
                "{m:?} at {z},{y},{x}: {v} vs {w}"
            );
        }
        // and the TF is not rotation invariant (the test can fail)
        let diff = t
            .iter()
            .zip(r.iter())
            .fold(0f32, |a, (p, q)| a.max((p - q).norm()));
        assert!(diff > 0.1 * mx);
    }
}

#[test]
fn pair_tf_is_odd_along_the_shear_axis_and_even_in_qz() {
    let g = Grid::new([12, 32, 32], [0.3, 0.12, 0.12]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    // lobe at azimuth 0 is mirror symmetric about the u_x axis
    let s = Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap();
    let t = otf(&g, &o, &pair(&s, 0.0), Method::Fast);
    let mx = maxabs(&t);
    for ((z, y, x), v) in t.indexed_iter() {
        let odd = t[[z, y, neg(x, 32)]];
        assert!(
            (v + odd).norm() <= 2e-5 * mx,
            "not odd in q_x at {z},{y},{x}"
        );
        let even = t[[neg(z, 12), y, x]];
        assert!(
            (v - even).norm() <= 2e-5 * mx,
            "not even in q_z at {z},{y},{x}"
        );
    }
    // a single LED is not even in q_z (the epi sign is visible there)
    let single = otf(&g, &o, &Illumination::Single(s), Method::Fast);
    let asym = single.indexed_iter().fold(0f32, |a, ((z, y, x), v)| {
        a.max((v - single[[neg(z, 12), y, x]]).norm())
    });
    assert!(asym > 0.05 * maxabs(&single));
}
