//! A Tikhonov reconstruction whose untiled solve exceeds the memory budget runs on the
//! whole field's lateral band (`BandedPlan`) when that fits: the exact untiled answer,
//! against the untiled in-memory pipeline it replaces, on data of an independent forward
//! model (qobm-sim's multi-slice, camera noise, its source in `source.tif`); in memory and
//! streamed to a TIFF written block by block; a budget below the band's falls back to tiles.

use std::path::PathBuf;

use ndarray::ArrayView3;
use qobm_core::acquisition::Acquisition;
use qobm_core::blocks::OutputFormat;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_recon::pipeline::{reconstruct, Method, ReconOptions};
use qobm_recon::tile::run::{reconstruct_to_dir, TileRequest, Tiled, TiledOutput};
use qobm_recon::tile::{solve_shape, MemoryModel};
use qobm_recon::Alpha;
use qobm_sim::phantom::beads;
use qobm_sim::simulate::{simulate, write_acquisition, Model, Scene, SimOptions};

/// The seed's lateral sampling (0.119 µm pixels), where the band is about a sixth of the
/// lateral spectrum.
const VOXEL: [f64; 3] = [0.5, 0.119, 0.119];

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("qobm-banded-{name}-{}", std::process::id()))
}

fn acquisition(name: &str, grid: Grid, seed: u64) -> PathBuf {
    let dir = tmp(name);
    let _ = std::fs::remove_dir_all(&dir);
    let scene = Scene {
        name: "beads".into(),
        dn: beads(&grid, 12, 1.2, 0.01, 0.3, seed),
        optics: Optics::new(0.72, 1.4, 0.7).unwrap(),
        description: format!("beads, seed {seed}"),
    };
    let so = SimOptions {
        model: Model::Multislice,
        stride: 12,
        substeps: 1,
        ..SimOptions::default()
    };
    let job = Job::silent();
    let r = simulate(&scene, &so, &job).unwrap();
    write_acquisition(&r, &dir, &job).unwrap();
    dir
}

fn rel_l2(a: ArrayView3<f32>, b: ArrayView3<f32>) -> f64 {
    let (mut d, mut n) = (0f64, 0f64);
    for (x, y) in a.iter().zip(b.iter()) {
        d += ((x - y) as f64).powi(2);
        n += (*y as f64).powi(2);
    }
    (d / n).sqrt()
}

/// The untiled Tikhonov pipeline's predicted peak for `grid`.
fn untiled_bytes(grid: &Grid) -> u64 {
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let pad = solve_shape(grid.shape(), grid.voxel_um(), &o, Some(0)).unwrap();
    MemoryModel::of(Method::Tikhonov).bytes(grid.shape(), pad)
}

#[test]
fn over_budget_tikhonov_runs_the_exact_untiled_solve_on_the_band() {
    let grid = Grid::new([12, 320, 288], VOXEL).unwrap();
    let dir = acquisition("ms", grid, 5);
    let job = Job::silent();
    let opts = ReconOptions {
        cache: None,
        ..Default::default()
    };
    let untiled = reconstruct(&dir, &opts, &job).unwrap();
    // Just below the untiled peak: the band fits, tiles are not needed.
    let req = TileRequest::with_budget(untiled_bytes(&grid) - 1);
    let acq = Acquisition::read(&dir).unwrap();
    let t = Tiled::prepare(&acq, &opts, &req, None, &job)
        .unwrap()
        .expect("over the budget: not the untiled pipeline");
    assert!(t.is_banded());
    assert!(
        t.plan().tile_bytes < t.plan().untiled_bytes,
        "{:?}",
        t.plan()
    );
    drop(t);
    // The pipeline's tiled branch plans for what this process holds (its band solve also
    // for the dn and ri volumes it returns): the untiled peak still just over what is left
    // (read just before each run: what the process holds grows with the volumes this test
    // keeps, and moves with what the allocator retains)
    let in_memory_now = || {
        let held = qobm_recon::tile::process_held_bytes().expect("/proc/self/status");
        TileRequest {
            budget: req.budget + held,
            ..req.clone()
        }
    };
    let banded = reconstruct(
        &dir,
        &ReconOptions {
            tiling: Some(in_memory_now()),
            ..opts.clone()
        },
        &job,
    )
    .unwrap();
    assert!(
        banded
            .dn
            .meta()
            .get("tiles")
            .is_some_and(|t| t.starts_with("none")),
        "{:?}",
        banded.dn.meta().get("tiles")
    );
    let da = (banded.alpha.0 / untiled.alpha.0 - 1.0).abs();
    assert!(da < 1e-6, "GCV α {} vs {}", banded.alpha.0, untiled.alpha.0);
    let e = rel_l2(banded.dn.view(), untiled.dn.view());
    eprintln!(
        "banded vs untiled pipeline, 12x320x288 multi-slice: α rel diff {da:.1e}, rel L2 {e:.2e}"
    );
    assert!(e < 1e-5, "{e}");
    let ri = rel_l2(banded.ri.view(), untiled.ri.view());
    assert!(ri < 1e-7, "{ri}");
    // At one α the two solves are the same arithmetic.
    let fixed = |tiling| ReconOptions {
        alpha: Alpha::Fixed(untiled.alpha.0),
        tiling,
        ..opts.clone()
    };
    let a = reconstruct(&dir, &fixed(None), &job).unwrap();
    let b = reconstruct(&dir, &fixed(Some(in_memory_now())), &job).unwrap();
    assert!(
        b.dn.meta()
            .get("tiles")
            .is_some_and(|t| t.starts_with("none")),
        "fixed α: not solved on the band: {:?}",
        b.dn.meta().get("tiles")
    );
    assert!(
        a.dn.view()
            .iter()
            .zip(b.dn.view().iter())
            .all(|(x, y)| x.to_bits() == y.to_bits()),
        "fixed α: banded differs from untiled"
    );

    // Streamed to disk in blocks: the TIFF another reader opens holds the same volume, and
    // the provenance says how it was solved.
    let out = tmp("out");
    let _ = std::fs::remove_dir_all(&out);
    let to = TiledOutput {
        dir: out.clone(),
        format: OutputFormat::Tiff,
        params: serde_json::Value::Null,
    };
    // reconstruct_to_dir also plans for what this process holds (the volumes above among
    // them): the same solve budget on top of that
    let held = qobm_recon::tile::process_held_bytes().expect("/proc/self/status");
    let streamed = TileRequest {
        budget: req.budget + held,
        ..req.clone()
    };
    let (r, files) = reconstruct_to_dir(&dir, &opts, &streamed, &to, None, &job)
        .unwrap()
        .expect("over the budget: not the untiled pipeline");
    assert!(files.iter().any(|f| f.ends_with("dn_ortho.png")));
    let dn = qobm_core::tiff::read_volume(&out.join("dn.tif")).unwrap();
    assert!(rel_l2(dn.view(), untiled.dn.view()) < 1e-5);
    assert_eq!(r.alpha.0.to_bits(), banded.alpha.0.to_bits());
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov["tiling"]["whole_field_band_limited"], true, "{prov}");

    // A budget the band does not fit either: tiles.
    let small = TileRequest::with_budget(untiled_bytes(&grid) / 8);
    let t = Tiled::prepare(&acq, &opts, &small, None, &job)
        .unwrap()
        .unwrap();
    assert!(!t.is_banded());
    assert!(t.plan().layout.count() > 1);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}
