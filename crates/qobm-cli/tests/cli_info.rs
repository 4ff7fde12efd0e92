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
