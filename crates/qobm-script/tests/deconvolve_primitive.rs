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
    let call = "let x = deconvolve([d0, d1], [t0, t1], #{ alpha: \"1e-6\" });";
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
