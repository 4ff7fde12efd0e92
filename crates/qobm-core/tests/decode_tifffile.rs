//! Files written by an independent writer (Python `tifffile`, checked-in fixtures made by
//! `tests/fixtures/make_fixtures.py`) read back with the right shape, type, values and
//! voxel size — uncompressed and Deflate / LZW / PackBits compressed, in strips and tiles,
//! whole and by plane and region.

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

/// Fixture 3's pattern, as the compressed fixtures hold it.
fn check_compressed(name: &str, sample: SampleType, f: impl Fn(f64) -> f64) {
    let s = tiff::read(&fixture(name)).unwrap();
    assert_eq!(s.sample, sample, "{name}");
    let v = &s.channels[0];
    assert_eq!(v.shape(), [3, 40, 36], "{name}");
    for ((z, y, x), &val) in v.view().indexed_iter() {
        assert_eq!(val as f64, f(pattern(0, z, y, x)), "{name} at {z},{y},{x}");
    }
}

#[test]
fn deflate_lzw_and_packbits_compressed_files() {
    use qobm_core::tiff::Compression;
    check_compressed("zlib_u16.tif", SampleType::U16, |p| p);
    check_compressed("lzw_pred_u16.tif", SampleType::U16, |p| p);
    check_compressed("packbits_be_u16.tif", SampleType::U16, |p| p);
    check_compressed("zlib_tiled_f32.tif", SampleType::F32, |p| p * 0.5 - 7.0);
    let compression = |n: &str| {
        tiff::StackReader::open(&fixture(n))
            .unwrap()
            .header()
            .compression
    };
    assert_eq!(compression("zlib_u16.tif"), Compression::Deflate);
    assert_eq!(compression("lzw_pred_u16.tif"), Compression::Lzw);
    assert_eq!(compression("packbits_be_u16.tif"), Compression::PackBits);
    assert_eq!(compression("plain_be_tiled_u16.tif"), Compression::None);
}

#[test]
fn regions_match_the_whole_plane_in_every_layout() {
    // Uncompressed strips and tiles, compressed strips (3 strip sizes) and tiles; regions
    // inside one chunk, across chunk borders, single rows/columns and the whole plane.
    let regions = [
        (0..40, 0..36),
        (3..4, 0..36),
        (5..23, 7..8),
        (14..33, 10..35),
        (39..40, 35..36),
        (0..1, 0..1),
        (16..32, 16..32),
    ];
    for name in [
        "plain_be_tiled_u16.tif",
        "zlib_u16.tif",
        "lzw_pred_u16.tif",
        "packbits_be_u16.tif",
        "zlib_tiled_f32.tif",
    ] {
        let whole = tiff::read_volume(&fixture(name)).unwrap();
        let mut r = tiff::StackReader::open(&fixture(name)).unwrap();
        assert_eq!(r.header().shape, [3, 40, 36]);
        for z in [2, 0, 1] {
            let plane = r.read_plane_f32(z).unwrap();
            let want: Vec<f32> = whole
                .view()
                .index_axis(ndarray::Axis(0), z)
                .iter()
                .copied()
                .collect();
            assert_eq!(plane, want, "{name} plane {z}");
            for (rows, cols) in regions.clone() {
                let got = r.read_region_f32(z, rows.clone(), cols.clone()).unwrap();
                let mut want = Vec::new();
                for y in rows.clone() {
                    for x in cols.clone() {
                        want.push(whole.view()[[z, y, x]]);
                    }
                }
                assert_eq!(got, want, "{name} z {z} rows {rows:?} cols {cols:?}");
            }
        }
    }
}

#[test]
fn sixteen_bit_planes_stay_sixteen_bit() {
    let mut r = tiff::StackReader::open(&fixture("ij_zcyx_u16.tif")).unwrap();
    let h = r.header().clone();
    assert_eq!((h.channels, h.shape), (2, [4, 10, 14]));
    // Channel 1, plane 3, exactly as stored.
    let p: Vec<u16> = r.read_plane(1, 3).unwrap();
    for (i, &v) in p.iter().enumerate() {
        assert_eq!(v as f64, pattern(1, 3, i / 14, i % 14));
    }
    let v = r.read_volume_u16(0).unwrap();
    assert_eq!(v.view()[[2, 9, 13]] as f64, pattern(0, 2, 9, 13));
    assert!((v.grid().voxel_um()[0] - 0.3).abs() < 1e-9);
    // u16 from a float file is a typed error, not a silent rounding.
    let mut f = tiff::StackReader::open(&fixture("zlib_tiled_f32.tif")).unwrap();
    match f.read_plane_u16(0) {
        Err(CoreError::Tiff {
            kind:
                TiffError::SampleType {
                    file: SampleType::F32,
                    requested: "uint16",
                },
            ..
        }) => {}
        other => panic!("expected a sample-type error, got {other:?}"),
    }
    // Out-of-range requests are typed errors too.
    assert!(matches!(
        r.read_plane_f32(4),
        Err(CoreError::InvalidParameter { field: "z", .. })
    ));
    assert!(matches!(
        r.read_region_f32(0, 5..11, 0..3),
        Err(CoreError::InvalidParameter { field: "rows", .. })
    ));
    assert!(matches!(
        r.read_region_into::<f32>(2, 0, 0..1, 0..1, &mut [0.0]),
        Err(CoreError::InvalidParameter {
            field: "channel",
            ..
        })
    ));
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

#[test]
fn a_region_read_decodes_only_the_tiles_it_touches() {
    // Corrupt the Deflate stream of the last tile of page 0 (rows 32..40, columns 32..36):
    // regions away from it still read (so that tile is never decoded), the whole plane
    // fails with a typed error naming the page, and the other pages are untouched.
    let src = fixture("zlib_tiled_f32.tif");
    let mut bytes = std::fs::read(&src).unwrap();
    let mut dec = ::tiff::decoder::Decoder::new(std::fs::File::open(&src).unwrap()).unwrap();
    let offsets = dec.get_tag_u64_vec(::tiff::tags::Tag::TileOffsets).unwrap();
    let counts = dec
        .get_tag_u64_vec(::tiff::tags::Tag::TileByteCounts)
        .unwrap();
    assert_eq!(offsets.len(), 9, "3 x 3 tiles of 16 x 16");
    let (off, n) = (offsets[8] as usize, counts[8] as usize);
    for b in &mut bytes[off..off + n] {
        *b ^= 0x5a;
    }
    let dir = std::env::temp_dir().join(format!("qobm-tile-skip-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("t.tif");
    std::fs::write(&p, &bytes).unwrap();
    let mut r = tiff::StackReader::open(&p).unwrap();
    let got = r.read_region_f32(0, 3..30, 0..36).unwrap();
    for (i, &v) in got.iter().enumerate() {
        let (y, x) = (3 + i / 36, i % 36);
        assert_eq!(v as f64, pattern(0, 0, y, x) * 0.5 - 7.0);
    }
    assert!(r.read_region_f32(0, 0..40, 0..31).is_ok());
    match r.read_plane_f32(0) {
        Err(CoreError::Tiff {
            kind: TiffError::Decode { page: 0, .. },
            ..
        }) => {}
        other => panic!("expected a decode error on page 0, got {other:?}"),
    }
    assert_eq!(
        r.read_plane_f32(2).unwrap()[0] as f64,
        pattern(0, 2, 0, 0) * 0.5 - 7.0
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
