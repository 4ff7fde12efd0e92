//! Stitching a 3 × 2 mosaic cut from one known volume: registration recovers the stage
//! errors, the mosaic equals the volume, the feather leaves no seam, bad fields are named,
//! and zarr-python reads the mosaic with the right shape and scale.

#[path = "../../qobm-core/tests/pyenv/mod.rs"]
mod pyenv;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use ndarray::{s, Array2, Array3};
use qobm_cluster::stitch::{
    seam_metric, stitch_fields, Blend, FieldImage, PairStatus, Resample, StitchOptions,
    StitchReport,
};
use qobm_core::blocks::{create_sink, OutputFormat, SinkSpec};
use qobm_core::progress::{Job, Progress};
use qobm_core::Grid;
use rand::Rng;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

const NZ: usize = 8;
/// The volume the fields are cut from: 300 × 400 voxels laterally.
const VOL: [usize; 2] = [300, 400];
/// Field size: two rows overlapping by 40, three columns overlapping by 24.
const FIELD: [usize; 2] = [170, 152];
const STEP: [usize; 2] = [130, 124];
const VOXEL: [f64; 3] = [0.5, 0.25, 0.25];

/// A simulated Δn of Gaussian beads (σ 1.5–3 voxels laterally, 3 planes in z), known at
/// any real position: a broadband texture like a bead phantom.
struct Texture {
    /// (amplitude, centre y, centre x, centre z, lateral σ), voxels.
    beads: Vec<[f64; 5]>,
}

/// Beads are summed out to this many σ (the tail beyond is below 1e-7 of the amplitude).
const CUT_SIGMA: f64 = 6.0;
const SIGMA_Z: f64 = 3.0;

impl Texture {
    fn new(seed: u64, n: usize) -> Texture {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let beads = (0..n)
            .map(|_| {
                [
                    rng.gen_range(0.5..1.0),
                    rng.gen_range(-10.0..VOL[0] as f64 + 10.0),
                    rng.gen_range(-10.0..VOL[1] as f64 + 10.0),
                    rng.gen_range(0.0..NZ as f64),
                    rng.gen_range(1.5..3.0),
                ]
            })
            .collect();
        Texture { beads }
    }

    /// Adds `f(bead, dy, dx)` for every bead to `out` (lateral, voxel [0, 0] at global
    /// `origin`) within `reach(σ)` voxels of the bead.
    fn splat(
        &self,
        origin: [f64; 2],
        out: &mut Array2<f64>,
        reach: impl Fn(f64) -> f64,
        f: impl Fn(&[f64; 5], f64, f64) -> f64,
    ) {
        let (ny, nx) = out.dim();
        for b in &self.beads {
            let r = reach(b[4]);
            let lo_y = ((b[1] - r - origin[0]).floor().max(0.0)) as usize;
            let hi_y = ((b[1] + r - origin[0]).ceil().min(ny as f64)).max(0.0) as usize;
            let lo_x = ((b[2] - r - origin[1]).floor().max(0.0)) as usize;
            let hi_x = ((b[2] + r - origin[1]).ceil().min(nx as f64)).max(0.0) as usize;
            for y in lo_y..hi_y {
                for x in lo_x..hi_x {
                    let (dy, dx) = (origin[0] + y as f64 - b[1], origin[1] + x as f64 - b[2]);
                    out[[y, x]] += f(b, dy, dx);
                }
            }
        }
    }

    /// The volume sampled with its voxel [0, 0] at global `origin` (voxels), `shape` [y, x].
    fn sample(&self, origin: [f64; 2], shape: [usize; 2]) -> Array3<f32> {
        let mut v = Array3::zeros((NZ, shape[0], shape[1]));
        for z in 0..NZ {
            let mut plane = Array2::zeros((shape[0], shape[1]));
            self.splat(
                origin,
                &mut plane,
                |s| CUT_SIGMA * s,
                |b, dy, dx| {
                    let az = b[0] * (-(z as f64 - b[3]).powi(2) / (2.0 * SIGMA_Z * SIGMA_Z)).exp();
                    az * (-(dy * dy + dx * dx) / (2.0 * b[4] * b[4])).exp()
                },
            );
            v.index_axis_mut(ndarray::Axis(0), z)
                .assign(&plane.mapv(|x| x as f32));
        }
        v
    }

    /// A pointwise bound (every plane) on |mosaic − volume| where each field is placed at
    /// most `delta` voxels (per axis) off and interpolated bilinearly. For a bead g of
    /// width σ at distance r, with t = r/σ: |∂²g/∂y²| ≤ 1.15/σ² · e^{−t²/4} (as
    /// max (u−1)e^{−u/4} = 1.146) and |∇g| ≤ 0.86/σ · e^{−t²/4} (as max t e^{−t²/4} =
    /// 0.858); bilinear interpolation errs by at most (max|f_yy| + max|f_xx|)/8 over the
    /// cell, a shift by |δ| ≤ √2·delta by at most |δ|·max|∇f| along it, and both maxima are
    /// taken within 1.5 voxels, hence r − 1.5 in the envelope.
    fn error_bound(&self, shape: [usize; 2], delta: f64) -> Array2<f64> {
        let mut e = Array2::zeros((shape[0], shape[1]));
        self.splat(
            [0.0, 0.0],
            &mut e,
            |s| 1.5 + 12.0 * s,
            |b, dy, dx| {
                let s = b[4];
                let r = (dy.hypot(dx) - 1.5).max(0.0);
                let env = (-(r * r) / (4.0 * s * s)).exp();
                b[0] * env * (2.0 * 1.15 / (s * s) / 8.0 + 2f64.sqrt() * delta * 0.86 / s)
            },
        );
        e
    }
}

fn write_image(path: &Path, data: &Array3<f32>, voxel: [f64; 3]) {
    let (nz, ny, nx) = data.dim();
    let spec = SinkSpec {
        path: path.to_path_buf(),
        grid: Grid::new([nz, ny, nx], voxel).unwrap(),
        format: OutputFormat::OmeZarr,
        chunk_yx: [64.min(ny), 64.min(nx)],
        resume: false,
        meta: Default::default(),
    };
    let mut sink = create_sink(&spec).unwrap();
    let [cy, cx] = spec.chunk_yx;
    for y0 in (0..ny).step_by(cy) {
        for x0 in (0..nx).step_by(cx) {
            let b = data.slice(s![.., y0..(y0 + cy).min(ny), x0..(x0 + cx).min(nx)]);
            sink.write_block([0, y0, x0], b).unwrap();
        }
    }
    sink.finish().unwrap();
}

/// Level 0 of an OME-Zarr image, read with zarrs.
fn read_level0(path: &Path) -> Array3<f32> {
    let store = Arc::new(zarrs::filesystem::FilesystemStore::new(path).unwrap());
    let arr = zarrs::array::Array::open(store, "/0").unwrap();
    let shape: Vec<usize> = arr.shape().iter().map(|&d| d as usize).collect();
    let sub = [0..shape[0] as u64, 0..shape[1] as u64, 0..shape[2] as u64];
    let v: Vec<f32> = arr.retrieve_array_subset(&sub).unwrap();
    Array3::from_shape_vec((shape[0], shape[1], shape[2]), v).unwrap()
}

/// The true placement (global voxels) of field `i` of the 2 × 3 grid, row-major.
fn true_pos(i: usize) -> [f64; 2] {
    [(i / 3 * STEP[0]) as f64, (i % 3 * STEP[1]) as f64]
}

struct Mosaic {
    _dir: tempfile::TempDir,
    root: PathBuf,
    fields: Vec<FieldImage>,
    /// Each field's true position (global voxels).
    truth: Vec<[f64; 2]>,
}

/// Six fields cut from `tex` at their grid positions, each passed through `edit` (field
/// index, data), with stage positions = truth + `err[i]` voxels.
fn mosaic(tex: &Texture, err: &[[f64; 2]; 6], edit: impl FnMut(usize, &mut Array3<f32>)) -> Mosaic {
    mosaic_at(tex, &[[0.0; 2]; 6], err, edit)
}

/// As [`mosaic`], each field's true position off its grid position by `sub[i]` voxels.
fn mosaic_at(
    tex: &Texture,
    sub: &[[f64; 2]; 6],
    err: &[[f64; 2]; 6],
    mut edit: impl FnMut(usize, &mut Array3<f32>),
) -> Mosaic {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("m.zarr");
    let mut fields = Vec::new();
    let mut truth = Vec::new();
    for (i, e) in err.iter().enumerate() {
        let g = true_pos(i);
        let p = [g[0] + sub[i][0], g[1] + sub[i][1]];
        truth.push(p);
        let mut data = tex.sample(p, FIELD);
        edit(i, &mut data);
        let path = root.join(format!("fields/f{i}"));
        write_image(&path, &data, VOXEL);
        fields.push(FieldImage {
            name: format!("f{i}"),
            path,
            origin_um: [(p[0] + e[0]) * VOXEL[1], (p[1] + e[1]) * VOXEL[2]],
        });
    }
    Mosaic {
        _dir: dir,
        root,
        fields,
        truth,
    }
}

/// Placed position (global voxels) of field `i` in a report.
fn placed(r: &StitchReport, i: usize) -> [f64; 2] {
    [
        r.positions_um[i][0] / VOXEL[1],
        r.positions_um[i][1] / VOXEL[2],
    ]
}

/// ‖mosaic − reference‖ / ‖reference‖ over the mosaic, the reference being the texture at
/// each mosaic voxel's global position.
fn relative_l2(r: &StitchReport, tex: &Texture) -> f64 {
    let m = read_level0(&r.out);
    let o = [r.origin_um[0] / VOXEL[1], r.origin_um[1] / VOXEL[2]];
    let t = tex.sample(o, [m.dim().1, m.dim().2]);
    let num: f64 = m
        .iter()
        .zip(&t)
        .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
        .sum();
    let den: f64 = t.iter().map(|&b| (b as f64).powi(2)).sum();
    (num / den).sqrt()
}

fn options(root: &Path) -> StitchOptions {
    let mut o = StitchOptions::for_store(root);
    o.chunk_yx = [64, 64];
    o.max_shift_um = 8.0 * VOXEL[1];
    o
}

const INTEGER_ERR: [[f64; 2]; 6] = [
    [0.0, 0.0],
    [2.0, -3.0],
    [-1.0, 2.0],
    [3.0, 1.0],
    [-2.0, -2.0],
    [1.0, 4.0],
];

const FRACTIONAL_ERR: [[f64; 2]; 6] = [
    [0.0, 0.0],
    [1.3, -2.6],
    [-0.7, 1.45],
    [2.4, 0.35],
    [-1.8, -2.25],
    [0.55, 3.7],
];

fn check_registration(r: &StitchReport, m: &Mosaic, err: &[[f64; 2]; 6]) -> f64 {
    let true_pos = |i: usize| m.truth[i];
    let mut worst = 0.0f64;
    for (i, e) in err.iter().enumerate() {
        let (p, t) = (placed(r, i), true_pos(i));
        worst = worst.max((p[0] - t[0]).abs()).max((p[1] - t[1]).abs());
        assert!(
            (0..2).all(|k| (p[k] - t[k]).abs() <= 0.2),
            "field {i}: placed {p:?}, true {t:?} (stage error {e:?})"
        );
    }
    for p in r.pairs.iter().filter(|p| p.status == PairStatus::Accepted) {
        let (a, b) = (true_pos(p.a), true_pos(p.b));
        let m = p.measured_vox;
        assert!(
            (m[0] - (b[0] - a[0])).abs() <= 0.2 && (m[1] - (b[1] - a[1])).abs() <= 0.2,
            "pair {:?}: measured {m:?}, true {:?}",
            (p.a, p.b),
            [b[0] - a[0], b[1] - a[1]]
        );
    }
    worst
}

#[test]
fn integer_stage_errors_are_recovered_and_the_mosaic_is_the_volume() {
    let tex = Texture::new(7, 800);
    let m = mosaic(&tex, &INTEGER_ERR, |_, _| {});
    let r = stitch_fields(&m.fields, &options(&m.root), &Job::silent()).unwrap();
    let worst = check_registration(&r, &m, &INTEGER_ERR);
    let accepted = r
        .pairs
        .iter()
        .filter(|p| p.status == PairStatus::Accepted)
        .count();
    assert!(
        accepted >= 7,
        "{accepted} of {} pairs accepted",
        r.pairs.len()
    );
    assert_eq!(r.shape, [NZ, VOL[0], VOL[1]]);
    assert_eq!(r.origin_um, [0.0, 0.0]);
    assert_eq!(r.uncovered_voxels, 0);
    let rel = relative_l2(&r, &tex);
    eprintln!("integer: worst placement error {worst:.4} voxel, relative L2 {rel:.2e}");
    assert!(rel <= 1e-3, "relative L2 {rel}");
}

#[test]
fn fractional_stage_errors_are_recovered_within_the_interpolation_bound() {
    let tex = Texture::new(11, 800);
    // Fields at fractional true positions (field 0, the fixed one, on the grid) with
    // fractional stage errors: the mosaic's voxels fall between the fields' voxels.
    let sub = [
        [0.0, 0.0],
        [0.5, 0.25],
        [0.3, -0.6],
        [-0.45, 0.7],
        [0.2, 0.5],
        [-0.35, -0.15],
    ];
    let m = mosaic_at(&tex, &sub, &FRACTIONAL_ERR, |_, _| {});
    let r = stitch_fields(&m.fields, &options(&m.root), &Job::silent()).unwrap();
    let worst = check_registration(&r, &m, &FRACTIONAL_ERR);
    // Each mosaic voxel is a convex combination of fields interpolated bilinearly at a
    // position off by at most `worst`, so the pointwise bound of `error_bound` holds for the
    // mosaic; its L2 over the volume's L2 bounds the relative L2 (+1e-6 for float32).
    let reference = tex.sample([0.0, 0.0], VOL);
    let norm = reference
        .iter()
        .map(|&x| (x as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let e = tex.error_bound(VOL, worst);
    let bound = (NZ as f64 * e.iter().map(|v| v * v).sum::<f64>()).sqrt() / norm + 1e-6;
    let rel = relative_l2(&r, &tex);
    eprintln!(
        "fractional: worst placement error {worst:.4} voxel, relative L2 {rel:.2e}, bound {bound:.2e}"
    );
    assert!(rel <= bound, "relative L2 {rel} above the bound {bound}");
    assert!(
        bound < 0.3,
        "the bound {bound} is too loose to test anything"
    );
    // The mosaic is the bounding box of the placed fields (within a voxel of the volume).
    assert!(
        r.shape[1].abs_diff(VOL[0]) <= 1 && r.shape[2].abs_diff(VOL[1]) <= 1,
        "{:?}",
        r.shape
    );
}

/// Owner of each mosaic voxel: the field whose centre is nearest (the lattice is regular,
/// so these cells are the rectangles a hard cut through the middle of each overlap gives).
fn owners(r: &StitchReport, ny: usize, nx: usize) -> Array2<usize> {
    let o = [r.origin_um[0] / VOXEL[1], r.origin_um[1] / VOXEL[2]];
    Array2::from_shape_fn((ny, nx), |(y, x)| {
        (0..6)
            .map(|i| {
                let p = placed(r, i);
                let c = [
                    p[0] + (FIELD[0] - 1) as f64 / 2.0,
                    p[1] + (FIELD[1] - 1) as f64 / 2.0,
                ];
                let d = (o[0] + y as f64 - c[0]).hypot(o[1] + x as f64 - c[1]);
                (i, d)
            })
            .fold(
                (0, f64::INFINITY),
                |b, (i, d)| if d < b.1 { (i, d) } else { b },
            )
            .0
    })
}

#[test]
fn feathering_leaves_no_seam_where_a_hard_cut_does() {
    let tex = Texture::new(3, 800);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
    // Each field its own slowly varying background (six waves of 40–120 voxels, as from an
    // imperfect phase reference) and its own faint white noise.
    let m = mosaic(&tex, &[[0.0; 2]; 6], |i, d| {
        let p = true_pos(i);
        let waves: Vec<[f64; 3]> = (0..6)
            .map(|_| {
                let k = std::f64::consts::TAU / rng.gen_range(40.0..120.0);
                let th: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
                [
                    k * th.sin(),
                    k * th.cos(),
                    rng.gen_range(0.0..std::f64::consts::TAU),
                ]
            })
            .collect();
        for ((_, y, x), v) in d.indexed_iter_mut() {
            let (gy, gx) = (p[0] + y as f64, p[1] + x as f64);
            let bg: f64 = waves
                .iter()
                .map(|w| 0.06 * (w[0] * gy + w[1] * gx + w[2]).cos())
                .sum();
            *v += (bg + rng.gen_range(-0.01..0.01)) as f32;
        }
    });
    let mut o = options(&m.root);
    o.refine = false;
    let mut metric = |blend: Blend, name: &str| {
        o.blend = blend;
        o.out = m.root.join(name);
        let r = stitch_fields(&m.fields, &o, &Job::silent()).unwrap();
        let v = read_level0(&r.out);
        let own = owners(&r, r.shape[1], r.shape[2]);
        let ms: Vec<f64> = (0..NZ)
            .map(|z| seam_metric(v.index_axis(ndarray::Axis(0), z), own.view()).unwrap())
            .collect();
        ms.iter().sum::<f64>() / NZ as f64
    };
    let feather = metric(Blend::Feather, "feather");
    let hard = metric(Blend::HardCut, "hard");
    eprintln!("seam metric: feather {feather:.3}, hard cut {hard:.3}");
    assert!(
        (feather - 1.0).abs() < 0.15,
        "feathered seam metric {feather}"
    );
    assert!(
        hard > 1.5 && hard > feather + 0.5,
        "hard cut {hard} vs feather {feather}"
    );
}

#[test]
fn flat_overlap_keeps_its_stage_position_and_far_shifts_are_rejected() {
    let tex = Texture::new(13, 800);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
    // Field 5 is flat (a constant and faint noise); field 3's stage is 7 voxels off in x,
    // beyond the 4 voxels allowed (the others' stage errors differ by under 3 voxels).
    let err = [
        [0.0, 0.0],
        [1.0, -1.0],
        [-1.0, 1.0],
        [0.0, 7.0],
        [1.0, 1.0],
        [1.0, -1.0],
    ];
    let m = mosaic(&tex, &err, |i, d| {
        if i == 5 {
            d.mapv_inplace(|_| 0.3 + rng.gen_range(-0.01..0.01));
        }
    });
    let mut o = options(&m.root);
    o.max_shift_um = 4.0 * VOXEL[1];
    let r = stitch_fields(&m.fields, &o, &Job::silent()).unwrap();
    for p in &r.pairs {
        eprintln!(
            "pair ({}, {}): {:?} confidence {:.3} correction {:?}",
            p.a,
            p.b,
            p.status,
            p.confidence,
            p.correction_vox()
        );
    }
    let of = |f: usize| r.pairs.iter().filter(move |p| p.a == f || p.b == f);
    assert!(of(5).count() >= 2);
    for p in of(5) {
        assert_eq!(p.status, PairStatus::LowConfidence, "{p:?}");
        assert!(p.confidence < o.min_confidence);
    }
    for p in of(3) {
        assert_ne!(p.status, PairStatus::Accepted, "{p:?}");
    }
    let vertical = r.pairs.iter().find(|p| (p.a, p.b) == (0, 3)).unwrap();
    assert_eq!(vertical.status, PairStatus::BeyondMaxShift, "{vertical:?}");
    assert!(
        (vertical.correction_vox()[1] + 7.0).abs() < 0.2,
        "{vertical:?}"
    );
    for f in [3, 5] {
        let nominal = [
            m.fields[f].origin_um[0] / VOXEL[1],
            m.fields[f].origin_um[1] / VOXEL[2],
        ];
        let p = placed(&r, f);
        assert!(
            (p[0] - nominal[0]).abs() < 1e-6 && (p[1] - nominal[1]).abs() < 1e-6,
            "field {f} placed at {p:?}, stage {nominal:?}"
        );
    }
    // The well-textured, in-range fields are still registered.
    for f in [1, 2, 4] {
        let (p, t) = (placed(&r, f), true_pos(f));
        assert!(
            (p[0] - t[0]).abs() <= 0.2 && (p[1] - t[1]).abs() <= 0.2,
            "field {f}: {p:?} vs {t:?}"
        );
    }
}

#[test]
fn bad_fields_are_named() {
    let tex = Texture::new(1, 100);
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("m.zarr");
    let field = |name: &str, voxel: [f64; 3], nz: usize| {
        let path = root.join(format!("fields/{name}"));
        let d = tex.sample([0.0, 0.0], [40, 40]);
        write_image(&path, &d.slice(s![..nz, .., ..]).to_owned(), voxel);
        FieldImage {
            name: name.into(),
            path,
            origin_um: [0.0, 0.0],
        }
    };
    let good = field("good", VOXEL, NZ);
    let o = options(&root);
    let err = |fields: &[FieldImage]| {
        stitch_fields(fields, &o, &Job::silent())
            .unwrap_err()
            .to_string()
    };
    let e = err(&[]);
    assert!(e.contains("empty"), "{e}");
    let mut bad = o.clone();
    bad.min_confidence = f64::NAN;
    let e = stitch_fields(std::slice::from_ref(&good), &bad, &Job::silent()).unwrap_err();
    assert!(e.to_string().contains("min_confidence"), "{e}");
    let missing = FieldImage {
        name: "lost".into(),
        path: root.join("fields/lost"),
        origin_um: [0.0, 30.0],
    };
    let e = err(&[good.clone(), missing]);
    assert!(e.contains("\"lost\"") && e.contains("fields/lost"), "{e}");
    let e = err(&[good.clone(), field("coarse", [0.5, 0.5, 0.5], NZ)]);
    assert!(e.contains("\"coarse\"") && e.contains("voxel size"), "{e}");
    let e = err(&[good.clone(), field("thin", VOXEL, NZ - 2)]);
    assert!(e.contains("\"thin\"") && e.contains("planes"), "{e}");
    let mut nan = good.clone();
    nan.name = "nowhere".into();
    nan.origin_um = [f64::NAN, 0.0];
    let e = err(&[good, nan]);
    assert!(e.contains("\"nowhere\"") && e.contains("not finite"), "{e}");
}

/// Cancels its job once `after` block rows of the blend are done.
struct CancelAfter {
    flag: Arc<AtomicBool>,
    after: u64,
    blending: AtomicBool,
    rows: AtomicU64,
}

impl Progress for CancelAfter {
    fn start(&self, name: &str, _total: u64) {
        self.blending
            .store(name.contains("blend"), Ordering::SeqCst);
    }
    fn inc(&self, n: u64) {
        if self.blending.load(Ordering::SeqCst)
            && self.rows.fetch_add(n, Ordering::SeqCst) + n >= self.after
        {
            self.flag.store(true, Ordering::SeqCst);
        }
    }
    fn finish(&self) {}
}

#[test]
fn cancelled_stitch_resumes_from_its_written_blocks() {
    let tex = Texture::new(7, 800);
    let m = mosaic(&tex, &INTEGER_ERR, |_, _| {});
    let mut o = options(&m.root);
    let whole = stitch_fields(&m.fields, &o, &Job::silent()).unwrap();
    assert_eq!((whole.blocks_written, whole.blocks_resumed), (5 * 7, 0));
    let want = read_level0(&whole.out);

    o.out = m.root.join("again");
    let flag = Arc::new(AtomicBool::new(false));
    let progress = Arc::new(CancelAfter {
        flag: flag.clone(),
        after: 2,
        blending: AtomicBool::new(false),
        rows: AtomicU64::new(0),
    });
    let e = stitch_fields(&m.fields, &o, &Job::new(flag, progress)).unwrap_err();
    assert!(e.to_string().to_lowercase().contains("cancel"), "{e}");
    assert!(
        !o.out.exists(),
        "a cancelled mosaic must not appear under its name"
    );
    o.resume = true;
    // Another placement (rounded positions) must not reuse those blocks.
    let mut other = o.clone();
    other.resample = Resample::Nearest;
    let e = stitch_fields(&m.fields, &other, &Job::silent()).unwrap_err();
    assert!(e.to_string().contains("another output"), "{e}");
    let r = stitch_fields(&m.fields, &o, &Job::silent()).unwrap();
    assert_eq!((r.blocks_resumed, r.blocks_written), (2 * 7, 3 * 7));
    assert_eq!(read_level0(&r.out), want);
}

#[test]
fn zarr_python_reads_the_mosaic_with_its_shape_and_scale() {
    let tex = Texture::new(7, 800);
    let m = mosaic(&tex, &INTEGER_ERR, |_, _| {});
    let mut o = options(&m.root);
    o.resample = Resample::Nearest;
    let r = stitch_fields(&m.fields, &o, &Job::silent()).unwrap();
    let py = pyenv::python("zarr, numpy");
    let script = r#"
import sys, json, zarr, numpy as np
g = zarr.open_group(sys.argv[1], mode="r")
ms = g.attrs["ome"]["multiscales"][0]
out = {"levels": []}
for d in ms["datasets"]:
    a = g[d["path"]]
    scale = [t for t in d["coordinateTransformations"] if t["type"] == "scale"][0]["scale"]
    out["levels"].append({"shape": list(a.shape), "scale": scale})
a0 = np.asarray(g[ms["datasets"][0]["path"]][:], dtype=np.float64)
out["sumsq"] = float((a0 * a0).sum())
out["value"] = float(a0[3, 150, 200])
out["units"] = [ax.get("unit") for ax in ms["axes"]]
print(json.dumps(out))
"#;
    let res = std::process::Command::new(py)
        .args(["-c", script])
        .arg(&r.out)
        .output()
        .unwrap();
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    let levels = v["levels"].as_array().unwrap();
    assert!(levels.len() >= 2, "{v}");
    assert_eq!(levels[0]["shape"], serde_json::json!([NZ, VOL[0], VOL[1]]));
    assert_eq!(levels[0]["scale"], serde_json::json!(VOXEL));
    assert_eq!(
        levels[1]["shape"],
        serde_json::json!([NZ, VOL[0] / 2, VOL[1] / 2])
    );
    assert_eq!(
        v["units"],
        serde_json::json!(["micrometer", "micrometer", "micrometer"])
    );
    // Values against the texture itself, not against our reader.
    let want = tex.sample([150.0, 200.0], [1, 1])[[3, 0, 0]] as f64;
    assert!(
        (v["value"].as_f64().unwrap() - want).abs() < 1e-4,
        "{v} vs {want}"
    );
    let sumsq: f64 = tex
        .sample([0.0, 0.0], VOL)
        .iter()
        .map(|&x| (x as f64).powi(2))
        .sum();
    let got = v["sumsq"].as_f64().unwrap();
    assert!((got - sumsq).abs() < 1e-4 * sumsq, "{v} vs {sumsq}");
}
