//! Files written by an independent writer (Python `tifffile`, checked-in fixtures made by
//! `tests/fixtures/make_fixtures.py`) read back with the right shape, type, values and
//! voxel size.

use std::path::PathBuf;

use qobm_core::tiff::{self, SampleType, TiffError};
use qobm_core::CoreError;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The fixture script's pattern: (1000 c + 100 z + 10 y + x) % 65521.
fn pattern(c: usize, z: usize, y: usize, x: usize) -> f64 {
    ((1000 * c + 100 * z + 10 * y + x) % 65521) as f64
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * b.abs().max(1.0)
}

#[test]
fn imagej_zstack_float32_with_spacing() {
    let s = tiff::read(&fixture("ij_zstack_f32.tif")).unwrap();
    assert_eq!(s.sample, SampleType::F32);
    assert!(!s.bigtiff);
    assert_eq!(s.channels.len(), 1);
    let v = &s.channels[0];
    assert_eq!(v.shape(), [5, 12, 16]);
    let [dz, dy, dx] = v.grid().voxel_um();
    assert!(
        close(dz, 0.5) && close(dy, 0.25) && close(dx, 0.25),
        "voxel {:?}",
        v.grid().voxel_um()
    );
    for ((z, y, x), &val) in v.view().indexed_iter() {
        assert_eq!(val as f64, pattern(0, z, y, x) * 0.25, "at {z},{y},{x}");
    }
    assert!(s.description.unwrap().starts_with("ImageJ="));
}

#[test]
fn imagej_hyperstack_uint16_two_channels() {
    let s = tiff::read(&fixture("ij_zcyx_u16.tif")).unwrap();
    assert_eq!(s.sample, SampleType::U16);
    assert_eq!(s.channels.len(), 2);
    for (c, v) in s.channels.iter().enumerate() {
        assert_eq!(v.shape(), [4, 10, 14]);
        let [dz, dy, dx] = v.grid().voxel_um();
        assert!(
            close(dz, 0.3) && close(dy, 0.2) && close(dx, 0.1),
            "voxel {:?}",
            v.grid().voxel_um()
        );
        for ((z, y, x), &val) in v.view().indexed_iter() {
            assert_eq!(
                val as f64,
                pattern(c, z, y, x),
                "channel {c} at {z},{y},{x}"
            );
        }
    }
    // Single-volume reading refuses a two-channel file.
    match tiff::read_volume(&fixture("ij_zcyx_u16.tif")) {
        Err(CoreError::Tiff {
            kind: TiffError::ImageJ(_),
            ..
        }) => {}
        other => panic!("expected a channel-count error, got {other:?}"),
    }
}

#[test]
fn plain_big_endian_tiled_uint16() {
    let v = tiff::read_volume(&fixture("plain_be_tiled_u16.tif")).unwrap();
    assert_eq!(v.shape(), [3, 40, 36]);
    assert_eq!(v.grid().voxel_um(), [1.0, 1.0, 1.0]);
    for ((z, y, x), &val) in v.view().indexed_iter() {
        assert_eq!(val as f64, pattern(0, z, y, x), "at {z},{y},{x}");
    }
}

#[test]
fn bigtiff_float32() {
    let s = tiff::read(&fixture("bigtiff_f32.tif")).unwrap();
    assert!(s.bigtiff);
    let v = &s.channels[0];
    assert_eq!(v.shape(), [3, 8, 9]);
    for ((z, y, x), &val) in v.view().indexed_iter() {
        assert_eq!(val as f64, pattern(0, z, y, x) - 50.0);
    }
}

#[test]
fn other_sample_types_are_converted() {
    let cases: [(&str, SampleType, [usize; 3]); 4] = [
        ("plain_i16_strips.tif", SampleType::I16, [2, 7, 5]),
        ("plain_f64.tif", SampleType::F64, [1, 6, 7]),
        ("plain_u8.tif", SampleType::U8, [2, 6, 7]),
        ("plain_u32.tif", SampleType::U32, [2, 6, 7]),
    ];
    for (name, sample, shape) in cases {
        let s = tiff::read(&fixture(name)).unwrap();
        assert_eq!(s.sample, sample, "{name}");
        let v = &s.channels[0];
        assert_eq!(v.shape(), shape, "{name}");
        for ((z, y, x), &val) in v.view().indexed_iter() {
            let p = pattern(0, z, y, x);
            let want = match sample {
                SampleType::I16 => p - 300.0,
                SampleType::F64 => p / 8.0,
                SampleType::U8 => p % 256.0,
                _ => p * 1000.0,
            };
            assert_eq!(val as f64, want, "{name} at {z},{y},{x}");
        }
    }
}

#[test]
fn zlib_compressed_is_a_typed_unsupported_compression_error() {
    match tiff::read(&fixture("zlib_u16.tif")) {
        Err(CoreError::Tiff {
            kind:
                TiffError::UnsupportedCompression {
                    page: 0,
                    compression: 8,
                },
            path,
        }) => {
            assert!(path.ends_with("zlib_u16.tif"));
        }
        other => panic!("expected unsupported compression 8, got {other:?}"),
    }
}

#[test]
fn bigtiff_big_endian_int32_strips() {
    let s = tiff::read(&fixture("bigtiff_be_i32.tif")).unwrap();
    assert!(s.bigtiff);
    assert_eq!(s.sample, SampleType::I32);
    let v = &s.channels[0];
    assert_eq!(v.shape(), [2, 5, 6]);
    for ((z, y, x), &val) in v.view().indexed_iter() {
        assert_eq!(val as f64, pattern(0, z, y, x) - 2000.0);
    }
}

#[test]
fn imagej_frames_fold_into_z_after_slices() {
    // T=2, Z=3, C=2; value = 1000 c + 1000 t + 100 z + 10 y + x.
    let s = tiff::read(&fixture("ij_tzcyx_f32.tif")).unwrap();
    assert_eq!(s.channels.len(), 2);
    for (c, v) in s.channels.iter().enumerate() {
        assert_eq!(v.shape(), [6, 4, 5]);
        assert_eq!(v.meta().get("frames").map(String::as_str), Some("2"));
        let [dz, dy, dx] = v.grid().voxel_um();
        assert!(close(dz, 1.5) && close(dy, 0.5) && close(dx, 0.5));
        for ((k, y, x), &val) in v.view().indexed_iter() {
            let (t, z) = (k / 3, k % 3);
            let want = 1000 * c + 1000 * t + 100 * z + 10 * y + x;
            assert_eq!(val, want as f32, "channel {c} t {t} z {z} y {y} x {x}");
        }
    }
}
