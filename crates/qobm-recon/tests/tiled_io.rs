//! The tiled run's reading and writing against the plain path, bit for bit: each tile's
//! normalised differences against `StackReader::read_region_into` plane by plane, the
//! camera offset subtracted and `subtract` applied to the regions (flat field with masked
//! pixels included); and the `dn.tif` / `ri.tif` the background writer streams against the
//! cores of `solve_tile` assembled in memory and `to_ri` of them.

use std::path::{Path, PathBuf};

use ndarray::{s, Array3};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use qobm_core::acquisition::{Acquisition, AcquisitionWriter};
use qobm_core::blocks::OutputFormat;
use qobm_core::progress::Job;
use qobm_core::tiff::{PixelFormat, StackReader};
use qobm_core::{Grid, Optics, Volume};
use qobm_recon::pipeline::{opposed_pairs, Method, ReconOptions};
use qobm_recon::tile::run::{reconstruct_to_dir, TileRequest, Tiled, TiledOutput};
use qobm_recon::{subtract, to_ri, Alpha, Quantity, SubtractOptions};

const VOXEL: [f64; 3] = [0.5, 0.24, 0.24];
const OFFSET: f32 = 100.0;
const SHAPE: [usize; 3] = [6, 150, 170];

fn optics() -> Optics {
    Optics::new(0.72, 1.4, 0.7).unwrap()
}

/// Four 16-bit LED stacks of smooth structure plus noise around 2000 counts (some pixels
/// near the offset, so that a + b ≤ 0 happens after it), camera offset 100 ADU.
fn write_acquisition(dir: &Path) -> PathBuf {
    let _ = std::fs::remove_dir_all(dir);
    let grid = Grid::new(SHAPE, VOXEL).unwrap();
    let mut w = AcquisitionWriter::create(dir, optics(), VOXEL).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    for (name, az) in [("a", 0.0), ("b", 90.0), ("c", 180.0), ("d", 270.0)] {
        let s = Array3::from_shape_fn(SHAPE, |(z, y, x)| {
            let v = 2000.0
                + 300.0
                    * ((y as f32 * 0.11 + az as f32).sin() + (x as f32 * 0.07 + z as f32).cos());
            let dark = (y + 3 * x) % 97 == 0;
            if dark {
                rng.gen_range(90.0..101.0f32)
            } else {
                v + rng.gen_range(-40.0..40.0f32)
            }
        });
        let v = Volume::new(grid, s).unwrap();
        w.write_led(name, az, &v, PixelFormat::U16).unwrap();
    }
    w.set_camera_offset(OFFSET as f64).unwrap();
    w.finish().unwrap();
    dir.to_path_buf()
}

/// A flat field `[1, ny, nx]` near 1 with a few pixels ≤ 0 (masked).
fn flat() -> Volume<f32> {
    let [_, ny, nx] = SHAPE;
    let a = Array3::from_shape_fn((1, ny, nx), |(_, y, x)| {
        if (y * 7 + x) % 211 == 0 {
            0.0
        } else {
            0.8 + 0.4 * ((y * nx + x) % 13) as f32 / 13.0
        }
    });
    Volume::new(Grid::new([1, ny, nx], VOXEL).unwrap(), a).unwrap()
}

fn opts() -> ReconOptions {
    ReconOptions {
        method: Method::Tikhonov,
        alpha: Alpha::Fixed(0.05),
        cache: None,
        flat: Some(flat()),
        ..Default::default()
    }
}

fn request() -> TileRequest {
    TileRequest {
        core: Some([64, 64]),
        overlap: Some(20),
        ..TileRequest::with_budget(u64::MAX)
    }
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("qobm-tiled-io-{name}-{}", std::process::id()))
}

/// The plain path: each plane's region read on its own, the offset subtracted in f32,
/// `subtract` on the two regions with the flat's region, placed in zeros of the tile shape.
fn plain_differences(
    acq: &Acquisition,
    pairs: &[(usize, usize)],
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    tile: [usize; 3],
    at: [usize; 2],
) -> (Vec<Array3<f32>>, u64) {
    let nz = SHAPE[0];
    let g = Grid::new([nz, rows.len(), cols.len()], VOXEL).unwrap();
    let read = |led: usize| {
        let mut r = StackReader::open(&acq.led_path(led).unwrap()).unwrap();
        let mut v = vec![0f32; nz * rows.len() * cols.len()];
        for (z, plane) in v.chunks_exact_mut(rows.len() * cols.len()).enumerate() {
            r.read_region_into::<f32>(0, z, rows.clone(), cols.clone(), plane)
                .unwrap();
        }
        v.iter_mut().for_each(|x| *x -= OFFSET);
        Volume::from_vec(g, v).unwrap()
    };
    let f = flat();
    let fr = f
        .view()
        .slice(s![.., rows.clone(), cols.clone()])
        .to_owned();
    let fr = Volume::new(Grid::new([1, rows.len(), cols.len()], VOXEL).unwrap(), fr).unwrap();
    let so = SubtractOptions {
        flat: Some(fr),
        ..Default::default()
    };
    let mut masked = 0;
    let out = pairs
        .iter()
        .map(|&(i, j)| {
            let d = subtract(&read(i), &read(j), &so).unwrap();
            masked += d.meta()["masked_pixels"].parse::<u64>().unwrap();
            let mut full = Array3::<f32>::zeros(tile);
            full.slice_mut(s![.., at[0]..at[0] + rows.len(), at[1]..at[1] + cols.len()])
                .assign(&d.view());
            full
        })
        .collect();
    (out, masked)
}

fn bits(a: &Array3<f32>) -> Vec<u32> {
    a.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn tile_differences_equal_the_plain_region_read_bit_for_bit() {
    let dir = write_acquisition(&tmp("diff"));
    let acq = Acquisition::read(&dir).unwrap();
    let o = opts();
    let job = Job::silent();
    let mut t = Tiled::prepare(&acq, &o, &request(), None, &job)
        .unwrap()
        .unwrap();
    let l = t.plan().layout.clone();
    assert_eq!(l.counts(), [3, 3]);
    let pairs = opposed_pairs(&acq).unwrap();
    let ts = l.tile_shape();
    // Tikhonov tiles read the field periodically on the untiled solve's padded grid
    let padded = qobm_optics::padded_shape(
        &Grid::new(SHAPE, VOXEL).unwrap(),
        &optics(),
        &qobm_optics::OtfOptions {
            pad_z: o.otf_pad_z,
            ..Default::default()
        },
    );
    let period = [padded[1], padded[2]];
    assert_eq!(t.read_period(), Some(period));
    assert!(period[0] > SHAPE[1] && period[1] > SHAPE[2], "{period:?}");
    let mut total_masked = 0;
    let mut wrapped = 0;
    for idx in 0..l.count() {
        let tile = l.tile(idx);
        // each run of field rows × columns the plain way, summed into zeros (the runs are
        // disjoint): coordinate c of the tile reads field voxel c mod period, zero in the gap
        let runs = |a: usize| {
            let (n, p) = (SHAPE[a + 1], period[a]);
            let c0 = tile.tile_origin[a];
            let mut r: Vec<(std::ops::Range<usize>, usize)> = Vec::new();
            for i in 0..ts[a + 1] {
                let c = (c0 + i as i64).rem_euclid(p as i64) as usize;
                if c >= n {
                    continue;
                }
                match r.last_mut() {
                    Some((f, at)) if *at + f.len() == i && f.end == c => f.end += 1,
                    _ => r.push((c..c + 1, i)),
                }
            }
            r
        };
        let (ry, rx) = (runs(0), runs(1));
        wrapped += (ry.len() > 1 || rx.len() > 1) as usize;
        let mut want = vec![Array3::<f32>::zeros(ts); pairs.len()];
        let mut wm = 0;
        for (rows, oy) in &ry {
            for (cols, ox) in &rx {
                let (w, m) =
                    plain_differences(&acq, &pairs, rows.clone(), cols.clone(), ts, [*oy, *ox]);
                for (a, b) in want.iter_mut().zip(&w) {
                    *a += b;
                }
                wm += m;
            }
        }
        let (got, gm) = t.differences(idx).unwrap();
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.dim(), w.dim(), "tile {idx}");
            assert!(
                bits(g) == bits(w),
                "tile {idx}: differences differ from the plain path"
            );
        }
        assert_eq!(gm, wm, "tile {idx}: masked pixels");
        total_masked += gm;
    }
    // the scene does exercise the mask (dark pixels and flat ≤ 0), and the edge tiles' wrap
    assert!(total_masked > 0);
    assert!(wrapped > 0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn streamed_outputs_equal_the_cores_solved_one_by_one() {
    let dir = write_acquisition(&tmp("out"));
    let out_dir = tmp("out-res");
    let _ = std::fs::remove_dir_all(&out_dir);
    let o = opts();
    let job = Job::silent();
    let out = TiledOutput {
        dir: out_dir.clone(),
        format: OutputFormat::Tiff,
        params: serde_json::Value::Null,
    };
    let (r, files) = reconstruct_to_dir(&dir, &o, &request(), &out, None, &job)
        .unwrap()
        .unwrap();
    assert_eq!((r.tiles_written, r.tiles_skipped), (9, 0));
    assert!(files.iter().any(|f| f.ends_with("dn.tif")));
    // The reference: every tile solved on its own and its core placed in memory.
    let acq = Acquisition::read(&dir).unwrap();
    let mut t = Tiled::prepare(&acq, &o, &request(), None, &job)
        .unwrap()
        .unwrap();
    let l = t.plan().layout.clone();
    let ov = l.overlap();
    let mut dn = Array3::<f32>::from_elem(SHAPE, f32::NAN);
    for idx in 0..l.count() {
        let tile = l.tile(idx);
        let (x, _) = t.solve_tile(idx, Alpha::Fixed(r.alpha.0)).unwrap();
        let [cy, cx] = tile.core_origin;
        let [hy, hx] = tile.core_shape;
        dn.slice_mut(s![.., cy..cy + hy, cx..cx + hx])
            .assign(&x.slice(s![.., ov[0]..ov[0] + hy, ov[1]..ov[1] + hx]));
    }
    assert!(
        dn.iter().all(|v| v.is_finite()),
        "the cores cover the field"
    );
    let dn = Volume::new(Grid::new(SHAPE, VOXEL).unwrap(), dn).unwrap();
    let ri = to_ri(&dn, Quantity::Dn, &acq.optics).unwrap();
    for (name, want) in [("dn.tif", &dn), ("ri.tif", &ri)] {
        let got = qobm_core::tiff::read_volume(&out_dir.join(name)).unwrap();
        assert_eq!(got.shape(), SHAPE);
        assert!(
            bits(&got.view().to_owned()) == bits(&want.view().to_owned()),
            "{name}: streamed pixels differ from the cores solved one by one"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&out_dir).unwrap();
}
