//! The tiled otf stage's half-spectrum path: a Tikhonov plan built from `otf3d_half`'s half
//! spectra (`TikhonovPlan::from_half_fn`, no full OTF) equals the plan of the full OTFs
//! (`TikhonovPlan::new`) bit for bit — the same Σ|T|², α and solution — for pairs at
//! estimated (not exactly perpendicular) azimuths; bad half spectra are clear errors.

use ndarray::Array3;
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{otf3d, otf3d_half, pair, OtfOptions, Source, Target};
use qobm_recon::{Alpha, ReconError, TikhonovPlan};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn data(shape: [usize; 3], seed: u64) -> Array3<f32> {
    let mut r = Xoshiro256PlusPlus::seed_from_u64(seed);
    Array3::from_shape_simple_fn((shape[0], shape[1], shape[2]), || r.gen_range(-1.0f32..1.0))
}

#[test]
#[allow(clippy::result_large_err)] // the closures return the crate's own Result type
fn plan_from_half_spectra_equals_the_plan_from_full_otfs() {
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    for (shape, pad_xy) in [([8, 40, 40], 8), ([7, 33, 35], 5)] {
        let g = Grid::new(shape, [0.5, 0.119, 0.119]).unwrap();
        let src = Source::default_lobe(&g, &o).unwrap();
        let opts = OtfOptions {
            target: Target::Dn,
            pad_xy: Some(pad_xy),
            ..Default::default()
        };
        let az = [0.44, 89.72]; // estimated azimuths
        let full: Vec<_> = az
            .iter()
            .map(|&a| otf3d(&g, &o, &pair(&src, a), &opts, &Job::silent()).unwrap())
            .collect();
        let pad = full[0].pad;
        let views: Vec<_> = full.iter().map(|t| t.data.view()).collect();
        let p_full = TikhonovPlan::new(&views, shape, PadMode::Reflect).unwrap();
        let p_half = TikhonovPlan::from_half_fn(2, shape, pad, PadMode::Reflect, |k| {
            Ok(
                otf3d_half(&g, &o, &pair(&src, az[k]), &opts, &Job::silent())
                    .unwrap()
                    .data,
            )
        })
        .unwrap();
        assert_eq!(p_half.pad_shape(), p_full.pad_shape());
        assert_eq!(p_half.s_max().to_bits(), p_full.s_max().to_bits());
        let d = [data(shape, 1), data(shape, 2)];
        let dv: Vec<_> = d.iter().map(|a| a.view()).collect();
        let (x0, c0) = p_full.solve(&dv, Alpha::Gcv, &Job::silent()).unwrap();
        let (x1, c1) = p_half.solve(&dv, Alpha::Gcv, &Job::silent()).unwrap();
        assert_eq!(c0.alpha.to_bits(), c1.alpha.to_bits());
        assert!(x0.iter().any(|v| *v != 0.0));
        assert_eq!(x0, x1);
    }
}

#[test]
#[allow(clippy::result_large_err)]
fn bad_half_spectra_are_errors_naming_the_otf() {
    let pad = [4, 8, 10];
    let ok = Array3::<C32>::from_elem((4, 8, 6), C32::new(1.0, 0.0));
    let e = TikhonovPlan::from_half_fn(2, [4, 8, 10], pad, PadMode::Zero, |k| {
        Ok(if k == 0 {
            ok.clone()
        } else {
            Array3::zeros((4, 8, 5))
        })
    })
    .unwrap_err();
    assert!(
        matches!(&e, ReconError::ShapeMismatch { context, .. } if context.contains("OTF 1")),
        "{e}"
    );
    let mut bad = ok.clone();
    bad[[2, 3, 4]] = C32::new(f32::NAN, 0.0);
    bad[[3, 0, 0]] = C32::new(f32::INFINITY, 0.0);
    let e = TikhonovPlan::from_half_fn(2, [4, 8, 10], pad, PadMode::Zero, |k| {
        Ok(if k == 0 { ok.clone() } else { bad.clone() })
    })
    .unwrap_err();
    assert!(
        matches!(&e, ReconError::NonFinite { source_name, plane: 2, y: 3, x: 4, .. } if source_name == "OTF 1"),
        "{e}"
    );
    let e = TikhonovPlan::from_half_fn(1, [5, 8, 10], pad, PadMode::Zero, |_| Ok(ok.clone()))
        .unwrap_err();
    assert!(matches!(e, ReconError::ShapeMismatch { .. }), "{e}");
}
