//! Line plots decode with their series where the axes say: the axis ranges hold the data,
//! a data point's pixel (from the frame) carries its series' colour, log axes place
//! decades evenly, legends and axis labels draw ink; bad series are typed errors.

use std::path::PathBuf;

use qobm_core::plot::{LinePlot, PlotFrame, PALETTE};
use qobm_core::{preview, CoreError};

/// A temporary folder, removed on drop.
struct Tmp(tempfile::TempDir);
impl Tmp {
    fn new(tag: &str) -> Tmp {
        Tmp(tempfile::Builder::new()
            .prefix(&format!("qobm-plot-{tag}"))
            .tempdir()
            .unwrap())
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.path().join(name)
    }
}

/// Pixels of colour `c` within `r` pixels of `(x, y)`.
fn colour_near(img: &image::RgbImage, (x, y): (f64, f64), r: i64, c: [u8; 3]) -> usize {
    let mut n = 0;
    for dy in -r..=r {
        for dx in -r..=r {
            let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
            if px >= 0
                && py >= 0
                && (px as u32) < img.width()
                && (py as u32) < img.height()
                && img.get_pixel(px as u32, py as u32).0 == c
            {
                n += 1;
            }
        }
    }
    n
}

fn dark_in(img: &image::RgbImage, x0: u32, y0: u32, w: u32, h: u32) -> usize {
    (y0..y0 + h)
        .flat_map(|y| (x0..x0 + w).map(move |x| (x, y)))
        .filter(|&(x, y)| img.get_pixel(x, y).0[0] < 100)
        .count()
}

#[test]
fn lines_sit_where_the_axes_say() {
    let t = Tmp::new("lines");
    let p = t.path("l.png");
    let z: Vec<f64> = (0..40).map(|i| i as f64 * 0.4).collect();
    let a: Vec<f64> = z
        .iter()
        .map(|z| 0.02 * (-(z - 6.0f64).powi(2) / 4.0).exp())
        .collect();
    let b: Vec<f64> = z.iter().map(|z| -0.004 + 0.0005 * z).collect();
    let f: PlotFrame = LinePlot::new("z (µm)", "Δn")
        .line("truth", &z, &a)
        .line("tv", &z, &b)
        .write_png(&p)
        .unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), qobm_core::plot::PLOT_SIZE);
    // x spans the positions exactly (lines); y holds −0.004 … 0.02 with a margin.
    assert_eq!(f.x_range, (0.0, z[39]));
    assert!(f.y_range.0 < -0.004 && f.y_range.1 > 0.02);
    assert!(f.y_range.1 - 0.02 < 0.1 * 0.024 && -0.004 - f.y_range.0 < 0.1 * 0.024);
    // The peak of the first series and the ends of the second are drawn where to_px says.
    for (x, y, c) in [
        (6.0, 0.02, PALETTE[0]),
        (0.4, -0.0038, PALETTE[1]),
        (15.2, 0.0036, PALETTE[1]),
    ] {
        assert!(
            colour_near(&img, f.to_px(x, y), 2, c) > 0,
            "({x}, {y}) drawn in {c:?}"
        );
    }
    // Nothing of the first series far from its curve (its tail is near 0 at z = 11).
    assert_eq!(colour_near(&img, f.to_px(11.0, 0.012), 4, PALETTE[0]), 0);
    // The legend (top right) names both series in their colours; axis labels draw ink.
    let (ax, ay, aw, ah) = (f.area.x, f.area.y, f.area.w, f.area.h);
    let legend = |c: [u8; 3]| {
        (ay..ay + 70)
            .flat_map(|y| (ax + aw / 2..ax + aw).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 == c)
            .count()
    };
    assert!(legend(PALETTE[1]) > 20, "the second series' legend entry");
    assert!(
        dark_in(&img, ax + aw / 3, ay + ah + 30, aw / 3, 26) > 20,
        "x axis label"
    );
    assert!(
        dark_in(&img, 2, ay + ah / 3, 30, ah / 3) > 20,
        "y axis label"
    );
}

#[test]
fn log_axes_place_decades_evenly() {
    let t = Tmp::new("log");
    let p = t.path("e.png");
    let f = LinePlot::new("time (s)", "relative RMSE")
        .log_x()
        .log_y()
        .points("a", &[0.01], &[1.0])
        .points("b", &[1.0], &[0.1])
        .points("c", &[100.0], &[0.01])
        .points("skipped", &[0.0, -1.0], &[1.0, 1.0])
        .write_png(&p)
        .unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert!(f.x_range.0 < 0.01 && f.x_range.1 > 100.0 && f.y_range.0 < 0.01 && f.y_range.1 > 1.0);
    let (pa, pb, pc) = (f.to_px(0.01, 1.0), f.to_px(1.0, 0.1), f.to_px(100.0, 0.01));
    // Equal ratios, equal distances.
    assert!(
        ((pb.0 - pa.0) - (pc.0 - pb.0)).abs() < 1.0 && ((pb.1 - pa.1) - (pc.1 - pb.1)).abs() < 1.0
    );
    for (q, c) in [(pa, PALETTE[0]), (pb, PALETTE[1]), (pc, PALETTE[2])] {
        assert!(colour_near(&img, q, 1, c) >= 9, "point at {q:?}");
    }
    // Within a decade, the axis widens to whole decades so that ticks have numbers.
    let f = LinePlot::new("t", "e")
        .log_y()
        .points("", &[1.0, 2.0], &[0.2, 0.5])
        .write_png(&p)
        .unwrap();
    assert!(f.y_range.0 <= 0.1 && f.y_range.1 >= 1.0, "{:?}", f.y_range);
}

#[test]
fn bad_series_are_typed_errors() {
    let t = Tmp::new("bad");
    let p = t.path("b.png");
    let x = [0.0, 1.0, 2.0];
    assert!(matches!(
        LinePlot::new("x", "y").line("a", &x, &[1.0]).write_png(&p),
        Err(CoreError::ShapeMismatch { .. })
    ));
    assert!(matches!(
        LinePlot::new("x", "y").write_png(&p),
        Err(CoreError::InvalidParameter { .. })
    ));
    let e = LinePlot::new("x", "y")
        .log_y()
        .line("a", &x, &[0.0, -1.0, f64::NAN])
        .write_png(&p)
        .unwrap_err();
    assert!(e.to_string().contains("positive on log axes"), "{e}");
    assert!(!p.exists(), "no file for a failed plot");
    assert!(matches!(
        preview::line_plot_png(&[1.0], &[&[1.0]], &p),
        Err(CoreError::InvalidParameter { .. })
    ));
    // A NaN breaks a line; the rest is drawn.
    let y = [1.0, f64::NAN, 3.0, 4.0];
    let f = preview::line_plot_labelled(&[0.0, 1.0, 2.0, 3.0], &[("a", &y)], ("x (µm)", "Δn"), &p)
        .unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert!(colour_near(&img, f.to_px(2.5, 3.5), 2, PALETTE[0]) > 0);
    assert_eq!(
        colour_near(&img, f.to_px(0.5, 2.0), 3, PALETTE[0]),
        0,
        "no segment across the NaN"
    );
}
