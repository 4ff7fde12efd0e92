//! Volumes pass through scripts without copying; the core primitives compute the right
//! numbers (checked against direct ndarray arithmetic, not against themselves).

use qobm_core::progress::Job;
use qobm_core::{Grid, Volume};
use qobm_script::{Runtime, Vol};
use rhai::Scope;

fn ramp(shape: [usize; 3]) -> Vol {
    let g = Grid::new(shape, [0.5, 0.2, 0.1]).unwrap();
    let n = g.len();
    Volume::from_vec(g, (0..n).map(|i| (i as f32 * 0.37).sin()).collect()).unwrap()
}

#[test]
fn a_volume_passed_through_many_calls_is_never_copied() {
    let rt = Runtime::new();
    let v = ramp([16, 32, 32]);
    let mut scope = Scope::new();
    scope.push("v", v.clone());
    let src = r#"
        fn pass(x) { x }
        let keep = [];
        let cur = v;
        for i in 0..200 {
            cur = pass(cur);
            let m = #{ vol: cur };
            cur = m.vol;
            keep.push(cur);
            let s = stats(cur);
            let i = info(cur);
            let sh = cur.shape;
        }
        keep[199]
    "#;
    let out: Vol = rt.engine().eval_with_scope(&mut scope, src).unwrap();
    assert!(
        out.shares_buffer_with(&v),
        "the volume was copied on its way through the script"
    );
    // and a primitive that must produce new data does not alias its input
    let doubled: Vol = rt
        .engine()
        .eval_with_scope(&mut scope, "scale(v, 2.0)")
        .unwrap();
    assert!(!doubled.shares_buffer_with(&v));
    assert_eq!(doubled.view()[[3, 4, 5]], 2.0 * v.view()[[3, 4, 5]]);
}

#[test]
fn arithmetic_crop_and_slice_match_ndarray() {
    let rt = Runtime::new();
    let a = ramp([4, 6, 8]);
    let b = a.map(|x| x * x + 1.0);
    let mut scope = Scope::new();
    scope.push("a", a.clone());
    scope.push("b", b.clone());
    let sum: Vol = rt.engine().eval_with_scope(&mut scope, "a + b").unwrap();
    let diff: Vol = rt
        .engine()
        .eval_with_scope(&mut scope, "sub(a, b)")
        .unwrap();
    let expect_sum = &a.view() + &b.view();
    let expect_diff = &a.view() - &b.view();
    assert_eq!(sum.view(), expect_sum.view());
    assert_eq!(diff.view(), expect_diff.view());

    let c: Vol = rt
        .engine()
        .eval_with_scope(&mut scope, "crop(a, #{ z: [1, 3], x: [2, 7] })")
        .unwrap();
    assert_eq!(c.shape(), [2, 6, 5]);
    assert_eq!(c.grid().voxel_um(), a.grid().voxel_um());
    assert_eq!(c.view()[[1, 4, 3]], a.view()[[2, 4, 5]]);

    let sx: Vol = rt
        .engine()
        .eval_with_scope(&mut scope, "slice(a, \"x\", 3)")
        .unwrap();
    assert_eq!(sx.shape(), [1, 4, 6]);
    assert_eq!(sx.grid().voxel_um(), [0.1, 0.5, 0.2]);
    assert_eq!(sx.view()[[0, 2, 5]], a.view()[[2, 5, 3]]);
    let sz: Vol = rt
        .engine()
        .eval_with_scope(&mut scope, "slice(a, 0, 2)")
        .unwrap();
    assert_eq!(sz.view()[[0, 5, 7]], a.view()[[2, 5, 7]]);

    for bad in [
        "crop(a, #{ z: [3, 3] })",
        "crop(a, #{ y: [0, 7] })",
        "slice(a, \"w\", 0)",
        "slice(a, \"z\", 4)",
        "a + crop(a, #{ z: [0, 2] })",
    ] {
        assert!(
            rt.engine().eval_with_scope::<Vol>(&mut scope, bad).is_err(),
            "{bad} should fail"
        );
    }
}

#[test]
fn stats_and_fft_against_direct_sums() {
    let rt = Runtime::new();
    let a = ramp([3, 5, 7]);
    let mut scope = Scope::new();
    scope.push("a", a.clone());
    let m: rhai::Map = rt.engine().eval_with_scope(&mut scope, "stats(a)").unwrap();
    let vals: Vec<f64> = a.view().iter().map(|&x| x as f64).collect();
    let n = vals.len() as f64;
    let mean = vals.iter().sum::<f64>() / n;
    let std = (vals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!((m["mean"].as_float().unwrap() - mean).abs() < 1e-12);
    assert!((m["std"].as_float().unwrap() - std).abs() < 1e-9);
    assert_eq!(m["count"].as_int().unwrap(), 105);

    // DC term of the forward (unnormalised) FFT is the plain sum
    let dc: f64 = rt
        .engine()
        .eval_with_scope(
            &mut scope,
            "stats(crop(real(fft(a)), #{ z: [0, 1], y: [0, 1], x: [0, 1] })).sum",
        )
        .unwrap();
    assert!((dc - vals.iter().sum::<f64>()).abs() < 1e-4, "{dc}");
    // one non-DC coefficient against a direct DFT sum
    let (kz, ky, kx) = (1usize, 2usize, 3usize);
    let mut re = 0f64;
    let mut im = 0f64;
    for ((z, y, x), &v) in a.view().indexed_iter() {
        let ph = -2.0 * std::f64::consts::PI * (kz * z) as f64 / 3.0
            - 2.0 * std::f64::consts::PI * (ky * y) as f64 / 5.0
            - 2.0 * std::f64::consts::PI * (kx * x) as f64 / 7.0;
        re += v as f64 * ph.cos();
        im += v as f64 * ph.sin();
    }
    let f: qobm_script::CVol = rt.engine().eval_with_scope(&mut scope, "fft(a)").unwrap();
    let got = f.view()[[kz, ky, kx]];
    assert!(
        (got.re as f64 - re).abs() < 1e-4 && (got.im as f64 - im).abs() < 1e-4,
        "{got} vs {re}+{im}i"
    );
}

#[test]
fn sphere_volume_matches_the_analytic_volume() {
    let mut rt = Runtime::new();
    let src = "let v = sphere(grid([64, 64, 64], [0.25, 0.25, 0.25]), #{ radius_um: 5.0, dn: 1.0 }); stats(v).sum * 0.25 * 0.25 * 0.25";
    let vol = rt
        .run_source("s.rhai", src, &[], &Job::silent())
        .unwrap()
        .value
        .as_float()
        .unwrap();
    let exact = 4.0 / 3.0 * std::f64::consts::PI * 125.0;
    assert!((vol / exact - 1.0).abs() < 0.02, "{vol} vs {exact}");
}

#[test]
fn save_open_round_trip_records_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sub/v.tif");
    let prov = dir.path().join("provenance.json");
    let src = format!(
        r#"
        let v = sphere(grid([4, 8, 8], [0.5, 0.2, 0.2]), #{{ radius_um: 0.7, dn: 0.02 }});
        save(v, "{o}");
        let w = open("{o}");
        if w.voxel[0] != 0.5 || w.voxel[2] != 0.2 {{ throw "voxel " + w.voxel; }}
        let d = stats(w - v);
        if d.max != 0.0 || d.min != 0.0 {{ throw "data changed"; }}
        save(scale(v, 1000.0), "{o16}", #{{ format: "u16" }});
        note("radius_um", 0.7);
        write_provenance("{p}");
        "#,
        o = out.display(),
        o16 = dir.path().join("v16.tif").display(),
        p = prov.display()
    );
    let r = Runtime::new()
        .run_source("rt.rhai", &src, &[], &Job::silent())
        .unwrap();
    assert_eq!(r.provenance.inputs.len(), 1);
    assert_eq!(r.provenance.outputs.len(), 2);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&prov).unwrap()).unwrap();
    assert_eq!(json["parameters"]["radius_um"], serde_json::json!(0.7));
    let (h, _) = qobm_script::provenance::sha256_file(&out).unwrap();
    assert_eq!(json["inputs"][0]["sha256"], serde_json::json!(h));
    assert_eq!(
        json["script"]["sha256"],
        serde_json::json!(qobm_script::provenance::sha256_hex(src.as_bytes()))
    );
    let st = qobm_core::tiff::read(&dir.path().join("v16.tif")).unwrap();
    assert_eq!(st.sample, qobm_core::tiff::SampleType::U16);
}

#[test]
fn sha256_matches_the_fips_test_vector() {
    // FIPS 180-2, appendix B.1
    assert_eq!(
        qobm_script::provenance::sha256_hex(b"abc"),
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    );
}

#[test]
fn noise_is_seeded_gaussian_and_thread_count_independent() {
    let src = "let v = noise(grid([16, 32, 32], [1.0, 1.0, 1.0]), #{ sigma: 2.0, seed: 7 }); v";
    let run = |threads: usize| -> Vol {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut rt = Runtime::new();
            let r = rt.run_source("n.rhai", src, &[], &Job::silent()).unwrap();
            assert_eq!(r.provenance.seeds["noise[0]"], 7);
            r.value.cast::<Vol>()
        })
    };
    let a = run(1);
    let b = run(3);
    assert_eq!(a.view(), b.view(), "noise depends on the thread count");
    let s = qobm_script::stats::stats(a.view());
    // 16384 samples: the sample mean has std 2/128 = 0.016, the sample std about 0.011
    assert!(s.mean.abs() < 0.08, "mean {}", s.mean);
    assert!((s.std - 2.0).abs() < 0.06, "std {}", s.std);
    let mut rt = Runtime::new();
    let other = rt
        .run_source(
            "n.rhai",
            &src.replace("seed: 7", "seed: 8"),
            &[],
            &Job::silent(),
        )
        .unwrap()
        .value
        .cast::<Vol>();
    assert_ne!(other.view(), a.view());
}

#[test]
fn a_runtime_reused_for_several_runs_starts_each_clean() {
    let mut rt = Runtime::new();
    let sets = vec![("x".to_string(), "1".to_string())];
    let r1 = rt
        .run_source("a.rhai", "note(\"first\", 1); x", &sets, &Job::silent())
        .unwrap();
    assert_eq!(r1.value.as_int().unwrap(), 1);
    let r2 = rt
        .run_source("b.rhai", "param(\"x\", 5)", &[], &Job::silent())
        .unwrap();
    assert_eq!(
        r2.value.as_int().unwrap(),
        5,
        "a --set value leaked into the next run"
    );
    assert!(
        !r2.provenance.parameters.contains_key("first"),
        "provenance leaked into the next run"
    );
    let cancelled = Job::silent();
    cancelled.cancel();
    assert!(rt.run_source("c.rhai", "loop {}", &[], &cancelled).is_err());
    assert!(rt
        .run_source(
            "d.rhai",
            "let i = 0; while i < 10000 { i += 1; } i",
            &[],
            &Job::silent()
        )
        .is_ok());
}
