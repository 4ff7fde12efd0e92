//! `qobm info` on files written by qobm and by the TIFF writer directly.

mod common;
use common::*;

use qobm_core::{Grid, Volume};

#[test]
fn info_reports_shape_dtype_voxel_and_range() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("ramp.tif");
    let g = Grid::new([3, 4, 5], [0.5, 0.25, 0.125]).unwrap();
    let v = Volume::from_vec(g, (0..60).map(|i| i as f32 - 10.0).collect()).unwrap();
    qobm_core::tiff::write_f32(&p, &v).unwrap();
    let o = qobm(&["info", "--stats", &p.display().to_string()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    assert!(s.contains("dtype:    float32"), "{s}");
    assert!(s.contains("[z, y, x] = [3, 4, 5]"), "{s}");
    assert!(s.contains("[dz, dy, dx] = [0.5, 0.25, 0.125] µm"), "{s}");
    // mean of -10..=49 is 19.5
    assert!(
        s.contains("min -1.000000e1, max 4.900000e1, mean 1.950000e1"),
        "{s}"
    );
    assert!(s.contains("spacing=0.5"), "{s}");
}

#[test]
fn info_on_a_script_written_u16_file() {
    let tmp = tempfile::tempdir().unwrap();
    let f = tmp.path().join("b16.tif");
    let s = script(
        tmp.path(),
        "w.rhai",
        &format!("let v = sphere(grid([4, 8, 8], [1.0, 0.5, 0.5]), #{{ radius_um: 1.0, dn: 300.0 }});\nsave(v, \"{}\", #{{ format: \"u16\" }});\n", f.display()),
    );
    assert_eq!(code(&qobm(&["-q", "run", &s])), 0);
    let o = qobm(&["info", "--stats", &f.display().to_string()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("dtype:    uint16"), "{out}");
    assert!(out.contains("min 0.000000e0, max 3.000000e2"), "{out}");
}

#[test]
fn info_on_a_bad_file_exits_1_with_the_cause() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("junk.tif");
    std::fs::write(&p, b"this is not a tiff file at all").unwrap();
    let o = qobm(&["info", &p.display().to_string()]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("not a TIFF"), "{}", stderr(&o));
}

#[test]
fn info_prints_physical_values_at_their_precision() {
    // 0.11 µm pixels are stored as a 32-bit rational (1/0.11 = 9090909/1000000), which
    // reads back as 0.1100000011...; info prints 0.11.
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("p.tif");
    let g = Grid::new([2, 3, 4], [0.3, 0.11, 0.11]).unwrap();
    let v = Volume::from_vec(g, vec![1.0; 24]).unwrap();
    qobm_core::tiff::write_f32(&p, &v).unwrap();
    let o = qobm(&["info", &p.display().to_string()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    assert!(s.contains("[dz, dy, dx] = [0.3, 0.11, 0.11] µm"), "{s}");
    assert!(
        s.contains("extent:   [z, y, x] = [0.6, 0.33, 0.44] µm"),
        "{s}"
    );
    assert!(!s.contains("min "), "no statistics without --stats: {s}");
}

#[test]
fn info_reads_the_header_only_unless_stats_are_asked_for() {
    // A Deflate file (written by tifffile) whose first compressed stream is corrupted:
    // the header is intact, so `info` works; `--stats` decodes and reports the damage.
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../qobm-core/tests/fixtures/zlib_u16.tif");
    let mut bytes = std::fs::read(src).unwrap();
    let at = bytes
        .windows(2)
        .position(|w| w[0] == 0x78 && matches!(w[1], 0x01 | 0x5e | 0x9c | 0xda))
        .expect("a zlib stream header");
    for b in &mut bytes[at..at + 40] {
        *b ^= 0xa5;
    }
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("broken.tif");
    std::fs::write(&p, &bytes).unwrap();
    let o = qobm(&["info", &p.display().to_string()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    assert!(
        s.contains("compression: deflate") && s.contains("[3, 40, 36]"),
        "{s}"
    );
    let o = qobm(&["info", "--stats", &p.display().to_string()]);
    assert_eq!(code(&o), 1, "{}", stdout(&o));
    assert!(stderr(&o).contains("page 0"), "{}", stderr(&o));
}

/// Writes a `[4, 40, 48]` volume (value = x) through a streaming sink in 16 × 16 blocks.
fn write_streamed(path: &std::path::Path, format: qobm_core::blocks::OutputFormat, big: bool) {
    use qobm_core::blocks::{create_sink, create_tiff_sink, SinkSpec};
    let g = Grid::new([4, 40, 48], [0.5, 0.2, 0.1]).unwrap();
    let spec = SinkSpec {
        path: path.to_path_buf(),
        grid: g,
        format,
        chunk_yx: [16, 16],
        resume: false,
        meta: Default::default(),
    };
    let mut sink = if big {
        create_tiff_sink(&spec, Some(true)).unwrap()
    } else {
        create_sink(&spec).unwrap()
    };
    for y in (0..40).step_by(16) {
        for x in (0..48).step_by(16) {
            let h = 16.min(40 - y);
            let b = ndarray::Array3::from_shape_fn((4, h, 16), |(_, _, i)| (x + i) as f32);
            sink.write_block([0, y, x], b.view()).unwrap();
        }
    }
    sink.finish().unwrap();
}

#[test]
fn info_on_a_streamed_bigtiff() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("dn.tif");
    write_streamed(&p, qobm_core::blocks::OutputFormat::Tiff, true);
    let o = qobm(&["info", "--stats", &p.display().to_string()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    assert!(s.contains("format:   BigTIFF"), "{s}");
    assert!(s.contains("[z, y, x] = [4, 40, 48]"), "{s}");
    assert!(s.contains("[dz, dy, dx] = [0.5, 0.2, 0.1] µm"), "{s}");
    // mean of x over 0..48 is 23.5
    assert!(
        s.contains("min 0.000000e0, max 4.700000e1, mean 2.350000e1"),
        "{s}"
    );
}

#[test]
fn info_on_an_ome_zarr_store_reads_its_levels() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("dn.zarr");
    write_streamed(&p, qobm_core::blocks::OutputFormat::OmeZarr, false);
    // Header only: removing every chunk leaves `info` working.
    for level in ["0", "1"] {
        std::fs::remove_dir_all(p.join(level).join("c")).unwrap();
    }
    let o = qobm(&["info", &p.display().to_string()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = stdout(&o);
    assert!(s.contains("format:   OME-Zarr (NGFF 0.5)"), "{s}");
    assert!(
        s.contains("axes:     [z, y, x] (micrometer, micrometer, micrometer)"),
        "{s}"
    );
    assert!(s.contains("levels:   2"), "{s}");
    assert!(s.contains("shape:    [z, y, x] = [4, 40, 48]"), "{s}");
    assert!(s.contains("voxel:    [z, y, x] = [0.5, 0.2, 0.1]"), "{s}");
    assert!(
        s.contains("level 1:  shape [4, 20, 24], chunks [4, 8, 8], voxel [0.5, 0.4, 0.2]"),
        "{s}"
    );
    let o = qobm(&["info", "--stats", &p.display().to_string()]);
    assert_eq!(code(&o), 1);
    assert!(stderr(&o).contains("TIFF stacks only"), "{}", stderr(&o));
}
