//! Bitwise-identical FFT output whatever the number of rayon threads (DESIGN.md,
//! "Determinism"). Each transform runs inside local pools of 1, 2 and 3 threads and the
//! results are compared bit for bit (f32::to_bits), not within a tolerance.

use ndarray::Array3;
use qobm_core::fft::{self, Direction};
use qobm_core::C32;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool")
        .install(f)
}

fn bits_c(a: &Array3<C32>) -> Vec<(u32, u32)> {
    a.iter().map(|v| (v.re.to_bits(), v.im.to_bits())).collect()
}

fn bits_r(a: &Array3<f32>) -> Vec<u32> {
    a.iter().map(|v| v.to_bits()).collect()
}

/// Shapes whose passes span many work units: x rows in several chunks, strided z/y lines
/// in many gather blocks with a partial last block, prime and smooth lengths.
const SHAPES: [[usize; 3]; 3] = [[24, 40, 90], [9, 37, 131], [40, 64, 64]];

fn input(sh: [usize; 3], seed: u64) -> Array3<C32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    Array3::from_shape_simple_fn((sh[0], sh[1], sh[2]), || {
        C32::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0))
    })
}

#[test]
fn fft3_fft2_planes_and_fft_axes_are_bitwise_identical_for_1_2_3_threads() {
    for (i, &sh) in SHAPES.iter().enumerate() {
        let x = input(sh, 500 + i as u64);
        let run = |t: usize| {
            in_pool(t, || {
                let mut a = x.clone();
                fft::fft3(&mut a, Direction::Forward);
                let f = bits_c(&a);
                fft::fft3(&mut a, Direction::Inverse);
                let b = bits_c(&a);
                let mut p = x.clone();
                fft::fft2_planes(&mut p, Direction::Forward);
                let mut z = x.clone();
                fft::fft_axes(&mut z, &[0], Direction::Inverse);
                (f, b, bits_c(&p), bits_c(&z))
            })
        };
        let r1 = run(1);
        for t in [2, 3] {
            let rt = run(t);
            assert!(r1.0 == rt.0, "fft3 forward {sh:?}: 1 vs {t} threads differ");
            assert!(r1.1 == rt.1, "fft3 inverse {sh:?}: 1 vs {t} threads differ");
            assert!(r1.2 == rt.2, "fft2_planes {sh:?}: 1 vs {t} threads differ");
            assert!(r1.3 == rt.3, "fft_axes [0] {sh:?}: 1 vs {t} threads differ");
        }
    }
}

#[test]
fn rfft3_and_irfft3_are_bitwise_identical_for_1_2_3_threads() {
    for (i, &sh) in SHAPES.iter().enumerate() {
        let x = input(sh, 600 + i as u64).map(|v| v.re);
        let run = |t: usize| {
            in_pool(t, || {
                let s = fft::rfft3(x.view());
                let sb = bits_c(&s);
                let back = fft::irfft3(s, sh[2]);
                (sb, bits_r(&back))
            })
        };
        let r1 = run(1);
        for t in [2, 3] {
            let rt = run(t);
            assert!(r1.0 == rt.0, "rfft3 {sh:?}: 1 vs {t} threads differ");
            assert!(r1.1 == rt.1, "irfft3 {sh:?}: 1 vs {t} threads differ");
        }
    }
}

#[test]
fn fused_xy_pass_is_bitwise_identical_to_one_pass_per_axis() {
    // fft3 fuses the x and y passes per z-plane when there are enough planes; it must give
    // exactly the bits of one unnormalised pass per axis followed by the 1/N scaling.
    for (i, &sh) in SHAPES.iter().enumerate() {
        let x = input(sh, 700 + i as u64);
        for dir in [Direction::Forward, Direction::Inverse] {
            let mut fused = x.clone();
            fft::fft3(&mut fused, dir);
            let mut sep = x.clone();
            let buf = sep.as_slice_mut().expect("standard layout");
            for ax in [2, 1, 0] {
                fft::fft_axis_raw(buf, sh, ax, dir);
            }
            if dir == Direction::Inverse {
                let s = 1.0 / (sh[0] * sh[1] * sh[2]) as f32;
                buf.iter_mut().for_each(|v| *v *= s);
            }
            assert!(
                bits_c(&fused) == bits_c(&sep),
                "{dir:?} {sh:?}: fused != separate"
            );
        }
    }
}

#[test]
fn fused_real_transforms_are_bitwise_identical_to_one_pass_per_axis() {
    // rfft3/irfft3 fuse the r2c (c2r) rows with the y pass per plane; compare bit for bit
    // with the unfused sequence built from the public plan cache and fft_axis_raw.
    for (i, &sh) in SHAPES.iter().enumerate() {
        let [nz, ny, nx] = sh;
        let nh = nx / 2 + 1;
        let x = input(sh, 800 + i as u64).map(|v| v.re);
        let (r2c, c2r) = fft::planner().plan_real(nx);
        let mut want = Array3::<C32>::zeros((nz, ny, nh));
        let mut scratch = vec![C32::default(); r2c.get_scratch_len().max(c2r.get_scratch_len())];
        for (mut d, s) in want.rows_mut().into_iter().zip(x.rows()) {
            let mut row = s.to_vec();
            r2c.process_with_scratch(&mut row, d.as_slice_mut().expect("row"), &mut scratch)
                .expect("r2c lengths");
        }
        let buf = want.as_slice_mut().expect("standard layout");
        fft::fft_axis_raw(buf, [nz, ny, nh], 1, Direction::Forward);
        fft::fft_axis_raw(buf, [nz, ny, nh], 0, Direction::Forward);
        let got = fft::rfft3(x.view());
        assert!(
            bits_c(&got) == bits_c(&want),
            "rfft3 {sh:?}: fused != separate"
        );

        let mut spec = got.clone();
        let buf = spec.as_slice_mut().expect("standard layout");
        fft::fft_axis_raw(buf, [nz, ny, nh], 0, Direction::Inverse);
        fft::fft_axis_raw(buf, [nz, ny, nh], 1, Direction::Inverse);
        let s = 1.0 / (nz * ny * nx) as f32;
        let mut back = Array3::<f32>::zeros((nz, ny, nx));
        for (mut d, mut row) in back.rows_mut().into_iter().zip(spec.rows_mut()) {
            let row = row.as_slice_mut().expect("row");
            row[0].im = 0.0;
            if nx % 2 == 0 {
                row[nh - 1].im = 0.0;
            }
            let d = d.as_slice_mut().expect("row");
            c2r.process_with_scratch(row, d, &mut scratch)
                .expect("c2r lengths");
            d.iter_mut().for_each(|v| *v *= s);
        }
        let got_back = fft::irfft3(got, nx);
        assert!(
            bits_r(&got_back) == bits_r(&back),
            "irfft3 {sh:?}: fused != separate"
        );
    }
}

#[test]
fn into_variants_overwrite_reused_buffers_with_the_same_bits() {
    use ndarray::ShapeBuilder;
    for (i, &sh) in SHAPES.iter().chain(&[[2, 5, 7], [3, 1, 8]]).enumerate() {
        let [nz, ny, nx] = sh;
        let x = input(sh, 900 + i as u64).map(|v| v.re);
        let want = fft::rfft3(x.view());
        // A dirty buffer (NaN everywhere) must be fully overwritten.
        let mut spec = Array3::from_elem((nz, ny, nx / 2 + 1), C32::new(f32::NAN, f32::NAN));
        fft::rfft3_into(x.view(), &mut spec);
        assert!(bits_c(&spec) == bits_c(&want), "rfft3_into {sh:?}");
        // A Fortran-order buffer is replaced by a standard one with the same values.
        let mut spec_f = Array3::<C32>::zeros((nz, ny, nx / 2 + 1).f());
        fft::rfft3_into(x.view(), &mut spec_f);
        assert!(
            bits_c(&spec_f) == bits_c(&want),
            "rfft3_into F-order {sh:?}"
        );

        let back = fft::irfft3(want.clone(), nx);
        let mut out = Array3::from_elem((nz, ny, nx), f32::NAN);
        let mut scratch = want.clone();
        fft::irfft3_into(&mut scratch, &mut out);
        assert!(bits_r(&out) == bits_r(&back), "irfft3_into {sh:?}");
    }
}

#[test]
#[should_panic(expected = "rfft3_into: output must be")]
fn rfft3_into_rejects_a_wrong_output_shape() {
    let x = Array3::<f32>::zeros((2, 3, 8));
    let mut out = Array3::<C32>::zeros((2, 3, 4));
    fft::rfft3_into(x.view(), &mut out);
}

#[test]
#[should_panic(expected = "irfft3_into: spectrum")]
fn irfft3_into_rejects_a_mismatched_spectrum() {
    let mut spec = Array3::<C32>::zeros((2, 3, 5));
    let mut out = Array3::<f32>::zeros((2, 3, 7));
    fft::irfft3_into(&mut spec, &mut out);
}
