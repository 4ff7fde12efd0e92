//! Acquisition folder → Δn and n volumes, with previews, entropy CSV and provenance:
//! what `qobm reconstruct` and the `reconstruct` protocol run.

use std::path::{Path, PathBuf};
use std::time::Instant;

use ndarray::{Array2, ArrayView3};

use crate::metrics::{entropy_per_plane, write_csv};
use crate::provenance::Provenance;
use crate::tikhonov::{Alpha, TikhonovPlan};
use crate::tv::{tv, Constraint, TvOptions};
use crate::{
    born_warnings, stack2d, subtract, to_ri, Quantity, ReconError, Result, SubtractOptions,
};
use qobm_core::acquisition::Acquisition;
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, Volume, C32};
use qobm_optics::{otf2d, otf3d_cached, pair, OtfCache, OtfOptions, Source, Target};

/// Reconstruction method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum Method {
    /// Direct 3D inversion (seed Eq. 17).
    #[default]
    Tikhonov,
    /// TV-regularised ADMM, Δn ≥ 0, warm-started from Tikhonov.
    Tv,
    /// Per-plane 2D deconvolution (seed Eq. 9 + Eq. 3).
    Stack2d,
}

impl std::str::FromStr for Method {
    type Err = ReconError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "tikhonov" => Ok(Method::Tikhonov),
            "tv" => Ok(Method::Tv),
            "stack2d" => Ok(Method::Stack2d),
            _ => Err(ReconError::invalid(
                "method",
                s,
                "expected tikhonov, tv or stack2d",
            )),
        }
    }
}

/// Which azimuth the pair OTFs are built with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum AzimuthSource {
    /// The manifest's `azimuth_deg` (the estimate is still computed and a disagreement
    /// beyond [`crate::azimuth::AZIMUTH_WARN_DEG`] is warned about).
    #[default]
    Manifest,
    /// The azimuth estimated from each pair's data ([`crate::azimuth::estimate_azimuth`]).
    Estimate,
}

/// The azimuth of one opposed pair: the manifest's, the estimate and the one used (°).
#[derive(Debug, Clone, PartialEq)]
pub struct PairAzimuth {
    /// LED names `a`, `b` of the pair (d = (a − b)/(a + b)).
    pub leds: (String, String),
    /// The manifest's azimuth of LED `a` (degrees).
    pub manifest_deg: f64,
    /// The estimate from the data (`None` when the estimate failed; the reason is in the
    /// warnings).
    pub estimate: Option<crate::azimuth::AzimuthEstimate>,
    /// The azimuth the OTF was built with (degrees).
    pub used_deg: f64,
}

/// Options of [`reconstruct`].
#[derive(Debug, Clone)]
pub struct ReconOptions {
    /// Method (default Tikhonov).
    pub method: Method,
    /// α rule (default GCV over the OTF support).
    pub alpha: Alpha,
    /// Padding of the data to the OTF grid (default zero).
    pub pad: PadMode,
    /// TV options (voxel size is taken from the acquisition).
    pub tv: TvOptions,
    /// Slice thickness for stack2d (µm); `None` = calibrated from the 3D OTF
    /// ([`crate::effective_slice_um`]; the focus step would overestimate Δn ≈ 5×).
    pub dz_slice_um: Option<f64>,
    /// Flat field dividing every LED frame after the camera offset (shape `[1, ny, nx]` or
    /// the stacks' shape; pixels where it is ≤ 0 are masked and counted), e.g. the mean of
    /// frames of a uniform target. `None`: no flat-field correction.
    pub flat: Option<Volume<f32>>,
    /// On-disk OTF cache (`None` = compute every time).
    pub cache: Option<OtfCache>,
    /// Planes the OTF adds along z ([`OtfOptions::pad_z`]). Default `Some(0)`: the OTF lives
    /// on the stack's own z grid (periodic model). Zero-padded planes would enter the
    /// least-squares fit as measured zeros the model cannot explain: on the demo bead
    /// (multi-slice + camera noise) the default OTF padding gave a projected-path error of
    /// −16 % and core Δn −64 %; `Some(0)` gives −4.5 % and +2.8 %. On the 40-plane bench
    /// beads (TV, plain ADMM) 16 added planes give core Δn −22.9 / −0.8 / −23.5 % (zero)
    /// and −44.5 / −56.5 / −57.3 % (reflect) against −7.9 / −0.3 / −1.0 % without
    /// (BENCHMARKS "z padding").
    pub otf_pad_z: Option<usize>,
    /// Azimuth of the pair OTFs: the manifest's (default) or the estimate from the data.
    pub azimuth: AzimuthSource,
    /// Lateral tiling ([`crate::tile`]): `None` (default) never tiles; `Some` tiles when the
    /// predicted untiled peak exceeds its budget or it forces a core.
    pub tiling: Option<crate::tile::run::TileRequest>,
    /// How far the untiled Tikhonov and TV solves pad the field laterally (default
    /// [`LateralPad::Psf`]).
    pub lateral_pad: LateralPad,
}

/// Zero padding the untiled Tikhonov and TV solves add along y and x before their FFTs.
///
/// The solve is periodic on its padded grid: a voxel `b` voxels inside the field sees the
/// periodic images of the field's data from `b + pad` voxels away. The estimator also
/// depends on the padded grid's size through the OTF itself, a sum over the pupil's points
/// on the grid's frequency lattice (spacing 1/(size · voxel)), so two solves whose padded
/// sizes differ differ by that quadrature as well as by their wrap-around. A tile
/// ([`crate::tile`]) and an untiled solve padded to the tile's padded size
/// ([`LateralPad::Voxels`]) share one lattice, one source sampling and one estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum LateralPad {
    /// The OTF's own padding by the PSF's extent ([`qobm_optics::padded_shape`]).
    #[default]
    Psf,
    /// Exactly this many voxels along y and x.
    Voxels(usize),
}

impl LateralPad {
    /// The OTF's `pad_xy` ([`OtfOptions::pad_xy`]).
    pub fn pad_xy(self) -> Option<usize> {
        match self {
            LateralPad::Psf => None,
            LateralPad::Voxels(p) => Some(p),
        }
    }
}

impl Default for ReconOptions {
    fn default() -> Self {
        ReconOptions {
            method: Method::Tikhonov,
            alpha: Alpha::Gcv,
            pad: PadMode::Zero,
            tv: TvOptions::default(),
            dz_slice_um: None,
            flat: None,
            cache: OtfCache::from_env(),
            otf_pad_z: Some(0),
            azimuth: AzimuthSource::Manifest,
            tiling: None,
            lateral_pad: LateralPad::Psf,
        }
    }
}

/// A finished reconstruction.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// Δn = n − n0 on the acquisition grid.
    pub dn: Volume<f32>,
    /// Absolute index n.
    pub ri: Volume<f32>,
    /// The normalised-difference stacks, one per opposed pair, with their azimuths (°).
    pub differences: Vec<(f64, Volume<f32>)>,
    /// α used (|T|² units) and α / max Σ|T|².
    pub alpha: (f64, f64),
    /// TV iterations (0 for direct methods).
    pub iterations: usize,
    /// Warnings (beyond-first-Born, masked pixels, ...).
    pub warnings: Vec<String>,
    /// (step, seconds) timings.
    pub timings: Vec<(String, f64)>,
    /// Where the source came from.
    pub source: String,
    /// Each pair's manifest, estimated and used azimuth.
    pub azimuths: Vec<PairAzimuth>,
    /// Optics of the acquisition.
    pub optics: Optics,
}

/// Pairs LEDs whose azimuths differ by 180° (±1°), in manifest order.
pub fn opposed_pairs(acq: &Acquisition) -> Result<Vec<(usize, usize)>> {
    let mut used = vec![false; acq.leds.len()];
    let mut pairs = Vec::new();
    for i in 0..acq.leds.len() {
        if used[i] {
            continue;
        }
        for j in i + 1..acq.leds.len() {
            let d = (acq.leds[j].azimuth_deg - acq.leds[i].azimuth_deg - 180.0).rem_euclid(360.0);
            if !used[j] && !(1.0..=359.0).contains(&d) {
                used[i] = true;
                used[j] = true;
                pairs.push((i, j));
                break;
            }
        }
    }
    if pairs.is_empty() {
        return Err(ReconError::Acquisition {
            dir: acq.dir.display().to_string(),
            reason: "no pair of LEDs with azimuths 180° apart".into(),
        });
    }
    Ok(pairs)
}

/// The default source when the acquisition names none: qobm's one default lobe
/// ([`qobm_optics::DEFAULT_LOBE`] through [`Source::default_lobe`]) for azimuth 0.
pub fn default_source(grid: &Grid, optics: &Optics) -> Result<Source> {
    Ok(Source::default_lobe(grid, optics)?)
}

/// What the provenance says when an acquisition names no source.
pub const DEFAULT_SOURCE_NOTE: &str = "default lobe (no source in the acquisition)";

/// Computes S(u) for azimuth 0 from the manifest's `[source] model` (the tissue and fibre of
/// a Monte Carlo source, [`Acquisition::source_model`]) on the given grid, returning the
/// source and a description for the provenance. qobm-recon does not depend on the Monte
/// Carlo crate: the layer above passes `qobm_mc::model_source` in through this.
pub type ModelSource<'a> = &'a (dyn Fn(&Acquisition, &Grid, &Job) -> std::result::Result<(Source, String), ModelSourceError>
         + Sync);

/// The error a [`ModelSource`] returns: any error (a [`ReconError`] is passed through; any
/// other is reported under the field `source.model`; a cancelled job stays a cancellation).
pub type ModelSourceError = Box<dyn std::error::Error + Send + Sync>;

/// The source of an acquisition and its description: `[source] file` (an error if listed
/// but missing), `[source] model` through `model` (an error naming `source.model` when
/// none is given), or — with neither — qobm's default lobe ([`default_source`]) with a
/// loud warning, described as [`DEFAULT_SOURCE_NOTE`].
pub fn acquisition_source(
    acq: &Acquisition,
    grid: &Grid,
    model: Option<ModelSource<'_>>,
    job: &Job,
) -> Result<(Source, String)> {
    if let Some(p) = acq.source_path() {
        if !p.is_file() {
            return Err(ReconError::Acquisition {
                dir: acq.dir.display().to_string(),
                reason: format!(
                    "[source] file = {:?} does not exist",
                    p.display().to_string()
                ),
            });
        }
        return Ok((Source::read(&p, grid)?, p.display().to_string()));
    }
    if let Some(m) = &acq.source_model {
        return match model {
            Some(f) => f(acq, grid, job).map_err(|e| match e.downcast::<ReconError>() {
                Ok(r) => *r,
                Err(_) if job.check().is_err() => ReconError::Core(qobm_core::CoreError::Cancelled),
                Err(e) => ReconError::invalid(
                    "source.model",
                    m.to_string().trim().replace('\n', "; "),
                    e.to_string(),
                ),
            }),
            None => Err(ReconError::invalid(
                "source.model",
                m.to_string().trim().replace('\n', "; "),
                "a Monte Carlo source model needs the Monte Carlo source (qobm-mc), which this \
                 caller does not provide (pipeline::reconstruct_with + qobm_mc::model_source)",
            )),
        };
    }
    tracing::warn!(
        dir = %acq.dir.display(),
        "the acquisition names no source (no [source] file or model): using qobm's default \
         lobe, which is not this sample's illumination; Δn may be biased"
    );
    Ok((
        default_source(grid, &acq.optics)?,
        DEFAULT_SOURCE_NOTE.to_string(),
    ))
}

/// [`reconstruct_with`] without a Monte Carlo model source: a manifest with `[source] model`
/// is an error naming `source.model`.
pub fn reconstruct(dir: &Path, opts: &ReconOptions, job: &Job) -> Result<Reconstruction> {
    reconstruct_with(dir, opts, None, job)
}

/// Reads the acquisition in `dir`, subtracts opposed pairs, builds the OTFs from its source
/// ([`acquisition_source`]: `[source] file`, `[source] model` through `model`, else the
/// default lobe with a warning) and deconvolves by `opts.method`.
pub fn reconstruct_with(
    dir: &Path,
    opts: &ReconOptions,
    model: Option<ModelSource<'_>>,
    job: &Job,
) -> Result<Reconstruction> {
    let t0 = Instant::now();
    let mut timings = Vec::new();
    let mut lap = |name: &str, t: &mut Instant| {
        timings.push((name.to_string(), t.elapsed().as_secs_f64()));
        *t = Instant::now();
    };
    let mut t = t0;
    let acq = Acquisition::read(dir)?;
    if !acq.complete {
        tracing::warn!("{}: acquisition.toml says complete = false", dir.display());
    }
    if let Some(req) = &opts.tiling {
        if let Some(r) = crate::tile::run::reconstruct_in_memory(&acq, opts, req, model, job)? {
            return Ok(r);
        }
    }
    let optics = acq.optics;
    let pairs = opposed_pairs(&acq)?;
    let mut warnings = Vec::new();
    if opts.pad == PadMode::Reflect && opts.otf_pad_z == Some(0) && opts.method != Method::Stack2d {
        warnings.push(
            "pad = reflect mirrors the stacks along z only, and pad_z = 0 adds no z planes: \
             it has no effect (set pad_z > 0 to mirror into added planes)"
                .to_string(),
        );
    }
    let mut diffs = Vec::new();
    let mut azimuths = Vec::new();
    for &(i, j) in &pairs {
        let mut a = acq.load_led(i)?;
        let mut b = acq.load_led(j)?;
        a.set_meta(
            "file",
            acq.led_path(i)
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
        );
        b.set_meta(
            "file",
            acq.led_path(j)
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
        );
        let so = SubtractOptions {
            flat: opts.flat.clone(),
            ..Default::default()
        };
        let d = subtract(&a, &b, &so)?;
        let masked = d.meta().get("masked_pixels").cloned().unwrap_or_default();
        if masked != "0" {
            warnings.push(format!(
                "{masked} pixels with a + b <= 0 masked in pair {}-{}",
                acq.leds[i].name, acq.leds[j].name
            ));
        }
        let (manifest_deg, pair_names) = (
            acq.leds[i].azimuth_deg,
            (acq.leds[i].name.clone(), acq.leds[j].name.clone()),
        );
        let pa = pair_azimuth(&a, &b, &d, manifest_deg, pair_names, &optics, opts, job)?;
        warnings.extend(pa.1);
        diffs.push((pa.0.used_deg, d));
        azimuths.push(pa.0);
    }
    let grid = *diffs[0].1.grid();
    lap("load+subtract", &mut t);
    // Tikhonov and TV: the source on the solve's padded lateral grid, the OTF's lattice
    // (crate::tile::source_grid; a source file is resampled onto it once, a model evaluated
    // on it once); stack2d's 2D OTFs live on the data grid.
    let source_grid = match opts.method {
        Method::Stack2d => grid,
        Method::Tikhonov | Method::Tv => {
            crate::tile::source_grid(&grid, &optics, opts.otf_pad_z, opts.lateral_pad.pad_xy())?
        }
    };
    let (source, source_desc) = acquisition_source(&acq, &source_grid, model, job)?;
    if source_desc == DEFAULT_SOURCE_NOTE {
        warnings.push(format!(
            "{DEFAULT_SOURCE_NOTE}: add source.tif or [source] model to the manifest"
        ));
    }
    let views: Vec<ArrayView3<f32>> = diffs.iter().map(|(_, d)| d.view()).collect();
    // The Δn OTF of opposed pair k, `pad_z` planes and `pad_xy` lateral voxels added,
    // through the cache.
    let pair_otf = |k: usize, pad_z: Option<usize>, pad_xy: Option<usize>| {
        let oopts = OtfOptions {
            target: Target::Dn,
            pad_z,
            pad_xy,
            ..Default::default()
        };
        otf3d_cached(
            &grid,
            &optics,
            &pair(&source, diffs[k].0),
            &oopts,
            opts.cache.as_ref(),
            job,
        )
    };
    let (dn, alpha, iterations) = match opts.method {
        Method::Stack2d => {
            let t2: Vec<Array2<C32>> = diffs
                .iter()
                .map(|(az, _)| otf2d(&grid, &optics, &pair(&source, *az)))
                .collect::<std::result::Result<_, _>>()?;
            lap("otf2d", &mut t);
            let tv2: Vec<_> = t2.iter().map(|a| a.view()).collect();
            let dz = match opts.dz_slice_um {
                Some(d) => d,
                None => {
                    // seed Eq. 3's Δz calibrated from the 3D OTF (see effective_slice_um)
                    let t3 = (0..diffs.len())
                        .map(|k| pair_otf(k, Some(0), None))
                        .collect::<std::result::Result<Vec<_>, _>>()?;
                    let v: Vec<_> = t3.iter().map(|o| o.data.view()).collect();
                    let l = crate::stack2d::effective_slice_um(&v, grid.voxel_um()[0])?;
                    tracing::info!(slice_um = l, "stack2d: slice thickness from the 3D OTF");
                    l
                }
            };
            let (x, c) = stack2d(&views, &tv2, opts.alpha, optics.k0(), dz, job)?;
            (x, (c.alpha, c.alpha_rel), 0)
        }
        Method::Tikhonov | Method::Tv => {
            // one full OTF in memory at a time: each is halved into the plan, then dropped
            let plan = TikhonovPlan::from_fn(diffs.len(), grid.shape(), opts.pad, |k| {
                Ok(ndarray::CowArray::from(
                    pair_otf(k, opts.otf_pad_z, opts.lateral_pad.pad_xy())?.data,
                ))
            })?;
            lap("otf3d", &mut t);
            if opts.method == Method::Tikhonov {
                let (x, c) = plan.solve(&views, opts.alpha, job)?;
                (x, (c.alpha, c.alpha_rel), 0)
            } else {
                let to = TvOptions {
                    voxel_um: grid.voxel_um(),
                    warm_alpha: opts.alpha,
                    constraint: Constraint::NonNegative,
                    ..opts.tv.clone()
                };
                let r = tv(&plan, &views, &to, job)?;
                // Stopping at the iteration cap is the normal case with the default cap
                // (metrics settle well before the relative change reaches tol); only a
                // change still above 10·tol at the cap is worth a warning.
                let last = r.rel_change.last().copied().unwrap_or(0.0);
                if !r.converged && last > 10.0 * to.tol {
                    warnings.push(format!(
                        "TV stopped at max_iter = {} with relative change {last:.1e} (> 10 × tol = {}): raise tv_iter",
                        to.max_iter, to.tol
                    ));
                } else if !r.converged {
                    tracing::info!(
                        max_iter = to.max_iter,
                        rel_change = last,
                        tol = to.tol,
                        "TV stopped at the iteration cap"
                    );
                }
                (
                    r.x,
                    (r.warm_alpha, r.warm_alpha / plan.s_max()),
                    r.iterations,
                )
            }
        }
    };
    lap("deconvolve", &mut t);
    let mut dn = Volume::new(grid, dn)?;
    dn.set_meta("quantity", "dn");
    dn.set_meta("method", format!("{:?}", opts.method).to_lowercase());
    dn.set_meta("alpha", alpha.0.to_string());
    warnings.extend(born_warnings(dn.view(), &grid, &optics));
    let ri = to_ri(&dn, Quantity::Dn, &optics)?;
    Ok(Reconstruction {
        dn,
        ri,
        differences: diffs,
        alpha,
        iterations,
        warnings,
        timings,
        source: source_desc,
        azimuths,
        optics,
    })
}

/// Each opposed pair's azimuth as the manifest gives it (no estimate): what a tiled run,
/// which never holds a pair's whole difference stack, builds its OTFs with.
pub fn manifest_azimuths(acq: &Acquisition) -> Result<Vec<PairAzimuth>> {
    Ok(opposed_pairs(acq)?
        .into_iter()
        .map(|(i, j)| PairAzimuth {
            leds: (acq.leds[i].name.clone(), acq.leds[j].name.clone()),
            manifest_deg: acq.leds[i].azimuth_deg,
            estimate: None,
            used_deg: acq.leds[i].azimuth_deg,
        })
        .collect())
}

/// Each pair's manifest, estimated and used azimuth as the provenance records them.
pub(crate) fn azimuths_json(azimuths: &[PairAzimuth]) -> serde_json::Value {
    serde_json::json!(azimuths
        .iter()
        .map(|p| serde_json::json!({
            "leds": [p.leds.0, p.leds.1],
            "manifest_deg": p.manifest_deg,
            "estimate_deg": p.estimate.as_ref().map(|e| e.azimuth_deg),
            "sigma_deg": p.estimate.as_ref().map(|e| e.sigma_deg),
            "used_deg": p.used_deg,
        }))
        .collect::<Vec<_>>())
}

/// Planes the manifest-azimuth check ([`AzimuthSource::Manifest`]) estimates from at most:
/// every k-th plane of a deeper stack (k the smallest that keeps them within this). The
/// check only warns past [`crate::azimuth::AZIMUTH_WARN_DEG`], far above the estimate's
/// standard error on this many planes; `--azimuth estimate` uses every plane.
pub const AZIMUTH_CHECK_PLANES: usize = 64;

/// Estimates one pair's azimuth, compares it with the manifest's and picks the one
/// `opts.azimuth` asks for; returns it with the warnings. A failed estimate is a warning
/// with the manifest's azimuth, or the error itself when the estimate was asked for.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pair_azimuth(
    a: &Volume<f32>,
    b: &Volume<f32>,
    d: &Volume<f32>,
    manifest_deg: f64,
    leds: (String, String),
    optics: &Optics,
    opts: &ReconOptions,
    job: &Job,
) -> Result<(PairAzimuth, Vec<String>)> {
    use crate::azimuth::{estimate_azimuth, pair_sum, wrap_deg, AzimuthOptions, AZIMUTH_WARN_DEG};
    let mut warnings = Vec::new();
    let pair = format!("{}-{}", leds.0, leds.1);
    // Checking the manifest needs no more than AZIMUTH_CHECK_PLANES planes; an estimate that
    // is used takes them all.
    let step = match opts.azimuth {
        AzimuthSource::Estimate => 1,
        AzimuthSource::Manifest => d.shape()[0].div_ceil(AZIMUTH_CHECK_PLANES).max(1),
    };
    let every = |v: &Volume<f32>| -> Result<Volume<f32>> {
        let sub = v
            .view()
            .slice(ndarray::s![step / 2..;step, .., ..])
            .to_owned();
        let g = v.grid();
        let [_, ny, nx] = g.shape();
        let vz = g.voxel_um();
        let grid = Grid::new(
            [sub.shape()[0], ny, nx],
            [vz[0] * step as f64, vz[1], vz[2]],
        )?;
        Ok(Volume::new(grid, sub)?)
    };
    let sub;
    let (a, b, d) = if step == 1 {
        (a, b, d)
    } else {
        sub = (every(a)?, every(b)?, every(d)?);
        (&sub.0, &sub.1, &sub.2)
    };
    let est = pair_sum(a, b)
        .and_then(|s| estimate_azimuth(d, Some(&s), &AzimuthOptions::for_optics(optics), job));
    let est = match est {
        Ok(e) => Some(e),
        Err(e) if e.is_cancelled() || opts.azimuth == AzimuthSource::Estimate => return Err(e),
        Err(e) => {
            warnings.push(format!(
                "pair {pair}: no azimuth estimate ({e}); using the manifest's"
            ));
            None
        }
    };
    if let Some(e) = &est {
        let diff = wrap_deg(e.azimuth_deg - manifest_deg);
        tracing::info!(pair = %pair, manifest_deg, estimate_deg = e.azimuth_deg, sigma_deg = e.sigma_deg, "pair azimuth");
        if diff.abs() > AZIMUTH_WARN_DEG {
            let w = format!(
                "pair {pair}: manifest azimuth {manifest_deg:.1}° differs from the estimate {:.1}° ± {:.1}° by {diff:+.1}° (> {AZIMUTH_WARN_DEG}°){}",
                e.azimuth_deg,
                e.sigma_deg,
                if opts.azimuth == AzimuthSource::Estimate { "; using the estimate" } else { "; --azimuth estimate would use it" }
            );
            tracing::warn!("{w}");
            warnings.push(w);
        }
    }
    let used_deg = match (&est, opts.azimuth) {
        (Some(e), AzimuthSource::Estimate) => e.azimuth_deg,
        _ => manifest_deg,
    };
    Ok((
        PairAzimuth {
            leds,
            manifest_deg,
            estimate: est,
            used_deg,
        },
        warnings,
    ))
}

/// The voxel `[z, y, x]` of largest |x| (the first in memory order on ties): where
/// [`write_outputs`]' line profiles pass when no point is given.
pub fn largest_abs_voxel(x: ArrayView3<f32>) -> [usize; 3] {
    let (mut best, mut at) = (-1f32, [0usize; 3]);
    for ((iz, iy, ix), v) in x.indexed_iter() {
        if v.abs() > best {
            (best, at) = (v.abs(), [iz, iy, ix]);
        }
    }
    at
}

/// Writes `dn.tif`, `ri.tif`, previews (`*_ortho.png`, `dn_mip.png`, `dn_fourier.png`),
/// `entropy.csv`, Δn line profiles along x and z (`profile_x.csv/.png`, `profile_z.csv/.png`)
/// through `profile_at_um` (`[z, y, x]` µm; `None` = the voxel of largest |Δn|) and
/// `provenance.json` (parameters, input hashes, timings, thread count, the profile point)
/// into `out`. Returns the files written.
pub fn write_outputs(
    rec: &Reconstruction,
    acq_dir: &Path,
    out: &Path,
    params: serde_json::Value,
    profile_at_um: Option<[f64; 3]>,
) -> Result<Vec<PathBuf>> {
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e| {
            ReconError::Core(qobm_core::CoreError::Io {
                path: p.clone(),
                source: e,
            })
        }
    };
    // the profile point first: a bad one fails before anything is written
    let at = match profile_at_um {
        Some(p) => p,
        None => rec.dn.grid().voxel_um_at(largest_abs_voxel(rec.dn.view())),
    };
    let lp = crate::metrics::line_profiles(rec.dn.view(), rec.dn.grid(), at)?;
    let lp_um = rec.dn.grid().voxel_um_at(lp.voxel);
    std::fs::create_dir_all(out).map_err(io(out))?;
    let mut files = Vec::new();
    let mut w = |name: &str| {
        let p = out.join(name);
        files.push(p.clone());
        p
    };
    qobm_core::tiff::write_f32(&w("dn.tif"), &rec.dn)?;
    qobm_core::tiff::write_f32(&w("ri.tif"), &rec.ri)?;
    qobm_core::preview::orthoslices(&rec.dn, &w("dn_ortho.png"))?;
    qobm_core::preview::depth_mip(&rec.dn, &w("dn_mip.png"))?;
    qobm_core::preview::fourier_views(&rec.dn, &w("dn_fourier.png"))?;
    if let Some((_, d)) = rec.differences.first() {
        let dpc = qobm_core::preview::FigureOptions::labelled("(a − b)/(a + b)");
        qobm_core::preview::orthoslices_figure(d, &w("dpc_ortho.png"), &dpc)?;
    }
    let ent = entropy_per_plane(rec.dn.view(), 256);
    let z = rec.dn.grid().coords_um(0);
    write_csv(&w("entropy.csv"), &["z_um", "entropy_bits"], &[&z, &ent])?;
    let axes = ("z (µm)", "entropy (bits)");
    qobm_core::preview::line_plot_labelled(&z, &[("", &ent)], axes, &w("entropy.png"))?;
    let profile_files = crate::metrics::write_profiles(&out.join("profile"), &[("dn", &lp)])?;
    files.extend(profile_files);
    // One provenance format (crate::provenance), written last.
    let mut prov = Provenance::new(env!("CARGO_PKG_VERSION"), "unknown");
    prov.tool = "qobm reconstruct".into();
    match params {
        serde_json::Value::Object(m) => prov.parameters.extend(m),
        serde_json::Value::Null => {}
        v => prov.param("parameters", v),
    }
    if let Ok(rd) = std::fs::read_dir(acq_dir) {
        let mut names: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        names.sort();
        for p in names {
            prov.input_file(&p).map_err(io(&p))?;
        }
    }
    for f in &files {
        prov.output_file(f).map_err(io(f))?;
    }
    for (step, seconds) in &rec.timings {
        prov.timing(step.clone(), *seconds);
    }
    prov.extra("acquisition", acq_dir.display().to_string().into());
    prov.extra("alpha", rec.alpha.0.into());
    prov.extra("alpha_rel", rec.alpha.1.into());
    prov.extra("tv_iterations", rec.iterations.into());
    prov.extra("source", rec.source.clone().into());
    prov.extra(
        "optics",
        serde_json::json!({"wavelength_um": rec.optics.wavelength_um(), "n0": rec.optics.n0(), "na": rec.optics.na()}),
    );
    prov.extra(
        "grid",
        serde_json::json!({"shape_zyx": rec.dn.shape(), "voxel_um_zyx": rec.dn.grid().voxel_um()}),
    );
    prov.extra("warnings", serde_json::json!(rec.warnings));
    prov.extra("azimuths", azimuths_json(&rec.azimuths));
    prov.extra(
        "profiles",
        serde_json::json!({
            "through_voxel_zyx": lp.voxel,
            "through_um_zyx": lp_um,
            "chosen": if profile_at_um.is_some() { "given" } else { "largest |dn|" },
        }),
    );
    let pp = out.join("provenance.json");
    prov.write(&pp)?;
    files.push(pp);
    Ok(files)
}
