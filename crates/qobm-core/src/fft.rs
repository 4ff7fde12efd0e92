//! The 3D FFT engine: rustfft along each axis, parallel over lines with rayon.
//!
//! * Forward transforms are unnormalised; inverse transforms are scaled by 1/N (DESIGN.md).
//! * Plans are cached per (length, direction) and shared as `Arc<dyn Fft>`.
//! * Results are bitwise identical for any `RAYON_NUM_THREADS`: every 1D line is
//!   transformed by the same plan with the same arithmetic, whichever thread runs it.
//!   Which lines are batched together depends only on the shape, never on the thread
//!   count, and the fused paths below give the same bits as one pass per axis.
//! * Strided axes are gathered in blocks of neighbouring lines (at least [`BLOCK`], about
//!   256 KiB per block) in 8-row tiles, so each gather reads long contiguous runs; gathered
//!   lines are padded against 4 KiB cache aliasing.
//! * With at least 4 z-planes, the x and y passes (and rfft3's r2c rows and y pass) run
//!   plane by plane, so the y pass reads a plane that is still in cache.
//! * Memory: [`fft3`], [`fft_axes`], [`fft2_planes`] work in place; [`rfft3`]/[`irfft3`]
//!   allocate only their output (fresh zero pages, advised to use huge pages on Linux).
//!   Each rayon thread keeps one reusable work buffer (gathered lines + rustfft scratch,
//!   typically ~260 KiB, at least 16 lines of the longest strided axis).
//! * Performance against scipy.fft: see `BENCHMARKS.md` (`## 3D FFT`).
//!
//! ```
//! use qobm_core::fft::{self, Direction};
//! use qobm_core::C32;
//! let mut a = ndarray::Array3::<C32>::from_elem((3, 4, 5), C32::new(1.0, 0.0));
//! fft::fft3(&mut a, Direction::Forward);
//! assert!((a[[0, 0, 0]].re - 60.0).abs() < 1e-4);
//! fft::fft3(&mut a, Direction::Inverse);
//! assert!((a[[2, 3, 4]].re - 1.0).abs() < 1e-5);
//! ```

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use ndarray::{Array3, ArrayView3};
use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};

use crate::C32;

/// Minimum number of neighbouring strided lines gathered together.
pub const BLOCK: usize = 16;

/// Transform direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// e^{-2πi kn/N}, unnormalised.
    Forward,
    /// e^{+2πi kn/N}, scaled by 1/N.
    Inverse,
}

type C2R = Arc<dyn ComplexToReal<f32>>;
type R2C = Arc<dyn RealToComplex<f32>>;
type ComplexCache = (
    FftPlanner<f32>,
    HashMap<(usize, Direction), Arc<dyn Fft<f32>>>,
);
type RealCache = (RealFftPlanner<f32>, HashMap<usize, (R2C, C2R)>);

/// Plan cache shared by the whole process.
pub struct Planner {
    complex: Mutex<ComplexCache>,
    real: Mutex<RealCache>,
}

impl Planner {
    fn new() -> Self {
        Planner {
            complex: Mutex::new((FftPlanner::new(), HashMap::new())),
            real: Mutex::new((RealFftPlanner::new(), HashMap::new())),
        }
    }

    /// The cached complex plan of length `n`.
    pub fn plan(&self, n: usize, dir: Direction) -> Arc<dyn Fft<f32>> {
        let mut g = self.complex.lock().unwrap_or_else(|p| p.into_inner());
        let (planner, cache) = &mut *g;
        cache
            .entry((n, dir))
            .or_insert_with(|| match dir {
                Direction::Forward => planner.plan_fft_forward(n),
                Direction::Inverse => planner.plan_fft_inverse(n),
            })
            .clone()
    }

    /// The cached real plans (forward r2c, inverse c2r) of length `n`.
    pub fn plan_real(&self, n: usize) -> (R2C, C2R) {
        let mut g = self.real.lock().unwrap_or_else(|p| p.into_inner());
        let (planner, cache) = &mut *g;
        cache
            .entry(n)
            .or_insert_with(|| (planner.plan_fft_forward(n), planner.plan_fft_inverse(n)))
            .clone()
    }
}

/// The process-wide planner.
pub fn planner() -> &'static Planner {
    static P: OnceLock<Planner> = OnceLock::new();
    P.get_or_init(Planner::new)
}

/// Raw pointer that may cross threads; every user touches disjoint elements.
#[derive(Clone, Copy)]
struct SyncPtr(*mut C32);
// SAFETY: the pointer is only dereferenced inside `Gather::run`, whose callers guarantee
// that concurrent users own disjoint elements of a buffer that outlives the parallel loop.
unsafe impl Send for SyncPtr {}
// SAFETY: as for Send: shared copies never touch the same element.
unsafe impl Sync for SyncPtr {}

/// 1D transforms along `axis` (0 = z, 1 = y, 2 = x) of a C-order `[nz, ny, nx]` buffer,
/// unnormalised in both directions. Allocates nothing but reusable per-thread scratch.
pub fn fft_axis_raw(buf: &mut [C32], shape: [usize; 3], axis: usize, dir: Direction) {
    fft_axis_scaled(buf, shape, axis, dir, None);
}

thread_local! {
    /// Per-thread work buffer (gathered lines + rustfft scratch), grown on demand and reused
    /// across calls, so a pass does not allocate (and page-fault) per task. Its contents never
    /// reach the output, so which thread's buffer is used cannot change a result.
    static WORK: std::cell::RefCell<Vec<C32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` with a scratch slice of `n` elements from this thread's reusable buffer (a fresh
/// allocation if the buffer is already in use on this thread).
fn with_work<R>(n: usize, f: impl FnOnce(&mut [C32]) -> R) -> R {
    WORK.with(|w| match w.try_borrow_mut() {
        Ok(mut v) => {
            if v.len() < n {
                v.resize(n, C32::default());
            }
            f(&mut v[..n])
        }
        Err(_) => f(&mut vec![C32::default(); n]),
    })
}

/// Target size of one gathered block of strided lines (fits in L2 with room to spare).
const GATHER_BYTES: usize = 256 * 1024;

/// Columns gathered per work unit for a strided pass: about [`GATHER_BYTES`] of data, at
/// least [`BLOCK`], never more than the stride, and small enough to leave a few units per
/// thread. Depends only on the shape, never on the thread count (determinism).
fn gather_cols(len: usize, stride: usize, outer: usize) -> usize {
    let mut nb = (GATHER_BYTES / (len * std::mem::size_of::<C32>())).max(BLOCK);
    nb = nb.min(stride);
    // Keep >= 16 units in total when the volume allows it (load balance on a few threads).
    while nb > BLOCK && outer * stride.div_ceil(nb) < 16 {
        nb /= 2;
    }
    nb.max(1)
}

/// Leading dimension of a gathered line: `len`, padded when `len` is a multiple of 64 so
/// consecutive lines in the gather buffer do not alias to the same L1 sets (4 KiB aliasing).
fn padded_len(len: usize) -> usize {
    if len.is_multiple_of(64) {
        len + 4
    } else {
        len
    }
}

fn scale_slice(v: &mut [C32], s: Option<f32>) {
    if let Some(s) = s {
        v.iter_mut().for_each(|x| *x *= s);
    }
}

/// [`fft_axis_raw`], then every element multiplied by `scale` (if given) while it is still in
/// cache. The product is the same f32 operation as a separate scaling pass: identical bits.
fn fft_axis_scaled(
    buf: &mut [C32],
    shape: [usize; 3],
    axis: usize,
    dir: Direction,
    scale: Option<f32>,
) {
    assert_eq!(
        buf.len(),
        shape.iter().product::<usize>(),
        "buffer/shape mismatch"
    );
    assert!(axis < 3, "axis must be 0, 1 or 2");
    let len = shape[axis];
    if buf.is_empty() {
        return;
    }
    if len <= 1 {
        if let Some(s) = scale {
            buf.par_chunks_mut(1 << 14)
                .for_each(|c| scale_slice(c, Some(s)));
        }
        return;
    }
    let plan = planner().plan(len, dir);
    let scratch_len = plan.get_inplace_scratch_len();
    let stride: usize = shape[axis + 1..].iter().product();
    let outer: usize = shape[..axis].iter().product();
    if stride == 1 {
        // Contiguous lines: hand rustfft many at once (~256 KiB per task).
        let rows_per_task = (GATHER_BYTES / std::mem::size_of::<C32>()).div_ceil(len);
        buf.par_chunks_mut(len * rows_per_task).for_each(|chunk| {
            with_work(scratch_len, |scratch| {
                plan.process_with_scratch(chunk, scratch)
            });
            scale_slice(chunk, scale);
        });
        return;
    }
    // Strided lines indexed by (outer o, column i): element k at o*len*stride + k*stride + i.
    let g = Gather::new(plan, len, stride, gather_cols(len, stride, outer));
    let blocks_per_outer = stride.div_ceil(g.nb_max);
    let ptr = SyncPtr(buf.as_mut_ptr());
    (0..outer * blocks_per_outer)
        .into_par_iter()
        .for_each(|unit| {
            let o = unit / blocks_per_outer;
            let i0 = (unit % blocks_per_outer) * g.nb_max;
            let nb = g.nb_max.min(stride - i0);
            with_work(g.work_len(), |work| {
                // SAFETY: unit (o, i0..i0+nb) owns the elements o*len*stride + i0 + k*stride + b
                // (k < len, b < nb), disjoint from every other unit's, all < buf.len().
                unsafe { g.run(ptr, o * len * stride + i0, nb, work, scale) }
            });
        });
}

/// One strided 1D pass, done block by block: a block of `nb <= nb_max` neighbouring
/// columns (contiguous runs of `nb` elements, `stride` apart, `len` of them) is gathered
/// into lines of leading dimension `ld`, transformed, and scattered back.
struct Gather {
    plan: Arc<dyn Fft<f32>>,
    len: usize,
    stride: usize,
    nb_max: usize,
    ld: usize,
    scratch_len: usize,
}

impl Gather {
    fn new(plan: Arc<dyn Fft<f32>>, len: usize, stride: usize, nb_max: usize) -> Self {
        let scratch_len = plan.get_inplace_scratch_len();
        Gather {
            plan,
            len,
            stride,
            nb_max,
            ld: padded_len(len),
            scratch_len,
        }
    }

    /// Work buffer length needed by [`Gather::run`].
    fn work_len(&self) -> usize {
        self.nb_max * self.ld + self.scratch_len
    }

    /// Transforms the `nb` lines starting at element `base` of `ptr`, multiplying the
    /// output by `scale` if given.
    ///
    /// # Safety
    /// The caller must own the elements `base + k*stride + b` (k < len, b < nb <= nb_max)
    /// exclusively for the duration of the call, all in bounds; `work.len() >= work_len()`.
    unsafe fn run(
        &self,
        ptr: SyncPtr,
        base: usize,
        nb: usize,
        work: &mut [C32],
        scale: Option<f32>,
    ) {
        let (len, stride, ld) = (self.len, self.stride, self.ld);
        let (lines, scratch) = work.split_at_mut(self.nb_max * ld);
        let p = ptr.0;
        // Gather in tiles of T rows: each line receives T consecutive elements (a whole
        // cache line) per visit, while the T source rows are read sequentially.
        const T: usize = 8;
        let kt = len - len % T;
        for k0 in (0..kt).step_by(T) {
            let src = p.add(base + k0 * stride);
            for b in 0..nb {
                let d = lines.as_mut_ptr().add(b * ld + k0);
                for t in 0..T {
                    *d.add(t) = *src.add(t * stride + b);
                }
            }
        }
        for k in kt..len {
            let src = p.add(base + k * stride);
            for b in 0..nb {
                *lines.get_unchecked_mut(b * ld + k) = *src.add(b);
            }
        }
        if ld == len {
            self.plan
                .process_with_scratch(&mut lines[..nb * len], &mut scratch[..self.scratch_len]);
        } else {
            for line in lines.chunks_exact_mut(ld).take(nb) {
                self.plan
                    .process_with_scratch(&mut line[..len], &mut scratch[..self.scratch_len]);
            }
        }
        let s = scale.unwrap_or(1.0);
        let scaled = scale.is_some();
        for k0 in (0..kt).step_by(T) {
            let dst = p.add(base + k0 * stride);
            for b in 0..nb {
                let l = lines.as_ptr().add(b * ld + k0);
                for t in 0..T {
                    let v = *l.add(t);
                    *dst.add(t * stride + b) = if scaled { v * s } else { v };
                }
            }
        }
        for k in kt..len {
            let dst = p.add(base + k * stride);
            for b in 0..nb {
                let v = *lines.get_unchecked(b * ld + k);
                *dst.add(b) = if scaled { v * s } else { v };
            }
        }
    }
}

/// Minimum number of z-planes for the fused x+y pass (fewer planes parallelise better
/// with one pass per axis). The choice depends only on the shape.
const FUSE_MIN_PLANES: usize = 4;

/// The x pass then the y pass, one z-plane at a time (parallel over planes), so the y
/// gathers read a plane the x pass has just left in cache instead of main memory. Each
/// line goes through the same plan with the same arithmetic as in [`fft_axis_raw`], so
/// the result is bitwise identical to the two separate passes.
fn fft_xy_fused(buf: &mut [C32], shape: [usize; 3], dir: Direction, scale: Option<f32>) {
    let [_, ny, nx] = shape;
    let plan_x = planner().plan(nx, dir);
    let sx = plan_x.get_inplace_scratch_len();
    let g = Gather::new(planner().plan(ny, dir), ny, nx, gather_cols(ny, nx, 16));
    let plane = ny * nx;
    let need = g.work_len().max(sx);
    buf.par_chunks_mut(plane).for_each(|pl| {
        with_work(need, |work| {
            plan_x.process_with_scratch(pl, &mut work[..sx]);
            let ptr = SyncPtr(pl.as_mut_ptr());
            let mut i0 = 0;
            while i0 < nx {
                let nb = g.nb_max.min(nx - i0);
                // SAFETY: this task owns the whole plane `pl`; columns i0..i0+nb, rows < ny
                // are inside it, and work.len() >= g.work_len().
                unsafe { g.run(ptr, i0, nb, work, scale) };
                i0 += nb;
            }
        });
    });
}

fn as_slice(a: &mut Array3<C32>) -> &mut [C32] {
    if !a.is_standard_layout() {
        *a = a.as_standard_layout().into_owned();
    }
    // Standard layout was just ensured.
    a.as_slice_mut().unwrap_or(&mut [])
}

/// In-place transform over the given axes; the inverse is scaled by 1/∏len.
pub fn fft_axes(a: &mut Array3<C32>, axes: &[usize], dir: Direction) {
    let shape = [a.shape()[0], a.shape()[1], a.shape()[2]];
    let buf = as_slice(a);
    let n: usize = axes.iter().map(|&ax| shape[ax]).product();
    // The 1/N of the inverse is applied by the last pass while its data is in cache.
    let s = (dir == Direction::Inverse && n > 1).then(|| 1.0 / n as f32);
    let mut i = 0;
    while i < axes.len() {
        let ax = axes[i];
        let fuse = ax == 2
            && axes.get(i + 1) == Some(&1)
            && shape[0] >= FUSE_MIN_PLANES
            && shape[1] > 1
            && shape[2] > 1;
        let step = if fuse { 2 } else { 1 };
        let last = i + step == axes.len();
        let si = if last { s } else { None };
        if fuse {
            fft_xy_fused(buf, shape, dir, si);
        } else {
            fft_axis_scaled(buf, shape, ax, dir, si);
        }
        i += step;
    }
}

/// In-place 3D transform (forward unnormalised, inverse 1/N).
pub fn fft3(a: &mut Array3<C32>, dir: Direction) {
    fft_axes(a, &[2, 1, 0], dir);
}

/// In-place 2D transform of every z-plane (axes y, x).
pub fn fft2_planes(a: &mut Array3<C32>, dir: Direction) {
    fft_axes(a, &[2, 1], dir);
}

/// Element types whose all-zero bit pattern is the value zero.
///
/// # Safety
/// Implementors must be plain data for which every byte being 0 is a valid zero value.
unsafe trait ZeroBits: Copy {
    const ZERO: Self;
}
// SAFETY: IEEE-754 +0.0 is all zero bits; Complex<f32> is #[repr(C)] { re, im }.
unsafe impl ZeroBits for f32 {
    const ZERO: Self = 0.0;
}
unsafe impl ZeroBits for C32 {
    const ZERO: Self = C32::new(0.0, 0.0);
}

/// Outputs at least this large (bytes) get the huge-page treatment of [`zeroed_output`].
const HUGE_MIN: usize = 4 << 20;

/// A zeroed `[nz, ny, nx]` array for a transform's output (allocates it).
///
/// The memory comes from `alloc_zeroed`, so a large buffer is fresh zero pages that nobody
/// has touched yet; on Linux it is then advised to use transparent huge pages before the
/// first write, as numpy does for its arrays. That cuts the page-fault cost of filling a
/// 128 MiB output roughly fourfold and changes no value.
fn zeroed_output<T: ZeroBits>(shape: (usize, usize, usize)) -> Array3<T> {
    let n = shape.0 * shape.1 * shape.2;
    let layout = match std::alloc::Layout::array::<T>(n) {
        Ok(l) if l.size() >= HUGE_MIN => l,
        _ => return Array3::from_elem(shape, T::ZERO),
    };
    // SAFETY: `layout` has non-zero size; the allocation is checked for null below.
    let ptr = unsafe { std::alloc::alloc_zeroed(layout) } as *mut T;
    if ptr.is_null() {
        std::alloc::handle_alloc_error(layout);
    }
    advise_huge_pages(ptr as *mut u8, layout.size());
    // SAFETY: `ptr` was allocated by the global allocator with the layout of [T; n], it
    // holds n initialised (all-zero, valid by `ZeroBits`) elements, capacity n.
    let v = unsafe { Vec::from_raw_parts(ptr, n, n) };
    match Array3::from_shape_vec(shape, v) {
        Ok(a) => a,
        // The length is the product of the shape by construction.
        Err(_) => unreachable!("shape and length agree"),
    }
}

/// Asks the kernel to back `[p, p+len)` with transparent huge pages (Linux only, advisory:
/// failure is ignored, other systems do nothing).
fn advise_huge_pages(p: *mut u8, len: usize) {
    // MADV_HUGEPAGE is 14 in <asm-generic/mman-common.h>, used by these architectures.
    #[cfg(all(
        target_os = "linux",
        any(
            target_arch = "x86_64",
            target_arch = "aarch64",
            target_arch = "riscv64"
        )
    ))]
    {
        const PAGE: usize = 4096;
        const MADV_HUGEPAGE: i32 = 14; // <asm-generic/mman-common.h>
        extern "C" {
            fn madvise(addr: *mut std::ffi::c_void, len: usize, advice: i32) -> i32;
        }
        let start = (p as usize).next_multiple_of(PAGE);
        let end = (p as usize + len) / PAGE * PAGE;
        if end > start {
            // SAFETY: the range lies inside an allocation we own; MADV_HUGEPAGE only
            // changes how the kernel backs it, never its contents.
            unsafe { madvise(start as *mut std::ffi::c_void, end - start, MADV_HUGEPAGE) };
        }
    }
    #[cfg(not(all(
        target_os = "linux",
        any(
            target_arch = "x86_64",
            target_arch = "aarch64",
            target_arch = "riscv64"
        )
    )))]
    let _ = (p, len);
}

/// Real-to-complex 3D transform: output `[nz, ny, nx/2 + 1]` (allocates it, and nothing
/// else of volume size).
///
/// With enough z-planes the r2c rows and the y pass run one plane at a time (parallel over
/// planes, the plane still in cache for the y gathers); every line sees the same plans
/// and arithmetic either way, so results do not depend on the schedule.
pub fn rfft3(a: ArrayView3<f32>) -> Array3<C32> {
    let (nz, ny, nx) = a.dim();
    let mut out = zeroed_output::<C32>((nz, ny, nx / 2 + 1));
    rfft3_into(a, &mut out);
    out
}

/// [`rfft3`] into an existing `[nz, ny, nx/2 + 1]` array, every element of which is
/// overwritten, so an iterative solver can reuse one spectrum buffer: allocates nothing of
/// volume size (unless `out` is not in standard layout; it is then replaced by one that is).
/// Same bits as [`rfft3`].
///
/// ```
/// use qobm_core::fft;
/// let x = ndarray::Array3::<f32>::from_elem((2, 3, 8), 1.0);
/// let mut spec = fft::rfft3(x.view()); // allocate once ...
/// let mut back = ndarray::Array3::<f32>::zeros((2, 3, 8));
/// for _ in 0..3 {
///     fft::rfft3_into(x.view(), &mut spec); // ... then reuse
///     assert!((spec[[0, 0, 0]].re - 48.0).abs() < 1e-4); // DC = sum of 48 ones
///     fft::irfft3_into(&mut spec, &mut back); // spec is scratch from here on
///     assert!((back[[1, 2, 7]] - 1.0).abs() < 1e-6);
/// }
/// ```
///
/// # Panics
/// If `out` does not have the shape `[nz, ny, nx/2 + 1]` of `a`'s spectrum.
pub fn rfft3_into(a: ArrayView3<f32>, out: &mut Array3<C32>) {
    let (nz, ny, nx) = a.dim();
    let nh = nx / 2 + 1;
    assert_eq!(
        out.dim(),
        (nz, ny, nh),
        "rfft3_into: output must be [nz, ny, nx/2+1]"
    );
    if a.is_empty() {
        return;
    }
    if !out.is_standard_layout() {
        *out = zeroed_output((nz, ny, nh));
    }
    let a = a.as_standard_layout();
    let src = a.as_slice().unwrap_or(&[]);
    let (r2c, _) = planner().plan_real(nx);
    let rs = r2c.get_scratch_len();
    let Some(dst) = out.as_slice_mut() else {
        return;
    };
    // One r2c row: realfft overwrites its input, so the row is copied first.
    let row_r2c = |row: &mut [f32], d: &mut [C32], s: &[f32], scratch: &mut [C32]| {
        row.copy_from_slice(s);
        // Lengths match the plan by construction, so this cannot fail.
        let _ = r2c.process_with_scratch(row, d, scratch);
    };
    if nz >= FUSE_MIN_PLANES && ny > 1 {
        let g = Gather::new(
            planner().plan(ny, Direction::Forward),
            ny,
            nh,
            gather_cols(ny, nh, 16),
        );
        let need = g.work_len().max(rs);
        dst.par_chunks_mut(ny * nh)
            .zip(src.par_chunks(ny * nx))
            .for_each(|(dp, sp)| {
                let mut row = vec![0f32; nx];
                with_work(need, |work| {
                    for (d, s) in dp.chunks_exact_mut(nh).zip(sp.chunks_exact(nx)) {
                        row_r2c(&mut row, d, s, &mut work[..rs]);
                    }
                    let ptr = SyncPtr(dp.as_mut_ptr());
                    let mut i0 = 0;
                    while i0 < nh {
                        let nb = g.nb_max.min(nh - i0);
                        // SAFETY: this task owns the whole plane `dp`; columns i0..i0+nb,
                        // rows < ny are inside it, and work.len() >= g.work_len().
                        unsafe { g.run(ptr, i0, nb, work, None) };
                        i0 += nb;
                    }
                });
            });
    } else {
        let rows_per_task = (GATHER_BYTES / std::mem::size_of::<C32>()).div_ceil(nh);
        dst.par_chunks_mut(nh * rows_per_task)
            .zip(src.par_chunks(nx * rows_per_task))
            .for_each(|(dc, sc)| {
                let mut row = vec![0f32; nx];
                with_work(rs, |scratch| {
                    for (d, s) in dc.chunks_exact_mut(nh).zip(sc.chunks_exact(nx)) {
                        row_r2c(&mut row, d, s, scratch);
                    }
                });
            });
        fft_axis_raw(dst, [nz, ny, nh], 1, Direction::Forward);
    }
    fft_axis_raw(dst, [nz, ny, nh], 0, Direction::Forward);
}

/// Inverse of [`rfft3`]: `[nz, ny, nx/2 + 1]` spectrum to a real `[nz, ny, nx]` volume,
/// scaled by 1/N. Consumes the spectrum as scratch (allocates only the output).
pub fn irfft3(mut spec: Array3<C32>, nx: usize) -> Array3<f32> {
    let (nz, ny, nh) = spec.dim();
    assert_eq!(nh, nx / 2 + 1, "spectrum width must be nx/2+1");
    let mut out = zeroed_output::<f32>((nz, ny, nx));
    irfft3_into(&mut spec, &mut out);
    out
}

/// [`irfft3`] into an existing real `[nz, ny, nx]` array (every element overwritten; `nx`
/// is taken from it), using `spec` as scratch (its contents are destroyed). Allocates
/// nothing of volume size unless an argument is not in standard layout. Same bits as
/// [`irfft3`].
///
/// # Panics
/// If `spec` is not `[nz, ny, nx/2 + 1]` for `out`'s `[nz, ny, nx]`.
pub fn irfft3_into(spec: &mut Array3<C32>, out: &mut Array3<f32>) {
    let (nz, ny, nh) = spec.dim();
    let (oz, oy, nx) = out.dim();
    assert!(
        oz == nz && oy == ny && nh == nx / 2 + 1,
        "irfft3_into: spectrum {:?} does not match output {:?}",
        spec.dim(),
        out.dim()
    );
    if !out.is_standard_layout() {
        *out = zeroed_output((nz, ny, nx));
    }
    let buf = as_slice(spec);
    if buf.is_empty() {
        return;
    }
    fft_axis_raw(buf, [nz, ny, nh], 0, Direction::Inverse);
    let (_, c2r) = planner().plan_real(nx);
    let cs = c2r.get_scratch_len();
    let s = 1.0 / (nz * ny * nx) as f32;
    let Some(dst) = out.as_slice_mut() else {
        return;
    };
    let row_c2r = |d: &mut [f32], row: &mut [C32], scratch: &mut [C32]| {
        // c2r needs a real DC (and Nyquist for even nx); for a Hermitian spectrum they
        // are real up to rounding.
        row[0].im = 0.0;
        if nx.is_multiple_of(2) {
            row[nh - 1].im = 0.0;
        }
        let _ = c2r.process_with_scratch(row, d, scratch);
        d.iter_mut().for_each(|v| *v *= s);
    };
    if nz >= FUSE_MIN_PLANES && ny > 1 {
        let g = Gather::new(
            planner().plan(ny, Direction::Inverse),
            ny,
            nh,
            gather_cols(ny, nh, 16),
        );
        let need = g.work_len().max(cs);
        dst.par_chunks_mut(ny * nx)
            .zip(buf.par_chunks_mut(ny * nh))
            .for_each(|(dp, sp)| {
                with_work(need, |work| {
                    let ptr = SyncPtr(sp.as_mut_ptr());
                    let mut i0 = 0;
                    while i0 < nh {
                        let nb = g.nb_max.min(nh - i0);
                        // SAFETY: this task owns the whole plane `sp`; columns i0..i0+nb,
                        // rows < ny are inside it, and work.len() >= g.work_len().
                        unsafe { g.run(ptr, i0, nb, work, None) };
                        i0 += nb;
                    }
                    for (d, row) in dp.chunks_exact_mut(nx).zip(sp.chunks_exact_mut(nh)) {
                        row_c2r(d, row, &mut work[..cs]);
                    }
                });
            });
    } else {
        fft_axis_raw(buf, [nz, ny, nh], 1, Direction::Inverse);
        let rows_per_task = (GATHER_BYTES / std::mem::size_of::<C32>()).div_ceil(nh);
        dst.par_chunks_mut(nx * rows_per_task)
            .zip(buf.par_chunks_mut(nh * rows_per_task))
            .for_each(|(dc, sc)| {
                with_work(cs, |scratch| {
                    for (d, row) in dc.chunks_exact_mut(nx).zip(sc.chunks_exact_mut(nh)) {
                        row_c2r(d, row, scratch);
                    }
                });
            });
    }
}

/// Complex forward 3D FFT of a real volume (allocates the complex copy).
///
/// The copy is made in parallel into fresh (huge-page advised) memory.
pub fn fft3_real(a: ArrayView3<f32>) -> Array3<C32> {
    let mut c = zeroed_output::<C32>(a.dim());
    let a = a.as_standard_layout();
    if let (Some(dst), Some(src)) = (c.as_slice_mut(), a.as_slice()) {
        dst.par_chunks_mut(1 << 15)
            .zip(src.par_chunks(1 << 15))
            .for_each(|(d, s)| {
                for (o, &v) in d.iter_mut().zip(s) {
                    o.re = v;
                }
            });
    }
    fft3(&mut c, Direction::Forward);
    c
}

/// Smallest 2·3·5-smooth integer ≥ `n` (1 for 0).
///
/// ```
/// assert_eq!(qobm_core::fft::next_smooth(97), 100);
/// assert_eq!(qobm_core::fft::next_smooth(128), 128);
/// ```
pub fn next_smooth(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for p in [2, 3, 5] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

/// Padding mode for [`pad`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PadMode {
    /// Zeros after the data.
    Zero,
    /// Mirror images of the data (edge sample repeated, as numpy's `symmetric`),
    /// so the periodic extension has no jump at the seam.
    Reflect,
}

/// Pads `a` to `shape` (each ≥ the input's), data at the origin (allocates the result;
/// also a standard-layout copy of `a` if it is not in standard layout). Parallel over
/// output planes, row by row. An axis of length 0 has nothing to mirror and is zero-padded
/// whatever the mode.
///
/// # Panics
/// If `shape` is smaller than `a`'s shape on some axis.
pub fn pad<T: Copy + Default + Send + Sync>(
    a: ArrayView3<T>,
    shape: [usize; 3],
    mode: PadMode,
) -> Array3<T> {
    let (nz, ny, nx) = a.dim();
    let src_shape = [nz, ny, nx];
    assert!(
        (0..3).all(|i| shape[i] >= src_shape[i]),
        "pad: target shape {shape:?} smaller than {src_shape:?}"
    );
    let [oz, oy, ox] = shape;
    if oz * oy * ox == 0 {
        return Array3::default((oz, oy, ox));
    }
    // Source index of output index j on an axis of n input samples (None: zero).
    let map = |n_out: usize, n: usize| -> Vec<Option<usize>> {
        (0..n_out)
            .map(|j| {
                if j < n {
                    Some(j)
                } else if mode == PadMode::Zero || n == 0 {
                    None
                } else {
                    // numpy 'symmetric': period 2n, mirrored half with the edge repeated.
                    let m = j % (2 * n);
                    Some(if m < n { m } else { 2 * n - 1 - m })
                }
            })
            .collect()
    };
    let (mz, my, mx) = (map(oz, nz), map(oy, ny), map(ox, nx));
    let a = a.as_standard_layout();
    let src = a.as_slice().unwrap_or(&[]);
    let mut out = Array3::<T>::uninit((oz, oy, ox));
    let bytes = oz * oy * ox * std::mem::size_of::<T>();
    if bytes >= HUGE_MIN {
        advise_huge_pages(out.as_mut_ptr() as *mut u8, bytes);
    }
    if let Some(o) = out.as_slice_mut() {
        o.par_chunks_mut(oy * ox)
            .enumerate()
            .for_each(|(z, plane)| {
                for (y, row) in plane.chunks_exact_mut(ox).enumerate() {
                    match (mz[z], my[y]) {
                        (Some(sz), Some(sy)) => {
                            let s = &src[(sz * ny + sy) * nx..][..nx];
                            for (d, &v) in row[..nx].iter_mut().zip(s) {
                                d.write(v);
                            }
                            for (d, m) in row[nx..].iter_mut().zip(&mx[nx..]) {
                                d.write(m.map_or_else(T::default, |sx| s[sx]));
                            }
                        }
                        _ => row.iter_mut().for_each(|d| {
                            d.write(T::default());
                        }),
                    }
                }
            });
    }
    // SAFETY: the uninit array is in standard layout (freshly made), so as_slice_mut
    // returned Some and the loop above wrote every one of its oz*oy*ox elements.
    unsafe { out.assume_init() }
}

/// The `[0..shape]` corner of `a` (allocates).
///
/// # Panics
/// If `shape` exceeds `a`'s shape on some axis.
pub fn crop<T: Copy>(a: ArrayView3<T>, shape: [usize; 3]) -> Array3<T> {
    a.slice(ndarray::s![..shape[0], ..shape[1], ..shape[2]])
        .to_owned()
}

/// Circular shift: `out[i] = a[(i + s) mod n]` on each axis, copied row by row (allocates).
fn roll3<T: Copy>(a: ArrayView3<T>, s: [usize; 3]) -> Array3<T> {
    let (nz, ny, nx) = a.dim();
    if a.is_empty() {
        return a.to_owned();
    }
    let a = a.as_standard_layout();
    let src = a.as_slice().unwrap_or(&[]);
    let mut out = Array3::<T>::uninit((nz, ny, nx));
    let bytes = nz * ny * nx * std::mem::size_of::<T>();
    if bytes >= HUGE_MIN {
        advise_huge_pages(out.as_mut_ptr() as *mut u8, bytes);
    }
    let k = s[2] % nx;
    if let Some(o) = out.as_slice_mut() {
        for (r, row) in o.chunks_exact_mut(nx).enumerate() {
            let (z, y) = (r / ny, r % ny);
            let start = (((z + s[0]) % nz) * ny + (y + s[1]) % ny) * nx;
            let srow = &src[start..start + nx];
            // out[x] = srow[(x + k) mod nx]
            for (d, &v) in row.iter_mut().zip(srow[k..].iter().chain(&srow[..k])) {
                d.write(v);
            }
        }
    }
    // SAFETY: standard layout (fresh), non-empty: every row of length nx was written.
    unsafe { out.assume_init() }
}

/// Moves the zero frequency to the centre (numpy's `fftshift`) on all three axes (allocates).
pub fn fftshift<T: Copy>(a: ArrayView3<T>) -> Array3<T> {
    let (nz, ny, nx) = a.dim();
    // numpy: roll by n//2, i.e. out[k] = a[(k - n//2) mod n] = a[(k + n - n//2) mod n].
    roll3(a, [nz - nz / 2, ny - ny / 2, nx - nx / 2])
}

/// Inverse of [`fftshift`] (allocates).
pub fn ifftshift<T: Copy>(a: ArrayView3<T>) -> Array3<T> {
    let (nz, ny, nx) = a.dim();
    roll3(a, [nz / 2, ny / 2, nx / 2])
}
