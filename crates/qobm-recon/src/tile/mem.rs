//! The tiled solve of difference stacks already in memory (the `deconvolve` primitive).
//!
//! The stacks (4 B per voxel each) are held by the caller; the solver's peak is what a
//! tiling bounds ([`MemoryModel`]: the untiled solve of `[nz, ny, nx]` on the OTFs' padded
//! grid against the budget). Tiles are cut from the stacks' views (one tile buffer per pair
//! at a time, never a copy of the whole), which they read as the untiled solve's FFTs see
//! them: periodic on the OTFs' padded lateral grid, the stacks and then their zero padding
//! repeated ([`super::read_runs`]; TV's background is only that padding), solved with one
//! plan on the tile grid and their cores written to a [`MemSink`]. TV solves the central
//! tile first, at the options' tolerance, and every other tile for the same number of
//! iterations, so tiles stop together.
//!
//! ## OTFs on the tile grid
//!
//! An [`Otf`] holds T on its padded grid and nothing of how it was made (no source, no
//! optics), so it is carried to the tile grid from its own data: the lateral inverse FFT of
//! each q_z plane gives the PSF h on the field's periodic grid, which is folded (summed
//! modulo the tile grid's lateral size; zero-extended where the tile grid is the larger)
//! and transformed back ([`fold_otfs`]). Folding is exact when the
//! PSF is zero outside the tile grid's central window (then both grids sample the same
//! continuous T); the PSF energy outside that window measures the error
//! ([`FoldedOtfs::leak`], relative amplitude), and an OTF that leaks more than the
//! request's tolerance is not carried (tiling is refused: [`mem_tiled`] then solves untiled
//! when that fits the budget, else errors naming it). z is not touched: every tile has the
//! field's planes.
//!
//! α is chosen once, on the field's central region as the file-based tiled path does
//! ([`super::run`]): the whole field when it is at most `probe_max` a side and its solve fits
//! the budget (then α is the untiled solve's), else the largest central square that fits.

use ndarray::{s, Array3, ArrayView3, ArrayViewMut3};

use super::{kernel_radius_px, MemoryModel, TileLayout, TilingPlan, CORE_ALIGN};
use crate::pipeline::Method;
use crate::tikhonov::{Alpha, TikhonovPlan};
use crate::tv::{tv, TvOptions};
use crate::{ReconError, Result};
use qobm_core::blocks::{BlockSink, MemSink};
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::{Grid, C32};
use qobm_optics::Otf;

/// The solver of [`mem_tiled`].
// one value per call, passed by reference: the Tikhonov variant's unused bytes cost nothing
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum MemSolver {
    /// Tikhonov (seed Eq. 17).
    Tikhonov,
    /// TV-ADMM with these options; their `warm_alpha` is replaced by the α chosen once.
    Tv(TvOptions),
}

impl MemSolver {
    fn method(&self) -> Method {
        match self {
            MemSolver::Tikhonov => Method::Tikhonov,
            MemSolver::Tv(_) => Method::Tv,
        }
    }
}

/// What [`mem_tiled`] is asked.
#[derive(Debug, Clone, PartialEq)]
pub struct MemTileRequest {
    /// Memory budget (bytes) the solver's predicted peak must fit.
    pub budget: u64,
    /// Force cores of `[y, x]` voxels (multiples of [`CORE_ALIGN`]).
    pub core: Option<[usize; 2]>,
    /// Relative error the overlap (estimator reach) and the OTF folding are held to.
    pub tolerance: f64,
    /// Largest side (voxels) of the central region α and the overlap are measured on.
    pub probe_max: usize,
}

impl MemTileRequest {
    /// `budget` bytes, nothing forced, the tile module's tolerance and probe size.
    pub fn with_budget(budget: u64) -> MemTileRequest {
        MemTileRequest {
            budget,
            core: None,
            tolerance: super::DEFAULT_TOLERANCE,
            probe_max: super::run::PROBE_MAX,
        }
    }
}

/// The outcome of a tiled in-memory solve.
#[derive(Debug, Clone)]
pub struct MemTiled {
    /// The solution on the stacks' shape.
    pub x: Array3<f32>,
    /// The tiling used.
    pub plan: TilingPlan,
    /// α of every tile (|T|² units) and α / max Σ|T|² of the probe's plan.
    pub alpha: (f64, f64),
    /// The TV iterations every tile ran: the central tile's count at the options' tolerance
    /// (0 for Tikhonov).
    pub iterations: usize,
    /// The folded OTFs' largest PSF leak (relative amplitude, [`FoldedOtfs::leak`]).
    pub fold_leak: f64,
    /// The lateral solve grid of a tile `[nz_otf, y, x]`.
    pub tile_solve_shape: [usize; 3],
}

/// OTFs carried to a smaller lateral grid by folding their PSFs.
#[derive(Debug, Clone)]
pub struct FoldedOtfs {
    /// One per input OTF, on the new grid, FFT order.
    pub data: Vec<Array3<C32>>,
    /// The largest over the OTFs of √(PSF energy outside the new grid's central window /
    /// total): the relative amplitude folding mixes in.
    pub leak: f64,
}

/// Carries each OTF (`[nz, py, px]`, FFT order) to the lateral grid `yx`: per q_z plane,
/// inverse 2D FFT, the PSF placed by signed coordinate modulo `yx` (summed where an axis
/// shrinks, zero-extended where it grows), forward 2D FFT. The leak is the PSF energy
/// outside the window that is carried without ambiguity: the new grid's central `yx` on
/// an axis that shrinks, the middle half of the OTF's grid on one that grows (its outer
/// half holds the periodic tails a larger grid would place elsewhere). An axis may grow to
/// at most twice the OTF's. Peak extra memory: two planes.
pub fn fold_otfs(otfs: &[ArrayView3<C32>], yx: [usize; 2]) -> Result<FoldedOtfs> {
    let mut data = Vec::with_capacity(otfs.len());
    let mut leak: f64 = 0.0;
    for t in otfs {
        let (nz, py, px) = t.dim();
        if yx[0] > 2 * py || yx[1] > 2 * px || yx[0] == 0 || yx[1] == 0 {
            return Err(ReconError::invalid(
                "otf",
                format!("{:?}", [nz, py, px]),
                format!(
                    "cannot be carried to a lateral grid of {yx:?}: more than twice the OTF's grid"
                ),
            ));
        }
        let mut out = Array3::<C32>::zeros((nz, yx[0], yx[1]));
        let (mut total, mut outside) = (0.0f64, 0.0f64);
        for z in 0..nz {
            let h = t.slice(s![z..z + 1, .., ..]).to_owned();
            let (plane, e) = qobm_optics::fold_plane(h, yx);
            out.slice_mut(s![z..z + 1, .., ..]).assign(&plane);
            total += e[0];
            outside += e[1];
        }
        if total > 0.0 {
            leak = leak.max((outside / total).sqrt());
        }
        data.push(out);
    }
    Ok(FoldedOtfs { data, leak })
}

/// The lateral solve grid of a `shape` region: its size plus the OTF's lateral padding
/// beyond the field (`extra`), z the OTF's.
fn solve_grid(shape: [usize; 3], otf_pad: [usize; 3], extra: [usize; 2]) -> [usize; 3] {
    [otf_pad[0], shape[1] + extra[0], shape[2] + extra[1]]
}

/// Chooses the tiling of an in-memory solve of `field` on OTFs of padded shape `otf_pad`,
/// as [`super::plan_tiling`] does for files: untiled when it fits `budget` and no core is
/// forced, else `force_core` or the largest square core (a multiple of [`CORE_ALIGN`]) whose
/// tile fits, with `overlap` voxels on each side.
pub fn plan_mem_tiling(
    field: [usize; 3],
    otf_pad: [usize; 3],
    method: Method,
    budget: u64,
    force_core: Option<[usize; 2]>,
    overlap: usize,
    kernel_radius_px: f64,
) -> Result<TilingPlan> {
    let model = MemoryModel::of(method);
    let extra = lateral_extra(field, otf_pad)?;
    let untiled = model.bytes(field, otf_pad);
    let tile_bytes = |l: &TileLayout| {
        let t = l.tile_shape();
        model.bytes(t, solve_grid(t, otf_pad, extra))
    };
    let layout = match force_core {
        Some(c) if c.iter().any(|&v| v == 0 || v % CORE_ALIGN != 0) => {
            return Err(ReconError::invalid(
                "tile",
                format!("{c:?}"),
                format!("tile cores must be positive multiples of {CORE_ALIGN} voxels"),
            ))
        }
        Some(c) => TileLayout::new(field, c, [overlap; 2])?,
        None if untiled <= budget => TileLayout::new(field, [field[1], field[2]], [0, 0])?,
        None => {
            let mut best = None;
            let mut c = CORE_ALIGN;
            while c < field[1].max(field[2]) {
                let l = TileLayout::new(field, [c, c], [overlap; 2])?;
                if tile_bytes(&l) > budget {
                    break;
                }
                best = Some(l);
                c += CORE_ALIGN;
            }
            best.ok_or_else(|| {
                ReconError::invalid(
                    "max_memory",
                    budget,
                    format!(
                        "even a {CORE_ALIGN}×{CORE_ALIGN} core with {overlap} voxels of overlap needs more ({method:?}; the untiled solve needs {untiled} bytes)"
                    ),
                )
            })?
        }
    };
    let tb = if layout.is_tiled() {
        tile_bytes(&layout)
    } else {
        untiled
    };
    Ok(TilingPlan {
        layout,
        untiled_bytes: untiled,
        tile_bytes: tb,
        budget,
        kernel_radius_px,
    })
}

/// The OTF's lateral padding beyond the field, or an error when the OTF is smaller.
fn lateral_extra(field: [usize; 3], otf_pad: [usize; 3]) -> Result<[usize; 2]> {
    if (0..3).any(|a| otf_pad[a] < field[a]) {
        return Err(ReconError::ShapeMismatch {
            context: "deconvolve: the OTF's padded grid must hold the stacks".into(),
            expected: field.to_vec(),
            got: otf_pad.to_vec(),
        });
    }
    Ok([otf_pad[1] - field[1], otf_pad[2] - field[2]])
}

/// Why the OTFs cannot be carried to a tile grid.
fn refuse(reason: String, untiled: u64, budget: u64) -> Result<Option<MemTiled>> {
    if untiled <= budget {
        tracing::warn!(
            untiled_peak_bytes = untiled,
            budget_bytes = budget,
            "deconvolve: not tiling ({reason}); the untiled solve fits the budget"
        );
        return Ok(None);
    }
    Err(ReconError::invalid(
        "max_memory",
        budget,
        format!(
            "the untiled solve needs {untiled} bytes, more than the budget, and tiling is refused: {reason}"
        ),
    ))
}

/// The tiled solve of `data` (normalised-difference stacks, one shape `[nz, ny, nx]`,
/// voxel size `voxel_um`) with `otfs` (one per stack, one padded shape), or `None` when
/// the untiled solve fits `req.budget` and no core is forced, or when the OTFs cannot be
/// carried to the tile grid and the untiled solve fits (a warning says why) — the caller
/// then solves untiled. α follows `alpha` once on the probe region (module docs). Logs
/// the tiling (tile, overlap, count, expected peak); progress per tile, cancellable.
#[allow(clippy::too_many_arguments)]
pub fn mem_tiled(
    data: &[ArrayView3<f32>],
    otfs: &[&Otf],
    voxel_um: [f64; 3],
    pad_mode: PadMode,
    solver: &MemSolver,
    alpha: Alpha,
    req: &MemTileRequest,
    job: &Job,
) -> Result<Option<MemTiled>> {
    let (Some(d0), Some(t0)) = (data.first(), otfs.first()) else {
        return Err(ReconError::invalid(
            "stacks",
            0,
            "at least one stack and OTF are needed",
        ));
    };
    if data.len() != otfs.len() {
        return Err(ReconError::invalid(
            "otfs",
            otfs.len(),
            format!("one OTF per stack ({} stacks)", data.len()),
        ));
    }
    let field: [usize; 3] = d0.dim().into();
    for (i, d) in data.iter().enumerate() {
        let got: [usize; 3] = d.dim().into();
        if got != field {
            return Err(ReconError::ShapeMismatch {
                context: format!("deconvolve: stacks[{i}]"),
                expected: field.to_vec(),
                got: got.to_vec(),
            });
        }
    }
    let pad = t0.pad;
    if let Some(i) = otfs.iter().position(|t| t.pad != pad) {
        return Err(ReconError::ShapeMismatch {
            context: format!("deconvolve: otfs[{i}]'s padded grid"),
            expected: pad.to_vec(),
            got: otfs[i].pad.to_vec(),
        });
    }
    let method = solver.method();
    let untiled = plan_mem_tiling(field, pad, method, u64::MAX, None, 0, 0.0)?.untiled_bytes;
    if req.core.is_none() && untiled <= req.budget {
        return Ok(None);
    }
    let extra = lateral_extra(field, pad)?;
    let views: Vec<ArrayView3<C32>> = otfs.iter().map(|t| t.data.view()).collect();
    let carry = |yx: [usize; 2]| -> Result<std::result::Result<FoldedOtfs, String>> {
        if yx[0] > 2 * pad[1] || yx[1] > 2 * pad[2] {
            return Ok(Err(format!(
                "the tile grid {yx:?} is more than twice the OTFs' lateral grid {:?}",
                &pad[1..]
            )));
        }
        let f = fold_otfs(&views, yx)?;
        if f.leak > req.tolerance {
            return Ok(Err(format!(
                "the OTFs' PSF is not contained in what a {}×{} tile grid can hold (relative amplitude {:.2e} outside, tolerance {:.0e}): they cannot be carried to the tile grid",
                yx[0], yx[1], f.leak, req.tolerance
            )));
        }
        Ok(Ok(f))
    };

    // α and the estimator's reach on the central probe region.
    let tik = MemoryModel::of(Method::Tikhonov);
    let [nz, ny, nx] = field;
    let mut side = req.probe_max.max(CORE_ALIGN);
    let probe_of = |side: usize| [nz, ny.min(side), nx.min(side)];
    while side > CORE_ALIGN
        && tik.bytes(probe_of(side), solve_grid(probe_of(side), pad, extra)) > req.budget
    {
        side -= CORE_ALIGN;
    }
    let probe = probe_of(side);
    let (y0, x0) = ((ny - probe[1]) / 2, (nx - probe[2]) / 2);
    let probe_data: Vec<ArrayView3<f32>> = data
        .iter()
        .map(|d| d.slice_move(s![.., y0..y0 + probe[1], x0..x0 + probe[2]]))
        .collect();
    let probe_plan = if probe == field {
        TikhonovPlan::new(&views, field, pad_mode)?
    } else {
        let pg = solve_grid(probe, pad, extra);
        match carry([pg[1], pg[2]])? {
            Ok(f) => {
                let v: Vec<_> = f.data.iter().map(|a| a.view()).collect();
                TikhonovPlan::new(&v, probe, pad_mode)?
            }
            Err(r) => return refuse(r, untiled, req.budget),
        }
    };
    job.check()?;
    let sp = probe_plan.spectra(&probe_data, &Job::silent())?;
    let c = probe_plan.choose_alpha(&sp, alpha)?;
    drop(sp);
    let radius = kernel_radius_px(
        &probe_plan,
        c.alpha,
        [voxel_um[1], voxel_um[2]],
        req.tolerance,
    );
    drop(probe_plan);
    let plan = plan_mem_tiling(
        field,
        pad,
        method,
        req.budget,
        req.core,
        radius.ceil() as usize,
        radius,
    )?;
    let l = plan.layout.clone();
    if !l.is_tiled() {
        return Ok(None);
    }
    let ts = l.tile_shape();
    let sg = solve_grid(ts, pad, extra);
    let folded = match carry([sg[1], sg[2]])? {
        Ok(f) => f,
        Err(r) => return refuse(r, untiled, req.budget),
    };
    tracing::info!(
        tile_shape = ?ts,
        solve_grid = ?sg,
        core = ?l.core(),
        overlap = ?l.overlap(),
        tiles = l.count(),
        kernel_radius_px = radius,
        probe = ?probe,
        alpha = c.alpha,
        alpha_rel = c.alpha_rel,
        fold_leak = folded.leak,
        expected_peak_bytes = plan.tile_bytes,
        untiled_peak_bytes = plan.untiled_bytes,
        budget_bytes = plan.budget,
        "deconvolve: tiled solve"
    );
    let tv_views: Vec<_> = folded.data.iter().map(|a| a.view()).collect();
    let tplan = TikhonovPlan::new(&tv_views, ts, pad_mode)?;
    let fold_leak = folded.leak;
    drop(tv_views);
    drop(folded);
    let mut sink = MemSink::new(Grid::new(field, voxel_um)?);
    let quiet = Job::silent();
    let mut buf: Vec<Array3<f32>> = (0..data.len()).map(|_| Array3::zeros(ts)).collect();
    // the untiled solve's periodic grid: the stacks, then the OTFs' zero padding, repeated
    let period = [pad[1], pad[2]];
    // TV: the central tile first, at the options' tolerance; the others then run its
    // iteration count (tolerance 0), so tiles stop together and agree at their seams
    let mut order: Vec<usize> = (0..l.count()).collect();
    order.swap(0, l.central());
    let mut common_iterations = None;
    job.start("tiles", l.count() as u64);
    for idx in order {
        job.check()?;
        let t = l.tile(idx);
        let rows = super::read_runs(t.tile_origin[0], ts[1], ny, Some(period[0]));
        let cols = super::read_runs(t.tile_origin[1], ts[2], nx, Some(period[1]));
        for (b, d) in buf.iter_mut().zip(data) {
            b.fill(0.0);
            for (r, oy) in &rows {
                for (c, ox) in &cols {
                    place(
                        b.view_mut(),
                        d.slice(s![.., r.clone(), c.clone()]),
                        [*oy, *ox],
                    );
                }
            }
        }
        let v: Vec<ArrayView3<f32>> = buf.iter().map(|a| a.view()).collect();
        let x = match solver {
            MemSolver::Tikhonov => tplan.solve(&v, Alpha::Fixed(c.alpha), &quiet)?.0,
            MemSolver::Tv(o) => {
                let (max_iter, tol) = common_iterations.map_or((o.max_iter, o.tol), |n| (n, 0.0));
                // the field's objective in every tile: the background only outside the
                // field (the period's gaps), the data scale the probe's
                let o = TvOptions {
                    voxel_um,
                    warm_alpha: Alpha::Fixed(c.alpha),
                    max_iter,
                    tol,
                    window: Some(super::FieldWindow {
                        origin: t.tile_origin,
                        field: [ny, nx],
                        period: Some(period),
                    }),
                    data_scale: (c.alpha_rel > 0.0).then(|| c.alpha / c.alpha_rel),
                    ..o.clone()
                };
                let r = tv(&tplan, &v, &o, &quiet)?;
                common_iterations.get_or_insert(r.iterations);
                r.x
            }
        };
        let o = l.overlap();
        sink.write_block(
            [0, t.core_origin[0], t.core_origin[1]],
            x.slice(s![
                ..,
                o[0]..o[0] + t.core_shape[0],
                o[1]..o[1] + t.core_shape[1]
            ]),
        )?;
        job.inc(1);
    }
    job.finish();
    Ok(Some(MemTiled {
        x: sink.into_volume()?.into_array(),
        plan,
        alpha: (c.alpha, c.alpha_rel),
        iterations: common_iterations.unwrap_or(0),
        fold_leak,
        tile_solve_shape: sg,
    }))
}

/// Copies `src` into `dst` at lateral offset `at`.
fn place(mut dst: ArrayViewMut3<f32>, src: ArrayView3<f32>, at: [usize; 2]) {
    let (_, h, w) = src.dim();
    dst.slice_mut(s![.., at[0]..at[0] + h, at[1]..at[1] + w])
        .assign(&src);
}
