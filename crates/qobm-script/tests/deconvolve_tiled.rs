//! `deconvolve` with `tile: [y, x]` tiles and agrees with the untiled solve (Tikhonov and
//! TV) over the whole field, recording the tiling on the result (meta
//! `tiles`); a `max_memory` below the untiled need that no tiling can meet is an error
//! naming the budget; bad `tile` / `max_memory` values are refused. (A budget that tiles by
//! itself: tests/tiled_mem.rs in qobm-recon, on a field large enough for tiles to pay.)

use qobm_script::{Runtime, Vol};

/// Six beads spread over a 16 × 192 × 192 field (several per tile), two opposed pairs.
const SETUP: &str = r#"
    let g = grid([16, 192, 192], [0.5, 0.15, 0.15]);
    let o = optics(#{ wavelength_um: 0.72, n0: 1.40, na: 0.7 });
    let obj = sphere(g, #{ radius_um: 1.5, dn: 0.01, center_um: [4.0, 5.0, 6.0] });
    for c in [[3.0, 14.0, 9.0], [4.5, 22.0, 21.0], [3.5, 8.0, 20.0], [4.0, 15.0, 15.0], [5.0, 25.0, 5.0]] {
        obj = obj + sphere(g, #{ radius_um: 1.2, dn: 0.008, center_um: c });
    }
    let s = source_lobe(g, o, #{ centre_na: 0.4, width_na: 0.3 });
    let t0 = otf3d(g, o, pair(s, 0.0), #{ cache: false, pad_z: 0 });
    let t1 = otf3d(g, o, pair(s, 90.0), #{ cache: false, pad_z: 0 });
    let d0 = otf_apply(t0, obj);
    let d1 = otf_apply(t1, obj);
"#;

fn run(rt: &Runtime, body: &str) -> Result<Vol, String> {
    rt.engine()
        .eval::<Vol>(&format!("{SETUP}\n{body}"))
        .map_err(|e| e.to_string())
}

/// The overlap (voxels per side) recorded in a tiled result's `tiles` meta.
fn overlap(v: &Vol) -> usize {
    let t = v
        .meta()
        .get("tiles")
        .expect("a tiled result records its tiling");
    let at = t.find("overlap [").expect("overlap in the tiles meta") + "overlap [".len();
    t[at..].split(',').next().unwrap().trim().parse().unwrap()
}

/// Relative L2 difference of a and b over the field less its lateral border of `b` voxels.
fn rel_l2_inner(a: &Vol, b: &Vol, border: usize) -> f64 {
    let [_, ny, nx] = a.shape();
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for ((z, y, x), &va) in a.view().indexed_iter() {
        if y < border || x < border || y >= ny - border || x >= nx - border {
            continue;
        }
        let vb = b.view()[[z, y, x]];
        num += (va as f64 - vb as f64).powi(2);
        den += (vb as f64).powi(2);
    }
    (num / den).sqrt()
}

#[test]
fn forced_tiles_agree_with_the_untiled_solve_for_tikhonov_and_tv() {
    let rt = Runtime::new();
    // TV at tv_tol 0: every tile and the untiled solve run the same 40 iterations, held to
    // the tiling's tolerance. At the default tv_tol the tiles run the central tile's count,
    // which may differ from the untiled solve's by an iteration: twice the tolerance (tiles
    // that each stopped at their own count differed by 1.9e-2).
    let tol = qobm_recon::tile::DEFAULT_TOLERANCE;
    for (method, extra, bound) in [
        ("tikhonov", ", alpha_rel: 0.05", tol),
        ("tv", ", alpha_rel: 0.05, tv_iter: 40, tv_tol: 0.0", tol),
        ("tv", ", alpha_rel: 0.05, tv_iter: 40", 2.0 * tol),
    ] {
        let untiled = run(
            &rt,
            &format!("deconvolve([d0, d1], [t0, t1], #{{ method: \"{method}\"{extra} }})"),
        )
        .unwrap();
        assert!(untiled.meta().get("tiles").is_none());
        let tiled = run(
            &rt,
            &format!(
                "deconvolve([d0, d1], [t0, t1], #{{ method: \"{method}\", tile: [64, 64]{extra} }})"
            ),
        )
        .unwrap();
        let t = tiled.meta().get("tiles").unwrap().clone();
        assert!(t.starts_with("3x3 core [64, 64]"), "{t}");
        assert_eq!(
            tiled.meta().get("alpha"),
            untiled.meta().get("alpha"),
            "one α, the untiled one"
        );
        // α = 0.05 max Σ|T|², as noisy data would get: GCV on this noise-free data picks
        // an α so small that the estimator reaches across the whole field. Tiles read the
        // stacks as the untiled solve's FFTs see them (periodic on the OTFs' padded grid),
        // so they agree over the whole field, its border included.
        let ov = overlap(&tiled);
        assert!(ov > 0, "overlap {ov}");
        for border in [0, 16, 32] {
            let d = rel_l2_inner(&tiled, &untiled, border);
            eprintln!("{method}: tiled vs untiled relative L2 {d:.3e} (border {border}, {t})");
        }
        let d = rel_l2_inner(&tiled, &untiled, 0);
        assert!(d <= bound, "{method}{extra}: {d}");
    }
}

#[test]
fn a_budget_no_tiling_can_meet_and_bad_options_are_refused() {
    let rt = Runtime::new();
    // The untiled Tikhonov solve of 16 × 192 × 192 on the OTFs' padded grid is predicted at
    // 29 MB. Below that it must tile, but the estimator's reach here (over 100 voxels) makes
    // every tile larger than the field: the error says so, naming the budget.
    let err = run(
        &rt,
        "deconvolve([d0, d1], [t0, t1], #{ max_memory: \"24M\" })",
    )
    .unwrap_err();
    assert!(
        err.contains("max_memory = 25165824") && err.contains("64×64 core"),
        "{err}"
    );
    let x = run(
        &rt,
        "deconvolve([d0, d1], [t0, t1], #{ max_memory: 1000000000 })",
    )
    .unwrap();
    assert!(x.meta().get("tiles").is_none());
    for (opt, want) in [
        ("tile: [64]", "[y, x]"),
        ("tile: [100, 64]", "multiples of 64"),
        ("max_memory: \"lots\"", "max_memory"),
        ("max_memory: 1000", "max_memory"),
        ("tv_tol: -0.1", "tv_tol"),
    ] {
        let err = run(
            &rt,
            &format!("deconvolve([d0, d1], [t0, t1], #{{ {opt} }})"),
        )
        .unwrap_err();
        assert!(err.contains(want), "{opt}: {err}");
    }
}
