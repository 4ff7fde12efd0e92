//! Hard cases: NA close to n0, Nz = 1, odd/prime sizes, a source outside the pupil, source
//! files with NaN, cancellation and thread-count determinism.

mod common;

use ndarray::{Array2, Axis};
use qobm_core::progress::Job;
use qobm_core::{tiff, Grid, Optics, Volume, C32};
use qobm_optics::{otf2d_born, otf3d, pair, Illumination, Method, OpticsError, OtfOptions, Source};

fn exact(method: Method) -> OtfOptions {
    OtfOptions {
        method,
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    }
}

#[test]
fn na_close_to_n0_is_finite_and_methods_agree() {
    let g = Grid::new([16, 32, 32], [0.3, 0.1, 0.1]).unwrap();
    let o = Optics::new(0.72, 1.33, 1.3299).unwrap();
    // a lobe reaching the pupil edge (a centro-symmetric source would have a zero projection)
    let s = Source::lobe(&g, &o, 0.9, 20.0, 0.4).unwrap();
    let il = Illumination::Pair(
        Source::half_disc(&g, &o, 1.33, 0.0).unwrap(),
        Source::half_disc(&g, &o, 1.33, 180.0).unwrap(),
    );
    for il in [Illumination::Single(s), il] {
        let f = otf3d(&g, &o, &il, &exact(Method::Fast), &Job::silent()).unwrap();
        let r = otf3d(&g, &o, &il, &exact(Method::Reference), &Job::silent()).unwrap();
        assert!(f
            .data
            .iter()
            .chain(r.data.iter())
            .all(|v| v.re.is_finite() && v.im.is_finite()));
        let (pf, pr) = (f.data.sum_axis(Axis(0)), r.data.sum_axis(Axis(0)));
        let e = common::rel_max_err_c(pf.iter(), pr.iter());
        assert!(e < 1e-4, "projection rel err {e}");
    }
}

#[test]
fn single_plane_grid_is_the_thin_slab() {
    let g = Grid::new([1, 30, 30], [0.4, 0.12, 0.12]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let il = pair(&Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap(), 0.0);
    let born = otf2d_born(&g, &o, &il).unwrap();
    let scale = (o.k0() * 0.4) as f32;
    for m in [Method::Fast, Method::Reference] {
        let t = otf3d(&g, &o, &il, &exact(m), &Job::silent()).unwrap();
        assert_eq!(t.pad, [1, 30, 30]);
        let plane: Array2<C32> = t.data.index_axis(Axis(0), 0).map(|v| v / scale);
        let e = common::rel_max_err_c(plane.iter(), born.iter());
        assert!(e < 2e-5, "{m:?}: {e}");
    }
}

#[test]
fn odd_and_prime_sizes_agree_between_methods() {
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    for shape in [[7, 31, 29], [5, 23, 17], [2, 19, 13]] {
        let g = Grid::new(shape, [0.35, 0.13, 0.11]).unwrap();
        let il = pair(&Source::lobe(&g, &o, 0.5, 30.0, 0.25).unwrap(), 60.0);
        let f = otf3d(&g, &o, &il, &exact(Method::Fast), &Job::silent()).unwrap();
        let r = otf3d(&g, &o, &il, &exact(Method::Reference), &Job::silent()).unwrap();
        let e = common::rel_max_err_c(
            f.data.sum_axis(Axis(0)).iter(),
            r.data.sum_axis(Axis(0)).iter(),
        );
        assert!(e < 1e-4, "{shape:?}: {e}");
    }
}

#[test]
fn source_outside_pupil_gives_zero_and_warns() {
    let g = Grid::new([8, 32, 32], [0.3, 0.1, 0.1]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::annulus(&g, &o, 1.0, 1.3).unwrap();
    assert!(s.total() > 0.0);
    let (t, log) = common::capture_warnings(|| {
        otf3d(
            &g,
            &o,
            &pair(&s, 0.0),
            &OtfOptions::default(),
            &Job::silent(),
        )
        .unwrap()
    });
    assert!(t.data.iter().all(|v| v.norm() == 0.0));
    assert!(
        log.contains("no source weight inside the pupil"),
        "log: {log}"
    );
}

#[test]
fn source_file_roundtrip_resample_and_nan() {
    let dir = std::env::temp_dir().join(format!("qobm-optics-src-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let g = Grid::new([4, 32, 32], [0.3, 0.1, 0.1]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let s = Source::lobe(&g, &o, 0.5, 30.0, 0.2).unwrap();
    let p = dir.join("source.tif");
    s.write(&p).unwrap();
    let back = Source::read(&p, &g).unwrap();
    let err = back
        .weights()
        .iter()
        .zip(s.weights().iter())
        .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(err < 1e-6, "roundtrip err {err}");
    // another grid: resampled, with a warning; centroid preserved
    let g2 = Grid::new([4, 48, 40], [0.3, 0.1, 0.1]).unwrap();
    let (r, log) = common::capture_warnings(|| Source::read(&p, &g2).unwrap());
    assert!(log.contains("resampling"), "log: {log}");
    assert_eq!(r.shape(), [48, 40]);
    let (c0, c1) = (s.centroid(), r.centroid());
    assert!(
        (c0[0] - c1[0]).abs() < 0.02 && (c0[1] - c1[1]).abs() < 0.02,
        "{c0:?} vs {c1:?}"
    );
    // NaN pixel: an error naming the file
    let mut bad = Volume::<f32>::zeros(Grid::new([1, 32, 32], [1.0, 1.0, 1.0]).unwrap());
    bad.data_mut()[[0, 16, 17]] = 1.0;
    bad.data_mut()[[0, 3, 5]] = f32::NAN;
    let pb = dir.join("nan_source.tif");
    tiff::write_f32(&pb, &bad).unwrap();
    let e = Source::read(&pb, &g).unwrap_err();
    assert!(matches!(e, OpticsError::BadSource { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("nan_source.tif") && msg.contains("[3, 5]"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn cancellation_and_thread_count_determinism() {
    let g = Grid::new([16, 48, 48], [0.3, 0.1, 0.1]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let il = pair(&Source::lobe(&g, &o, 0.5, 10.0, 0.2).unwrap(), 0.0);
    let job = Job::silent();
    job.cancel();
    assert!(otf3d(&g, &o, &il, &OtfOptions::default(), &job).is_err());
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                otf3d(&g, &o, &il, &OtfOptions::default(), &Job::silent())
                    .unwrap()
                    .data
            })
    };
    let (a, b) = (run(1), run(3));
    assert!(a
        .iter()
        .zip(b.iter())
        .all(|(x, y)| x.re.to_bits() == y.re.to_bits() && x.im.to_bits() == y.im.to_bits()));
}
