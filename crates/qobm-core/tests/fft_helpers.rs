//! Smooth sizes, padding, cropping and shifts of the FFT module, each against a reference
//! written independently here (brute-force enumeration, explicit mirrored sequences,
//! numpy's documented outputs).

use ndarray::Array3;
use qobm_core::fft::{self, PadMode};

#[test]
fn next_smooth_matches_brute_force_enumeration() {
    // All 2^a 3^b 5^c up to 10_000, sorted: the reference set.
    let mut smooth = vec![];
    let mut p2 = 1usize;
    while p2 <= 10_000 {
        let mut p3 = p2;
        while p3 <= 10_000 {
            let mut p5 = p3;
            while p5 <= 10_000 {
                smooth.push(p5);
                p5 *= 5;
            }
            p3 *= 3;
        }
        p2 *= 2;
    }
    smooth.sort_unstable();
    for n in 0..=8000usize {
        let want = *smooth
            .iter()
            .find(|&&m| m >= n.max(1))
            .expect("reference covers n");
        assert_eq!(fft::next_smooth(n), want, "next_smooth({n})");
    }
    assert_eq!(fft::next_smooth(1025), 1080);
    assert_eq!(fft::next_smooth(7), 8);
    assert_eq!(fft::next_smooth(0), 1);
}

/// numpy.pad(x, (0, m - n), mode='symmetric') for 1D x, built by concatenating the data and
/// its mirror image (x, reversed x, x, ...) — no modular arithmetic.
fn symmetric_1d(n: usize, m: usize) -> Vec<usize> {
    let fwd: Vec<usize> = (0..n).collect();
    let rev: Vec<usize> = (0..n).rev().collect();
    let mut out = vec![];
    let mut flip = false;
    while out.len() < m {
        out.extend_from_slice(if flip { &rev } else { &fwd });
        flip = !flip;
    }
    out.truncate(m);
    out
}

#[test]
fn symmetric_reference_matches_numpy_literal() {
    // numpy.pad([1, 2, 3], (0, 5), 'symmetric') == [1, 2, 3, 3, 2, 1, 1, 2]
    let v: Vec<usize> = symmetric_1d(3, 8).iter().map(|&i| i + 1).collect();
    assert_eq!(v, [1, 2, 3, 3, 2, 1, 1, 2]);
}

fn sample(shape: [usize; 3]) -> Array3<f32> {
    Array3::from_shape_fn((shape[0], shape[1], shape[2]), |(z, y, x)| {
        (100 * z + 10 * y + x) as f32 + 1.0
    })
}

#[test]
fn pad_zero_puts_data_at_origin_and_zeros_elsewhere() {
    let a = sample([2, 3, 4]);
    let p = fft::pad(a.view(), [5, 7, 9], PadMode::Zero);
    assert_eq!(p.shape(), &[5, 7, 9]);
    for ((z, y, x), &v) in p.indexed_iter() {
        let want = if z < 2 && y < 3 && x < 4 {
            a[[z, y, x]]
        } else {
            0.0
        };
        assert_eq!(v, want, "at {:?}", (z, y, x));
    }
}

#[test]
fn pad_reflect_matches_mirrored_sequences_on_every_axis() {
    for (src, dst) in [
        ([2, 3, 4], [5, 7, 9]),
        ([1, 2, 3], [4, 9, 3]),
        ([3, 1, 5], [3, 4, 16]),
    ] {
        let a = sample(src);
        let p = fft::pad(a.view(), dst, PadMode::Reflect);
        let iz = symmetric_1d(src[0], dst[0]);
        let iy = symmetric_1d(src[1], dst[1]);
        let ix = symmetric_1d(src[2], dst[2]);
        for ((z, y, x), &v) in p.indexed_iter() {
            assert_eq!(
                v,
                a[[iz[z], iy[y], ix[x]]],
                "{src:?}->{dst:?} at {:?}",
                (z, y, x)
            );
        }
    }
}

#[test]
fn pad_to_same_shape_is_identity_and_crop_undoes_pad() {
    let a = sample([3, 4, 5]);
    for mode in [PadMode::Zero, PadMode::Reflect] {
        assert_eq!(fft::pad(a.view(), [3, 4, 5], mode), a);
        let p = fft::pad(a.view(), [6, 8, 10], mode);
        assert_eq!(fft::crop(p.view(), [3, 4, 5]), a);
    }
    let c = fft::crop(a.view(), [2, 1, 3]);
    assert_eq!(c.shape(), &[2, 1, 3]);
    for ((z, y, x), &v) in c.indexed_iter() {
        assert_eq!(v, a[[z, y, x]]);
    }
}

/// numpy.fft.fftshift on 1D: fftshift(arange(n))
fn np_fftshift_1d(n: usize) -> Vec<usize> {
    // numpy's definition: roll(x, n // 2): out[k] = x[(k - n//2) mod n].
    (0..n).map(|k| (k + n - n / 2) % n).collect()
}

#[test]
fn fftshift_matches_numpy_documented_outputs() {
    // numpy: fftshift(arange(5)) = [3 4 0 1 2]; fftshift(arange(4)) = [2 3 0 1];
    // ifftshift(arange(5)) = [2 3 4 0 1]; ifftshift(arange(4)) = [2 3 0 1].
    assert_eq!(np_fftshift_1d(5), [3, 4, 0, 1, 2]);
    assert_eq!(np_fftshift_1d(4), [2, 3, 0, 1]);
    let line = |n: usize, ax: usize| {
        let mut sh = [1, 1, 1];
        sh[ax] = n;
        Array3::from_shape_fn((sh[0], sh[1], sh[2]), |(z, y, x)| z + y + x)
    };
    for ax in 0..3 {
        let get = |a: &Array3<usize>| a.iter().copied().collect::<Vec<_>>();
        assert_eq!(
            get(&fft::fftshift(line(5, ax).view())),
            [3, 4, 0, 1, 2],
            "axis {ax}"
        );
        assert_eq!(
            get(&fft::fftshift(line(4, ax).view())),
            [2, 3, 0, 1],
            "axis {ax}"
        );
        assert_eq!(
            get(&fft::ifftshift(line(5, ax).view())),
            [2, 3, 4, 0, 1],
            "axis {ax}"
        );
        assert_eq!(
            get(&fft::ifftshift(line(4, ax).view())),
            [2, 3, 0, 1],
            "axis {ax}"
        );
    }
}

#[test]
fn fftshift_sorts_fftfreq_and_ifftshift_inverts_it() {
    for n in [1usize, 2, 5, 6, 7, 8] {
        // fftshift(fftfreq(n)) is increasing with DC at index n/2 (numpy's convention).
        let f = qobm_core::fftfreq(n, 1.0);
        let a = Array3::from_shape_fn((1, 1, n), |(_, _, x)| f[x]);
        let s = fft::fftshift(a.view());
        let v: Vec<f64> = s.iter().copied().collect();
        assert!(v.windows(2).all(|w| w[0] < w[1]), "n={n}: {v:?}");
        assert_eq!(v[n / 2], 0.0, "n={n}: DC not at n/2");
    }
    for sh in [[3, 4, 5], [4, 5, 6], [1, 7, 2], [3, 5, 7]] {
        let a = sample(sh);
        assert_eq!(fft::ifftshift(fft::fftshift(a.view()).view()), a, "{sh:?}");
        assert_eq!(fft::fftshift(fft::ifftshift(a.view()).view()), a, "{sh:?}");
        // For all-odd shapes the shifts differ (they are not self-inverse).
        if sh.iter().all(|n| n % 2 == 1) {
            assert_ne!(fft::fftshift(a.view()), fft::ifftshift(a.view()));
        }
    }
}

#[test]
fn fftshift_is_per_axis_numpy_definition_in_3d() {
    let sh = [4, 5, 6];
    let a = sample(sh);
    let s = fft::fftshift(a.view());
    let (mz, my, mx) = (np_fftshift_1d(4), np_fftshift_1d(5), np_fftshift_1d(6));
    for ((z, y, x), &v) in s.indexed_iter() {
        assert_eq!(v, a[[mz[z], my[y], mx[x]]]);
    }
}

#[test]
fn pad_and_shifts_accept_non_standard_layouts() {
    use ndarray::ShapeBuilder;
    let a = sample([3, 4, 5]);
    let mut f = Array3::<f32>::zeros((3, 4, 5).f());
    f.assign(&a);
    for mode in [PadMode::Zero, PadMode::Reflect] {
        assert_eq!(
            fft::pad(f.view(), [5, 6, 11], mode),
            fft::pad(a.view(), [5, 6, 11], mode)
        );
    }
    assert_eq!(fft::fftshift(f.view()), fft::fftshift(a.view()));
    assert_eq!(fft::ifftshift(f.view()), fft::ifftshift(a.view()));
    // A strided view (every other x sample) is shifted as the logical array it is.
    let wide = sample([3, 4, 10]);
    let v = wide.slice(ndarray::s![.., .., ..;2]);
    assert_eq!(fft::fftshift(v), fft::fftshift(v.to_owned().view()));
    let s = fft::fftshift(v);
    assert_eq!(s[[1, 2, 2]], v[[0, 0, 0]]); // DC moves to [n/2, n/2, n/2] = [1, 2, 2]
}

#[test]
fn pad_of_empty_axis_is_zero_in_both_modes() {
    let a = Array3::<f32>::zeros((0, 3, 4));
    for mode in [PadMode::Zero, PadMode::Reflect] {
        let p = fft::pad(a.view(), [2, 3, 4], mode);
        assert_eq!(p.shape(), &[2, 3, 4]);
        assert!(p.iter().all(|&v| v == 0.0));
        assert_eq!(fft::pad(a.view(), [0, 5, 4], mode).shape(), &[0, 5, 4]);
    }
}

#[test]
fn large_pad_and_shift_match_the_references() {
    // Outputs >= 4 MiB take the huge-page-advised allocation path.
    let src = [9, 100, 130];
    let dst = [20, 256, 256];
    let a = sample(src);
    let p = fft::pad(a.view(), dst, PadMode::Reflect);
    let (iz, iy, ix) = (
        symmetric_1d(src[0], dst[0]),
        symmetric_1d(src[1], dst[1]),
        symmetric_1d(src[2], dst[2]),
    );
    for ((z, y, x), &v) in p.indexed_iter() {
        assert_eq!(v, a[[iz[z], iy[y], ix[x]]], "at {:?}", (z, y, x));
    }
    let s = fft::fftshift(p.view());
    let (mz, my, mx) = (
        np_fftshift_1d(dst[0]),
        np_fftshift_1d(dst[1]),
        np_fftshift_1d(dst[2]),
    );
    for ((z, y, x), &v) in s.indexed_iter() {
        assert_eq!(v, p[[mz[z], my[y], mx[x]]]);
    }
    assert_eq!(fft::ifftshift(s.view()), p);
}
