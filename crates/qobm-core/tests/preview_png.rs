//! PNG previews decode with the expected dimensions and content: slice orientation,
//! depth-coded MIP hues, Fourier planes against the full 3D FFT, 2D images, line plots.

use std::path::PathBuf;

use qobm_core::preview::{self, Scaling};
use qobm_core::{fft, CoreError, Grid, Volume};

struct Tmp(PathBuf);
impl Tmp {
    fn new(tag: &str) -> Tmp {
        let d = std::env::temp_dir().join(format!("qobm-preview-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Tmp(d)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}
impl Drop for Tmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn vol(
    shape: [usize; 3],
    voxel: [f64; 3],
    mut f: impl FnMut(usize, usize, usize) -> f32,
) -> Volume<f32> {
    let g = Grid::new(shape, voxel).unwrap();
    let a = ndarray::Array3::from_shape_fn((shape[0], shape[1], shape[2]), |(z, y, x)| f(z, y, x));
    Volume::new(g, a).unwrap()
}

fn rgb(p: &std::path::Path) -> image::RgbImage {
    image::open(p).unwrap().to_rgb8()
}

#[test]
fn orthoslices_layout_orientation_and_aspect() {
    let t = Tmp::new("ortho");
    let p = t.path("o.png");
    // Value = z: xz panel darkens upwards, yz panel darkens to the left.
    let v = vol([8, 16, 20], [0.5, 0.25, 0.25], |z, _, _| z as f32);
    preview::orthoslices(&v, &p).unwrap();
    let img = rgb(&p);
    // Extents 4 x 4 x 5 µm at the finest pitch 0.25 µm: xy 20x16, z panels 16 px deep, 4 px gaps.
    assert_eq!((img.width(), img.height()), (20 + 4 + 16, 16 + 4 + 16));
    let g = |x: u32, y: u32| img.get_pixel(x, y)[0];
    assert!(g(5, 20) < g(5, 35), "xz: z increases downwards");
    assert!(g(24, 5) < g(39, 5), "yz: z increases to the right");
    assert_eq!(g(5, 20), 0, "z = 0 is black at the 0.5th percentile");
    assert_eq!(g(5, 35), 255, "z = 7 is white at the 99.5th percentile");
    // A fixed window: the xy slice (z = 4) is mid-grey in 0..8.
    preview::orthoslices_scaled(&v, &p, Scaling::Fixed { min: 0.0, max: 8.0 }).unwrap();
    assert_eq!(rgb(&p).get_pixel(3, 3)[0], 128);
}

fn hue(px: [u8; 3]) -> f64 {
    let [r, g, b] = px.map(|c| c as f64 / 255.0);
    let (mx, mn) = (r.max(g).max(b), r.min(g).min(b));
    let d = mx - mn;
    assert!(d > 0.1, "pixel {px:?} has no hue");
    let h = if mx == r {
        60.0 * (((g - b) / d).rem_euclid(6.0))
    } else if mx == g {
        60.0 * ((b - r) / d + 2.0)
    } else {
        60.0 * ((r - g) / d + 4.0)
    };
    h.rem_euclid(360.0)
}

#[test]
fn depth_mip_colour_encodes_depth() {
    let t = Tmp::new("mip");
    let p = t.path("m.png");
    let blob = |z: usize, y: usize, x: usize, c: [f32; 3]| {
        let d2 = (z as f32 - c[0]).powi(2) + (y as f32 - c[1]).powi(2) + (x as f32 - c[2]).powi(2);
        (-d2 / 4.0).exp()
    };
    let v = vol([16, 32, 32], [1.0, 0.5, 0.5], |z, y, x| {
        blob(z, y, x, [2.0, 8.0, 8.0]) + 0.4 * blob(z, y, x, [13.0, 24.0, 24.0])
    });
    preview::depth_mip(&v, &p).unwrap();
    let img = rgb(&p);
    assert_eq!(
        (img.width(), img.height()),
        (32, 32 + preview::DEPTH_KEY as u32)
    );
    // The depth key: red at the left (first plane), violet at the right (last plane).
    assert!(hue(img.get_pixel(0, 36).0) < 2.0);
    assert!((hue(img.get_pixel(31, 36).0) - 270.0).abs() < 2.0);
    let (h1, h2) = (hue(img.get_pixel(8, 8).0), hue(img.get_pixel(24, 24).0));
    let (w1, w2) = (preview::depth_hue(2, 16), preview::depth_hue(13, 16));
    assert!((h1 - w1).abs() < 4.0, "shallow blob hue {h1}, want {w1}");
    assert!((h2 - w2).abs() < 4.0, "deep blob hue {h2}, want {w2}");
    assert!((h1 - h2).abs() > 150.0);
    // Brightness follows the value: the weaker blob is dimmer; the background is black.
    let max = |x: u32, y: u32| img.get_pixel(x, y).0.into_iter().max().unwrap();
    assert!(max(8, 8) > max(24, 24));
    assert_eq!(img.get_pixel(0, 31).0, [0, 0, 0]);
    // mip_with_depth finds the depth of each maximum.
    let (m, d) = preview::mip_with_depth(&v);
    assert_eq!((d[[8, 8]], d[[24, 24]]), (2, 13));
    assert!((m[[8, 8]] - 1.0).abs() < 1e-3);
}

#[test]
fn fourier_planes_match_the_full_3d_fft() {
    // A deterministic pseudo-random volume with odd and even sizes.
    let mut s = 12345u64;
    let v = vol([5, 8, 7], [0.5, 0.1, 0.1], |_, _, _| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
    });
    let (kxy, kxz) = preview::fourier_planes(&v);
    assert_eq!(kxy.dim(), (8, 7));
    assert_eq!(kxz.dim(), (5, 7));
    let full = fft::fft3_real(v.view());
    let shifted = fft::fftshift(full.map(|c| (1.0 + c.norm()).log10()).view());
    let (nz, ny) = (5, 8);
    for ((y, x), &a) in kxy.indexed_iter() {
        let b = shifted[[nz / 2, y, x]];
        assert!(
            (a - b).abs() < 1e-4 * b.abs().max(1.0),
            "kx-ky ({y},{x}): {a} vs {b}"
        );
    }
    for ((z, x), &a) in kxz.indexed_iter() {
        let b = shifted[[z, ny / 2, x]];
        assert!(
            (a - b).abs() < 1e-4 * b.abs().max(1.0),
            "kx-kz ({z},{x}): {a} vs {b}"
        );
    }
}

#[test]
fn fourier_views_png_dimensions() {
    let t = Tmp::new("fourier");
    let p = t.path("f.png");
    let v = vol([16, 32, 32], [0.5, 0.1, 0.1], |z, y, x| {
        ((z + 2 * y + 3 * x) % 5) as f32
    });
    preview::fourier_views(&v, &p).unwrap();
    let img = rgb(&p);
    // Frequency extents 10 x 10 (lateral) and 2 (axial) cycles/µm; finest pitch 1/8 -> 8 px per cycle/µm.
    assert_eq!((img.width(), img.height()), (80 + 4 + 80, 80));
}

#[test]
fn image2d_and_line_plot() {
    let t = Tmp::new("2d");
    let p = t.path("i.png");
    let a = ndarray::Array2::from_shape_fn((5, 7), |(y, x)| (y * 7 + x) as f32);
    preview::image2d(a.view(), &p, Scaling::MinMax).unwrap();
    let img = image::open(&p).unwrap().to_luma8();
    assert_eq!((img.width(), img.height()), (7, 5));
    assert_eq!((img.get_pixel(0, 0)[0], img.get_pixel(6, 4)[0]), (0, 255));
    assert!(matches!(
        preview::image2d(
            ndarray::Array2::<f32>::zeros((0, 3)).view(),
            &p,
            Scaling::MinMax
        ),
        Err(CoreError::InvalidParameter { .. })
    ));

    let q = t.path("plot.png");
    let x: Vec<f64> = (0..50).map(|i| i as f64 * 2.0).collect();
    let y1: Vec<f64> = x.iter().map(|v| (v / 10.0).sin()).collect();
    let y2: Vec<f64> = x.iter().map(|v| v / 100.0).collect();
    preview::line_plot_png(&x, &[&y1, &y2], &q).unwrap();
    let img = rgb(&q);
    assert_eq!(
        (img.width() as usize, img.height() as usize),
        preview::PLOT_SIZE
    );
    let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    assert!(count([31, 119, 180]) > 300, "first series drawn");
    assert!(count([214, 39, 40]) > 300, "second series drawn");
    assert!(matches!(
        preview::line_plot_png(&x, &[&y1[..10]], &q),
        Err(CoreError::ShapeMismatch { .. })
    ));

    // Named series: the legend writes each name in its series' colour, top right, where
    // the unnamed plot has none of that colour (the series runs along the bottom).
    let low: Vec<f64> = x.iter().map(|_| -2.0).collect();
    let top_right_red = |named: bool| {
        let (a, b) = if named { ("truth", "tv") } else { ("", "") };
        preview::line_plot_png_named(&x, &[(a, &y1), (b, &low)], &q).unwrap();
        let img = rgb(&q);
        let (w, _) = preview::PLOT_SIZE;
        img.enumerate_pixels()
            .filter(|(px, py, p)| *px as usize > w / 2 && *py < 40 && p.0 == [214, 39, 40])
            .count()
    };
    assert_eq!(top_right_red(false), 0);
    assert!(
        top_right_red(true) > 20,
        "legend text for the second series"
    );
}

#[test]
fn percentiles() {
    let mut v: Vec<f32> = (0..=1000).rev().map(|i| i as f32).collect();
    assert_eq!(preview::percentile(&mut v, 0.5), 5.0);
    assert_eq!(preview::percentile(&mut v, 99.5), 995.0);
    let w = Scaling::default().window([f32::NAN, 1.0, 2.0, f32::INFINITY].into_iter());
    assert_eq!(w, (1.0, 2.0));
}
