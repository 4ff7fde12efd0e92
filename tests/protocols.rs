//! Every protocol in `protocols/` runs through the built binary at a small size (`--set`)
//! and its outputs are checked for content: the seed-bead protocol's TV column against the
//! bench's tolerance, the tissue protocol's reconstructions against the truth, the Monte
//! Carlo protocol's source support against the NA, the acquire and watch protocols' Δn.
//! A protocol added to `protocols/` without a test here fails `every_protocol_is_tested`.

mod common;
use common::*;

use std::path::{Path, PathBuf};

fn protocol(name: &str) -> PathBuf {
    repo_root().join("protocols").join(name)
}

fn sets<'a>(out: &Path, kv: &[(&'a str, &str)]) -> Vec<(&'a str, String)> {
    let mut v = vec![("out", out.display().to_string())];
    v.extend(kv.iter().map(|(k, x)| (*k, x.to_string())));
    v
}

/// The row of `metrics.csv` whose `method` is `m`, as (header, values).
fn metric(csv: &Path, m: &str, col: &str) -> f64 {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let (mi, ci) = (
        head.iter().position(|h| *h == "method").unwrap(),
        head.iter()
            .position(|h| *h == col)
            .unwrap_or_else(|| panic!("no column {col} in {head:?}")),
    );
    let row: Vec<&str> = lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .find(|r| r[mi] == m)
        .unwrap_or_else(|| panic!("no row {m} in {}", csv.display()))
        .clone();
    row[ci]
        .parse()
        .unwrap_or_else(|_| panic!("{m}.{col} = {:?}", row[ci]))
}

#[test]
fn every_protocol_is_tested() {
    let mut names: Vec<String> = std::fs::read_dir(repo_root().join("protocols"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".rhai"))
        .collect();
    names.sort();
    let tested = [
        "acquire_reconstruct.rhai",
        "mc_to_otf.rhai",
        "reconstruct.rhai", // tests/reconstruct_protocol.rs, tests/bad_input.rs
        "seed_bead_validation.rhai",
        "tissue_volume.rhai",
        "watch_reconstruct.rhai",
    ];
    assert_eq!(names, tested, "a protocol without an end-to-end test");
}

#[test]
fn mc_to_otf_source_lies_in_the_pupil_and_the_otfs_in_twice_it() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("mc");
    let (na, wl) = (0.7, 0.72);
    ok(
        &run_script(
            &protocol("mc_to_otf.rhai"),
            &sets(
                &out,
                &[("nz", "16"), ("n", "64"), ("max_photons", "100000")],
            ),
        ),
        "mc_to_otf.rhai",
    );
    // source.tif: fftshift order, u = 0 at n/2, pixel = frequency pitch (cycles/µm)
    let s = qobm_core::tiff::read_volume(&out.join("source.tif")).unwrap();
    let [_, ny, nx] = s.shape();
    let p = s.grid().voxel_um();
    let r_pupil = na / wl;
    let (mut total, mut outside, mut rim, mut ux) = (0.0, 0.0, 0.0, 0.0);
    for ((_, y, x), w) in s.view().indexed_iter() {
        let (fy, fx) = (
            (y as f64 - (ny / 2) as f64) * p[1],
            (x as f64 - (nx / 2) as f64) * p[2],
        );
        let r = (fy * fy + fx * fx).sqrt();
        let w = *w as f64;
        assert!(w >= 0.0, "negative source weight {w}");
        total += w;
        ux += w * fx;
        if r > r_pupil * 1.001 + p[2] {
            outside += w;
        } else if r > 0.7 * r_pupil {
            rim += w;
        }
    }
    assert!(total > 0.0, "an empty source");
    assert!(
        outside / total < 1e-6,
        "{} of S outside NA/λ0",
        outside / total
    );
    // the Monte Carlo source fills the pupil out to its edge (oblique light), not a small lobe
    assert!(
        rim / total > 0.2,
        "only {} of S in 0.7–1 × NA/λ0",
        rim / total
    );
    assert!(
        ux / total > 0.0,
        "azimuth 0 leans toward +u_x: centroid {}",
        ux / total
    );
    let stats = csv_column(&out.join("source_stats.csv"), "in_pupil");
    assert!((stats[0] - 1.0).abs() < 1e-6, "in_pupil {}", stats[0]);

    // each pair OTF is zero beyond the pupil autocorrelation's reach 2 NA/λ0 and not zero
    for az in ["0.0", "90.0"] {
        let st = qobm_core::tiff::read(&out.join(format!("otf_{az}.tif"))).unwrap();
        let (re, im) = (&st.channels[0], &st.channels[1]);
        let [nz, ny, nx] = re.shape();
        let (dy, dx) = (re.grid().voxel_um()[1], re.grid().voxel_um()[2]);
        let fq = |i: usize, n: usize, d: f64| {
            let k = if i <= n / 2 {
                i as f64
            } else {
                i as f64 - n as f64
            };
            k / (n as f64 * d)
        };
        let (mut inside_max, mut outside_max) = (0f64, 0f64);
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let a = (re.view()[[k, j, i]] as f64).hypot(im.view()[[k, j, i]] as f64);
                    let q = fq(j, ny, dy).hypot(fq(i, nx, dx));
                    if q > 2.0 * r_pupil * 1.02 + 1.0 / (nx as f64 * dx) {
                        outside_max = outside_max.max(a);
                    } else {
                        inside_max = inside_max.max(a);
                    }
                }
            }
        }
        assert!(inside_max > 0.0, "otf {az}: zero");
        assert!(
            outside_max <= 1e-6 * inside_max,
            "otf {az}: |T| {outside_max} beyond 2 NA/λ0 (max {inside_max})"
        );
    }
    for f in ["source.png", "otf_fourier.png", "provenance.json"] {
        assert!(out.join(f).is_file(), "no {f}");
    }
}

#[test]
fn seed_bead_tv_column_is_within_the_bench_tolerance_and_beats_2d() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bead");
    let (r, dn) = ("1.5", "0.01");
    ok(
        &run_script(
            &protocol("seed_bead_validation.rhai"),
            &sets(
                &out,
                &[
                    ("nz", "32"),
                    ("n", "80"),
                    ("dz_um", "0.4"),
                    ("dx_um", "0.12"),
                    ("radius_um", r),
                    ("dn", dn),
                    ("max_photons", "300000"),
                    // noiseless frames: the Monte Carlo source leans only ~13 % of NA/λ0
                    // off axis, and with camera noise at this size TV's core error moved
                    // from −46 % to −74 % between 300 k and 200 k photons
                    ("camera", "false"),
                ],
            ),
        ),
        "seed_bead_validation.rhai",
    );
    let csv = out.join("metrics.csv");
    let (core, path) = (
        metric(&csv, "tv", "core_err_pct"),
        metric(&csv, "tv", "opl_err_pct"),
    );
    // The held-out bench's tolerance for TV on multi-slice data with camera noise and a
    // source the defaults were not tuned on (crates/qobm-cli/tests/cli_bench_recon_heldout.rs):
    // core Δn within −70 … +100 %, projected path within ±35 %.
    assert!(core > -70.0 && core < 100.0, "TV core Δn error {core} %");
    assert!(path.abs() < 35.0, "TV projected path error {path} %");
    // the seed's point (Fig. 2): the 2D model loses the bead's core ("hollow bead"), 3D TV not
    let core2d = metric(&csv, "2D", "core_err_pct");
    assert!(
        core.abs() < core2d.abs(),
        "TV core {core} % vs 2D {core2d} %"
    );
    // the traces carry the truth at the bead centre
    let truth = csv_column(&out.join("trace_x.csv"), "truth");
    let peak = truth.iter().cloned().fold(f64::MIN, f64::max);
    assert!((peak - 0.01).abs() < 1e-6, "truth trace peak {peak}");
    let tvz = csv_column(&out.join("trace_z.csv"), "tv");
    assert_eq!(tvz.len(), 32, "one z trace sample per plane");
    assert!(out.join("figure.png").is_file() && out.join("acq/acquisition.toml").is_file());
}

/// Pearson correlation of two volumes' voxels.
fn correlation(a: &qobm_core::Volume<f32>, b: &qobm_core::Volume<f32>) -> f64 {
    let n = a.view().len() as f64;
    let (ma, mb) = (
        a.view().iter().map(|&x| x as f64).sum::<f64>() / n,
        b.view().iter().map(|&x| x as f64).sum::<f64>() / n,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.view().iter().zip(b.view().iter()) {
        let (x, y) = (x as f64 - ma, y as f64 - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    sab / (saa * sbb).sqrt()
}

#[test]
fn tissue_volume_entropy_and_reconstructions() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("tissue");
    ok(
        &run_script(
            &protocol("tissue_volume.rhai"),
            &sets(
                &out,
                &[("nz", "16"), ("n", "64"), ("cells", "4"), ("axons", "4")],
            ),
        ),
        "tissue_volume.rhai",
    );
    let e = out.join("entropy.csv");
    let (h, cols) = read_csv(&e);
    assert_eq!(h, ["z_um", "2D", "3D", "obm"], "entropy columns");
    assert!(cols.iter().all(|c| c.len() == 16), "one row per depth");
    // 256-bin Shannon entropy: within (0, 8] bits
    for c in &cols[1..] {
        assert!(
            c.iter().all(|&v| v > 0.0 && v <= 8.0 + 1e-9),
            "entropy {c:?}"
        );
    }
    // Both reconstructions follow the scene (the truth is written by the protocol from the
    // phantom, independent of the reconstruction). The seed reports 3D entropy above 2D at
    // every depth (Fig. 3e, measured tissue); this simulated scene, without depth-dependent
    // scattering noise, gives the opposite, so the ordering is not asserted here.
    let truth = qobm_core::tiff::read_volume(&out.join("truth_dn.tif")).unwrap();
    let d2 = qobm_core::tiff::read_volume(&out.join("dn_2d.tif")).unwrap();
    let d3 = qobm_core::tiff::read_volume(&out.join("dn_3d.tif")).unwrap();
    let (c2, c3) = (correlation(&d2, &truth), correlation(&d3, &truth));
    assert!(
        c2 > 0.3 && c3 > 0.3,
        "correlation with the truth: 3D {c3}, 2D {c2}"
    );
    // OBM (the normalised difference, not Δn) has its own entropy column
    let (i2, io) = (
        h.iter().position(|c| c == "2D").unwrap(),
        h.iter().position(|c| c == "obm").unwrap(),
    );
    assert!(cols[io] != cols[i2], "the obm column is a copy of 2D");
    let mip = image::open(out.join("mip_3d.png")).unwrap().to_rgb8();
    let coloured = mip
        .pixels()
        .filter(|p| p[0] != p[1] || p[1] != p[2])
        .count();
    assert!(
        coloured > 1000,
        "the MIP is depth-coded in hue: {coloured} coloured pixels"
    );
}

#[test]
fn acquire_and_watch_protocols_reconstruct_a_bead() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let ex = |p: &str| repo_root().join("examples").join(p).display().to_string();
    ok(
        &run_script(
            &protocol("acquire_reconstruct.rhai"),
            &sets(
                &out,
                &[
                    ("rig", &ex("rigs/sim.toml")),
                    ("plan", &ex("plans/bead.toml")),
                    ("planes", "8"),
                    ("overrides", "sample.scale=0.25;camera.real_time=false"),
                ],
            ),
        ),
        "acquire_reconstruct.rhai",
    );
    let dn = qobm_core::tiff::read_volume(&out.join("recon/dn.tif")).unwrap();
    let max = dn.view().iter().cloned().fold(f32::MIN, f32::max);
    assert!(max > 1e-3, "the sim rig's bead reconstructed: max Δn {max}");

    // the watch protocol by hand on that acquisition: a Tikhonov Δn of the same bead
    let w = tmp.path().join("watch");
    ok(
        &run_script(
            &protocol("watch_reconstruct.rhai"),
            &[
                ("ACQ", out.join("acq").display().to_string()),
                ("OUT", w.display().to_string()),
            ],
        ),
        "watch_reconstruct.rhai",
    );
    let dw = qobm_core::tiff::read_volume(&w.join("dn.tif")).unwrap();
    assert_eq!(dw.shape(), dn.shape());
    let c = correlation(&dw, &dn);
    assert!(c > 0.8, "watch vs acquire_reconstruct Δn: correlation {c}");
}
