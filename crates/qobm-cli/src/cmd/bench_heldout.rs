//! `qobm bench recon --suite held-out`: scenes and source models no default was tuned on.
//!
//! Held-out scenes (multi-slice data, the bench camera, reconstructed with the default lobe
//! source the data were simulated with): other radii and Δn, a bead off-centre in all three
//! axes, two beads at different depths, a 64-plane stack, and a cell-like scene (a
//! low-contrast body, a nucleus, sub-micron granules) scored per granule. Source-model
//! mismatch: one bead simulated with another source than the reconstruction assumes (the
//! default lobe's centre ± 0.1 NA, its width ± 30 %, a Monte Carlo source of grey matter).
//! Writes `heldout.md` (the tables) and `heldout_granules.csv` (per granule).

use std::path::Path;
use std::time::Instant;

use ndarray::{Array3, ArrayView3};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_mc::{mc_source, McSourceOptions, Tissue};
use qobm_optics::Source;
use qobm_recon::metrics::{bead_metrics, rel_rmse, BeadMetrics};
use qobm_recon::pipeline::default_source;
use qobm_recon::{tv, Alpha, PlaneMeans, TvOptions};

use super::scenes::{self, Scene};
use super::{simulate, tv_label, Rig};

/// One reconstruction of one scene.
struct Rec {
    method: String,
    secs: f64,
    x: Array3<f32>,
}

/// The reconstructions compared on every held-out scene: stack2d (GCV and the seed's α),
/// Tikhonov (GCV), TV with its defaults, with its mean ridge on whole planes instead of
/// local means, with the previous plane-mean rule (ridge) and with no plane-mean rule at
/// all (positivity alone).
fn reconstruct(rig: &Rig, d: &[Array3<f32>; 2], all: bool, job: &Job) -> anyhow::Result<Vec<Rec>> {
    let views: [ArrayView3<f32>; 2] = [d[0].view(), d[1].view()];
    let mut out = Vec::new();
    if all {
        for (lab, rule) in [("GCV", Alpha::Gcv), ("seed α=5e-3", Alpha::Fixed(5e-3))] {
            let t = Instant::now();
            let (x, _) = rig.stack2d(&views, rule, job)?;
            out.push(Rec {
                method: format!("stack2d ({lab})"),
                secs: t.elapsed().as_secs_f64(),
                x,
            });
        }
    }
    let t = Instant::now();
    let (x, ch) = rig.plan.solve(&views, Alpha::Gcv, job)?;
    out.push(Rec {
        method: format!("tikhonov GCV a_rel={:.1e}", ch.alpha_rel),
        secs: t.elapsed().as_secs_f64(),
        x,
    });
    let d0 = TvOptions {
        voxel_um: rig.grid.voxel_um(),
        tol: 0.0,
        ..Default::default()
    };
    let mut tvs = vec![(d0.clone(), true)];
    // the background region (lateral padding), the ridge only, and no plane-mean rule
    let bg = PlaneMeans::Background {
        rim_um: 0.0,
        dn: 0.0,
    };
    // and the default's mean ridge on whole planes instead of local means
    let (w, planes) = (d0.mean_ridge_um, f64::INFINITY);
    let variants: &[(PlaneMeans, f64, f64)] = if all {
        &[
            (bg, 1e-3, w),
            (PlaneMeans::Ridge, 1e-3, w),
            (PlaneMeans::Ridge, 0.0, w),
            (bg, 1e-3, planes),
        ]
    } else {
        &[(bg, 1e-3, w), (bg, 1e-3, planes)]
    };
    for &(plane_means, mean_ridge, mean_ridge_um) in variants {
        tvs.push((
            TvOptions {
                plane_means,
                mean_ridge,
                mean_ridge_um,
                ..d0.clone()
            },
            false,
        ));
    }
    for (o, default) in tvs {
        let same = (o.plane_means, o.mean_ridge, o.mean_ridge_um)
            == (d0.plane_means, d0.mean_ridge, d0.mean_ridge_um);
        if same && !default {
            continue;
        }
        let t = Instant::now();
        let r = tv(&rig.plan, &views, &o, job)?;
        out.push(Rec {
            method: tv_label(&o, default),
            secs: t.elapsed().as_secs_f64(),
            x: r.x,
        });
    }
    Ok(out)
}

fn f(v: f64, p: usize) -> String {
    if v.is_finite() {
        format!("{v:.p$}")
    } else {
        "—".into()
    }
}

/// The rows of one bead scene: one per (method, object).
fn bead_rows(s: &Scene, recs: &[Rec], table: &mut String) -> anyhow::Result<()> {
    for r in recs {
        let rmse = rel_rmse(r.x.view(), s.truth.view())?;
        let mass = scenes::mass_ratio(r.x.view(), s.truth.view());
        let floor = scenes::empty_plane_floor(r.x.view(), s.truth.view());
        for (lab, b) in &s.objects {
            let m: BeadMetrics = bead_metrics(r.x.view(), &s.grid, b, Some(s.truth.view()))?;
            *table += &format!(
                "| {} | {} | {} | {:.3} | {} | {} | {} | {} | {} | {} | {} |\n",
                s.name,
                lab,
                r.method,
                r.secs,
                f(rmse, 3),
                f(m.core_err_pct, 1),
                f(m.opl_err_pct, 1),
                f(m.fwhm_z_ratio, 2),
                f(m.centre_edge, 2),
                f(mass, 2),
                f(floor, 5)
            );
        }
    }
    Ok(())
}

/// [min, median, max] of finite values (NaN when there are none).
fn spread(mut v: Vec<f64>) -> [f64; 3] {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return [f64::NAN; 3];
    }
    v.sort_by(f64::total_cmp);
    [v[0], v[v.len() / 2], v[v.len() - 1]]
}

/// The cell scene's summary row per method, and the per-granule CSV lines.
fn cell_rows(s: &Scene, recs: &[Rec], table: &mut String, csv: &mut String) -> anyhow::Result<()> {
    let granules: Vec<_> = s.objects.iter().filter(|(l, _)| l != "nucleus").collect();
    let truth_ex: Vec<f64> = granules
        .iter()
        .map(|(_, b)| scenes::excess_path(s.truth.view(), &s.grid, b))
        .collect();
    for r in recs {
        let (mut core, mut ex, mut col) = (Vec::new(), Vec::new(), Vec::new());
        for ((lab, b), te) in granules.iter().zip(&truth_ex) {
            let m = bead_metrics(r.x.view(), &s.grid, b, Some(s.truth.view()))?;
            let e = scenes::excess_path(r.x.view(), &s.grid, b);
            let e_pct = 100.0 * (e - te) / te;
            core.push(m.core_err_pct);
            ex.push(e_pct);
            col.push(m.opl_err_pct);
            *csv += &format!(
                "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.4},{:.6},{:.6},{:.2},{:.2},{:.2}\n",
                s.name,
                r.method.replace(',', ";"),
                lab,
                b.center_um[0],
                b.center_um[1],
                b.center_um[2],
                b.radius_um,
                b.dn,
                te,
                e,
                e_pct,
                m.opl_err_pct,
                m.core_err_pct
            );
        }
        let nucleus = match s.objects.iter().find(|(l, _)| l == "nucleus") {
            Some((_, b)) => Some(bead_metrics(r.x.view(), &s.grid, b, Some(s.truth.view()))?),
            None => None,
        };
        let [c0, c1, c2] = spread(core);
        let [e0, e1, e2] = spread(ex);
        let [p0, p1, p2] = spread(col);
        *table += &format!(
            "| {} | {} | {:.3} | {} | {} … {} (median {}) | {} … {} (median {}) | {} … {} (median {}) | {} | {} | {} |\n",
            s.name,
            r.method,
            r.secs,
            f(rel_rmse(r.x.view(), s.truth.view())?, 3),
            f(e0, 1),
            f(e2, 1),
            f(e1, 1),
            f(p0, 1),
            f(p2, 1),
            f(p1, 1),
            f(c0, 1),
            f(c2, 1),
            f(c1, 1),
            nucleus.map_or("—".into(), |m| f(m.core_err_pct, 1)),
            f(scenes::mass_ratio(r.x.view(), s.truth.view()), 2),
            f(scenes::empty_plane_floor(r.x.view(), s.truth.view()), 5)
        );
    }
    Ok(())
}

const BEAD_HEADER: &str = "| scene | object | method | s | rel. RMSE | core Δn err % | projected path err % | FWHM_z/true | centre/edge | Δn mass / true | floor Δn (empty planes) |\n|---|---|---|---|---|---|---|---|---|---|---|\n";

/// Runs the held-out suite and writes `heldout.md` and `heldout_granules.csv` into `out_dir`.
pub(super) fn run(out_dir: &Path, quick: bool, job: &Job) -> anyhow::Result<()> {
    let optics = Optics::new(0.72, 1.533, 0.7)?;
    // lengths scale with the quick grid (half the field)
    let k = if quick { 0.5 } else { 1.0 };
    let (n, planes, deep) = if quick { (48, 24, 32) } else { (96, 40, 64) };
    let base = Grid::new([planes, n, n], [0.4, 0.12, 0.12])?;
    let deep_grid = Grid::new([deep, n, n], [0.4, 0.12, 0.12])?;
    let t_all = Instant::now();
    let rig = Rig::new(base, optics, job)?;
    let src = default_source(&base, &optics)?;
    let bead_scenes = [
        scenes::beads("2um_dn0.02", base, &[([0.0; 3], 1.0 * k, 0.02)]),
        scenes::beads("4.5um_dn0.008", base, &[([0.0; 3], 2.25 * k, 0.008)]),
        scenes::beads(
            "offc_3um_dn0.015",
            base,
            &[([2.4 * k, 2.0 * k, -2.5 * k], 1.5 * k, 0.015)],
        ),
        scenes::beads(
            "two_2.5um_dn0.01",
            base,
            &[
                ([-3.2 * k, -2.2 * k, 0.0], 1.25 * k, 0.01),
                ([3.2 * k, 2.2 * k, 0.0], 1.25 * k, 0.01),
            ],
        ),
    ];
    let cell_spec = scenes::CellSpec {
        body_um: [2.5 * k, 4.0 * k, 4.0 * k],
        body_dn: 0.005,
        nucleus_dn: 0.005,
        granules: if quick { 4 } else { 10 },
        granule_r_um: if quick { (0.25, 0.3) } else { (0.35, 0.5) },
        granule_dn: 0.02,
        seed: 11,
    };
    let cell = scenes::cell("cell", base, &cell_spec);
    let mut beads_md = String::from(BEAD_HEADER);
    let mut cell_md = String::from(
        "| scene | method | s | rel. RMSE | granule excess path err % | granule column path err % | granule core Δn err % | nucleus core Δn err % | Δn mass / true | floor Δn (empty planes) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut csv = String::from("scene,method,granule,z_um,y_um,x_um,radius_um,true_dn,true_excess_path_um,excess_path_um,excess_path_err_pct,column_path_err_pct,core_err_pct\n");
    for s in bead_scenes.iter().chain(std::iter::once(&cell)) {
        let t = Instant::now();
        let (d, _) = simulate(s.truth.view(), &s.grid, &optics, &src, job)?;
        eprintln!("{}: multislice {:.1} s", s.name, t.elapsed().as_secs_f64());
        let recs = reconstruct(&rig, &d, true, job)?;
        if s.cell {
            cell_rows(s, &recs, &mut cell_md, &mut csv)?;
        } else {
            bead_rows(s, &recs, &mut beads_md)?;
        }
    }
    drop(rig);
    // the deep stack: its own OTFs and plan
    {
        let rig = Rig::new(deep_grid, optics, job)?;
        let src = default_source(&deep_grid, &optics)?;
        let s = scenes::beads("deep64_3um_dn0.012", deep_grid, &[([0.0; 3], 1.5 * k, 0.012)]);
        let name = format!("deep{deep}_3um_dn0.012");
        let s = Scene { name, ..s };
        let (d, _) = simulate(s.truth.view(), &s.grid, &optics, &src, job)?;
        let recs = reconstruct(&rig, &d, true, job)?;
        bead_rows(&s, &recs, &mut beads_md)?;
    }
    // source mismatch: one bead, data from another source than the reconstruction's lobe
    let rig = Rig::new(base, optics, job)?;
    let mm = scenes::beads("mismatch_2.5um_dn0.012", base, &[([0.0; 3], 1.25 * k, 0.012)]);
    let na = optics.na();
    // the default lobe is centre 0.786·NA, width 0.357·NA (pipeline::default_source)
    let (c0, w0) = (0.786 * na, 0.357 * na);
    let t = Instant::now();
    let mc = mc_source(
        &McSourceOptions {
            tissue: Tissue::custom(optics.n0(), 0.22, 80.0, 0.90)?,
            max_photons: if quick { 20_000 } else { 200_000 },
            target_rel_err: 1e-3,
            cache: false,
            ..Default::default()
        },
        &base,
        &optics,
        job,
    )?;
    let mc_note = format!(
        "Monte Carlo source: grey-matter scattering (µs 80, µa 0.22 /cm, g 0.90) with n = n0 = {}, default fibre, focal plane 50 µm deep, {} packets, {:.1} s, centroid |λ0·u| = {:.2} NA (default lobe {:.2}), per-cell rel. error {:.2}",
        optics.n0(),
        mc.stats.photons,
        t.elapsed().as_secs_f64(),
        {
            let c = mc.source.centroid();
            optics.wavelength_um() * (c[0] * c[0] + c[1] * c[1]).sqrt()
        },
        {
            let c = src.centroid();
            optics.wavelength_um() * (c[0] * c[0] + c[1] * c[1]).sqrt()
        },
        mc.stats.rel_err
    );
    let sources: Vec<(String, Source)> = vec![
        ("matched (default lobe)".into(), src.clone()),
        (
            format!("lobe centre {:.2} NA (+0.1)", c0 + 0.1),
            Source::lobe(&base, &optics, c0 + 0.1, 0.0, w0)?,
        ),
        (
            format!("lobe centre {:.2} NA (−0.1)", c0 - 0.1),
            Source::lobe(&base, &optics, c0 - 0.1, 0.0, w0)?,
        ),
        (
            format!("lobe width {:.3} NA (+30 %)", 1.3 * w0),
            Source::lobe(&base, &optics, c0, 0.0, 1.3 * w0)?,
        ),
        (
            format!("lobe width {:.3} NA (−30 %)", 0.7 * w0),
            Source::lobe(&base, &optics, c0, 0.0, 0.7 * w0)?,
        ),
        ("Monte Carlo (grey matter)".into(), mc.source),
    ];
    let mut mm_md = String::from(BEAD_HEADER);
    for (lab, s_data) in &sources {
        let (d, _) = simulate(mm.truth.view(), &mm.grid, &optics, s_data, job)?;
        let recs = reconstruct(&rig, &d, false, job)?;
        let sc = Scene {
            name: format!("data: {lab}"),
            grid: mm.grid,
            truth: mm.truth.clone(),
            objects: mm.objects.clone(),
            cell: false,
        };
        bead_rows(&sc, &recs, &mut mm_md)?;
    }
    let mut out = format!(
        "Held-out scenes (multi-slice, {planes} planes of {n}×{n}, voxel 0.4×0.12×0.12 µm; deep stack {deep} planes), reconstructed with the default lobe source the data were simulated with; total {:.0} s.\n\n",
        t_all.elapsed().as_secs_f64()
    );
    out += "### Beads\n\n";
    out += &beads_md;
    out += &format!(
        "\n### Cell-like scene\n\nBody semi-axes {:?} µm Δn {}, nucleus +{}, {} granules of radius {:?} µm +{} (positions in heldout_granules.csv); excess path = column ∫Δn dz within R/2 of a granule minus the mean over 1.5R…2.5R, against the same on the truth; column path = the whole column within R/2.\n\n",
        cell_spec.body_um,
        cell_spec.body_dn,
        cell_spec.nucleus_dn,
        cell.objects.len() - 1,
        cell_spec.granule_r_um,
        cell_spec.granule_dn
    );
    out += &cell_md;
    out += &format!(
        "\n### Source-model mismatch\n\nData simulated with the source named in the scene column, reconstructed with the default lobe (centre {c0:.2} NA, width {w0:.3} NA). {mc_note}.\n\n"
    );
    out += &mm_md;
    print!("{out}");
    std::fs::create_dir_all(out_dir)?;
    qobm_core::atomic::write_bytes(&out_dir.join("heldout.md"), out.as_bytes())?;
    qobm_core::atomic::write_bytes(&out_dir.join("heldout_granules.csv"), csv.as_bytes())?;
    eprintln!("wrote {}", out_dir.join("heldout.md").display());
    Ok(())
}
