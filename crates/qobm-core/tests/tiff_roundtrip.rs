//! Writer round trips (float32, uint16, two channels, BigTIFF), the exact ImageJ
//! description, atomic replacement, and an independent reader's view of qobm's files
//! (Python `tifffile` from `tests/fixtures/.venv`, which `.ci/run` creates; required when
//! `CI` is set, skipped with a message on a developer machine without it).

mod pyenv;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use qobm_core::tiff::{self, PixelFormat, SampleType, WriteOptions};
use qobm_core::{CoreError, Grid, Volume};

struct Tmp(PathBuf);
impl Tmp {
    fn new(tag: &str) -> Tmp {
        let d = std::env::temp_dir().join(format!("qobm-rt-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Tmp(d)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}
impl Drop for Tmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn vol(shape: [usize; 3], voxel: [f64; 3], f: impl Fn(usize, usize, usize) -> f32) -> Volume<f32> {
    let g = Grid::new(shape, voxel).unwrap();
    let a = ndarray::Array3::from_shape_fn((shape[0], shape[1], shape[2]), |(z, y, x)| f(z, y, x));
    Volume::new(g, a).unwrap()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * b.abs()
}

fn assert_voxel(v: &Volume<f32>, want: [f64; 3]) {
    let got = v.grid().voxel_um();
    assert!(
        (0..3).all(|i| close(got[i], want[i])),
        "voxel {got:?}, want {want:?}"
    );
}

#[test]
fn float32_round_trip_is_bitwise() {
    let t = Tmp::new("f32");
    let p = t.path("a.tif");
    let v = vol([4, 7, 9], [0.5, 0.108, 0.108], |z, y, x| {
        (z as f32 - 1.5) * 1e-3 + (y * 9 + x) as f32 * 0.731 - 7.0
    });
    let mut v = v;
    v.data_mut()[[1, 2, 3]] = f32::NAN;
    v.data_mut()[[2, 3, 4]] = -0.0;
    tiff::write_f32(&p, &v).unwrap();
    let s = tiff::read(&p).unwrap();
    assert_eq!(s.sample, SampleType::F32);
    assert!(!s.bigtiff);
    let b = &s.channels[0];
    assert_eq!(b.shape(), v.shape());
    assert_voxel(b, [0.5, 0.108, 0.108]);
    for (x, y) in v.view().iter().zip(b.view().iter()) {
        assert_eq!(x.to_bits(), y.to_bits());
    }
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(&bytes[..4], b"II\x2a\x00", "small files are classic TIFF");
}

#[test]
fn uint16_round_trip_rounds_and_clamps() {
    let t = Tmp::new("u16");
    let p = t.path("b.tif");
    let vals = [-3.0, 0.4, 0.6, 70000.0, f32::NAN, 123.5, 65535.0, 4095.2];
    let want = [0.0, 0.0, 1.0, 65535.0, 0.0, 124.0, 65535.0, 4095.0];
    let v = vol([2, 2, 2], [2.0, 0.3, 0.3], |z, y, x| {
        vals[z * 4 + y * 2 + x]
    });
    let opts = WriteOptions {
        format: PixelFormat::U16,
        ..Default::default()
    };
    tiff::write(&p, &[&v], &opts).unwrap();
    let s = tiff::read(&p).unwrap();
    assert_eq!(s.sample, SampleType::U16);
    let got: Vec<f32> = s.channels[0].view().iter().copied().collect();
    assert_eq!(got, want);
    assert_voxel(&s.channels[0], [2.0, 0.3, 0.3]);
}

#[test]
fn two_channels_come_back_as_channels() {
    let t = Tmp::new("2c");
    let p = t.path("c.tif");
    let re = vol([3, 4, 5], [0.25, 0.1, 0.2], |z, y, x| {
        (z * 100 + y * 10 + x) as f32
    });
    let im = re.map(|v| -v - 0.5);
    tiff::write(&p, &[&re, &im], &Default::default()).unwrap();
    let s = tiff::read(&p).unwrap();
    assert_eq!(s.channels.len(), 2);
    assert_eq!(s.channels[0].view(), re.view());
    assert_eq!(s.channels[1].view(), im.view());
    assert_voxel(&s.channels[1], [0.25, 0.1, 0.2]);
    // Page order on disk is ImageJ's: channel fastest, then z (page 1 = channel 1, z 0).
    let d = s.description.unwrap();
    assert!(d.contains("images=6\nchannels=2\nslices=3\n"), "{d}");
}

#[test]
fn forced_bigtiff_round_trip() {
    let t = Tmp::new("big");
    let p = t.path("d.tif");
    let a = vol([3, 5, 4], [0.7, 0.2, 0.2], |z, y, x| {
        (z * 20 + y * 4 + x) as f32 * 0.5
    });
    let b = a.map(|v| v + 1000.0);
    for format in [PixelFormat::F32, PixelFormat::U16] {
        let opts = WriteOptions {
            format,
            bigtiff: Some(true),
            ..Default::default()
        };
        tiff::write(&p, &[&a, &b], &opts).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..8], b"II\x2b\x00\x08\x00\x00\x00", "BigTIFF header");
        let s = tiff::read(&p).unwrap();
        assert!(s.bigtiff);
        assert_eq!(s.channels.len(), 2);
        let round = |v: &Volume<f32>| match format {
            PixelFormat::U16 => v.map(|x| x.round()),
            _ => v.clone(),
        };
        assert_eq!(s.channels[0].view(), round(&a).view());
        assert_eq!(s.channels[1].view(), round(&b).view());
        assert_voxel(&s.channels[0], [0.7, 0.2, 0.2]);
    }
}

#[test]
fn exact_imagej_description() {
    let t = Tmp::new("desc");
    let p = t.path("e.tif");
    let a = vol([3, 2, 2], [0.5, 0.1, 0.1], |z, y, x| {
        (z * 4 + y * 2 + x) as f32 - 2.0
    });
    let b = a.map(|v| v * 0.75);
    let mut extra = BTreeMap::new();
    extra.insert("qobm.quantity".to_string(), "dn".to_string());
    let opts = WriteOptions {
        extra,
        ..Default::default()
    };
    tiff::write(&p, &[&a, &b], &opts).unwrap();
    let s = tiff::read(&p).unwrap();
    let want = "ImageJ=1.11a\nimages=6\nchannels=2\nslices=3\nhyperstack=true\nmode=grayscale\n\
                unit=micron\nspacing=0.5\nloop=false\nmin=-2.0\nmax=9.0\nqobm.quantity=dn\n";
    assert_eq!(s.description.as_deref(), Some(want));
    // Extra lines come back as volume metadata.
    assert_eq!(
        s.channels[0]
            .meta()
            .get("qobm.quantity")
            .map(String::as_str),
        Some("dn")
    );
    assert_eq!(
        s.channels[0].meta().get("unit").map(String::as_str),
        Some("micron")
    );

    // A 2D image (one page) and a stack with spacing 1.0: ImageJ leaves those lines out.
    let img = vol([1, 3, 3], [1.0, 0.2, 0.2], |_, y, x| (y * 3 + x) as f32);
    tiff::write_f32(&p, &img).unwrap();
    let d = tiff::read(&p).unwrap().description.unwrap();
    assert_eq!(
        d,
        "ImageJ=1.11a\nhyperstack=true\nmode=grayscale\nunit=micron\nmin=0.0\nmax=8.0\n"
    );
    let st = vol([2, 3, 3], [1.0, 0.2, 0.2], |z, _, _| z as f32);
    tiff::write_f32(&p, &st).unwrap();
    let d = tiff::read(&p).unwrap().description.unwrap();
    assert_eq!(
        d,
        "ImageJ=1.11a\nimages=2\nslices=2\nhyperstack=true\nmode=grayscale\nunit=micron\n\
         loop=false\nmin=0.0\nmax=1.0\n"
    );
    // The public description builder gives the same text.
    assert_eq!(
        tiff::imagej_description(1, 4, 0.25, 0.0, 1.0, &BTreeMap::new()),
        "ImageJ=1.11a\nimages=4\nslices=4\nhyperstack=true\nmode=grayscale\nunit=micron\n\
         spacing=0.25\nloop=false\nmin=0.0\nmax=1.0\n"
    );
}

#[test]
fn bad_write_requests_are_typed_errors() {
    let t = Tmp::new("bad");
    let p = t.path("f.tif");
    let a = vol([2, 2, 2], [1.0, 1.0, 1.0], |_, _, _| 1.0);
    let b = vol([2, 2, 3], [1.0, 1.0, 1.0], |_, _, _| 1.0);
    assert!(matches!(
        tiff::write(&p, &[], &Default::default()),
        Err(CoreError::InvalidParameter { .. })
    ));
    assert!(matches!(
        tiff::write(&p, &[&a, &b], &Default::default()),
        Err(CoreError::ShapeMismatch { .. })
    ));
    for key in ["slices", "a=b", "x\ny", ""] {
        let mut extra = BTreeMap::new();
        extra.insert(key.to_string(), "1".to_string());
        let opts = WriteOptions {
            extra,
            ..Default::default()
        };
        assert!(
            matches!(
                tiff::write(&p, &[&a], &opts),
                Err(CoreError::InvalidParameter { field: "extra", .. })
            ),
            "key {key:?}"
        );
    }
    assert!(!p.exists(), "nothing written on error");
}

#[test]
fn write_replaces_atomically_and_leaves_no_temp_file() {
    let t = Tmp::new("atomic");
    let p = t.path("g.tif");
    std::fs::write(&p, b"old content").unwrap();
    let a = vol([2, 3, 3], [1.0, 1.0, 1.0], |z, y, x| (z + y + x) as f32);
    tiff::write_f32(&p, &a).unwrap();
    assert_eq!(tiff::read_volume(&p).unwrap().view(), a.view());
    let names: Vec<String> = std::fs::read_dir(&t.0)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["g.tif".to_string()]);
    // A directory that does not exist: an I/O error naming the temporary file's place.
    let missing = t.path("no/such/dir/x.tif");
    assert!(matches!(
        tiff::write_f32(&missing, &a),
        Err(CoreError::Io { .. })
    ));
}

/// Python with `tifffile` and `numpy` (see `pyenv`: created when missing, never skipped).
fn tifffile_python() -> PathBuf {
    pyenv::python("tifffile, numpy")
}

fn python_reads(py: &Path, file: &Path) -> String {
    let script = r#"
import sys, tifffile
with tifffile.TiffFile(sys.argv[1]) as t:
    a = t.asarray()
    ij = t.imagej_metadata
    p = t.pages[0]
    xr = p.tags['XResolution'].value
    print(t.is_bigtiff, a.dtype, a.shape, ij.get('channels', 1), ij.get('slices', 1), ij.get('spacing'), ij.get('unit'), '%.6f' % (xr[1] / xr[0]), p.tags['ResolutionUnit'].value, '%.1f' % a.astype('float64').sum(), '%.1f' % a.ravel()[-1])
"#;
    let out = std::process::Command::new(py)
        .args(["-c", script])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn tifffile_reads_qobm_files() {
    let py = tifffile_python();
    let t = Tmp::new("py");
    let p = t.path("h.tif");
    let a = vol([3, 4, 5], [0.5, 0.108, 0.108], |z, y, x| {
        (z * 20 + y * 5 + x) as f32
    });
    let b = a.map(|v| v * 2.0);
    tiff::write(&p, &[&a, &b], &Default::default()).unwrap();
    // ImageJ axes TZCYX: shape (slices, channels, y, x).
    assert_eq!(
        python_reads(&py, &p),
        "False float32 (3, 2, 4, 5) 2 3 0.5 micron 0.108000 1 5310.0 118.0"
    );
    let opts = WriteOptions {
        format: PixelFormat::U16,
        bigtiff: Some(true),
        ..Default::default()
    };
    tiff::write(&p, &[&a], &opts).unwrap();
    assert_eq!(
        python_reads(&py, &p),
        "True uint16 (3, 4, 5) 1 3 0.5 micron 0.108000 1 1770.0 59.0"
    );
}

#[test]
fn concurrent_writers_and_a_reader_never_see_half_a_file() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let t = Tmp::new("concurrent");
    let p = t.path("c.tif");
    let make = |val: f32| vol([6, 32, 32], [1.0, 1.0, 1.0], move |_, _, _| val);
    tiff::write_f32(&p, &make(1.0)).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let reader = {
        let (p, done) = (p.clone(), done.clone());
        std::thread::spawn(move || {
            let mut reads = 0;
            while !done.load(Ordering::Relaxed) || reads == 0 {
                let v = tiff::read_volume(&p).expect("a reader saw an incomplete file");
                let first = v.view()[[0, 0, 0]];
                assert!(first == 1.0 || first == 2.0);
                assert!(v.view().iter().all(|&x| x == first), "mixed content");
                reads += 1;
            }
            reads
        })
    };
    let writers: Vec<_> = [1.0f32, 2.0]
        .into_iter()
        .map(|val| {
            let (p, v) = (p.clone(), make(val));
            std::thread::spawn(move || {
                for _ in 0..15 {
                    tiff::write_f32(&p, &v).unwrap();
                }
            })
        })
        .collect();
    for w in writers {
        w.join().unwrap();
    }
    done.store(true, Ordering::Relaxed);
    assert!(reader.join().unwrap() > 0);
    let left: Vec<_> = std::fs::read_dir(&t.0).unwrap().collect();
    assert_eq!(left.len(), 1, "temporary files left behind");
}
