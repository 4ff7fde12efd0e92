//! `deconvolve` inverts the forward model: data made by `otf_apply` from a weak bead (two
//! opposed pairs, the seed's two shear axes) is deconvolved, and the result, pushed back
//! through the same OTFs, must reproduce the data; it must also correlate with the bead.
//! Bad calls (no OTF per stack, a non-Volume) are errors naming the argument.

use qobm_script::{Runtime, Vol};

const SETUP: &str = r#"
    let g = grid([16, 48, 48], [0.5, 0.15, 0.15]);
    let o = optics(#{ wavelength_um: 0.72, n0: 1.40, na: 0.7 });
    let bead = sphere(g, #{ radius_um: 1.5, dn: 0.01 });
    let s = source_lobe(g, o, #{ centre_na: 0.4, width_na: 0.3 });
    let t0 = otf3d(g, o, pair(s, 0.0), #{ cache: false, pad_z: 0, pad_xy: 0 });
    let t1 = otf3d(g, o, pair(s, 90.0), #{ cache: false, pad_z: 0, pad_xy: 0 });
    let d0 = otf_apply(t0, bead);
    let d1 = otf_apply(t1, bead);
"#;

fn run(body: &str) -> Result<Vol, String> {
    let rt = Runtime::new();
    rt.engine()
        .eval::<Vol>(&format!("{SETUP}\n{body}"))
        .map_err(|e| e.to_string())
}

fn corr(a: &Vol, b: &Vol) -> f64 {
    let (a, b) = (a.view(), b.view());
    let (ma, mb) = (a.mean().unwrap() as f64, b.mean().unwrap() as f64);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b.iter()) {
        let (x, y) = (*x as f64 - ma, *y as f64 - mb);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    ab / (aa * bb).sqrt()
}

fn rel_residual(body: &str) -> f64 {
    let x = run(&format!("{body}\n let r0 = sub(otf_apply(t0, x), d0); r0")).unwrap();
    let d0 = run("d0").unwrap();
    let num: f64 = x.view().iter().map(|v| (*v as f64).powi(2)).sum();
    let den: f64 = d0.view().iter().map(|v| (*v as f64).powi(2)).sum();
    (num / den).sqrt()
}

#[test]
fn tikhonov_deconvolution_reproduces_the_data_and_the_bead() {
    let call = "let x = deconvolve([d0, d1], [t0, t1], #{ alpha: 1e-6 });";
    let res = rel_residual(call);
    assert!(res < 0.05, "data residual {res}");
    let x = run(&format!("{call} x")).unwrap();
    let bead = run("bead").unwrap();
    assert_eq!(x.shape(), bead.shape());
    let c = corr(&x, &bead);
    assert!(c > 0.6, "correlation with the bead {c}");
    // The bead's centre is positive; the far corner is near zero.
    let centre = x.view()[[8, 24, 24]];
    assert!(centre > 0.002, "centre Δn {centre}");
}

#[test]
fn tv_deconvolution_runs_through_the_primitive() {
    let x = run("deconvolve([d0, d1], [t0, t1], #{ method: \"tv\", tv_iter: 5 })").unwrap();
    let bead = run("bead").unwrap();
    assert!(
        x.view().iter().all(|v| v.is_finite() && *v >= 0.0),
        "TV keeps Δn ≥ 0"
    );
    assert!(corr(&x, &bead) > 0.6);
}

#[test]
fn mismatched_arguments_are_errors_naming_them() {
    let e = run("deconvolve([d0, d1], [t0])").unwrap_err();
    assert!(e.contains("2 stacks and 1 OTFs"), "{e}");
    let e = run("deconvolve([d0, 3], [t0, t1])").unwrap_err();
    assert!(e.contains("stacks[1]"), "{e}");
    let e = run("deconvolve([d0], [t0], #{ alfa: 1 })").unwrap_err();
    assert!(e.contains("accepted options"), "{e}");
    let e = run("deconvolve([d0], [t0], #{ method: \"tv\", tv_z_weight: -1.0 })").unwrap_err();
    assert!(e.contains("z_weight"), "{e}");
}

/// `subtract` with a flat field: it divides both frames after the offset (a raw difference
/// through a flat of 0.5 doubles), and pixels where it is 0 are masked (a disc-shaped flat
/// leaves the normalised difference only inside the disc). A flat that is not a Volume, or
/// of another lateral size, is an error naming it.
#[test]
fn subtract_divides_by_the_flat_field() {
    let body = r#"
        let g1 = grid([1, 48, 48], [0.5, 0.15, 0.15]);
        let one = sphere(g, #{ radius_um: 100.0, dn: 1.0 });
        let a = add(scale(d0, 100.0), scale(one, 1000.0));
        let b = add(scale(d0, -100.0), scale(one, 1000.0));
        let half = scale(sphere(g1, #{ radius_um: 100.0, dn: 1.0 }), 0.5);
        let disc = sphere(g1, #{ radius_um: 2.0, dn: 1.0 });
    "#;
    let raw = run(&format!(
        "{body} subtract(a, b, #{{ mode: \"difference\" }})"
    ))
    .unwrap();
    let raw_half = run(&format!(
        "{body} subtract(a, b, #{{ mode: \"difference\", flat: half }})"
    ))
    .unwrap();
    let dev = raw
        .view()
        .iter()
        .zip(raw_half.view().iter())
        .fold(0f32, |m, (x, y)| m.max((2.0 * x - y).abs()));
    assert!(dev < 1e-3, "raw difference through a flat of 0.5: {dev}");
    let plain = run(&format!("{body} subtract(a, b)")).unwrap();
    let masked = run(&format!("{body} subtract(a, b, #{{ flat: disc }})")).unwrap();
    let (mut inside, mut outside) = (0usize, 0usize);
    for ((z, y, x), v) in masked.view().indexed_iter() {
        let r2 = (y as f64 - 24.0).powi(2) + (x as f64 - 24.0).powi(2);
        if r2 * 0.15 * 0.15 > 2.1 * 2.1 {
            assert_eq!(*v, 0.0, "outside the disc at {z},{y},{x}");
            outside += 1;
        } else if r2 * 0.15 * 0.15 < 1.9 * 1.9 {
            assert!((v - plain.view()[[z, y, x]]).abs() < 1e-6);
            inside += 1;
        }
    }
    assert!(inside > 1000 && outside > 1000, "{inside} {outside}");
    assert!(masked.meta().get("masked_pixels").is_some_and(|m| m != "0"));
    let e = run(&format!("{body} subtract(a, b, #{{ flat: 3 }})")).unwrap_err();
    assert!(e.contains("flat"), "{e}");
    let e = run(&format!(
        "{body} subtract(a, b, #{{ flat: sphere(grid([1, 8, 8], [0.5, 0.15, 0.15]), #{{ radius_um: 9.0 }}) }})"
    ))
    .unwrap_err();
    assert!(e.to_lowercase().contains("flat"), "{e}");
}

/// stack2d through `deconvolve`: the 2D OTFs from `otf2d`, the slice from `effective_slice`
/// (more than the plane step for a thick-focus system); the result is linear in 1/slice_um
/// (seed Eq. 3) and correlates with the bead. Missing options and 3D OTFs are errors.
#[test]
fn stack2d_deconvolution_runs_through_the_primitive() {
    let setup2 = r#"
        let u0 = otf2d(g, o, pair(s, 0.0));
        let u1 = otf2d(g, o, pair(s, 90.0));
        let l = effective_slice([t0, t1]);
    "#;
    let rt = Runtime::new();
    let l: f64 = rt.engine().eval(&format!("{SETUP}\n{setup2}\n l")).unwrap();
    assert!(l > 2.0 * 0.5, "effective slice {l} µm vs plane step 0.5 µm");
    let call = |slice: &str| {
        run(&format!(
            "{setup2} deconvolve([d0, d1], [u0, u1], #{{ method: \"stack2d\", slice_um: {slice}, wavelength_um: 0.72 }})"
        ))
    };
    let x1 = call("l").unwrap();
    let x2 = call("2.0 * l").unwrap();
    let dev = x1
        .view()
        .iter()
        .zip(x2.view().iter())
        .fold(0f32, |m, (a, b)| m.max((a - 2.0 * b).abs()));
    let peak = x1.view().iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(dev <= 1e-5 * peak, "slice scaling: {dev} (peak {peak})");
    let bead = run("bead").unwrap();
    // stack2d's hollow, axially smeared bead still correlates clearly with the truth (a
    // broken inversion gives ≈ 0 or a negative value); measured 0.49 on this scene with the
    // voxel-centred sphere
    assert!(corr(&x1, &bead) > 0.4, "correlation {}", corr(&x1, &bead));
    let e = run(&format!(
        "{setup2} deconvolve([d0, d1], [u0, u1], #{{ method: \"stack2d\", wavelength_um: 0.72 }})"
    ))
    .unwrap_err();
    assert!(e.contains("slice_um"), "{e}");
    let e = run(&format!(
        "{setup2} deconvolve([d0, d1], [t0, t1], #{{ method: \"stack2d\", slice_um: l, wavelength_um: 0.72 }})"
    ))
    .unwrap_err();
    assert!(e.contains("otf2d"), "{e}");
}
