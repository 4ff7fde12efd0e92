//! The FFT engine against its slow, obviously-correct twin: a naive O(N²) DFT in f64,
//! written here from the definition X[k] = Σ_n x[n] e^{∓2πi k·n/N} (forward unnormalised,
//! inverse scaled by 1/N, DESIGN.md).
//!
//! Shapes are small, odd, prime and non-cubic, plus degenerate axes of length 1 and a
//! medium shape whose lines span several rayon chunks and gather blocks (checked against a
//! separable naive reference, still f64 and written from the definition).

use ndarray::{Array3, ArrayView3, ShapeBuilder};
use num_complex::Complex64;
use qobm_core::fft::{self, Direction};
use qobm_core::C32;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn random_c32(shape: [usize; 3], seed: u64) -> Array3<C32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    Array3::from_shape_simple_fn((shape[0], shape[1], shape[2]), || {
        C32::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0))
    })
}

fn random_f32(shape: [usize; 3], seed: u64) -> Array3<f32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    Array3::from_shape_simple_fn((shape[0], shape[1], shape[2]), || rng.gen_range(-1.0..1.0))
}

/// Sign of the exponent: -1 forward, +1 inverse.
fn sign(dir: Direction) -> f64 {
    match dir {
        Direction::Forward => -1.0,
        Direction::Inverse => 1.0,
    }
}

/// Naive DFT over the axes flagged in `on` (O(N·∏ transformed lengths)); for all three
/// axes this is the full O(N²) triple sum. Inverse is scaled by 1/∏ transformed lengths.
fn naive_dft(a: ArrayView3<C32>, on: [bool; 3], dir: Direction) -> Array3<Complex64> {
    let (nz, ny, nx) = a.dim();
    let n = [nz, ny, nx];
    let s = sign(dir);
    let range = |ax: usize, k: usize| if on[ax] { 0..n[ax] } else { k..k + 1 };
    let mut norm = 1.0;
    for ax in 0..3 {
        if on[ax] {
            norm *= n[ax] as f64;
        }
    }
    let scale = if dir == Direction::Inverse {
        1.0 / norm
    } else {
        1.0
    };
    Array3::from_shape_fn((nz, ny, nx), |(kz, ky, kx)| {
        let mut acc = Complex64::new(0.0, 0.0);
        for z in range(0, kz) {
            for y in range(1, ky) {
                for x in range(2, kx) {
                    let mut phase = 0.0;
                    if on[0] {
                        phase += (kz * z % nz) as f64 / nz as f64;
                    }
                    if on[1] {
                        phase += (ky * y % ny) as f64 / ny as f64;
                    }
                    if on[2] {
                        phase += (kx * x % nx) as f64 / nx as f64;
                    }
                    let w = Complex64::from_polar(1.0, s * 2.0 * std::f64::consts::PI * phase);
                    let v = a[[z, y, x]];
                    acc += Complex64::new(v.re as f64, v.im as f64) * w;
                }
            }
        }
        acc * scale
    })
}

/// Separable naive reference: a naive 1D DFT (f64) along each flagged axis in turn.
fn naive_separable(a: ArrayView3<C32>, on: [bool; 3], dir: Direction) -> Array3<Complex64> {
    let mut cur = a.map(|v| Complex64::new(v.re as f64, v.im as f64));
    let s = sign(dir);
    for ax in (0..3).filter(|&ax| on[ax]) {
        let len = cur.shape()[ax];
        let twiddle: Vec<Complex64> = (0..len)
            .map(|m| {
                Complex64::from_polar(1.0, s * 2.0 * std::f64::consts::PI * m as f64 / len as f64)
            })
            .collect();
        let scale = if dir == Direction::Inverse {
            1.0 / len as f64
        } else {
            1.0
        };
        let mut next = cur.clone();
        for (src, mut dst) in cur
            .lanes(ndarray::Axis(ax))
            .into_iter()
            .zip(next.lanes_mut(ndarray::Axis(ax)))
        {
            for k in 0..len {
                let mut acc = Complex64::new(0.0, 0.0);
                for (j, v) in src.iter().enumerate() {
                    acc += v * twiddle[k * j % len];
                }
                dst[k] = acc * scale;
            }
        }
        cur = next;
    }
    cur
}

/// Relative L2 error ‖got − want‖ / ‖want‖.
fn rel_l2(got: ArrayView3<C32>, want: ArrayView3<Complex64>) -> f64 {
    assert_eq!(got.shape(), want.shape());
    let mut num = 0.0;
    let mut den = 0.0;
    for (g, w) in got.iter().zip(want.iter()) {
        num += (Complex64::new(g.re as f64, g.im as f64) - w).norm_sqr();
        den += w.norm_sqr();
    }
    (num / den.max(1e-300)).sqrt()
}

/// f32 FFT vs f64 reference: expected ~1e-7·log2 N; 2e-6 leaves room, a wrong twiddle,
/// sign, axis or scale is O(1).
const TOL: f64 = 2e-6;

const SHAPES: [[usize; 3]; 7] = [
    [3, 5, 7],
    [7, 11, 13],
    [1, 17, 4],
    [2, 1, 9],
    [5, 3, 1],
    [4, 6, 8],
    [13, 2, 3],
];

#[test]
fn fft3_matches_naive_dft_forward_and_inverse() {
    for (i, &sh) in SHAPES.iter().enumerate() {
        let a = random_c32(sh, 10 + i as u64);
        for dir in [Direction::Forward, Direction::Inverse] {
            let want = naive_dft(a.view(), [true; 3], dir);
            let mut got = a.clone();
            fft::fft3(&mut got, dir);
            let e = rel_l2(got.view(), want.view());
            assert!(e < TOL, "fft3 {dir:?} {sh:?}: rel L2 error {e:e}");
        }
    }
}

#[test]
fn fft_axes_matches_naive_on_every_axis_subset() {
    let sh = [5, 7, 6];
    let a = random_c32(sh, 3);
    let subsets: [&[usize]; 7] = [&[0], &[1], &[2], &[0, 1], &[2, 0], &[1, 2], &[0, 1, 2]];
    for axes in subsets {
        let mut on = [false; 3];
        for &ax in axes {
            on[ax] = true;
        }
        for dir in [Direction::Forward, Direction::Inverse] {
            let want = naive_dft(a.view(), on, dir);
            let mut got = a.clone();
            fft::fft_axes(&mut got, axes, dir);
            let e = rel_l2(got.view(), want.view());
            assert!(e < TOL, "fft_axes {axes:?} {dir:?}: rel L2 error {e:e}");
        }
    }
}

#[test]
fn fft2_planes_is_a_2d_dft_of_each_z_plane() {
    for (i, &sh) in [[3, 5, 7], [4, 11, 2], [2, 1, 9]].iter().enumerate() {
        let a = random_c32(sh, 40 + i as u64);
        for dir in [Direction::Forward, Direction::Inverse] {
            let want = naive_dft(a.view(), [false, true, true], dir);
            let mut got = a.clone();
            fft::fft2_planes(&mut got, dir);
            let e = rel_l2(got.view(), want.view());
            assert!(e < TOL, "fft2_planes {dir:?} {sh:?}: rel L2 error {e:e}");
        }
    }
}

#[test]
fn fft_axis_raw_is_unnormalised_in_both_directions() {
    let sh = [3, 4, 5];
    let a = random_c32(sh, 5);
    for ax in 0..3 {
        let mut on = [false; 3];
        on[ax] = true;
        let mut want = naive_dft(a.view(), on, Direction::Inverse);
        want.mapv_inplace(|v| v * sh[ax] as f64);
        let mut got = a.clone();
        fft::fft_axis_raw(
            got.as_slice_mut().expect("standard layout"),
            sh,
            ax,
            Direction::Inverse,
        );
        let e = rel_l2(got.view(), want.view());
        assert!(e < TOL, "fft_axis_raw axis {ax}: rel L2 error {e:e}");
    }
}

#[test]
fn fft3_on_a_non_standard_layout_transforms_the_logical_array() {
    // A Fortran-order array: same logical values, different memory order.
    let c = random_c32([4, 5, 3], 6);
    let mut f = Array3::<C32>::zeros((4, 5, 3).f());
    f.assign(&c);
    assert!(!f.is_standard_layout());
    let want = naive_dft(c.view(), [true; 3], Direction::Forward);
    fft::fft3(&mut f, Direction::Forward);
    let e = rel_l2(f.view(), want.view());
    assert!(e < TOL, "F-order fft3: rel L2 error {e:e}");
}

#[test]
fn fft3_medium_shapes_across_chunks_blocks_and_padded_lines() {
    // 6·50·131 = 39300 elements: the x pass spans several rayon chunks, the y and z passes
    // have strides (131, 6550) that split into several gather blocks with a partial last
    // one, and 131 is prime. Lengths that are multiples of 64 on strided axes (y = 64,
    // z = 128) take the padded gather-buffer path.
    for (i, sh) in [[6, 50, 131], [3, 64, 5], [128, 3, 2], [64, 64, 3]]
        .into_iter()
        .enumerate()
    {
        let a = random_c32(sh, 7 + i as u64);
        for dir in [Direction::Forward, Direction::Inverse] {
            let want = naive_separable(a.view(), [true; 3], dir);
            let mut got = a.clone();
            fft::fft3(&mut got, dir);
            let e = rel_l2(got.view(), want.view());
            assert!(e < TOL, "fft3 {dir:?} {sh:?}: rel L2 error {e:e}");
        }
    }
}

#[test]
fn separable_reference_agrees_with_triple_sum() {
    // The two references are independent formulations; pin them to each other so the
    // medium-shape test above rests on a checked reference.
    let a = random_c32([3, 4, 5], 8);
    let full = naive_dft(a.view(), [true; 3], Direction::Forward);
    let sep = naive_separable(a.view(), [true; 3], Direction::Forward);
    let mut m = 0.0f64;
    for (x, y) in full.iter().zip(sep.iter()) {
        m = m.max((x - y).norm());
    }
    assert!(m < 1e-10, "references disagree by {m:e}");
}

#[test]
fn rfft3_matches_the_half_spectrum_of_the_naive_dft() {
    let shapes = [
        [3, 5, 7],
        [7, 11, 13],
        [1, 17, 4],
        [2, 1, 9],
        [4, 3, 1],
        [3, 4, 2],
        [2, 3, 10],
    ];
    for (i, &sh) in shapes.iter().enumerate() {
        let r = random_f32(sh, 60 + i as u64);
        let c = r.map(|&v| C32::new(v, 0.0));
        let full = naive_dft(c.view(), [true; 3], Direction::Forward);
        let nh = sh[2] / 2 + 1;
        let want = full.slice(ndarray::s![.., .., ..nh]);
        let got = fft::rfft3(r.view());
        assert_eq!(got.shape(), &[sh[0], sh[1], nh]);
        let e = rel_l2(got.view(), want);
        assert!(e < TOL, "rfft3 {sh:?}: rel L2 error {e:e}");

        let got_full = fft::fft3_real(r.view());
        let e = rel_l2(got_full.view(), full.view());
        assert!(e < TOL, "fft3_real {sh:?}: rel L2 error {e:e}");
    }
}

#[test]
fn irfft3_inverts_a_naive_hermitian_spectrum() {
    let shapes = [
        [3, 5, 7],
        [7, 11, 13],
        [1, 17, 4],
        [2, 1, 9],
        [3, 4, 2],
        [2, 3, 10],
        [1, 1, 1],
    ];
    for (i, &sh) in shapes.iter().enumerate() {
        let r = random_f32(sh, 80 + i as u64);
        let c = r.map(|&v| C32::new(v, 0.0));
        let full = naive_dft(c.view(), [true; 3], Direction::Forward);
        let nh = sh[2] / 2 + 1;
        let half = full
            .slice(ndarray::s![.., .., ..nh])
            .map(|v| C32::new(v.re as f32, v.im as f32));
        let got = fft::irfft3(half, sh[2]);
        assert_eq!(got.shape(), &sh);
        let want = r.map(|&v| Complex64::new(v as f64, 0.0));
        let e = rel_l2(got.map(|&v| C32::new(v, 0.0)).view(), want.view());
        assert!(e < TOL, "irfft3 {sh:?}: rel L2 error {e:e}");
    }
}

#[test]
fn empty_and_unit_arrays_are_left_alone() {
    let mut e = Array3::<C32>::zeros((0, 3, 4));
    fft::fft3(&mut e, Direction::Forward);
    assert_eq!(e.len(), 0);
    assert_eq!(
        fft::rfft3(Array3::<f32>::zeros((2, 0, 5)).view()).shape(),
        &[2, 0, 3]
    );
    let mut one = Array3::from_elem((1, 1, 1), C32::new(2.5, -1.0));
    fft::fft3(&mut one, Direction::Inverse);
    assert_eq!(one[[0, 0, 0]], C32::new(2.5, -1.0));
}

#[test]
fn rfft3_and_irfft3_medium_shapes_against_separable_reference() {
    // [2, 300, 130]: too few planes to fuse, r2c rows split over several tasks;
    // [6, 64, 30] and [5, 27, 49]: fused per-plane r2c + y pass (y = 64 uses padded lines).
    for (i, sh) in [[2, 300, 130], [6, 64, 30], [5, 27, 49]]
        .into_iter()
        .enumerate()
    {
        let r = random_f32(sh, 90 + i as u64);
        let c = r.map(|&v| C32::new(v, 0.0));
        let full = naive_separable(c.view(), [true; 3], Direction::Forward);
        let nh = sh[2] / 2 + 1;
        let want = full.slice(ndarray::s![.., .., ..nh]);
        let got = fft::rfft3(r.view());
        let e = rel_l2(got.view(), want);
        assert!(e < TOL, "rfft3 {sh:?}: rel L2 error {e:e}");

        let half = want.map(|v| C32::new(v.re as f32, v.im as f32));
        let back = fft::irfft3(half, sh[2]);
        let e = rel_l2(
            back.map(|&v| C32::new(v, 0.0)).view(),
            c.map(|v| Complex64::new(v.re as f64, 0.0)).view(),
        );
        assert!(e < TOL, "irfft3 {sh:?}: rel L2 error {e:e}");
    }
}

#[test]
fn fft3_real_of_a_strided_view_matches_naive() {
    // Every other x sample of a wider array: a non-contiguous view.
    let wide = random_f32([3, 5, 14], 95);
    let v = wide.slice(ndarray::s![.., .., ..;2]);
    let c = v.map(|&r| C32::new(r, 0.0));
    let want = naive_dft(c.view(), [true; 3], Direction::Forward);
    let got = fft::fft3_real(v);
    let e = rel_l2(got.view(), want.view());
    assert!(e < TOL, "fft3_real of a strided view: rel L2 error {e:e}");
}
