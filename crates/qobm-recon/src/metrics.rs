//! Figures of merit for a reconstruction of a bead (seed Fig. 2) and of tissue (Fig. 3e).
//!
//! Definitions (distances in µm, from voxel centres at index × voxel size):
//! * **relative RMSE** ‖x − t‖ / ‖t‖ over the whole volume;
//! * **core Δn**: mean over voxels within R/2 of the bead centre;
//! * **FWHM_x / FWHM_z**: full width at half the line's maximum, on the lines through the
//!   voxel nearest the centre, with linear interpolation of the two half-maximum crossings;
//! * **halo**: the most negative value in the shell R < r ≤ 2R (a negative number means
//!   an undershoot ring; reported as Δn and as a fraction of the bead's Δn);
//! * **projected optical path** ∫Δn dz (µm), per column, averaged over the central disc
//!   r_xy ≤ R/2 (the quantity a linear method with a missing cone can still get right);
//! * **centre/edge ratio**: mean within R/4 over mean in the shell R/2 < r ≤ R (< 1 for
//!   the "hollow bead" of the 2D model);
//! * **Shannon entropy** per z plane, in bits, of a 256-bin histogram spanning the whole
//!   volume's range (so planes are comparable);
//! * **line profiles** (seed Fig. 2c–d): the lines along x and along z through a point,
//!   written as CSV (position µm, one column per series) and PNG with a legend.

use std::io::Write;
use std::path::Path;

use ndarray::ArrayView3;

use crate::{ReconError, Result};
use qobm_core::Grid;

/// A spherical bead: centre `[z, y, x]` in µm (from voxel 0's centre), radius µm, Δn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bead {
    /// Centre `[z, y, x]` in µm.
    pub center_um: [f64; 3],
    /// Radius in µm.
    pub radius_um: f64,
    /// Index contrast Δn of the bead.
    pub dn: f64,
}

/// All bead figures of one reconstruction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeadMetrics {
    /// ‖x − t‖/‖t‖ (NaN when no truth volume was given).
    pub rel_rmse: f64,
    /// Mean Δn within R/2.
    pub core_dn: f64,
    /// (core − Δn_true)/Δn_true in %.
    pub core_err_pct: f64,
    /// FWHM along x in µm (NaN when the line never drops to half its maximum).
    pub fwhm_x_um: f64,
    /// FWHM along z in µm.
    pub fwhm_z_um: f64,
    /// FWHM_z / (2R).
    pub fwhm_z_ratio: f64,
    /// Most negative value in R < r ≤ 2R.
    pub halo_dn: f64,
    /// Mean ∫Δn dz over the central disc (µm).
    pub opl_um: f64,
    /// Error of `opl_um` against the truth's (or the analytic sphere's) in %.
    pub opl_err_pct: f64,
    /// In the xy plane through the centre (the seed's Fig. 2 cross-section): mean within
    /// r⊥ ≤ R/4 over mean in R/2 < r⊥ ≤ R; < 1 is a hollow bead, 1 a level profile.
    pub centre_edge: f64,
}

fn check_shape(x: &ArrayView3<f32>, grid: &Grid) -> Result<()> {
    if x.shape() != grid.shape() {
        return Err(ReconError::ShapeMismatch {
            context: "metrics".into(),
            expected: grid.shape().to_vec(),
            got: x.shape().to_vec(),
        });
    }
    Ok(())
}

/// ‖x − t‖ / ‖t‖ (f64 accumulation).
pub fn rel_rmse(x: ArrayView3<f32>, truth: ArrayView3<f32>) -> Result<f64> {
    if x.shape() != truth.shape() {
        return Err(ReconError::ShapeMismatch {
            context: "rel_rmse".into(),
            expected: truth.shape().to_vec(),
            got: x.shape().to_vec(),
        });
    }
    let (mut e, mut t) = (0f64, 0f64);
    for (a, b) in x.iter().zip(truth.iter()) {
        let d = *a as f64 - *b as f64;
        e += d * d;
        t += (*b as f64) * (*b as f64);
    }
    Ok(if t > 0.0 { (e / t).sqrt() } else { e.sqrt() })
}

/// Mean of `x` over voxels whose distance r from the bead centre satisfies lo < r ≤ hi
/// (NaN if none).
pub fn shell_mean(x: ArrayView3<f32>, grid: &Grid, bead: &Bead, lo_um: f64, hi_um: f64) -> f64 {
    let (s, n) = shell_fold(x, grid, bead, lo_um, hi_um, (0f64, 0usize), |(s, n), v| {
        (s + v as f64, n + 1)
    });
    if n > 0 {
        s / n as f64
    } else {
        f64::NAN
    }
}

fn shell_fold<A>(
    x: ArrayView3<f32>,
    grid: &Grid,
    bead: &Bead,
    lo: f64,
    hi: f64,
    init: A,
    f: impl Fn(A, f32) -> A,
) -> A {
    let c = bead.center_um;
    let mut acc = init;
    for ((z, y, xi), &v) in x.indexed_iter() {
        let p = grid.voxel_um_at([z, y, xi]);
        let r = ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt();
        if r > lo && r <= hi {
            acc = f(acc, v);
        }
    }
    acc
}

/// Full width at half maximum of `profile` (sample spacing `step_um`) around its maximum,
/// linearly interpolating the crossings; NaN if either side never drops to half.
pub fn fwhm(profile: &[f32], step_um: f64) -> f64 {
    let Some((ip, &peak)) = profile.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)) else {
        return f64::NAN;
    };
    if peak.is_nan() || peak <= 0.0 {
        return f64::NAN;
    }
    let half = peak as f64 / 2.0;
    let cross = |dir: isize| -> Option<f64> {
        let mut i = ip as isize;
        loop {
            let j = i + dir;
            if j < 0 || j >= profile.len() as isize {
                return None;
            }
            let (a, b) = (profile[i as usize] as f64, profile[j as usize] as f64);
            if b <= half {
                let t = (a - half) / (a - b);
                return Some(i as f64 + dir as f64 * t);
            }
            i = j;
        }
    };
    match (cross(-1), cross(1)) {
        (Some(l), Some(r)) => (r - l) * step_um,
        _ => f64::NAN,
    }
}

/// The voxel nearest the bead centre, clamped into the grid.
pub fn centre_voxel(grid: &Grid, bead: &Bead) -> [usize; 3] {
    grid.nearest_voxel(bead.center_um)
}

/// The lines through the centre voxel along x and along z.
pub fn centre_lines(x: ArrayView3<f32>, grid: &Grid, bead: &Bead) -> (Vec<f32>, Vec<f32>) {
    let [cz, cy, cx] = centre_voxel(grid, bead);
    let lx = x.slice(ndarray::s![cz, cy, ..]).to_vec();
    let lz = x.slice(ndarray::s![.., cy, cx]).to_vec();
    (lx, lz)
}

/// The lines through a point along x and along z ([`line_profiles`]).
#[derive(Debug, Clone, PartialEq)]
pub struct LineProfiles {
    /// The voxel the lines pass through, `[z, y, x]`.
    pub voxel: [usize; 3],
    /// Positions along x (µm, voxel centres from voxel 0).
    pub x_um: Vec<f64>,
    /// Values along x.
    pub along_x: Vec<f64>,
    /// Positions along z (µm).
    pub z_um: Vec<f64>,
    /// Values along z.
    pub along_z: Vec<f64>,
}

/// The lines along x and along z through the voxel nearest `at_um` (`[z, y, x]` µm from
/// voxel 0's centre). A point outside the grid (by more than half a voxel) or not finite
/// is an error naming it.
pub fn line_profiles(x: ArrayView3<f32>, grid: &Grid, at_um: [f64; 3]) -> Result<LineProfiles> {
    check_shape(&x, grid)?;
    let h = grid.voxel_um();
    let s = grid.shape();
    for a in 0..3 {
        let i = at_um[a] / h[a];
        if !(i.is_finite() && i > -0.5 && i < s[a] as f64 - 0.5) {
            return Err(ReconError::invalid(
                "profile point",
                format!("{at_um:?} µm"),
                format!(
                    "must lie inside the grid (0 … {:.3} µm along axis {a} of [z, y, x])",
                    (s[a] - 1) as f64 * h[a]
                ),
            ));
        }
    }
    let voxel = grid.nearest_voxel(at_um);
    let [cz, cy, cx] = voxel;
    Ok(LineProfiles {
        voxel,
        x_um: grid.coords_um(2),
        along_x: x
            .slice(ndarray::s![cz, cy, ..])
            .iter()
            .map(|v| *v as f64)
            .collect(),
        z_um: grid.coords_um(0),
        along_z: x
            .slice(ndarray::s![.., cy, cx])
            .iter()
            .map(|v| *v as f64)
            .collect(),
    })
}

/// Writes `<stem>.csv` (header `<axis>_um,<name>,…`, one row per position) and `<stem>.png`
/// (the series against position, legend with the names) and returns both paths. Every
/// series must have one value per position.
pub fn write_profile(
    stem: &Path,
    axis: &str,
    pos_um: &[f64],
    series: &[(&str, &[f64])],
) -> Result<Vec<std::path::PathBuf>> {
    if let Some((name, _)) = series
        .iter()
        .find(|(n, _)| n.contains([',', '\n', '\r', '"']))
    {
        return Err(ReconError::invalid(
            "profile series name",
            format!("{name:?}"),
            "must not contain a comma, quote or line break (it is a CSV column name)",
        ));
    }
    if let Some((name, v)) = series.iter().find(|(_, v)| v.len() != pos_um.len()) {
        return Err(ReconError::ShapeMismatch {
            context: format!("profile series {name:?}"),
            expected: vec![pos_um.len()],
            got: vec![v.len()],
        });
    }
    let with_ext = |e: &str| {
        let mut p = stem.as_os_str().to_owned();
        p.push(e);
        std::path::PathBuf::from(p)
    };
    let (csv, png) = (with_ext(".csv"), with_ext(".png"));
    let head = format!("{axis}_um");
    let mut header = vec![head.as_str()];
    header.extend(series.iter().map(|s| s.0));
    let mut cols = vec![pos_um];
    cols.extend(series.iter().map(|s| s.1));
    write_csv(&csv, &header, &cols)?;
    let x_label = format!("{axis} (µm)");
    qobm_core::preview::line_plot_labelled(pos_um, series, (&x_label, "Δn"), &png)?;
    Ok(vec![csv, png])
}

/// Writes `<prefix>_x.csv/.png` and `<prefix>_z.csv/.png` ([`write_profile`]), one series
/// per named [`LineProfiles`] (all from volumes on one grid; positions from the first).
/// Returns the four paths.
pub fn write_profiles(
    prefix: &Path,
    named: &[(&str, &LineProfiles)],
) -> Result<Vec<std::path::PathBuf>> {
    let Some((_, first)) = named.first() else {
        return Err(ReconError::invalid(
            "profiles",
            0,
            "at least one series is needed",
        ));
    };
    let mut files = Vec::with_capacity(4);
    for (axis, pos) in [("x", &first.x_um), ("z", &first.z_um)] {
        let series: Vec<(&str, &[f64])> = named
            .iter()
            .map(|(n, p)| {
                (
                    *n,
                    if axis == "x" {
                        &p.along_x[..]
                    } else {
                        &p.along_z[..]
                    },
                )
            })
            .collect();
        let mut stem = prefix.as_os_str().to_owned();
        stem.push(format!("_{axis}"));
        files.extend(write_profile(Path::new(&stem), axis, pos, &series)?);
    }
    Ok(files)
}

/// Mean ∫x dz (µm) over the columns within r_xy ≤ R/2 of the bead axis.
pub fn projected_opl(x: ArrayView3<f32>, grid: &Grid, bead: &Bead) -> f64 {
    ring_path(x, grid, bead, -1.0, bead.radius_um / 2.0)
}

/// Mean ∫x dz (µm) over the columns whose lateral distance r from the bead's axis has
/// `lo_um` < r ≤ `hi_um` (a disc for `lo_um` < 0); NaN when no column qualifies.
pub fn ring_path(x: ArrayView3<f32>, grid: &Grid, bead: &Bead, lo_um: f64, hi_um: f64) -> f64 {
    let h = grid.voxel_um();
    let c = bead.center_um;
    let (nz, ny, nx) = x.dim();
    let (mut s, mut n) = (0f64, 0usize);
    for y in 0..ny {
        for xi in 0..nx {
            let p = grid.voxel_um_at([0, y, xi]);
            let r = ((p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt();
            if r > lo_um && r <= hi_um {
                s += (0..nz).map(|z| x[[z, y, xi]] as f64).sum::<f64>() * h[0];
                n += 1;
            }
        }
    }
    if n > 0 {
        s / n as f64
    } else {
        f64::NAN
    }
}

/// Analytic mean of ∫Δn dz = 2Δn√(R² − r²) over the disc r ≤ a = R/2:
/// (2Δn/a²)·(2/3)(R³ − (R² − a²)^{3/2}).
pub fn projected_opl_sphere(bead: &Bead) -> f64 {
    let r = bead.radius_um;
    let a = r / 2.0;
    2.0 * bead.dn / (a * a) * (2.0 / 3.0) * (r.powi(3) - (r * r - a * a).powf(1.5))
}

/// Centre/edge ratio in the xy plane through the bead centre: mean within r⊥ ≤ R/4 over
/// mean in R/2 < r⊥ ≤ R (NaN when either region has no voxel or the edge mean is 0).
pub fn centre_edge_xy(x: ArrayView3<f32>, grid: &Grid, bead: &Bead) -> f64 {
    let [cz, _, _] = centre_voxel(grid, bead);
    let c = bead.center_um;
    let r = bead.radius_um;
    let (mut a, mut na, mut b, mut nb) = (0f64, 0usize, 0f64, 0usize);
    for ((y, xi), &v) in x.index_axis(ndarray::Axis(0), cz).indexed_iter() {
        let p = grid.voxel_um_at([cz, y, xi]);
        let rr = ((p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt();
        if rr <= r / 4.0 {
            a += v as f64;
            na += 1;
        } else if rr > r / 2.0 && rr <= r {
            b += v as f64;
            nb += 1;
        }
    }
    if na == 0 || nb == 0 || b == 0.0 {
        return f64::NAN;
    }
    (a / na as f64) / (b / nb as f64)
}

/// Every figure of [`BeadMetrics`]; the truth volume (same grid) gives RMSE and the
/// reference projection, else the analytic sphere is the reference and RMSE is NaN.
pub fn bead_metrics(
    x: ArrayView3<f32>,
    grid: &Grid,
    bead: &Bead,
    truth: Option<ArrayView3<f32>>,
) -> Result<BeadMetrics> {
    check_shape(&x, grid)?;
    let r = bead.radius_um;
    let core = shell_mean(x, grid, bead, -1.0, r / 2.0);
    let (lx, lz) = centre_lines(x, grid, bead);
    let h = grid.voxel_um();
    let fx = fwhm(&lx, h[2]);
    let fz = fwhm(&lz, h[0]);
    let halo = shell_fold(x, grid, bead, r, 2.0 * r, f64::INFINITY, |m, v| {
        m.min(v as f64)
    });
    let opl = projected_opl(x, grid, bead);
    let (rmse, opl_ref) = match truth {
        Some(t) => {
            check_shape(&t, grid)?;
            (rel_rmse(x, t)?, projected_opl(t, grid, bead))
        }
        None => (f64::NAN, projected_opl_sphere(bead)),
    };
    let centre_edge = centre_edge_xy(x, grid, bead);
    Ok(BeadMetrics {
        rel_rmse: rmse,
        core_dn: core,
        core_err_pct: 100.0 * (core - bead.dn) / bead.dn,
        fwhm_x_um: fx,
        fwhm_z_um: fz,
        fwhm_z_ratio: fz / (2.0 * r),
        halo_dn: if halo.is_finite() { halo } else { f64::NAN },
        opl_um: opl,
        opl_err_pct: 100.0 * (opl - opl_ref) / opl_ref,
        centre_edge,
    })
}

/// Shannon entropy (bits) of each z plane, from a `bins`-bin histogram over the volume's
/// global [min, max] (seed Fig. 3e). A constant volume gives 0 for every plane.
pub fn entropy_per_plane(x: ArrayView3<f32>, bins: usize) -> Vec<f64> {
    let bins = bins.max(1);
    let (lo, hi) = x
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    x.outer_iter()
        .map(|plane| {
            if hi.is_nan() || lo.is_nan() || hi <= lo {
                return 0.0;
            }
            let mut h = vec![0u64; bins];
            let mut n = 0u64;
            for &v in plane.iter().filter(|v| v.is_finite()) {
                let k = (((v - lo) / (hi - lo)) as f64 * bins as f64).floor() as usize;
                h[k.min(bins - 1)] += 1;
                n += 1;
            }
            histogram_entropy_bits(&h, n)
        })
        .collect()
}

/// Shannon entropy (bits) of a histogram of `n` counts.
pub(crate) fn histogram_entropy_bits(h: &[u64], n: u64) -> f64 {
    h.iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = c as f64 / n as f64;
            -p * p.log2()
        })
        .sum()
}

/// Writes a CSV with a header line and one row per sample (`columns` of equal length).
pub fn write_csv(path: &Path, header: &[&str], columns: &[&[f64]]) -> Result<()> {
    // Through the atomic writer: a reader never sees half a table.
    qobm_core::atomic::write_with(path, |f| {
        writeln!(f, "{}", header.join(","))?;
        let n = columns.iter().map(|c| c.len()).max().unwrap_or(0);
        for i in 0..n {
            let row: Vec<String> = columns
                .iter()
                .map(|c| c.get(i).map_or(String::new(), |v| format!("{v:.6e}")))
                .collect();
            writeln!(f, "{}", row.join(","))?;
        }
        Ok(())
    })
    .map_err(ReconError::Core)
}
