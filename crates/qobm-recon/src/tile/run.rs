//! The tiled solve: stacks read region by region, opposed pairs subtracted per tile, one
//! solver plan (OTFs on the tile grid, for Tikhonov the field's folded onto it) for every
//! tile, α chosen once on the central region (and for TV one iteration count, the central
//! tile's at the options' tolerance), each tile's core written to the `dn` and `ri` sinks.
//! A Tikhonov field whose band-limited whole-field solve ([`BandedPlan`]) fits the budget
//! is solved that way instead, and written in blocks through the same sinks.
//!
//! [`Tiled::prepare`] plans the tiling (PSF radius, memory budget) and builds the OTFs;
//! the caller then opens its sinks with the core pitch as block pitch
//! ([`TileLayout::core`], `SinkSpec::chunk_yx`) and calls [`Tiled::run`].

use std::ops::Range;
use std::time::Instant;

use ndarray::{s, Array2, Array3, ArrayView3};

use super::stats::StreamStats;
use super::{plan_tiling, SeamMeter, Tile, TileLayout, TilingPlan};
use crate::banded::BandedPlan;
use crate::pipeline::{
    acquisition_source, manifest_azimuths, opposed_pairs, pair_azimuth, Method, ModelSource,
    PairAzimuth, ReconOptions,
};
use crate::tikhonov::{Alpha, SpectraBuffers, TikhonovPlan};
use crate::tv::{tv, Constraint, TvOptions};
use crate::{born_warnings, stack2d, subtract, ReconError, Result, SubtractOptions};
use qobm_core::acquisition::Acquisition;
use qobm_core::blocks::{create_sink, BlockSink, MemSink, OutputFormat, SinkSpec};
use qobm_core::progress::Job;
use qobm_core::tiff::StackReader;
use qobm_core::{Grid, Optics, Volume, C32};
use qobm_optics::{
    otf2d, otf3d_cached, otf3d_folded, otf3d_half_cached, otf3d_support, pair, OtfOptions, Source,
    Target,
};

/// Largest side (voxels) of the previews [`reconstruct_to_dir`] streams.
const PREVIEW_SIDE: usize = 1024;

/// What the caller asks of the tiling.
#[derive(Debug, Clone, PartialEq)]
pub struct TileRequest {
    /// Memory budget (bytes) the predicted peak must fit.
    pub budget: u64,
    /// Bytes held beside every tile's solve for the whole run ([`reconstruct_to_dir`] adds
    /// the streamed previews' accumulator, [`super::stats::StreamStats::held_bytes`]): a
    /// tiled or band-limited solve is planned in `budget − held_bytes − process_bytes`
    /// ([`TileRequest::solve_budget`]). The untiled pipeline does not hold them.
    pub held_bytes: u64,
    /// What the process holds of its own beside any solve, tiled or not
    /// ([`super::process_held_bytes`], measured by [`reconstruct_to_dir`]): every plan, the
    /// untiled decision included, is made in the budget less these.
    pub process_bytes: u64,
    /// Force this core size `[y, x]` (voxels, multiples of [`super::CORE_ALIGN`]).
    pub core: Option<[usize; 2]>,
    /// Force this overlap (voxels per side) instead of the PSF's.
    pub overlap: Option<usize>,
    /// Skip tiles both sinks report as written and verified.
    pub resume: bool,
    /// Relative truncation error the overlap is sized for ([`super::DEFAULT_TOLERANCE`]).
    pub tolerance: f64,
    /// Largest side (voxels) of the central region α and the overlap are measured on
    /// ([`PROBE_MAX`] by default).
    pub probe_max: usize,
}

impl TileRequest {
    /// A request with `budget` bytes, nothing forced, the default tolerance.
    pub fn with_budget(budget: u64) -> TileRequest {
        TileRequest {
            budget,
            held_bytes: 0,
            process_bytes: 0,
            core: None,
            overlap: None,
            resume: false,
            tolerance: super::DEFAULT_TOLERANCE,
            probe_max: PROBE_MAX,
        }
    }

    /// The budget a tiled or band-limited solve is planned in: `budget` less `held_bytes`
    /// and `process_bytes`.
    pub fn solve_budget(&self) -> u64 {
        self.budget
            .saturating_sub(self.held_bytes)
            .saturating_sub(self.process_bytes)
    }

    /// Everything held beside a tile's solve: `held_bytes` and `process_bytes`.
    pub fn beside_bytes(&self) -> u64 {
        self.held_bytes + self.process_bytes
    }
}

/// The solver built once for every tile.
enum Solver {
    Plan(TikhonovPlan),
    /// Tikhonov on the whole field's lateral band ([`BandedPlan`]): no tiles are solved,
    /// the layout's tiles are only the blocks the sinks are written in.
    Banded(BandedPlan),
    Stack2d {
        otf: Vec<Array2<C32>>,
        slice_um: f64,
    },
}

/// A planned tiled reconstruction with its OTFs built.
pub struct Tiled<'a> {
    acq: &'a Acquisition,
    opts: &'a ReconOptions,
    plan: TilingPlan,
    pairs: Vec<(usize, usize)>,
    readers: Vec<StackReader>,
    solver: Solver,
    field: Grid,
    source: String,
    resume: bool,
    alpha: (f64, f64),
    otf_seconds: f64,
    radii: (f64, f64),
    /// Each pair's manifest, estimated (on the probe region) and used azimuth.
    azimuths: Vec<PairAzimuth>,
    /// Warnings of the azimuth estimates.
    az_warnings: Vec<String>,
    /// Whether the tiles' OTFs are the field's folded onto the tile grid.
    folded: bool,
    /// The lateral period `[py, px]` tiles read the field with ([`super::read_runs`]): the
    /// untiled solve's padded grid for Tikhonov and TV (whose FFTs make the field periodic
    /// with it, so tiles solve the same problem up to the field's edges); `None` for stack2d
    /// (zeros outside the field).
    period: Option<[usize; 2]>,
    /// TV's overlap checks, one per overlap tried: (overlap, the checked tile's RMS
    /// difference from the solve with twice that overlap, relative; [`Tiled::tv_overlap_check`]).
    tv_checks: Vec<(usize, f64)>,
    /// TV's iteration count for every tile: the central tile's at the options' tolerance
    /// (`None` while it is not known, and with tolerance 0: every tile runs the cap).
    tv_iterations: Option<usize>,
    /// [`TileRequest::beside_bytes`] and [`TileRequest::budget`] of the request planned for.
    held_bytes: u64,
    budget: u64,
}

/// A TV solve of the region two overlaps around one tile's core, the reference that tile is
/// checked against ([`Tiled::prepare`]).
struct TvReference {
    /// Field voxel `[y, x]` of the region's voxel `[0, 0]` (negative past the field's start).
    origin: [i64; 2],
    /// The core (origin, shape; field voxels) of the tile checked.
    core: ([usize; 2], [usize; 2]),
    /// The region's TV solution (`[nz, ry, rx]`).
    x: Array3<f32>,
}

impl std::fmt::Debug for Tiled<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tiled").field("plan", &self.plan).finish()
    }
}

/// The outcome of [`Tiled::run`].
#[derive(Debug, Clone)]
pub struct TiledResult {
    /// α used on every tile (|T|² units) and α / max Σ|T|² of the probe's plan.
    pub alpha: (f64, f64),
    /// Most TV iterations of any tile (0 for direct methods).
    pub iterations: usize,
    /// Warnings (beyond-first-Born, masked pixels, ...).
    pub warnings: Vec<String>,
    /// Seconds by stage: `otf`, `read` (read + subtract), `solve`, `write` (ri, sinks, stats).
    pub timings: Vec<(String, f64)>,
    /// Where the source came from.
    pub source: String,
    /// Tiles solved and written.
    pub tiles_written: usize,
    /// Tiles skipped because the sinks had them (`resume`).
    pub tiles_skipped: usize,
    /// The seam metric ([`super::SeamMeter`]) over the borders between tiles written in this
    /// run, pooled and per plane ([`super::SeamReport`]); `None` when there is no such border.
    pub seams: Option<super::SeamReport>,
    /// Whether the field was solved whole on the OTF's lateral band ([`BandedPlan`]); its
    /// "tiles" are then only the blocks written.
    pub banded: bool,
}

impl TiledResult {
    /// The pooled seam ratio ([`super::SeamMeter::ratio`]); `None` without borders.
    pub fn seam_ratio(&self) -> Option<f64> {
        self.seams.as_ref().map(|r| r.ratio)
    }
}

/// [`plan_tiling`] of a `shape` field of `acq` solved by `opts` within `req`'s budget.
fn plan_of(
    acq: &Acquisition,
    opts: &ReconOptions,
    req: &TileRequest,
    shape: [usize; 3],
    core: Option<[usize; 2]>,
    overlap: usize,
    radius: f64,
) -> Result<TilingPlan> {
    plan_tiling(
        shape,
        acq.voxel_um,
        &acq.optics,
        opts.method,
        opts.otf_pad_z,
        req.solve_budget(),
        core,
        overlap,
        radius,
    )
    .map_err(|e| match e {
        // the budget the user gave, and what of it was left for the solve
        ReconError::InvalidParameter {
            field: "max_memory",
            reason,
            ..
        } if req.beside_bytes() > 0 => ReconError::invalid(
            "max_memory",
            req.budget,
            format!(
                "{} bytes are held beside every solve ({} of them the process's own), leaving {} bytes for it: {reason}",
                req.beside_bytes(),
                req.process_bytes,
                req.solve_budget()
            ),
        ),
        e => e,
    })
}

/// The sources built so far in one tiled run, by the grid they were built on: a Monte Carlo
/// model is evaluated once per grid.
type SourceMemo = Vec<(Grid, Source, String)>;

/// The source for a solve of `tile` padded laterally by `pad_xy` voxels (`None`: the PSF's
/// padding): Tikhonov and TV sample it on the solve's padded lateral grid
/// ([`super::source_grid`], the OTF's lattice, as the untiled pipeline does), stack2d on
/// `tile` itself ([`acquisition_source`]: a `source.tif` is resampled onto that grid once,
/// a model evaluated on it). Reuses a source of `memo` built on the same grid.
fn tile_source(
    acq: &Acquisition,
    opts: &ReconOptions,
    tile: &Grid,
    pad_xy: Option<usize>,
    memo: &mut SourceMemo,
    model: Option<ModelSource<'_>>,
    job: &Job,
) -> Result<(Source, String)> {
    let g = match opts.method {
        Method::Stack2d => *tile,
        Method::Tikhonov | Method::Tv => {
            super::source_grid(tile, &acq.optics, opts.otf_pad_z, pad_xy)?
        }
    };
    if let Some((_, s, d)) = memo.iter().find(|m| m.0 == g) {
        return Ok((s.clone(), d.clone()));
    }
    let (s, d) = acquisition_source(acq, &g, model, job)?;
    memo.push((g, s.clone(), d.clone()));
    Ok((s, d))
}

/// The Δn OTF of the opposed pair at azimuth `az` on `grid`, through the cache: the full
/// OTF, or (`half`) only its half spectrum as [`otf3d_half_cached`] builds it (the full OTF
/// never exists when its entry is over the cache's size limit). Returns the half spectrum
/// or the full data, and the padded shape.
#[allow(clippy::too_many_arguments)]
fn pair_otf(
    grid: &Grid,
    optics: &Optics,
    source: &Source,
    az: f64,
    pad_z: Option<usize>,
    pad_xy: Option<usize>,
    half: bool,
    opts: &ReconOptions,
    job: &Job,
) -> Result<(Array3<C32>, [usize; 3])> {
    let o = OtfOptions {
        target: Target::Dn,
        pad_z,
        pad_xy,
        ..Default::default()
    };
    let (il, cache) = (pair(source, az), opts.cache.as_ref());
    Ok(if half {
        let h = otf3d_half_cached(grid, optics, &il, &o, cache, job)?;
        (h.data, h.pad)
    } else {
        let t = otf3d_cached(grid, optics, &il, &o, cache, job)?;
        (t.data, t.pad)
    })
}

/// The factor by which TV's overlap check ([`Tiled::prepare`]) must be below the
/// tolerance: it measures one tile, and the tiles of one field differ from their
/// twice-overlap solve by different amounts (on the multi-slice 8 × 384² scene the four
/// tiles' cores by 4.4e-4 to 7.6e-4, a factor 1.7: BENCHMARKS session 11).
pub const TV_CHECK_MARGIN: f64 = 2.0;

/// The most overlaps TV's overlap check tries ([`Tiled::prepare`]): the rule's, then each
/// half as large again.
const TV_OVERLAP_STEPS: usize = 4;

/// Largest share of a tile's predicted peak the folded tile OTFs' transient may take
/// ([`fold_transient_bytes`]); past it, tiles build their OTFs on their own lattice.
pub const FOLD_SHARE: f64 = 0.5;

/// The transient (bytes) of folding the field's OTFs onto a tile grid ([`otf3d_folded`]),
/// which scales with the field's padded lateral area, not the tile's: per rayon thread the
/// five box buffers of the field lattice's correlation (4·NA/λ0 wide) and two field planes.
pub fn fold_transient_bytes(field: &Grid, optics: &Optics, opts: &ReconOptions) -> u64 {
    let [_, py, px] = qobm_optics::padded_shape(field, optics, &field_otf_options(opts));
    let v = field.voxel_um();
    let fc = optics.na() / optics.wavelength_um();
    let side = |n: usize, d: f64| {
        qobm_core::fft::next_smooth(4 * (fc * n as f64 * d).floor() as usize + 1) as u64
    };
    let per_thread = 8 * (5 * side(py, v[1]) * side(px, v[2]) + 2 * (py * px) as u64);
    per_thread * rayon::current_num_threads().max(1) as u64
}

/// The Δn OTF options of the untiled solve of the field (`opts`' z padding and lateral
/// padding): what the band-limited solve and the tiles' folded OTFs are built with.
fn field_otf_options(opts: &ReconOptions) -> OtfOptions {
    OtfOptions {
        target: Target::Dn,
        pad_z: opts.otf_pad_z,
        pad_xy: opts.lateral_pad.pad_xy(),
        ..Default::default()
    }
}

/// The error of the solving side when the writer thread stopped first (its own error is
/// the cause, reported instead).
fn writer_stopped() -> ReconError {
    ReconError::invalid(
        "tile writer",
        "stopped",
        "the writer stopped before the last block",
    )
}

/// Largest side (voxels) of the central probe region α and the overlap are measured on.
pub const PROBE_MAX: usize = 1024;

/// Logs (tracing, info) the seconds one sub-stage of the "otf" stage took since `t`, and
/// returns them.
fn stage_done(stage: &str, t: Instant) -> f64 {
    let seconds = t.elapsed().as_secs_f64();
    tracing::info!(stage, seconds, "tiled otf stage: sub-stage done");
    seconds
}

impl<'a> Tiled<'a> {
    /// Plans the tiling of the acquisition `acq` for `opts` and `req`. Returns `None` when the
    /// untiled solve fits the budget and no core is forced (the caller runs the untiled
    /// pipeline); otherwise opens the stacks, builds the source and the solver plan on the
    /// tile grid, and logs the tiling (tile shape, overlap, count, expected peak).
    pub fn prepare(
        acq: &'a Acquisition,
        opts: &'a ReconOptions,
        req: &TileRequest,
        model: Option<ModelSource<'_>>,
        job: &Job,
    ) -> Result<Option<Tiled<'a>>> {
        let pairs = opposed_pairs(acq)?;
        let mut readers = Vec::with_capacity(acq.leds.len());
        for i in 0..acq.leds.len() {
            let p = acq
                .led_path(i)
                .ok_or_else(|| ReconError::invalid("led", i, "no stack"))?;
            readers.push(StackReader::open(&p)?);
        }
        let shape = readers[pairs[0].0].header().shape;
        for (i, r) in readers.iter().enumerate() {
            if r.header().shape != shape {
                return Err(ReconError::ShapeMismatch {
                    context: format!("tiled reconstruction: stack of LED {}", acq.leds[i].name),
                    expected: shape.to_vec(),
                    got: r.header().shape.to_vec(),
                });
            }
        }
        let field = Grid::new(shape, acq.voxel_um)?;
        let plan_for =
            |core, overlap, radius| plan_of(acq, opts, req, shape, core, overlap, radius);
        // the untiled pipeline holds no streamed previews: its decision takes the budget less
        // the process's own bytes only
        let whole = TileRequest {
            held_bytes: 0,
            ..req.clone()
        };
        let untiled = plan_of(acq, opts, &whole, shape, None, 0, 0.0)?;
        if req.core.is_none() && !untiled.layout.is_tiled() {
            return Ok(None);
        }
        let banded =
            (opts.method == Method::Tikhonov && req.core.is_none() && req.overlap.is_none())
                .then(|| banded_plan_of(acq, opts, req, shape, pairs.len()))
                .transpose()?
                .flatten();
        let t0 = Instant::now();
        let mut me = Tiled {
            acq,
            opts,
            plan: untiled,
            pairs,
            readers,
            solver: Solver::Stack2d {
                otf: Vec::new(),
                slice_um: 1.0,
            },
            field,
            source: String::new(),
            resume: req.resume,
            alpha: (0.0, 0.0),
            otf_seconds: 0.0,
            radii: (0.0, 0.0),
            azimuths: manifest_azimuths(acq)?,
            az_warnings: Vec::new(),
            folded: false,
            period: match opts.method {
                Method::Tikhonov | Method::Tv => {
                    let p =
                        qobm_optics::padded_shape(&field, &acq.optics, &field_otf_options(opts));
                    Some([p[1], p[2]])
                }
                Method::Stack2d => None,
            },
            tv_checks: Vec::new(),
            tv_iterations: None,
            held_bytes: req.beside_bytes(),
            budget: req.budget,
        };
        let mut sources = SourceMemo::new();
        if let Some(plan) = banded {
            me.prepare_banded(plan, req, &mut sources, model, job)?;
            me.otf_seconds = stage_done("otf (total)", t0);
            return Ok(Some(me));
        }
        let (alpha, radius, probe) = me.probe(req, &mut sources, model, job)?;
        let mut overlap = req.overlap.unwrap_or(radius.ceil() as usize);
        // TV with the overlap from the rule: grown while the tile checked differs from the
        // solve with twice its overlap by more than the tolerance over TV_CHECK_MARGIN (TV
        // reaches farther than its warm start on some data), within the budget, the fold of
        // the field's OTFs and TV_OVERLAP_STEPS
        let grow = opts.method == Method::Tv && req.overlap.is_none();
        let cap = if grow { me.overlap_cap(req) } else { 0 };
        loop {
            let plan = plan_for(req.core, overlap, radius)?;
            if !plan.layout.is_tiled() {
                return Ok(None);
            }
            let Some(err) =
                me.prepare_layout(plan, req, alpha, radius, probe, &mut sources, model, job)?
            else {
                break;
            };
            me.tv_checks.push((overlap, err));
            if err <= req.tolerance / TV_CHECK_MARGIN {
                tracing::info!(
                    overlap,
                    tile_vs_twice_overlap = err,
                    "tiling: a TV tile against the solve of the region around it with twice its overlap"
                );
                break;
            }
            // (TV tiles read the field periodically: a wider overlap always reads more of it,
            // even past the field's size)
            let next = (3 * overlap).div_ceil(2);
            let folds = next <= cap && me.fold_reaches(&plan_for(req.core, next, radius)?)?;
            if !folds || me.tv_checks.len() >= TV_OVERLAP_STEPS {
                tracing::warn!(
                    overlap,
                    tile_vs_twice_overlap = err,
                    tolerance = req.tolerance,
                    margin = TV_CHECK_MARGIN,
                    budget_cap = cap,
                    next_overlap_folds = folds,
                    "tiling: a TV tile differs from the solve of the region around it with twice its overlap by more than the tolerance, and the overlap cannot grow further here (the budget, the fold of the field's OTFs or the number of steps); tiles may differ from an untiled solve by about this much, some tiles by up to the margin more"
                );
                break;
            }
            tracing::info!(
                overlap,
                tile_vs_twice_overlap = err,
                next_overlap = next,
                "tiling: a TV tile differs from the solve with twice its overlap by more than the tolerance over the margin; the overlap grows by half"
            );
            overlap = next;
        }
        me.common_tv_iterations(job)?;
        me.otf_seconds = stage_done("otf (total)", t0);
        Ok(Some(me))
    }

    /// Builds the solver of `plan`'s tiles (the field's OTFs folded onto the tile grid when
    /// that fits, else the tile's own) and makes `plan` the run's. For TV with the overlap
    /// from the rule and folded OTFs, also returns the overlap check: the tile nearest the
    /// field's centre against a TV solve of the region two overlaps around its core with the
    /// same forward model (solved before the tile solver exists, so the two peaks do not
    /// add); `None` otherwise or when that solve does not fit the budget.
    #[allow(clippy::too_many_arguments)]
    fn prepare_layout(
        &mut self,
        plan: TilingPlan,
        req: &TileRequest,
        alpha: (f64, f64),
        radius: f64,
        probe: [usize; 3],
        sources: &mut SourceMemo,
        model: Option<ModelSource<'_>>,
        job: &Job,
    ) -> Result<Option<f64>> {
        let (acq, opts) = (self.acq, self.opts);
        // the check below solves its tile at the options' tolerance and sets the count
        self.tv_iterations = None;
        let l = &plan.layout;
        let ov = l.overlap()[0].max(l.overlap()[1]);
        let pad_xy = super::tile_pad_xy(
            l.tile_shape(),
            acq.voxel_um,
            &acq.optics,
            opts.otf_pad_z,
            ov,
        )?;
        tracing::info!(
            tile_shape = ?l.tile_shape(),
            core = ?l.core(),
            overlap = ?l.overlap(),
            tiles = l.count(),
            kernel_radius_px = radius,
            probe = ?probe,
            alpha = alpha.0,
            alpha_rel = alpha.1,
            pad_xy,
            expected_peak_bytes = plan.tile_bytes + req.beside_bytes(),
            held_bytes = req.beside_bytes(),
            untiled_peak_bytes = plan.untiled_bytes,
            budget_bytes = req.budget,
            "tiled reconstruction (expected peak: a tile's solve and the bytes held beside it)"
        );
        let tg = Grid::new(l.tile_shape(), acq.voxel_um)?;
        // the previous layout's solver, if any, goes before this one's is built
        self.solver = Solver::Stack2d {
            otf: Vec::new(),
            slice_um: 1.0,
        };
        let t = Instant::now();
        // Padding by the overlap keeps a tile's own wrap-around (its far edge's data, through
        // the periodic grid) at least two overlaps from its core; stack2d keeps its 2D plan's.
        let solve3d = matches!(opts.method, Method::Tikhonov | Method::Tv);
        let pad = solve3d.then_some(pad_xy);
        let fold_bytes = fold_transient_bytes(&self.field, &acq.optics, opts);
        let fold = solve3d
            && self.fold_reaches(&plan)?
            && fold_bytes as f64 <= FOLD_SHARE * plan.tile_bytes as f64
            && plan.tile_bytes + fold_bytes <= req.solve_budget();
        if solve3d {
            tracing::info!(
                fold,
                fold_transient_bytes = fold_bytes,
                tile_bytes = plan.tile_bytes,
                "tiled solve: tile OTFs folded from the field's (one PSF with the untiled solve) when that transient is within {:.0} % of a tile's peak and the budget, else on the tile's own lattice",
                100.0 * FOLD_SHARE
            );
        }
        let reference = if fold && opts.method == Method::Tv && req.overlap.is_none() {
            self.tv_reference(&plan, req, alpha, sources, model, job)?
        } else {
            None
        };
        let (solver, source) = if fold {
            // The field's OTFs (source on the untiled solve's padded grid) folded onto the
            // tile's padded grid: tiles and the untiled solve share one PSF.
            let fp = opts.lateral_pad.pad_xy();
            let (src, source) = tile_source(acq, opts, &self.field, fp, sources, model, job)?;
            stage_done("field source", t);
            (self.folded_solver(&tg, pad_xy, &src, job)?, source)
        } else {
            let (src, source) = tile_source(acq, opts, &tg, pad, sources, model, job)?;
            stage_done("tile source", t);
            (self.build_solver(&tg, &src, pad, "tile", job)?, source)
        };
        self.plan = plan;
        self.solver = solver;
        self.source = source;
        self.alpha = alpha;
        self.folded = fold;
        let Some(r) = &reference else {
            return Ok(None);
        };
        let t = Instant::now();
        let err = self.tv_tile_error(r, job)?;
        stage_done("tv overlap check", t);
        Ok(err)
    }

    /// Whether the field's OTFs fold onto the padded grid of `plan`'s tiles:
    /// [`otf3d_folded`] carries them to at most twice the field's padded lateral grid.
    fn fold_reaches(&self, plan: &TilingPlan) -> Result<bool> {
        let (acq, opts) = (self.acq, self.opts);
        let l = &plan.layout;
        let ov = l.overlap()[0].max(l.overlap()[1]);
        let shape = l.tile_shape();
        let pad_xy = super::tile_pad_xy(shape, acq.voxel_um, &acq.optics, opts.otf_pad_z, ov)?;
        let tile = Grid::new(shape, acq.voxel_um)?;
        let t = self.tile_padded(&tile, pad_xy);
        let f = qobm_optics::padded_shape(&self.field, &acq.optics, &field_otf_options(opts));
        Ok(t[1] <= 2 * f[1] && t[2] <= 2 * f[2])
    }

    /// The padded shape of a solve of `tile` padded laterally by `pad_xy` (the z padding of
    /// the run's options): the grid the tiles' folded OTFs are carried to.
    fn tile_padded(&self, tile: &Grid, pad_xy: usize) -> [usize; 3] {
        qobm_optics::padded_shape(
            tile,
            &self.acq.optics,
            &OtfOptions {
                pad_z: self.opts.otf_pad_z,
                pad_xy: Some(pad_xy),
                ..Default::default()
            },
        )
    }

    /// The whole-field band-limited Tikhonov set-up: each pair's azimuth estimated on the
    /// central region the probe would use (as the tiled path does), the source on the
    /// field's padded lateral grid and the band OTFs on it, exactly the untiled pipeline's.
    /// α is chosen in [`Tiled::run`] from the whole field's spectra.
    fn prepare_banded(
        &mut self,
        plan: TilingPlan,
        req: &TileRequest,
        sources: &mut SourceMemo,
        model: Option<ModelSource<'_>>,
        job: &Job,
    ) -> Result<()> {
        let shape = self.probe_shape(req)?;
        let [_, ny, nx] = self.field.shape();
        let (y0, x0) = ((ny - shape[1]) / 2, (nx - shape[2]) / 2);
        drop(self.estimate_azimuths(y0..y0 + shape[1], x0..x0 + shape[2], job)?);
        let (acq, opts) = (self.acq, self.opts);
        let pad_xy = opts.lateral_pad.pad_xy();
        let t = Instant::now();
        let (src, source) = tile_source(acq, opts, &self.field, pad_xy, sources, model, job)?;
        stage_done("field source", t);
        let t = Instant::now();
        let az: Vec<f64> = self.azimuths.iter().map(|p| p.used_deg).collect();
        let o = field_otf_options(opts);
        let field = self.field;
        let bp = BandedPlan::from_support_fn(az.len(), field.shape(), opts.pad, |k| {
            Ok(otf3d_support(
                &field,
                &acq.optics,
                &pair(&src, az[k]),
                &o,
                job,
            )?)
        })?;
        stage_done("field band OTFs", t);
        tracing::info!(
            blocks = plan.layout.count(),
            block_yx = ?plan.layout.core(),
            padded = ?bp.pad_shape(),
            band_columns = bp.columns(),
            band_fraction = bp.columns() as f64 / (bp.pad_shape()[1] * (bp.pad_shape()[2] / 2 + 1)) as f64,
            expected_peak_bytes = plan.tile_bytes + req.beside_bytes(),
            held_bytes = req.beside_bytes(),
            untiled_peak_bytes = plan.untiled_bytes,
            budget_bytes = req.budget,
            "whole-field Tikhonov on the OTF's lateral band (no tiles: the exact untiled solve)"
        );
        self.plan = plan;
        self.solver = Solver::Banded(bp);
        self.source = source;
        Ok(())
    }

    /// Whether the tiles' OTFs are the whole field's folded onto the tile grid
    /// ([`otf3d_folded`]; Tikhonov when its transient fits, see [`FOLD_SHARE`]) rather
    /// than computed on the tile's own lattice.
    pub fn tile_otfs_folded(&self) -> bool {
        self.folded
    }

    /// Whether the field is solved whole on the OTF's lateral band ([`BandedPlan`]) rather
    /// than in tiles; the layout's tiles are then only the blocks written.
    pub fn is_banded(&self) -> bool {
        matches!(self.solver, Solver::Banded(_))
    }

    /// The shape of the central region the probe measures on: at most
    /// [`TileRequest::probe_max`] a side and what an untiled solve of it fits in the budget.
    fn probe_shape(&self, req: &TileRequest) -> Result<[usize; 3]> {
        let [nz, ny, nx] = self.field.shape();
        let v = self.field.voxel_um();
        let m = super::MemoryModel::of(Method::Tikhonov);
        let mut side = req.probe_max.max(super::CORE_ALIGN);
        let fits = |side: usize| -> Result<bool> {
            let p = [nz, ny.min(side), nx.min(side)];
            Ok(m.bytes(
                p,
                super::solve_shape(p, v, &self.acq.optics, self.opts.otf_pad_z)?,
            ) <= req.solve_budget())
        };
        while side > super::CORE_ALIGN && !fits(side)? {
            side -= super::CORE_ALIGN;
        }
        Ok([nz, ny.min(side), nx.min(side)])
    }

    /// The Tikhonov solver of tiles on `tile` padded laterally by `pad_xy`: each pair's OTF
    /// of the whole field from `src` (on the untiled solve's padded grid) carried to the
    /// tile's padded grid by folding its PSF, one focus plane at a time ([`otf3d_folded`]:
    /// memory of one field plane per thread). A tile then inverts the untiled
    /// solve's forward model: each grid's own OTF is a lattice sum over the pupil whose
    /// values depend on the lattice, and two such estimators differ across the band by more
    /// than the tiles' truncation (BENCHMARKS.md, session 9). Logs the PSF energy folding
    /// leaves ambiguous (outside the tile grid's window).
    fn folded_solver(&self, tile: &Grid, pad_xy: usize, src: &Source, job: &Job) -> Result<Solver> {
        let t0 = Instant::now();
        let (acq, opts) = (self.acq, self.opts);
        let tpad = self.tile_padded(tile, pad_xy);
        let o = field_otf_options(opts);
        let az: Vec<f64> = self.azimuths.iter().map(|p| p.used_deg).collect();
        let mut leak: f64 = 0.0;
        let mut halves = Vec::with_capacity(az.len());
        for &a in &az {
            job.check()?;
            let (h, l) = otf3d_folded(
                &self.field,
                &acq.optics,
                &pair(src, a),
                &o,
                [tpad[1], tpad[2]],
                job,
            )?;
            if h.pad != tpad {
                return Err(ReconError::ShapeMismatch {
                    context: "tiled Tikhonov: the field's OTF folded onto the tile grid".into(),
                    expected: tpad.to_vec(),
                    got: h.pad.to_vec(),
                });
            }
            leak = leak.max(l);
            halves.push(h.data);
        }
        let mut it = halves.into_iter();
        let plan = TikhonovPlan::from_half_fn(az.len(), tile.shape(), tpad, opts.pad, |_| {
            it.next()
                .ok_or_else(|| ReconError::invalid("otfs", 0, "fewer folded OTFs than pairs"))
        })?;
        tracing::info!(
            stage = "tile OTFs (the field's, folded)",
            seconds = t0.elapsed().as_secs_f64(),
            fold_leak = leak,
            "tiled otf stage: sub-stage done"
        );
        Ok(Solver::Plan(plan))
    }

    /// The OTFs of every pair on `grid` from `src`, as the method's solver; `what` names the
    /// grid ("probe", "tile") in the sub-stage timings it logs.
    fn build_solver(
        &self,
        grid: &Grid,
        src: &Source,
        pad_xy: Option<usize>,
        what: &str,
        job: &Job,
    ) -> Result<Solver> {
        let t = Instant::now();
        let mut otf_s = 0.0;
        let (acq, opts, tg, src) = (self.acq, self.opts, grid, src);
        let az: Vec<f64> = self.azimuths.iter().map(|p| p.used_deg).collect();
        let solver = match opts.method {
            Method::Stack2d => {
                let otf = az
                    .iter()
                    .map(|&a| otf2d(tg, &acq.optics, &pair(src, a)))
                    .collect::<std::result::Result<Vec<_>, _>>()?;
                let slice_um = match opts.dz_slice_um {
                    Some(d) => d,
                    None => {
                        let t3 = az
                            .iter()
                            .map(|&a| {
                                pair_otf(tg, &acq.optics, src, a, Some(0), None, false, opts, job)
                            })
                            .collect::<Result<Vec<_>>>()?;
                        let v: Vec<_> = t3.iter().map(|o| o.0.view()).collect();
                        crate::stack2d::effective_slice_um(&v, acq.voxel_um[0])?
                    }
                };
                Solver::Stack2d { otf, slice_um }
            }
            Method::Tikhonov | Method::Tv => Solver::Plan(TikhonovPlan::from_half_fn(
                az.len(),
                tg.shape(),
                qobm_optics::padded_shape(
                    tg,
                    &acq.optics,
                    &OtfOptions {
                        pad_z: opts.otf_pad_z,
                        pad_xy,
                        ..Default::default()
                    },
                ),
                opts.pad,
                |k| {
                    let t0 = Instant::now();
                    let t = pair_otf(
                        tg,
                        &acq.optics,
                        src,
                        az[k],
                        opts.otf_pad_z,
                        pad_xy,
                        true,
                        opts,
                        job,
                    )?;
                    otf_s += t0.elapsed().as_secs_f64();
                    Ok(t.0)
                },
            )?),
        };
        let total = t.elapsed().as_secs_f64();
        tracing::info!(
            stage = format!("{what} OTFs"),
            seconds = otf_s,
            "tiled otf stage: sub-stage done"
        );
        tracing::info!(
            stage = format!("{what} plan (half spectra, sum |T|^2)"),
            seconds = total - otf_s,
            "tiled otf stage: sub-stage done"
        );
        Ok(solver)
    }

    /// The tiling chosen.
    pub fn plan(&self) -> &TilingPlan {
        &self.plan
    }

    /// α every tile is solved with (|T|² units) and α / max Σ|T|² of the probe's plan.
    pub fn alpha(&self) -> (f64, f64) {
        self.alpha
    }

    /// The overlap radii the probe measured (voxels): the L1-tail bound's
    /// ([`super::kernel_tail_radius_px`], the one used) and the energy criterion's
    /// ([`super::kernel_radius_px`], for comparison); zeros when the overlap was forced.
    pub fn overlap_radii(&self) -> (f64, f64) {
        self.radii
    }

    /// The field's grid.
    pub fn grid(&self) -> &Grid {
        &self.field
    }

    /// Reads LED `led`'s region of the tile into `out` (`[nz, rows, cols]`), camera offset
    /// subtracted as [`Acquisition::load_led`] does.
    fn read_region(
        &mut self,
        led: usize,
        rows: &Range<usize>,
        cols: &Range<usize>,
    ) -> Result<Volume<f32>> {
        use rayon::prelude::*;
        let nz = self.field.shape()[0];
        let (nr, nc) = (rows.len(), cols.len());
        let mut v = vec![0f32; nz * nr * nc];
        let r = &self.readers[led];
        // Planes shared among rayon's threads, each with its own reader.
        let per = nz.div_ceil(rayon::current_num_threads().max(1) * 2).max(1);
        v.par_chunks_mut((per * nr * nc).max(1))
            .enumerate()
            .try_for_each(|(c, chunk)| -> Result<()> {
                let mut rd = r.try_clone()?;
                for (dz, plane) in chunk.chunks_exact_mut((nr * nc).max(1)).enumerate() {
                    rd.read_region_into::<f32>(0, c * per + dz, rows.clone(), cols.clone(), plane)?;
                }
                Ok(())
            })?;
        if let Some(off) = self.acq.camera_offset_adu.filter(|&o| o != 0.0) {
            v.iter_mut().for_each(|x| *x -= off as f32);
        }
        let g = Grid::new([nz, nr, nc], self.field.voxel_um())?;
        let mut vol = Volume::from_vec(g, v)?;
        vol.set_meta("file", r.path().display().to_string());
        Ok(vol)
    }

    /// The flat field's region (`[1 or nz, rows, cols]`), if any.
    fn flat_region(&self, rows: &Range<usize>, cols: &Range<usize>) -> Result<Option<Volume<f32>>> {
        let Some(f) = &self.opts.flat else {
            return Ok(None);
        };
        let [fz, fy, fx] = f.shape();
        let [_, ny, nx] = self.field.shape();
        if fy != ny || fx != nx {
            return Err(ReconError::ShapeMismatch {
                context:
                    "tiled reconstruction: flat field (expected [1, ny, nx] or the stacks' shape)"
                        .into(),
                expected: self.field.shape().to_vec(),
                got: f.shape().to_vec(),
            });
        }
        let a = f
            .view()
            .slice(s![.., rows.clone(), cols.clone()])
            .to_owned();
        let g = Grid::new([fz, rows.len(), cols.len()], self.field.voxel_um())?;
        Ok(Some(Volume::new(g, a)?))
    }

    /// The normalised-difference stacks of tile `index` on the tile shape (the field read
    /// with the run's period, [`Tiled::region_differences`]) into `bufs` (one per pair;
    /// arrays of the tile shape are reused, others replaced), and the number of masked
    /// pixels of its read.
    fn tile_differences(&mut self, index: usize, bufs: &mut Vec<Array3<f32>>) -> Result<u64> {
        let l = &self.plan.layout;
        let t = l.tile(index);
        let ts = l.tile_shape();
        self.region_differences(t.tile_origin, ts, bufs)
    }

    /// The normalised-difference stacks of tile `index` as [`Tiled::run`] solves them: one
    /// array of the tile shape per opposed pair (the field read with the run's period, zeros
    /// in its gaps), and the number of masked pixels. Allocates the arrays.
    pub fn differences(&mut self, index: usize) -> Result<(Vec<Array3<f32>>, u64)> {
        let mut d = Vec::new();
        let m = self.tile_differences(index, &mut d)?;
        Ok((d, m))
    }

    /// The normalised differences of every pair on a lateral region of `shape` whose voxel
    /// `[0, 0]` is field voxel `origin`, the field read by [`super::read_runs`] with the run's
    /// period (zero elsewhere), into `out`'s arrays (arrays of another shape are replaced),
    /// and the number of masked pixels. Each pair's planes are read and subtracted straight
    /// into its array ([`Tiled::pair_into`]), one block of field rows × columns at a time.
    fn region_differences(
        &mut self,
        origin: [i64; 2],
        shape: [usize; 3],
        out: &mut Vec<Array3<f32>>,
    ) -> Result<u64> {
        let [_, ny, nx] = self.field.shape();
        let period = |a: usize| self.period.map(|p| p[a]);
        let rows = super::read_runs(origin[0], shape[1], ny, period(0));
        let cols = super::read_runs(origin[1], shape[2], nx, period(1));
        let np = self.pairs.len();
        let dim = (shape[0], shape[1], shape[2]);
        out.truncate(np);
        // one run each way, from the region's first voxel to its last: nothing stays zero
        let whole =
            |runs: &[(Range<usize>, usize)], n: usize| matches!(runs, [(r, 0)] if r.len() == n);
        let covers = whole(&rows, shape[1]) && whole(&cols, shape[2]);
        for a in out.iter_mut() {
            if a.dim() != dim {
                *a = Array3::zeros(dim);
            } else if !covers {
                // the part no field voxel is read into must be zero; the rest is overwritten
                a.fill(0.0);
            }
        }
        while out.len() < np {
            out.push(Array3::zeros(dim));
        }
        let mut masked = 0;
        for (r, ay) in &rows {
            for (c, ax) in &cols {
                let flat = self.flat_region(r, c)?;
                for (k, full) in out.iter_mut().enumerate() {
                    let dst = full.slice_mut(s![.., *ay..ay + r.len(), *ax..ax + c.len()]);
                    masked += self.pair_into(k, 0, r, c, flat.as_ref(), dst)?;
                }
            }
        }
        Ok(masked)
    }

    /// Pair `k`'s normalised difference over field rows × cols of planes `z0..` written into
    /// `dst` (`[planes, rows, cols]`): each plane of both stacks read into a plane buffer, the camera
    /// offset subtracted in f32 (as [`Tiled::read_region`] does), then [`subtract`]'s
    /// per-pixel rule row by row — the same bits as `subtract` on the read regions. The
    /// planes are shared among rayon's threads, each with its own readers
    /// ([`StackReader::try_clone`]). Returns the masked pixels; allocates two planes per
    /// thread.
    fn pair_into(
        &self,
        k: usize,
        z0: usize,
        rows: &Range<usize>,
        cols: &Range<usize>,
        flat: Option<&Volume<f32>>,
        mut dst: ndarray::ArrayViewMut3<f32>,
    ) -> Result<u64> {
        use rayon::prelude::*;
        let (i, j) = self.pairs[k];
        let (nr, nc) = (rows.len(), cols.len());
        let nz = dst.dim().0;
        if nz == 0 || nr == 0 || nc == 0 {
            return Ok(0);
        }
        let off = self.acq.camera_offset_adu.filter(|&o| o != 0.0);
        let kernel = crate::subtract::Kernel::new(&SubtractOptions::default());
        let flat = flat.map(|f| f.view());
        let threads = rayon::current_num_threads().max(1);
        let per = nz.div_ceil(threads * 2).max(1);
        let readers = [&self.readers[i], &self.readers[j]];
        let t0 = Instant::now();
        let read_ns = std::sync::atomic::AtomicU64::new(0);
        use std::sync::atomic::Ordering::Relaxed;
        let masked = dst
            .axis_chunks_iter_mut(ndarray::Axis(0), per)
            .into_par_iter()
            .enumerate()
            .map(|(c, mut chunk)| -> Result<u64> {
                let mut r = [readers[0].try_clone()?, readers[1].try_clone()?];
                let mut planes = [vec![0f32; nr * nc], vec![0f32; nr * nc]];
                let mut row = vec![0f32; nc];
                let mut masked = 0u64;
                for (dz, mut out) in chunk.outer_iter_mut().enumerate() {
                    let z = z0 + c * per + dz;
                    let t = Instant::now();
                    for (rd, plane) in r.iter_mut().zip(planes.iter_mut()) {
                        rd.read_region_into::<f32>(0, z, rows.clone(), cols.clone(), plane)?;
                        check_plane(plane, nc, rd, z, [rows.start, cols.start])?;
                        if let Some(o) = off {
                            plane.iter_mut().for_each(|x| *x -= o as f32);
                        }
                    }
                    read_ns.fetch_add(t.elapsed().as_nanos() as u64, Relaxed);
                    let fl = flat.as_ref().map(|f| {
                        let fz = if f.dim().0 == 1 { 0 } else { z };
                        f.index_axis(ndarray::Axis(0), fz)
                    });
                    for (y, mut line) in out.outer_iter_mut().enumerate() {
                        let a = &planes[0][y * nc..(y + 1) * nc];
                        let b = &planes[1][y * nc..(y + 1) * nc];
                        let f = fl.as_ref().map(|f| f.row(y));
                        let f = f.as_ref().and_then(|f| f.as_slice());
                        match line.as_slice_mut() {
                            Some(o) => masked += kernel.row(o, a, b, f),
                            None => {
                                masked += kernel.row(&mut row, a, b, f);
                                line.assign(&ndarray::ArrayView1::from(&row[..]));
                            }
                        }
                    }
                }
                Ok(masked)
            })
            .try_reduce(|| 0, |a, b| Ok(a + b));
        tracing::debug!(
            pair = k,
            wall_s = t0.elapsed().as_secs_f64(),
            read_thread_s = read_ns.load(Relaxed) as f64 * 1e-9,
            "pair region read and subtracted"
        );
        masked
    }

    /// Pair `k`'s stacks over field rows × cols and their normalised difference.
    fn pair_region(
        &mut self,
        k: usize,
        rows: &Range<usize>,
        cols: &Range<usize>,
        flat: &Option<Volume<f32>>,
    ) -> Result<(Volume<f32>, Volume<f32>, Volume<f32>)> {
        let (i, j) = self.pairs[k];
        let a = self.read_region(i, rows, cols)?;
        let b = self.read_region(j, rows, cols)?;
        let so = SubtractOptions {
            flat: flat.clone(),
            ..Default::default()
        };
        let d = subtract(&a, &b, &so)?;
        Ok((a, b, d))
    }

    /// Estimates every pair's azimuth on field rows × cols (the probe region) as the untiled
    /// pipeline does on the whole field, and keeps the one `opts.azimuth` asks for (the
    /// manifest's unless `estimate`), warning beyond [`crate::azimuth::AZIMUTH_WARN_DEG`].
    /// Returns the pairs' differences over the region, for the probe's solve.
    fn estimate_azimuths(
        &mut self,
        rows: Range<usize>,
        cols: Range<usize>,
        job: &Job,
    ) -> Result<Vec<Array3<f32>>> {
        let flat = self.flat_region(&rows, &cols)?;
        let mut azimuths = Vec::with_capacity(self.pairs.len());
        let mut warnings = Vec::new();
        let mut diffs = Vec::with_capacity(self.pairs.len());
        let (mut read_s, mut est_s) = (0.0, 0.0);
        for k in 0..self.pairs.len() {
            job.check()?;
            let (i, j) = self.pairs[k];
            let t = Instant::now();
            let (a, b, d) = self.pair_region(k, &rows, &cols, &flat)?;
            read_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let leds = (self.acq.leds[i].name.clone(), self.acq.leds[j].name.clone());
            let (pa, w) = pair_azimuth(
                &a,
                &b,
                &d,
                self.acq.leds[i].azimuth_deg,
                leds,
                &self.acq.optics,
                self.opts,
                job,
            )?;
            est_s += t.elapsed().as_secs_f64();
            azimuths.push(pa);
            warnings.extend(w);
            diffs.push(d.into_array());
        }
        tracing::info!(
            stage = "probe read + subtract",
            seconds = read_s,
            "tiled otf stage: sub-stage done"
        );
        tracing::info!(
            stage = "azimuth estimates",
            seconds = est_s,
            "tiled otf stage: sub-stage done"
        );
        self.azimuths = azimuths;
        self.az_warnings = warnings;
        Ok(diffs)
    }

    /// The TV options of a solve whose data voxel `[0, 0]` is field voxel `origin` (the
    /// background rule pins only voxels outside the field), warm-started at `alpha`, with
    /// the data scale S (the probe's max Σ|T|², the untiled solve's when the probe covers
    /// the field): every tile solves the field's objective. Once the tiles' common
    /// iteration count is known ([`Tiled::common_tv_iterations`]), exactly that many.
    fn tv_options(&self, origin: [i64; 2], alpha: Alpha, data_scale: Option<f64>) -> TvOptions {
        let [_, ny, nx] = self.field.shape();
        let (max_iter, tol) = self
            .tv_iterations
            .map_or((self.opts.tv.max_iter, self.opts.tv.tol), |n| (n, 0.0));
        TvOptions {
            max_iter,
            tol,
            voxel_um: self.field.voxel_um(),
            warm_alpha: alpha,
            constraint: Constraint::NonNegative,
            window: Some(super::FieldWindow {
                origin,
                field: [ny, nx],
                period: self.period,
            }),
            data_scale,
            ..self.opts.tv.clone()
        }
    }

    /// The TV solve of the region of the field around the core of `plan`'s tile nearest the
    /// field's centre, two overlaps wide on every side (clipped to the field without a
    /// period; with one, read periodically as the tiles are): the tiles'
    /// solve with twice their overlap — the field's OTFs folded onto the region's grid,
    /// padded by at least twice the overlap — at the probe's `alpha`. `None` (logged) when
    /// that solve does not fit the budget.
    fn tv_reference(
        &mut self,
        plan: &TilingPlan,
        req: &TileRequest,
        alpha: (f64, f64),
        sources: &mut SourceMemo,
        model: Option<ModelSource<'_>>,
        job: &Job,
    ) -> Result<Option<TvReference>> {
        let t = Instant::now();
        let [nz, ny, nx] = self.field.shape();
        let l = &plan.layout;
        let o = l.overlap();
        let centre = |t: &super::Tile| {
            let d = |a: usize, n: usize| {
                (2 * t.core_origin[a] + t.core_shape[a]) as f64 / 2.0 - n as f64 / 2.0
            };
            d(0, ny).hypot(d(1, nx))
        };
        let tile = (0..l.count())
            .map(|i| l.tile(i))
            .min_by(|a, b| centre(a).total_cmp(&centre(b)))
            .ok_or_else(|| ReconError::invalid("tile", 0, "no tiles"))?;
        // (origin, length) on one axis: clipped to the field without a period; with one, the
        // whole span, read periodically like the tiles
        let span = |a: usize, n: usize| -> (i64, usize) {
            let (c0, cn) = (tile.core_origin[a] as i64, tile.core_shape[a]);
            let lo = c0 - 2 * o[a] as i64;
            let hi = c0 + (cn + 2 * o[a]) as i64;
            match self.period {
                None => (lo.max(0), (hi.min(n as i64) - lo.max(0)) as usize),
                Some(_) => (lo, (hi - lo) as usize),
            }
        };
        let ((mut oy, mut ry), (mut ox, mut rx)) = (span(0, ny), span(1, nx));
        let v = self.field.voxel_um();
        let pad_of = |shape: [usize; 3]| {
            super::tile_pad_xy(
                shape,
                v,
                &self.acq.optics,
                self.opts.otf_pad_z,
                2 * o[0].max(o[1]),
            )
        };
        // read periodically, the span may pass what the field's OTFs fold onto (twice their
        // padded grid): it then narrows, evenly on both sides, down to the tile's own span
        // (the period is the field's padded lateral grid)
        if let Some(f) = self.period {
            let tile_len = |a: usize| tile.core_shape[a] + 2 * o[a];
            loop {
                let pad = pad_of([nz, ry, rx])?;
                let over = [ry + pad > 2 * f[0], rx + pad > 2 * f[1]];
                let (narrow_y, narrow_x) =
                    (over[0] && ry > tile_len(0), over[1] && rx > tile_len(1));
                if over == [false, false] {
                    break;
                }
                if !narrow_y && !narrow_x {
                    tracing::info!(
                        region = ?[nz, ry, rx],
                        "tiling: no TV overlap check (the region's grid passes what the field's OTFs fold onto)"
                    );
                    return Ok(None);
                }
                if narrow_y {
                    let step = (ry - tile_len(0)).min(16) / 2;
                    (oy, ry) = (oy + step as i64, ry - 2 * step.max(1));
                }
                if narrow_x {
                    let step = (rx - tile_len(1)).min(16) / 2;
                    (ox, rx) = (ox + step as i64, rx - 2 * step.max(1));
                }
            }
        }
        let shape = [nz, ry, rx];
        let pad = pad_of(shape)?;
        let auto = super::solve_shape(shape, v, &self.acq.optics, self.opts.otf_pad_z)?;
        let bytes = super::MemoryModel::of(Method::Tv)
            .bytes(shape, [auto[0], shape[1] + pad, shape[2] + pad])
            + fold_transient_bytes(&self.field, &self.acq.optics, self.opts);
        if bytes > req.solve_budget() {
            tracing::info!(
                region = ?shape,
                bytes,
                budget_bytes = req.solve_budget(),
                "tiling: no TV overlap check (the TV solve of the region does not fit the budget)"
            );
            return Ok(None);
        }
        let origin = [oy, ox];
        let mut d = Vec::new();
        self.region_differences(origin, shape, &mut d)?;
        let g = Grid::new(shape, v)?;
        let fp = self.opts.lateral_pad.pad_xy();
        let (src, _) = tile_source(self.acq, self.opts, &self.field, fp, sources, model, job)?;
        let Solver::Plan(rplan) = self.folded_solver(&g, pad, &src, job)? else {
            return Ok(None);
        };
        let views: Vec<_> = d.iter().map(|a| a.view()).collect();
        let data_scale = (alpha.1 > 0.0).then(|| alpha.0 / alpha.1);
        let to = self.tv_options(origin, Alpha::Fixed(alpha.0), data_scale);
        let x = tv(&rplan, &views, &to, job)?.x;
        stage_done("tv check region solve", t);
        Ok(Some(TvReference {
            origin,
            core: (tile.core_origin, tile.core_shape),
            x,
        }))
    }

    /// The tile of the current layout whose core is the reference's, solved as the run
    /// solves it: the RMS of its difference from the reference over the core less the
    /// field's border of one overlap (the whole core when that leaves nothing), relative to
    /// the reference's RMS over the whole core (a larger sample of the signal than that part,
    /// which shrinks as the overlap grows); `None` when the layout has no tile with that core.
    fn tv_tile_error(&mut self, r: &TvReference, job: &Job) -> Result<Option<f64>> {
        let l = &self.plan.layout;
        let Some(index) = (0..l.count()).find(|&i| {
            let t = l.tile(i);
            (t.core_origin, t.core_shape) == r.core
        }) else {
            return Ok(None);
        };
        let tile_origin = l.tile(index).tile_origin;
        let (d, _) = self.differences(index)?;
        let (x, _, iterations) = self.solve(index, &d, Alpha::Fixed(self.alpha.0))?;
        self.tv_iterations = Some(iterations);
        job.check()?;
        let o = self.plan.layout.overlap();
        let [_, ny, nx] = self.field.shape();
        // the core less the field's border of one overlap (where tiles are compared with an
        // untiled solve); the whole core when that is empty
        let inner = |a: usize, n: usize| {
            let (c0, c1) = (r.core.0[a], r.core.0[a] + r.core.1[a]);
            let (lo, hi) = (c0.max(o[a]), c1.min(n.saturating_sub(o[a])));
            if lo < hi {
                lo..hi
            } else {
                c0..c1
            }
        };
        let (ry, rx) = (inner(0, ny), inner(1, nx));
        // tile voxel of field voxel f: f − tile origin; region voxel: f − region origin
        let at = |f: usize, a: usize| (f as i64 - tile_origin[a]) as usize;
        let tile_part = x.slice(s![
            ..,
            at(ry.start, 0)..at(ry.end, 0),
            at(rx.start, 1)..at(rx.end, 1)
        ]);
        let rat = |f: usize, a: usize| (f as i64 - r.origin[a]) as usize;
        let region = |y: std::ops::Range<usize>, x: std::ops::Range<usize>| {
            r.x.view().slice_move(s![
                ..,
                rat(y.start, 0)..rat(y.end, 0),
                rat(x.start, 1)..rat(x.end, 1)
            ])
        };
        let (c0, cs) = r.core;
        let ref_core = region(c0[0]..c0[0] + cs[0], c0[1]..c0[1] + cs[1]);
        let ref_part = region(ry, rx);
        let mut num = 0f64;
        ndarray::Zip::from(&tile_part)
            .and(&ref_part)
            .for_each(|&a, &b| num += ((a - b) as f64).powi(2));
        let den: f64 = ref_core.iter().map(|&b| (b as f64).powi(2)).sum();
        let (n_part, n_core) = (ref_part.len() as f64, ref_core.len() as f64);
        Ok(Some(if den > 0.0 {
            ((num / n_part) / (den / n_core)).sqrt()
        } else {
            0.0
        }))
    }

    /// TV's overlap check of [`Tiled::prepare`] for the overlap used (from the rule, tile
    /// OTFs folded): the RMS difference of the tile nearest the field's centre from the TV
    /// solve of the region two overlaps around its core (the same forward model, twice the
    /// overlap), over the part of its core at least one overlap from the field's edges,
    /// relative to that solve's RMS over the core;
    /// `None` for other methods, a forced overlap, OTFs on the tile's own lattice, or when
    /// the region's solve does not fit the budget.
    pub fn tv_overlap_check(&self) -> Option<f64> {
        self.tv_checks
            .last()
            .filter(|c| c.0 == self.plan.layout.overlap()[0])
            .map(|c| c.1)
    }

    /// Every TV overlap check of [`Tiled::prepare`], in the order tried: (overlap, the
    /// check's difference). The overlap grows by half while the check exceeds the tolerance.
    pub fn tv_overlap_checks(&self) -> &[(usize, f64)] {
        &self.tv_checks
    }

    /// The largest overlap the budget allows this field's tiling ([`super::max_overlap`]).
    fn overlap_cap(&self, req: &TileRequest) -> usize {
        let shape = self.field.shape();
        super::max_overlap([shape[1], shape[2]], req.core.is_some(), |o| {
            plan_of(self.acq, self.opts, req, shape, req.core, o, 0.0)
        })
    }

    /// The lateral period `[py, px]` the tiles read the field with ([`super::read_runs`]:
    /// the untiled solve's padded grid for Tikhonov and TV), `None` for stack2d.
    pub fn read_period(&self) -> Option<[usize; 2]> {
        self.period
    }

    /// Each pair's manifest, estimated (on the probe region) and used azimuth.
    pub fn azimuths(&self) -> &[PairAzimuth] {
        &self.azimuths
    }

    /// α and the estimator's reach (voxels) measured on the field's central region (at most
    /// [`PROBE_MAX`] a side, and what fits the budget), solved as the untiled pipeline would
    /// solve a field of that size. Returns (α, α relative), the radius and the probe shape.
    fn probe(
        &mut self,
        req: &TileRequest,
        sources: &mut SourceMemo,
        model: Option<ModelSource<'_>>,
        job: &Job,
    ) -> Result<((f64, f64), f64, [usize; 3])> {
        let [nz, ny, nx] = self.field.shape();
        let v = self.field.voxel_um();
        let shape = self.probe_shape(req)?;
        let (y0, x0) = ((ny - shape[1]) / 2, (nx - shape[2]) / 2);
        let pg = Grid::new(shape, v)?;
        // One read of the probe region serves the azimuth estimates and the probe's solve.
        let d = self.estimate_azimuths(y0..y0 + shape[1], x0..x0 + shape[2], job)?;
        let t = Instant::now();
        let (src, _) = tile_source(self.acq, self.opts, &pg, None, sources, model, job)?;
        stage_done("probe source", t);
        let solver = self.build_solver(&pg, &src, None, "probe", job)?;
        job.check()?;
        let views: Vec<ArrayView3<f32>> = d.iter().map(|a| a.view()).collect();
        let quiet = Job::silent();
        let vyx = [v[1], v[2]];
        let (plan, alpha, tail) = match solver {
            Solver::Plan(plan) => {
                let t = Instant::now();
                let sp = plan.spectra(&views, &quiet)?;
                stage_done("probe spectra", t);
                let t = Instant::now();
                let c = plan.choose_alpha(&sp, self.opts.alpha)?;
                stage_done("probe alpha", t);
                drop(sp);
                let t = Instant::now();
                let tail = match req.overlap {
                    Some(_) => None,
                    None => Some(super::kernel_tail_radius_px(
                        &plan,
                        c.alpha,
                        &views,
                        vyx,
                        req.tolerance,
                        self.overlap_cap(req),
                    )?),
                };
                stage_done("probe tail radius", t);
                (plan, (c.alpha, c.alpha_rel), tail)
            }
            Solver::Banded(_) => return Err(not_tiled()),
            Solver::Stack2d { otf, slice_um } => {
                let o: Vec<_> = otf.iter().map(|a| a.view()).collect();
                let (_, c) = stack2d(
                    &views,
                    &o,
                    self.opts.alpha,
                    self.acq.optics.k0(),
                    slice_um,
                    &quiet,
                )?;
                // stack2d is a 3D Tikhonov solve whose OTF does not depend on q_z: its reach is
                // that of a one-plane plan of the 2D OTFs, on the middle plane's data
                let t: Vec<Array3<C32>> = otf
                    .iter()
                    .map(|a| a.clone().insert_axis(ndarray::Axis(0)))
                    .collect();
                let tv: Vec<_> = t.iter().map(|a| a.view()).collect();
                let p =
                    TikhonovPlan::new(&tv, [1, shape[1], shape[2]], qobm_core::fft::PadMode::Zero)?;
                let a = c.alpha;
                let mid: Vec<_> = views
                    .iter()
                    .map(|d| d.slice(s![nz / 2..nz / 2 + 1, .., ..]))
                    .collect();
                let tail = match req.overlap {
                    Some(_) => None,
                    None => Some(super::kernel_tail_radius_px(
                        &p,
                        a,
                        &mid,
                        vyx,
                        req.tolerance,
                        self.overlap_cap(req),
                    )?),
                };
                (p, (c.alpha, c.alpha_rel), tail)
            }
        };
        let radius = match (req.overlap, tail) {
            (Some(o), _) => o as f64,
            (None, None) => 0.0,
            (None, Some((r, bound))) => {
                let t = Instant::now();
                let re = super::kernel_radius_px(&plan, alpha.0, vyx, req.tolerance);
                stage_done("probe energy radius", t);
                let reach = plan.pad_shape()[1].min(plan.pad_shape()[2]) as f64 / 3.0;
                tracing::info!(
                    tail_radius_px = r,
                    energy_radius_px = re,
                    tail_error_estimate = bound,
                    "tiling: overlap from the estimator's data-weighted tail (the energy criterion's radius beside it)"
                );
                if bound > req.tolerance {
                    tracing::warn!(
                        overlap_px = r,
                        tail_error_estimate = bound,
                        tolerance = req.tolerance,
                        budget_bytes = req.solve_budget(),
                        "tiling: the overlap that keeps the tiles within the tolerance of an untiled solve does not fit the probe or the memory budget; the overlap is capped here, and tiles may differ from an untiled solve by up to about the estimate (smooth, low-frequency differences; scenes that fill the field reach farthest)"
                    );
                } else if r > reach {
                    tracing::warn!(
                        radius_px = r,
                        probe = ?plan.pad_shape(),
                        "tiling: the estimator reaches beyond a third of the probe grid; the overlap may be too small for the tolerance"
                    );
                }
                self.radii = (r, re);
                r
            }
        };
        Ok((alpha, radius, shape))
    }

    /// TV's tiles stop together: the central tile's iteration count at the options'
    /// tolerance (from the overlap check's solve of it when one ran on this layout, else
    /// solved here, one tile's extra work) is the count of every tile, so tiles never stop
    /// at different points of the same objective. Nothing to do for other methods or
    /// tolerance 0.
    fn common_tv_iterations(&mut self, job: &Job) -> Result<()> {
        if self.opts.method != Method::Tv || self.opts.tv.tol <= 0.0 {
            self.tv_iterations = None;
            return Ok(());
        }
        if self.tv_iterations.is_none() {
            let t = Instant::now();
            let index = self.plan.layout.central();
            let (d, _) = self.differences(index)?;
            job.check()?;
            let (_, _, n) = self.solve(index, &d, Alpha::Fixed(self.alpha.0))?;
            self.tv_iterations = Some(n);
            stage_done("tv central tile (iteration count)", t);
        }
        tracing::info!(
            iterations = self.tv_iterations,
            cap = self.opts.tv.max_iter,
            tol = self.opts.tv.tol,
            "tiled TV: every tile runs the central tile's iteration count at the tolerance"
        );
        Ok(())
    }

    /// Solves one tile's differences with `alpha`; returns x on the tile shape, the α used
    /// (|T|² units and relative) and TV's iteration count.
    fn solve(
        &self,
        index: usize,
        d: &[Array3<f32>],
        alpha: Alpha,
    ) -> Result<(Array3<f32>, (f64, f64), usize)> {
        let views: Vec<ArrayView3<f32>> = d.iter().map(|a| a.view()).collect();
        let quiet = Job::silent();
        match &self.solver {
            Solver::Banded(_) => Err(not_tiled()),
            Solver::Stack2d { otf, slice_um } => {
                let o: Vec<_> = otf.iter().map(|a| a.view()).collect();
                let (x, c) = stack2d(&views, &o, alpha, self.acq.optics.k0(), *slice_um, &quiet)?;
                Ok((x, (c.alpha, c.alpha_rel), 0))
            }
            Solver::Plan(plan) if self.opts.method == Method::Tikhonov => {
                let (x, c) = plan.solve(&views, alpha, &quiet)?;
                Ok((x, (c.alpha, c.alpha_rel), 0))
            }
            Solver::Plan(plan) => {
                let window = self.plan.layout.tile(index).tile_origin;
                let data_scale = (self.alpha.1 > 0.0).then(|| self.alpha.0 / self.alpha.1);
                let to = self.tv_options(window, alpha, data_scale);
                let r = tv(plan, &views, &to, &quiet)?;
                Ok((
                    r.x,
                    (r.warm_alpha, r.warm_alpha / plan.s_max()),
                    r.iterations,
                ))
            }
        }
    }

    /// Solves tile `index`'s differences `d` with `alpha` and leaves x (the tile shape) in
    /// `d[0]`; returns TV's iteration count. Tikhonov solves in `bufs` and straight into
    /// `d[0]` (no differences are needed after the back-projection), so a run of tiles
    /// allocates no fresh half spectra or solution after its first tile.
    fn solve_in_place(
        &self,
        index: usize,
        d: &mut [Array3<f32>],
        alpha: Alpha,
        bufs: &mut SpectraBuffers,
    ) -> Result<usize> {
        if d.is_empty() {
            return Err(ReconError::invalid(
                "tile",
                "pairs",
                "no difference stacks to solve",
            ));
        }
        match &self.solver {
            Solver::Plan(plan) if self.opts.method == Method::Tikhonov => {
                let views: Vec<ArrayView3<f32>> = d.iter().map(|a| a.view()).collect();
                let sp = plan.spectra_reusing(&views, &Job::silent(), bufs)?;
                drop(views);
                let c = plan.choose_alpha(&sp, alpha)?;
                plan.solve_spectra_into(sp, c.alpha, &mut d[0], bufs);
                Ok(0)
            }
            _ => {
                let (x, _, it) = self.solve(index, d, alpha)?;
                d[0] = x;
                Ok(it)
            }
        }
    }

    /// Tile `index` solved with `alpha` on the whole tile shape (overlap included, the field
    /// read with the run's period): what [`Tiled::run`] crops to the core, exposed for
    /// seam studies (blending the overlaps instead of cropping).
    pub fn solve_tile(&mut self, index: usize, alpha: Alpha) -> Result<(Array3<f32>, f64)> {
        let (d, _) = self.differences(index)?;
        let (x, a, _) = self.solve(index, &d, alpha)?;
        Ok((x, a.0))
    }

    /// Solves every tile in raster order with the α [`Tiled::prepare`] chose on the central
    /// probe region, and writes each core to `dn` and its index n to `ri`, feeding `stats`.
    /// Reports progress per tile (with an ETA in the log) and honours cancellation between
    /// tile stages. The sinks are not finished: the caller finishes them after success, so
    /// an interrupted run leaves no output that looks complete.
    ///
    /// Writing runs on a second thread ([`TileWriter`]) while the next tile is read and
    /// solved: one core (`nz × core_y × core_x` f32) is in flight at most, handed over
    /// when the writer has finished the one before, and tiles are written in raster order.
    /// With `resume`, every tile is first checked against both sinks (`has_block`, which
    /// re-verifies the checksums); the ones they hold are read back on the writer thread
    /// in their raster place, so the previews, the entropy and the seam metric cover them.
    pub fn run(
        &mut self,
        dn: &mut dyn BlockSink,
        ri: &mut dyn BlockSink,
        stats: Option<&mut StreamStats>,
        job: &Job,
    ) -> Result<TiledResult> {
        let layout: TileLayout = self.plan.layout.clone();
        let nz = self.field.shape()[0];
        let count = layout.count();
        let mut have = vec![false; count];
        if self.resume {
            for (idx, h) in have.iter_mut().enumerate() {
                let t = layout.tile(idx);
                let origin = [0, t.core_origin[0], t.core_origin[1]];
                let cshape = [nz, t.core_shape[0], t.core_shape[1]];
                *h = dn.has_block(origin, cshape)? && ri.has_block(origin, cshape)?;
            }
        }
        let writer = TileWriter {
            layout: &layout,
            grid: self.field,
            optics: &self.acq.optics,
            dn,
            ri,
            stats,
            seams: SeamMeter::new(&layout),
            warnings: Vec::new(),
            seconds: 0.0,
            job,
            start: Instant::now(),
        };
        let (tx, rx) = std::sync::mpsc::sync_channel::<(usize, Option<Array3<f32>>)>(0);
        job.start("tiles", count as u64);
        let (solved, written) = std::thread::scope(|scope| {
            let handle = std::thread::Builder::new()
                .name("qobm-tile-writer".into())
                .spawn_scoped(scope, move || writer.serve(rx))
                .map_err(|e| {
                    ReconError::invalid("tile writer", e, "could not start the writing thread")
                });
            let handle = match handle {
                Ok(h) => h,
                Err(e) => {
                    return (
                        Err(e),
                        Err(ReconError::invalid("tile writer", "", "not started")),
                    )
                }
            };
            let solved = self.solve_tiles(&layout, &have, &tx, job);
            drop(tx);
            let written = match handle.join() {
                Ok(w) => w,
                Err(_) => Err(ReconError::invalid(
                    "tile writer",
                    "panic",
                    "the thread writing the tiles panicked",
                )),
            };
            (solved, written)
        });
        // The writer's error (a sink that failed) is the cause when both failed: the
        // solving side then only saw its hand-over refused.
        let w = written?;
        let s = solved?;
        job.finish();
        let seams = w.seams.report();
        if let Some(r) = &seams {
            let max = r.plane_ratio_max();
            tracing::info!(
                seam_ratio = r.ratio,
                plane_ratio_median = r.plane_ratio_median(),
                plane_ratio_max = max.map(|m| m.1),
                plane_of_max = max.map(|m| m.0),
                worst_plane_border_jump_over_max_abs = r.worst_plane_jump_over_max(),
                "seam metric: mean |jump| across tile borders / mean |jump| inside the cores (all planes; per plane; the worst plane's mean border jump against max |x|)"
            );
        }
        let mut warnings = w.warnings;
        if s.masked > 0 {
            warnings.push(format!(
                "{} pixels with a + b <= 0 masked (counted per tile read: overlap pixels once per tile reading them)",
                s.masked
            ));
        }
        warnings.extend(self.az_warnings.iter().cloned());
        let skipped = have.iter().filter(|&&h| h).count();
        Ok(TiledResult {
            alpha: self.alpha,
            iterations: s.iterations,
            warnings,
            timings: vec![
                ("otf".into(), self.otf_seconds),
                ("read".into(), s.read),
                ("solve".into(), s.solve),
                ("write".into(), w.seconds),
                ("write_wait".into(), s.wait),
            ],
            source: self.source.clone(),
            tiles_written: count - skipped,
            tiles_skipped: skipped,
            seams,
            banded: self.is_banded(),
        })
    }

    /// The solving side of [`Tiled::run`]: reads and solves each tile `have` does not mark,
    /// hands its core (or `None` for a tile the sinks hold) to the writer through `tx`.
    fn solve_tiles(
        &mut self,
        layout: &TileLayout,
        have: &[bool],
        tx: &std::sync::mpsc::SyncSender<(usize, Option<Array3<f32>>)>,
        job: &Job,
    ) -> Result<SolveStats> {
        if matches!(self.solver, Solver::Banded(_)) {
            return self.solve_banded(layout, have, tx, job);
        }
        let alpha = Alpha::Fixed(self.alpha.0);
        let mut st = SolveStats::default();
        // The differences' arrays, reused from tile to tile (the first also for x), and the
        // Tikhonov solve's half spectra.
        let mut d = Vec::new();
        let mut bufs = SpectraBuffers::default();
        for (idx, &h) in have.iter().enumerate() {
            job.check()?;
            if h {
                let t = Instant::now();
                tx.send((idx, None)).map_err(|_| writer_stopped())?;
                st.wait += t.elapsed().as_secs_f64();
                continue;
            }
            let t = layout.tile(idx);
            let t1 = Instant::now();
            st.masked += self.tile_differences(idx, &mut d)?;
            st.read += t1.elapsed().as_secs_f64();
            job.check()?;
            let t2 = Instant::now();
            let it = self.solve_in_place(idx, &mut d, alpha, &mut bufs)?;
            st.solve += t2.elapsed().as_secs_f64();
            st.iterations = st.iterations.max(it);
            job.check()?;
            let o = layout.overlap();
            let core = d[0]
                .slice(s![
                    ..,
                    o[0]..o[0] + t.core_shape[0],
                    o[1]..o[1] + t.core_shape[1]
                ])
                .to_owned();
            let t3 = Instant::now();
            tx.send((idx, Some(core))).map_err(|_| writer_stopped())?;
            st.wait += t3.elapsed().as_secs_f64();
        }
        Ok(st)
    }
}

impl Tiled<'_> {
    /// [`Tiled::solve_tiles`] of the whole-field band-limited solve: every plane of every
    /// pair read and subtracted in batches into the band spectra, α by the options' rule
    /// on the whole field (as the untiled pipeline chooses it), the solution rebuilt plane
    /// by plane into the blocks it is written in, then handed to the writer block by block. Blocks the
    /// sinks hold (`have`) are not handed over again; when they hold every block nothing is
    /// solved.
    fn solve_banded(
        &mut self,
        layout: &TileLayout,
        have: &[bool],
        tx: &std::sync::mpsc::SyncSender<(usize, Option<Array3<f32>>)>,
        job: &Job,
    ) -> Result<SolveStats> {
        let mut st = SolveStats::default();
        let mut x = None;
        if have.iter().any(|h| !h) {
            let Solver::Banded(plan) = &self.solver else {
                return Err(not_tiled());
            };
            let [nz, ny, nx] = self.field.shape();
            let flat = self.flat_region(&(0..ny), &(0..nx))?;
            let t = Instant::now();
            let (mut read, mut masked) = (0.0, 0);
            let me = &*self;
            let mut fill = |zs: Range<usize>, bufs: &mut [Array3<f32>]| -> Result<()> {
                let t = Instant::now();
                for (k, b) in bufs.iter_mut().enumerate() {
                    masked +=
                        me.pair_into(k, zs.start, &(0..ny), &(0..nx), flat.as_ref(), b.view_mut())?;
                }
                read += t.elapsed().as_secs_f64();
                Ok(())
            };
            let sp = plan.spectra(&mut fill, job)?;
            let c = plan.choose_alpha(&sp, self.opts.alpha)?;
            // The solution held as the blocks it is written in (full-width strips of rows),
            // each handed over whole: the field in memory once.
            let blocks: Vec<Tile> = (0..layout.count()).map(|i| layout.tile(i)).collect();
            let mut out: Vec<Option<Array3<f32>>> = blocks
                .iter()
                .map(|t| Some(Array3::zeros((nz, t.core_shape[0], t.core_shape[1]))))
                .collect();
            let mut put = |z0: usize, p: ndarray::ArrayView3<f32>| -> Result<()> {
                for (t, b) in blocks.iter().zip(out.iter_mut()) {
                    let (o, c) = (t.core_origin, t.core_shape);
                    if let Some(b) = b {
                        let src = p.slice(s![.., o[0]..o[0] + c[0], o[1]..o[1] + c[1]]);
                        crate::banded::place(b.view_mut(), z0, src);
                    }
                }
                Ok(())
            };
            plan.solve_spectra(sp, c.alpha, &mut put, job)?;
            st.read = read;
            st.solve = t.elapsed().as_secs_f64() - read;
            st.masked = masked;
            self.alpha = (c.alpha, c.alpha_rel);
            tracing::info!(
                alpha = c.alpha,
                alpha_rel = c.alpha_rel,
                read_s = st.read,
                solve_s = st.solve,
                "whole-field band-limited Tikhonov solved"
            );
            x = Some(out);
        }
        for (idx, &h) in have.iter().enumerate() {
            job.check()?;
            let core = match (&mut x, h) {
                (Some(x), false) => x[idx].take(),
                _ => None,
            };
            let t3 = Instant::now();
            tx.send((idx, core)).map_err(|_| writer_stopped())?;
            st.wait += t3.elapsed().as_secs_f64();
        }
        Ok(st)
    }
}

/// The error of a tile-solving call on a whole-field band-limited run (a programming
/// error: such a run solves no tiles).
fn not_tiled() -> ReconError {
    ReconError::invalid(
        "tile",
        "whole field",
        "this run solves the whole field on the OTF's lateral band, not in tiles",
    )
}

/// The whole-field band-limited plan of a Tikhonov `shape` field with `pairs` opposed
/// pairs when its predicted peak fits `req`'s budget (`None` otherwise): the sinks' blocks
/// (strips of [`BANDED_BLOCK`] rows, the field's width), the band spectra and OTFs, the
/// field's solution (4 bytes a voxel) and one block's n = n0 + Δn being written.
fn banded_plan_of(
    acq: &Acquisition,
    opts: &ReconOptions,
    req: &TileRequest,
    shape: [usize; 3],
    pairs: usize,
) -> Result<Option<TilingPlan>> {
    let g = Grid::new(shape, acq.voxel_um)?;
    let pad = qobm_optics::padded_shape(&g, &acq.optics, &field_otf_options(opts));
    let layout = TileLayout::new(shape, [BANDED_BLOCK, shape[2].max(1)], [0; 2])?;
    let [by, bx] = layout.core();
    let bytes = crate::banded::predicted_bytes(shape, &g.with_shape(pad)?, &acq.optics, pairs)
        + 4 * (shape[0] * shape[1] * shape[2]) as u64
        + 4 * (shape[0] * by * bx) as u64;
    let untiled = super::MemoryModel::of(Method::Tikhonov).bytes(shape, pad);
    if bytes > req.solve_budget() {
        tracing::info!(
            banded_bytes = bytes,
            budget_bytes = req.solve_budget(),
            "whole-field band-limited Tikhonov does not fit the budget: tiling"
        );
        return Ok(None);
    }
    Ok(Some(TilingPlan {
        layout,
        untiled_bytes: untiled,
        tile_bytes: bytes,
        budget: req.solve_budget(),
        kernel_radius_px: 0.0,
    }))
}

/// Rows of the full-width blocks a whole-field band-limited run writes.
pub const BANDED_BLOCK: usize = 256;

/// Seconds between successive calls (for the debug log of the writer's stages).
struct Laps(Instant);

impl Laps {
    fn start() -> Laps {
        Laps(Instant::now())
    }
    fn next(&mut self) -> f64 {
        let now = Instant::now();
        let s = (now - self.0).as_secs_f64();
        self.0 = now;
        s
    }
}

/// What the solving side of [`Tiled::run`] measured (seconds, pixels).
#[derive(Debug, Default)]
struct SolveStats {
    read: f64,
    solve: f64,
    /// Time spent waiting for the writer to take a core.
    wait: f64,
    iterations: usize,
    masked: u64,
}

/// The writing side of [`Tiled::run`], on its own thread: for each core handed over (in
/// raster order) the seam meter, the first-Born check, n = n0 + Δn, both sinks and the
/// streamed statistics; for a tile the sinks already hold, its core read back.
struct TileWriter<'s> {
    layout: &'s TileLayout,
    grid: Grid,
    optics: &'s Optics,
    dn: &'s mut dyn BlockSink,
    ri: &'s mut dyn BlockSink,
    stats: Option<&'s mut StreamStats>,
    seams: SeamMeter,
    warnings: Vec<String>,
    /// Seconds spent writing (everything after the hand-over).
    seconds: f64,
    job: &'s Job,
    start: Instant,
}

impl TileWriter<'_> {
    /// Handles cores until the solving side hangs up; returns itself for its results.
    fn serve(
        mut self,
        rx: std::sync::mpsc::Receiver<(usize, Option<Array3<f32>>)>,
    ) -> Result<Self> {
        let mut done = 0;
        for (idx, core) in rx {
            let t = Instant::now();
            match core {
                Some(c) => self.write(idx, c)?,
                None => self.resumed(idx)?,
            }
            self.seconds += t.elapsed().as_secs_f64();
            self.job.inc(1);
            done += 1;
            let (n, el) = (self.layout.count(), self.start.elapsed().as_secs_f64());
            tracing::info!(
                tile = idx,
                done,
                of = n,
                eta_s = el / done as f64 * (n - done) as f64,
                "tile written"
            );
        }
        Ok(self)
    }

    fn origin_shape(&self, idx: usize) -> ([usize; 3], [usize; 3]) {
        let t = self.layout.tile(idx);
        let nz = self.grid.shape()[0];
        (
            [0, t.core_origin[0], t.core_origin[1]],
            [nz, t.core_shape[0], t.core_shape[1]],
        )
    }

    /// A tile the sinks hold: read back so the previews, entropy and seams cover it.
    fn resumed(&mut self, idx: usize) -> Result<()> {
        let (origin, cshape) = self.origin_shape(idx);
        let mut core = Array3::<f32>::zeros(cshape);
        self.dn.read_block(origin, core.view_mut())?;
        self.seams.add(idx, core.view())?;
        if let Some(s) = self.stats.as_deref_mut() {
            s.add(origin, core.view())?;
        }
        Ok(())
    }

    /// Writes a solved core: Δn to `dn`, then the same array turned into n = n0 + Δn in
    /// place to `ri` (one core in memory, not two).
    fn write(&mut self, idx: usize, core: Array3<f32>) -> Result<()> {
        let (origin, cshape) = self.origin_shape(idx);
        let mut lap = Laps::start();
        self.seams.add(idx, core.view())?;
        let g = Grid::new(cshape, self.grid.voxel_um())?;
        if self.warnings.is_empty() {
            let at = [origin[1], origin[2]];
            self.warnings.extend(
                born_warnings(core.view(), &g, self.optics)
                    .into_iter()
                    .map(|w| format!("tile at {at:?}: {w}")),
            );
        }
        let t_check = lap.next();
        if let Some(s) = self.stats.as_deref_mut() {
            s.add(origin, core.view())?;
        }
        let t_stats = lap.next();
        self.dn.write_block(origin, core.view())?;
        let t_dn = lap.next();
        let mut n = core;
        crate::ri::dn_to_n_in_place(&mut n, self.optics);
        let t_n = lap.next();
        self.ri.write_block(origin, n.view())?;
        tracing::debug!(
            tile = idx,
            seams_born_s = t_check,
            stats_s = t_stats,
            dn_sink_s = t_dn,
            to_n_s = t_n,
            ri_sink_s = lap.next(),
            "tile write stages"
        );
        Ok(())
    }
}

/// An error naming the stack, the plane and the field voxel when `plane` (rows of `nc`
/// columns, from field row `at[0]` and column `at[1]` of plane `z`) holds a NaN or
/// infinity; integer stacks hold none, so they are not scanned.
fn check_plane(plane: &[f32], nc: usize, r: &StackReader, z: usize, at: [usize; 2]) -> Result<()> {
    use qobm_core::tiff::SampleType;
    if !matches!(r.header().sample, SampleType::F32 | SampleType::F64) {
        return Ok(());
    }
    let Some(p) = plane.iter().position(|v| !v.is_finite()) else {
        return Ok(());
    };
    Err(ReconError::NonFinite {
        source_name: r.path().display().to_string(),
        plane: z,
        y: at[0] + p / nc.max(1),
        x: at[1] + p % nc.max(1),
        value: plane[p],
    })
}

/// `req` with what a run holds beside every solve added: `held(shape)` of the acquisition's
/// stack shape (`what`, logged; 0 without a stack, when [`Tiled::prepare`] says what is wrong
/// with the acquisition) in [`TileRequest::held_bytes`], and what the process holds of its own
/// (its code, the runtime, what the caller holds: [`super::process_held_bytes`]) in
/// [`TileRequest::process_bytes`].
fn with_held_bytes(
    acq: &Acquisition,
    req: &TileRequest,
    what: &str,
    held: impl Fn([usize; 3]) -> u64,
) -> Result<TileRequest> {
    let shape = acq.led_path(0).map(|p| StackReader::open(&p)).transpose()?;
    let beside = shape.map_or(0, |r| held(r.header().shape));
    let resident = super::process_held_bytes().unwrap_or(0);
    tracing::info!(
        held_bytes = beside,
        held = what,
        process_bytes = resident,
        "tiled plan: bytes held beside every solve (the process's own: anonymous resident memory, and its executable as if paged in whole)"
    );
    Ok(TileRequest {
        held_bytes: req.held_bytes + beside,
        process_bytes: req.process_bytes.max(resident),
        ..req.clone()
    })
}

/// [`crate::pipeline::reconstruct_with`]'s tiled branch: the tiled solve into memory sinks,
/// or `None` when `req` leads to no tiling. The result's `differences` are empty (they are
/// never held whole). As for [`reconstruct_to_dir`], the budget is the whole process's: what
/// the process holds when this plans is counted in [`TileRequest::process_bytes`], and the
/// two memory sinks (`dn` and `ri`, 4 B per field voxel each) in
/// [`TileRequest::held_bytes`].
pub fn reconstruct_in_memory(
    acq: &Acquisition,
    opts: &ReconOptions,
    req: &TileRequest,
    model: Option<ModelSource<'_>>,
    job: &Job,
) -> Result<Option<crate::pipeline::Reconstruction>> {
    // held beside every tile's solve: the dn and ri volumes (4 B per voxel each)
    let req = &with_held_bytes(acq, req, "dn and ri volumes", |shape| {
        8 * shape.iter().product::<usize>() as u64
    })?;
    let Some(mut t) = Tiled::prepare(acq, opts, req, model, job)? else {
        return Ok(None);
    };
    let g = *t.grid();
    let (mut dn, mut ri) = (MemSink::new(g), MemSink::new(g));
    let r = t.run(&mut dn, &mut ri, None, job)?;
    let mut dn = dn.into_volume()?;
    dn.set_meta("quantity", "dn");
    dn.set_meta("method", format!("{:?}", opts.method).to_lowercase());
    dn.set_meta("alpha", r.alpha.0.to_string());
    let l = &t.plan().layout;
    dn.set_meta(
        "tiles",
        if t.is_banded() {
            "none: the whole field on the OTF's lateral band".to_string()
        } else {
            format!(
                "{}x{} core {:?} overlap {:?}",
                l.counts()[0],
                l.counts()[1],
                l.core(),
                l.overlap()
            )
        },
    );
    Ok(Some(crate::pipeline::Reconstruction {
        dn,
        ri: ri.into_volume()?,
        differences: Vec::new(),
        alpha: r.alpha,
        iterations: r.iterations,
        warnings: r.warnings,
        timings: r.timings,
        source: r.source,
        optics: acq.optics,
        azimuths: t.azimuths().to_vec(),
    }))
}

/// Where [`reconstruct_to_dir`] writes and in which format.
#[derive(Debug, Clone)]
pub struct TiledOutput {
    /// Output folder (created).
    pub dir: std::path::PathBuf,
    /// `dn` and `ri` format (TIFF: `dn.tif`; OME-Zarr: `dn.zarr`).
    pub format: OutputFormat,
    /// Parameters recorded in the provenance.
    pub params: serde_json::Value,
}

/// The tiled reconstruction of the acquisition in `acq_dir` streamed into `out`: `dn` and
/// `ri` through [`create_sink`] (block pitch = the core), previews (`dn_ortho.png`,
/// `dn_mip.png`, `dn_fourier.png`) of the volume downsampled while it streams (at most 1024
/// voxels a side), `entropy.csv/.png` accumulated per plane, and `provenance.json` last.
/// `None` when `req` needs no tiling (the caller runs the untiled pipeline). An error or a
/// cancellation leaves no `dn`/`ri` that looks complete (the sinks are finished only after
/// every tile) and no provenance. The budget is the whole process's: what the process holds
/// when this plans ([`super::process_held_bytes`], the caller's data included) is counted in
/// [`TileRequest::process_bytes`].
pub fn reconstruct_to_dir(
    acq_dir: &std::path::Path,
    opts: &ReconOptions,
    req: &TileRequest,
    out: &TiledOutput,
    model: Option<ModelSource<'_>>,
    job: &Job,
) -> Result<Option<(TiledResult, Vec<std::path::PathBuf>)>> {
    let acq = Acquisition::read(acq_dir)?;
    if !acq.complete {
        tracing::warn!(
            "{}: acquisition.toml says complete = false",
            acq_dir.display()
        );
    }
    // held beside every tile's solve: the previews' accumulator
    let req = &with_held_bytes(&acq, req, "previews' accumulator", |shape| {
        StreamStats::held_bytes(shape, PREVIEW_SIDE)
    })?;
    let Some(mut t) = Tiled::prepare(&acq, opts, req, model, job)? else {
        return Ok(None);
    };
    let io = |p: &std::path::Path| {
        let p = p.to_path_buf();
        move |e| {
            ReconError::Core(qobm_core::CoreError::Io {
                path: p.clone(),
                source: e,
            })
        }
    };
    std::fs::create_dir_all(&out.dir).map_err(io(&out.dir))?;
    let grid = *t.grid();
    let core = t.plan().layout.core();
    let ext = match out.format {
        OutputFormat::Tiff => "tif",
        OutputFormat::OmeZarr => "zarr",
    };
    let method = format!("{:?}", opts.method).to_lowercase();
    let spec = |q: &str| SinkSpec {
        path: out.dir.join(format!("{q}.{ext}")),
        grid,
        format: out.format,
        chunk_yx: core,
        resume: req.resume,
        meta: [("quantity", q), ("method", method.as_str())]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect(),
    };
    let mut dn = create_sink(&spec("dn"))?;
    let mut ri = create_sink(&spec("ri"))?;
    let mut stats = StreamStats::new(grid, PREVIEW_SIDE);
    let mut r = t.run(&mut *dn, &mut *ri, Some(&mut stats), job)?;
    job.check()?;
    let t0 = Instant::now();
    let mut files = dn.finish()?;
    files.extend(ri.finish()?);
    let prev = stats.preview()?;
    let mut w = |name: &str| {
        let p = out.dir.join(name);
        files.push(p.clone());
        p
    };
    qobm_core::preview::orthoslices(&prev, &w("dn_ortho.png"))?;
    qobm_core::preview::depth_mip(&prev, &w("dn_mip.png"))?;
    qobm_core::preview::fourier_views(&prev, &w("dn_fourier.png"))?;
    let ent = stats.entropy(256);
    let z = grid.coords_um(0);
    crate::metrics::write_csv(&w("entropy.csv"), &["z_um", "entropy_bits"], &[&z, &ent])?;
    qobm_core::preview::line_plot_labelled(
        &z,
        &[("", &ent)],
        ("z (µm)", "entropy (bits)"),
        &w("entropy.png"),
    )?;
    r.timings
        .push(("finish+previews".into(), t0.elapsed().as_secs_f64()));
    let mut prov = crate::provenance::Provenance::new(env!("CARGO_PKG_VERSION"), "unknown");
    prov.tool = "qobm reconstruct (tiled)".into();
    match &out.params {
        serde_json::Value::Object(m) => prov.parameters.extend(m.clone()),
        serde_json::Value::Null => {}
        v => prov.param("parameters", v.clone()),
    }
    let t1 = Instant::now();
    let inputs: Vec<_> = (0..acq.leds.len())
        .filter_map(|i| acq.led_path(i))
        .collect();
    let outputs: Vec<_> = files.iter().filter(|f| f.is_file()).cloned().collect();
    prov.files(&inputs, &outputs).map_err(|(p, e)| io(&p)(e))?;
    r.timings
        .push(("provenance hashes".into(), t1.elapsed().as_secs_f64()));
    for (step, s) in &r.timings {
        prov.timing(step.clone(), *s);
    }
    let l = &t.plan().layout;
    prov.extra("acquisition", acq_dir.display().to_string().into());
    prov.extra("alpha", r.alpha.0.into());
    prov.extra("alpha_rel", r.alpha.1.into());
    prov.extra("source", r.source.clone().into());
    prov.extra(
        "tiling",
        serde_json::json!({
            "tile_shape_zyx": l.tile_shape(), "core_yx": l.core(), "overlap_yx": l.overlap(),
            "tiles": l.count(), "tiles_written": r.tiles_written, "tiles_resumed": r.tiles_skipped,
            "whole_field_band_limited": t.is_banded(), "tile_otfs_folded": t.tile_otfs_folded(),
            "kernel_radius_px": t.plan().kernel_radius_px,
            "tv_tile_vs_twice_overlap": t.tv_overlap_check(),
            "tv_overlap_checks": t.tv_overlap_checks(),
            "expected_peak_bytes": t.plan().tile_bytes + t.held_bytes,
            "held_bytes": t.held_bytes,
            "untiled_peak_bytes": t.plan().untiled_bytes, "budget_bytes": t.budget,
            "preview_downsampling": stats.factor(),
            "seams": r.seams.as_ref().map(|s| s.to_json()),
        }),
    );
    prov.extra(
        "grid",
        serde_json::json!({"shape_zyx": grid.shape(), "voxel_um_zyx": grid.voxel_um()}),
    );
    prov.extra("warnings", serde_json::json!(r.warnings));
    prov.extra("azimuths", crate::pipeline::azimuths_json(t.azimuths()));
    let pp = out.dir.join("provenance.json");
    prov.write(&pp)?;
    files.push(pp);
    Ok(Some((r, files)))
}
