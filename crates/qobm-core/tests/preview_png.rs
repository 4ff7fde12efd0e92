//! PNG figures decode with the expected content: panel sizes and orientation, scale bars
//! as long as their µm, colour bars that map values monotonically and match the panels,
//! labels that draw ink, real µ and Δ glyphs, a depth key that matches the MIP's hues, a
//! grating's peak at its frequency on the Fourier axes, Fourier planes against the full
//! 3D FFT, 2D images.

use std::path::PathBuf;

use qobm_core::plot;
use qobm_core::preview::{self, Scaling};
use qobm_core::{fft, CoreError, Grid, Volume};

/// A temporary folder, removed on drop.
struct Tmp(tempfile::TempDir);
impl Tmp {
    fn new(tag: &str) -> Tmp {
        Tmp(tempfile::Builder::new()
            .prefix(&format!("qobm-preview-{tag}"))
            .tempdir()
            .unwrap())
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.path().join(name)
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

fn grey_at(img: &image::RgbImage, x: u32, y: u32) -> u8 {
    let p = img.get_pixel(x, y).0;
    assert!(
        p[0] == p[1] && p[1] == p[2],
        "({x}, {y}) = {p:?} is not grey"
    );
    p[0]
}

/// The length of the run of pure-white pixels through `(x, y)` along the row.
fn white_run(img: &image::RgbImage, x: u32, y: u32) -> u32 {
    let white = |x: u32| img.get_pixel(x, y).0 == [255; 3];
    assert!(white(x), "({x}, {y}) is not white");
    let (mut a, mut b) = (x, x);
    while a > 0 && white(a - 1) {
        a -= 1;
    }
    while b + 1 < img.width() && white(b + 1) {
        b += 1;
    }
    b - a + 1
}

/// The scale bar is as long in pixels as its µm are in the panel: measured on the image
/// (the white run through the bar) against the panel's width for the volume's extent.
fn check_scale_bar(
    img: &image::RgbImage,
    bar: preview::ScaleBar,
    panel: preview::PixelRect,
    extent_um: f64,
) {
    let mid = (bar.rect.x + bar.rect.w / 2, bar.rect.y + bar.rect.h / 2);
    let run = white_run(img, mid.0, mid.1);
    assert_eq!(run, bar.rect.w);
    let want = bar.um / extent_um * panel.w as f64;
    assert!(
        (run as f64 - want).abs() <= 1.0,
        "bar {run} px for {} µm, want {want:.1}",
        bar.um
    );
    // A 1-2-5 length between a tenth and a quarter of the panel.
    let m = bar.um / 10f64.powf(bar.um.log10().floor());
    assert!(
        [1.0, 2.0, 5.0].iter().any(|k| (m - k).abs() < 1e-9),
        "{} µm",
        bar.um
    );
    assert!(bar.um <= extent_um / 4.0 + 1e-9 && bar.um > extent_um / 10.0);
    // Inside the panel's lower right quarter.
    assert!(bar.rect.x > panel.x + panel.w / 2 && bar.rect.x + bar.rect.w <= panel.x + panel.w);
    assert!(bar.rect.y > panel.y + panel.h / 2 && bar.rect.y + bar.rect.h <= panel.y + panel.h);
}

/// Some pixel in `r` is brighter than `min` (white text on the dark label box).
fn has_text(img: &image::RgbImage, r: (u32, u32, u32, u32), min: u8) -> bool {
    (r.1..r.1 + r.3)
        .any(|y| (r.0..r.0 + r.2).any(|x| img.get_pixel(x, y).0.iter().all(|c| *c > min)))
}

#[test]
fn orthoslices_figure_layout_scale_bar_and_colour_bar() {
    let t = Tmp::new("ortho");
    let p = t.path("o.png");
    // Value = z: the xz panel brightens downwards, the yz panel to the right.
    let mut v = vol([8, 16, 20], [0.5, 0.25, 0.25], |z, _, _| z as f32);
    v.set_meta("quantity", "dn");
    let f = preview::orthoslices_figure(&v, &p, &Default::default()).unwrap();
    let img = rgb(&p);
    assert_eq!((img.width(), img.height()), f.size);
    // Extents x 5, y 4, z 4 µm: readable and aspect-true.
    assert!(
        f.xy.w >= preview::MIN_PANEL as u32,
        "xy panel {} px wide",
        f.xy.w
    );
    let near = |a: u32, b: f64| (a as f64 - b).abs() <= 1.0;
    assert!(near(f.xy.h, f.xy.w as f64 * 4.0 / 5.0));
    assert!(near(f.xz.h, f.xy.w as f64 * 4.0 / 5.0) && f.xz.w == f.xy.w);
    assert!(f.yz.w == f.xz.h && f.yz.h == f.xy.h);
    assert!((f.px_per_um - f.xy.w as f64 / 5.0).abs() < 0.3);
    // The panels are where the layout says: framed in black, grey inside.
    let (cx, cy) = (f.xy.x + f.xy.w * 3 / 4, f.xy.y + f.xy.h / 2);
    assert_eq!(img.get_pixel(f.xy.x - 1, cy).0, [0; 3]);
    assert_eq!(img.get_pixel(f.xy.x + f.xy.w, cy).0, [0; 3]);
    let mid_grey = grey_at(&img, cx, cy);
    assert_eq!(
        mid_grey,
        (4.0f64 / 7.0 * 255.0).round() as u8,
        "xy is the slice z = 4 of 0..7"
    );
    let xz = |fy: f64| {
        grey_at(
            &img,
            f.xz.x + f.xz.w * 3 / 4,
            f.xz.y + (fy * f.xz.h as f64) as u32,
        )
    };
    let yz = |fx: f64| {
        grey_at(
            &img,
            f.yz.x + (fx * f.yz.w as f64) as u32,
            f.yz.y + f.yz.h * 3 / 4,
        )
    };
    assert!(
        xz(0.4) < xz(0.6) && xz(0.6) < xz(0.95),
        "xz: z increases downwards"
    );
    assert!(
        yz(0.4) < yz(0.6) && yz(0.6) < yz(0.95),
        "yz: z increases to the right"
    );
    assert_eq!((xz(0.99), yz(0.01)), (255, 0));
    check_scale_bar(&img, f.scale_bar, f.xy, 5.0);
    // Panel labels: white text in the top-left corner of each panel.
    for r in [f.xy, f.xz, f.yz] {
        assert!(
            has_text(&img, (r.x + 4, r.y + 4, 40, 30), 200),
            "label in {r:?}"
        );
    }
    // The colour bar: grey levels rise monotonically from black (value 0) to white (7).
    let bar = f.colour_bar;
    assert_eq!((bar.low, bar.high, bar.horizontal), (0.0, 7.0, false));
    let col = bar.rect.x + bar.rect.w / 2;
    let levels: Vec<u8> = (bar.rect.y..bar.rect.y + bar.rect.h)
        .rev()
        .map(|y| grey_at(&img, col, y))
        .collect();
    assert!(levels.windows(2).all(|w| w[0] <= w[1]), "monotonic");
    assert_eq!((levels[0], *levels.last().unwrap()), (0, 255));
    // The bar shows the xy panel's grey at the value 4.
    let row = (bar.rect.y..bar.rect.y + bar.rect.h)
        .min_by_key(|&y| (grey_at(&img, col, y) as i32 - mid_grey as i32).abs())
        .unwrap();
    assert!(
        (row as f64 + 0.5 - bar.pixel_of(4.0)).abs() <= 1.5,
        "row {row} vs {}",
        bar.pixel_of(4.0)
    );
    // Tick numbers to the right of the bar, the label Δn above it.
    let right = (bar.rect.x + bar.rect.w + 8, bar.rect.y, 50, bar.rect.h);
    let dark = |r: (u32, u32, u32, u32)| {
        (r.1..r.1 + r.3)
            .filter(|&y| (r.0..r.0 + r.2).any(|x| img.get_pixel(x, y).0[0] < 100))
            .count()
    };
    assert!(dark(right) > 30, "tick numbers");
    assert!(
        dark((bar.rect.x - 2, bar.rect.y - 30, 40, 26)) > 5,
        "the Δn label"
    );

    // A fixed window: the xy slice (z = 4) is mid-grey in 0..8, and so is the bar's middle.
    let f = preview::orthoslices_figure(
        &v,
        &p,
        &preview::FigureOptions::scaled(Scaling::Fixed { min: 0.0, max: 8.0 }),
    )
    .unwrap();
    assert_eq!(
        grey_at(&rgb(&p), f.xy.x + f.xy.w * 3 / 4, f.xy.y + f.xy.h / 2),
        128
    );
    assert_eq!((f.colour_bar.low, f.colour_bar.high), (0.0, 8.0));
    preview::orthoslices(&v, &p).unwrap();
    assert_eq!((rgb(&p).width(), rgb(&p).height()), f.size);
}

#[test]
fn labels_come_from_the_volume_or_the_options() {
    let mut v = vol([2, 2, 2], [1.0; 3], |_, _, _| 0.0);
    assert_eq!(preview::value_label(&v), "");
    v.set_meta("quantity", "dn");
    assert_eq!(preview::value_label(&v), "Δn");
    v.set_meta("quantity", "n");
    assert_eq!(preview::value_label(&v), "n");
}

#[test]
fn text_renders_with_real_glyphs_for_mu_and_delta() {
    let ink = |s: &str| {
        let (w, h, px) = plot::render_text(s, 40).unwrap();
        assert_eq!(px.len(), (w * h * 3) as usize);
        let dark: Vec<bool> = px.chunks(3).map(|p| p[0] < 128).collect();
        (w, dark)
    };
    // A character DejaVu Sans lacks (private use area) draws the missing-glyph box.
    let missing = ink("\u{E000}");
    for s in ["µ", "Δ", "z (µm)"] {
        let got = ink(s);
        assert!(got.1.iter().filter(|d| **d).count() > 40, "{s} drew ink");
        assert_ne!(got, missing, "{s} is not the missing-glyph box");
    }
    // µ is not u, nor Δ a triangle of another glyph: their bitmaps differ.
    assert_ne!(ink("µ"), ink("u"));
    assert_ne!(ink("Δ"), ink("A"));
    let (w1, _) = ink("0.020");
    let (w2, _) = ink("0.0200");
    assert!(w2 > w1, "advances add up");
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
fn depth_mip_colour_encodes_depth_with_a_key_in_um() {
    let t = Tmp::new("mip");
    let p = t.path("m.png");
    let blob = |z: usize, y: usize, x: usize, c: [f32; 3]| {
        let d2 = (z as f32 - c[0]).powi(2) + (y as f32 - c[1]).powi(2) + (x as f32 - c[2]).powi(2);
        (-d2 / 4.0).exp()
    };
    let v = vol([16, 32, 32], [1.0, 0.5, 0.5], |z, y, x| {
        blob(z, y, x, [2.0, 8.0, 8.0]) + 0.4 * blob(z, y, x, [13.0, 24.0, 24.0])
    });
    let f = preview::depth_mip_figure(&v, &p).unwrap();
    let img = rgb(&p);
    assert_eq!((img.width(), img.height()), f.size);
    assert!(f.image.w >= preview::MIN_PANEL as u32 && f.image.w == f.image.h);
    // The depth key spans 0 … 15 µm (16 planes of 1 µm): hue rises from red to violet,
    // and at the position of z µm it is the hue of plane z.
    let k = f.depth_key;
    assert_eq!((k.low, k.high, k.horizontal), (0.0, 15.0, true));
    let ky = k.rect.y + k.rect.h / 2;
    let hues: Vec<f64> = (k.rect.x..k.rect.x + k.rect.w)
        .map(|x| hue(img.get_pixel(x, ky).0))
        .collect();
    assert!(
        hues.windows(2).all(|w| w[1] >= w[0] - 1.0),
        "hue rises along the key"
    );
    for z in [0usize, 5, 10, 15] {
        let x = k.pixel_of(z as f64).floor() as u32;
        let h = hue(img.get_pixel(x, ky).0);
        assert!(
            (h - preview::depth_hue(z, 16)).abs() < 3.0,
            "key at {z} µm: hue {h}"
        );
    }
    // Tick numbers under the key.
    let dark = (ky + k.rect.h..ky + k.rect.h + 30)
        .flat_map(|y| (k.rect.x..k.rect.x + k.rect.w).map(move |x| (x, y)))
        .filter(|&(x, y)| img.get_pixel(x, y).0[0] < 100)
        .count();
    assert!(dark > 30, "tick numbers under the key");
    // Voxel (y, x) at (i + ½) d · px_per_um from the image corner.
    let at = |y: usize, x: usize| {
        let s = f.px_per_um * 0.5;
        img.get_pixel(
            f.image.x + ((x as f64 + 0.5) * s) as u32,
            f.image.y + ((y as f64 + 0.5) * s) as u32,
        )
        .0
    };
    let (h1, h2) = (hue(at(8, 8)), hue(at(24, 24)));
    let (w1, w2) = (preview::depth_hue(2, 16), preview::depth_hue(13, 16));
    assert!((h1 - w1).abs() < 4.0, "shallow blob hue {h1}, want {w1}");
    assert!((h2 - w2).abs() < 4.0, "deep blob hue {h2}, want {w2}");
    // Brightness follows the value: the weaker blob is dimmer; the background is black.
    let max = |p: [u8; 3]| p.into_iter().max().unwrap();
    assert!(max(at(8, 8)) > max(at(24, 24)));
    assert_eq!(at(2, 30), [0, 0, 0]);
    check_scale_bar(&img, f.scale_bar, f.image, 16.0);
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
fn fourier_figure_puts_a_grating_at_its_frequency_in_cycles_per_um() {
    let t = Tmp::new("fourier");
    let p = t.path("f.png");
    // A cosine of 2 cycles/µm along x (dx = 0.125 µm, 32 samples: 8 per period).
    let v = vol([8, 32, 32], [0.5, 0.125, 0.125], |_, _, x| {
        (2.0 * std::f32::consts::PI * 2.0 * x as f32 * 0.125).cos()
    });
    let f = preview::fourier_figure(&v, &p).unwrap();
    let img = rgb(&p);
    assert_eq!((img.width(), img.height()), f.size);
    // Extents 8 (kx, ky) and 2 (kz) cycles/µm, aspect-true.
    let [a, b] = f.panels;
    assert!((a.h as f64 - a.w as f64).abs() <= 2.0, "{a:?}");
    assert!((b.h as f64 - b.w as f64 * 2.0 / 8.0).abs() <= 2.0, "{b:?}");
    assert!((f.px_per_cycle_um - a.w as f64 / 8.0).abs() < 1e-9);
    // kx runs from −4 − ½ pitch (left edge) with pitch 1/4: column of kx.
    let col = |r: preview::PixelRect, k: f64| r.x as f64 + (k + 4.0 + 0.125) * r.w as f64 / 8.0;
    // In the kx–ky panel the brightest pixels outside the DC column sit at kx = ±2.
    // ky runs from 4 − ½ pitch (top edge) down: the row of ky = 0.
    let row = a.y + ((4.0 - 0.125) * a.h as f64 / 8.0) as u32;
    let dc = col(a, 0.0);
    let bright: Vec<u32> = (a.x..a.x + a.w)
        .filter(|&x| (x as f64 - dc).abs() > 8.0 && img.get_pixel(x, row).0[0] == 255)
        .collect();
    assert!(!bright.is_empty());
    for x in bright {
        let d = (x as f64 - col(a, 2.0))
            .abs()
            .min((x as f64 - col(a, -2.0)).abs());
        assert!(
            d <= f.px_per_cycle_um * 0.25,
            "bright column {x} not at ±2 cycles/µm"
        );
    }
    // Axes: tick numbers below the panel.
    let dark = (a.y + a.h + 6..a.y + a.h + 26)
        .flat_map(|y| (a.x..a.x + a.w).map(move |x| (x, y)))
        .filter(|&(x, y)| img.get_pixel(x, y).0[0] < 100)
        .count();
    assert!(dark > 30);
    let bar = f.colour_bar;
    let c = bar.rect.x + bar.rect.w / 2;
    let g: Vec<u8> = (bar.rect.y..bar.rect.y + bar.rect.h)
        .rev()
        .map(|y| img.get_pixel(c, y).0[0])
        .collect();
    assert!(g.windows(2).all(|w| w[0] <= w[1]) && g[0] == 0 && g[g.len() - 1] == 255);
    preview::fourier_views(&v, &p).unwrap();
}

#[test]
fn image2d_writes_one_pixel_per_sample() {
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
}

#[test]
fn percentiles() {
    let mut v: Vec<f32> = (0..=1000).rev().map(|i| i as f32).collect();
    assert_eq!(preview::percentile(&mut v, 0.5), 5.0);
    assert_eq!(preview::percentile(&mut v, 99.5), 995.0);
    let w = Scaling::default().window([f32::NAN, 1.0, 2.0, f32::INFINITY].into_iter());
    assert_eq!(w, (1.0, 2.0));
}
