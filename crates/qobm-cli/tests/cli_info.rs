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
    let o = qobm(&["info", &p.display().to_string()]);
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
    let o = qobm(&["info", &f.display().to_string()]);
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
