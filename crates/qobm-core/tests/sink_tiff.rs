//! The streaming TIFF sink: blocks in any order give a stack that qobm's `StackReader`
//! (whole and by region) and Python's `tifffile` read back exactly, classic and BigTIFF;
//! nothing appears under the final name before `finish`; a child process killed with
//! SIGKILL midway and resumed gives the same bytes as an uninterrupted run.

mod sink_common;

use std::time::Duration;

use qobm_core::blocks::{create_sink, create_tiff_sink, OutputFormat};
use qobm_core::sink::partial_path;
use qobm_core::tiff::StackReader;
use qobm_core::Grid;
use sink_common::*;

const SHAPE: [usize; 3] = [5, 37, 29];
const CHUNK: [usize; 2] = [16, 12];

fn grid() -> Grid {
    Grid::new(SHAPE, [0.5, 0.25, 0.2]).unwrap()
}

#[test]
fn blocks_in_any_order_read_back_whole_and_by_region() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume(SHAPE);
    for big in [false, true] {
        let path = dir.path().join(format!("dn{big}.tif"));
        let spec = spec(&path, grid(), OutputFormat::Tiff, CHUNK);
        let mut sink = create_tiff_sink(&spec, Some(big)).unwrap();
        assert_eq!(write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO), 0);
        assert!(!path.exists(), "the final name appeared before finish");
        assert!(partial_path(&path).exists());
        assert_eq!(sink.finish().unwrap(), vec![path.clone()]);
        assert!(!partial_path(&path).exists());

        let mut r = StackReader::open(&path).unwrap();
        let h = r.header().clone();
        assert_eq!(h.shape, SHAPE);
        assert_eq!(h.bigtiff, big);
        for (a, b) in h.voxel_um.iter().zip([0.5, 0.25, 0.2]) {
            assert!((a - b).abs() < 1e-6, "voxel {:?}", h.voxel_um);
        }
        let back = r.read_volume::<f32>(0).unwrap();
        assert_eq!(back.view(), vol.view());
        // A rectangle across four blocks of plane 3.
        let reg = r.read_region_f32(3, 10..30, 5..20).unwrap();
        let want: Vec<f32> = (10..30)
            .flat_map(|y| (5..20).map(move |x| pattern(3, y, x)))
            .collect();
        assert_eq!(reg, want);
    }
}

#[test]
fn tifffile_reads_the_stack_with_its_imagej_scale() {
    let py = python("tifffile, numpy");
    let dir = tempfile::tempdir().unwrap();
    let vol = volume(SHAPE);
    let script = r#"
import sys, numpy, tifffile
with tifffile.TiffFile(sys.argv[1]) as t:
    a = t.asarray()
    ij = t.imagej_metadata
    xr = t.pages[0].tags['XResolution'].value
    yr = t.pages[0].tags['YResolution'].value
    want = numpy.fromfile(sys.argv[2], dtype='<f4').reshape(a.shape)
    print(t.is_bigtiff, t.is_imagej, a.dtype, a.shape, ij.get('slices'), ij.get('spacing'), ij.get('unit'),
          '%.6f %.6f' % (xr[1] / xr[0], yr[1] / yr[0]), bool((a == want).all()))
    print(repr(float(ij['min'])), repr(float(ij['max'])), repr(float(a.min())), repr(float(a.max())))
"#;
    let raw = dir.path().join("raw.f32");
    let bytes: Vec<u8> = vol.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&raw, bytes).unwrap();
    let (lo, hi) = vol
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    for big in [false, true] {
        let path = dir.path().join("dn.tif");
        let mut sink =
            create_tiff_sink(&spec(&path, grid(), OutputFormat::Tiff, CHUNK), Some(big)).unwrap();
        write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO);
        sink.finish().unwrap();
        let out = run_python(&py, script, &[&path, &raw]);
        let (fields, range) = out.split_once('\n').unwrap();
        let big_py = if big { "True" } else { "False" };
        assert_eq!(
            fields,
            format!("{big_py} True float32 (5, 37, 29) 5 0.5 micron 0.200000 0.250000 True")
        );
        // The description's display range is the data's range (ImageJ's min/max).
        let r: Vec<f64> = range.split(' ').map(|v| v.parse().unwrap()).collect();
        assert_eq!(r[2..], [lo as f64, hi as f64], "{range}");
        for (ij, data) in [(r[0], lo), (r[1], hi)] {
            assert!(
                (ij - data as f64).abs() <= 1e-6 * (data as f64).abs(),
                "{range}"
            );
        }
    }
}

#[test]
fn child_for_resume() {
    // Only does something when run as the child of `killed_run_resumes_to_identical_bytes`.
    if let Some(out) = std::env::var_os(CHILD_ENV) {
        let spec = spec(out.as_ref(), grid(), OutputFormat::Tiff, [8, 8]);
        child_writes_forever(&spec);
    }
}

#[test]
fn killed_run_resumes_to_identical_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume(SHAPE);
    let chunk = [8, 8];
    // Reference: one uninterrupted run.
    let reference = dir.path().join("ref.tif");
    let mut sink = create_sink(&spec(&reference, grid(), OutputFormat::Tiff, chunk)).unwrap();
    write_all(sink.as_mut(), &vol, chunk, Duration::ZERO);
    sink.finish().unwrap();

    let path = dir.path().join("dn.tif");
    let journal = qobm_core::sink::journal_path(&partial_path(&path));
    run_child_and_kill("child_for_resume", &path, &journal, 4);
    assert!(
        !path.exists(),
        "a killed run left a file that looks complete"
    );
    let text = std::fs::read_to_string(&journal).unwrap();
    assert!(text.lines().count() >= 5, "{text}");

    let mut resumed = spec(&path, grid(), OutputFormat::Tiff, chunk);
    resumed.resume = true;
    let mut sink = create_sink(&resumed).unwrap();
    let skipped = write_all(sink.as_mut(), &vol, chunk, Duration::ZERO);
    let total = blocks(&grid(), chunk).len();
    assert!(
        (4..=total).contains(&skipped),
        "skipped {skipped} of {total}"
    );
    sink.finish().unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        std::fs::read(&reference).unwrap()
    );
}

#[test]
fn a_block_changed_on_disk_is_not_trusted_and_gaps_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume(SHAPE);
    let path = dir.path().join("dn.tif");
    let reference = dir.path().join("ref.tif");
    let mut sink = create_sink(&spec(&reference, grid(), OutputFormat::Tiff, CHUNK)).unwrap();
    write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO);
    sink.finish().unwrap();

    // A run that stops after two blocks (its sink dropped without finish).
    let mut sp = spec(&path, grid(), OutputFormat::Tiff, CHUNK);
    let mut sink = create_sink(&sp).unwrap();
    let bl = blocks(&grid(), CHUNK);
    for &(o, sh) in &bl[..2] {
        let b = vol.slice(ndarray::s![.., o[1]..o[1] + sh[1], o[2]..o[2] + sh[2]]);
        sink.write_block(o, b).unwrap();
    }
    // Finishing with gaps is refused and keeps the partial file.
    let err = sink.finish().unwrap_err().to_string();
    assert!(err.contains("do not cover"), "{err}");
    let partial = partial_path(&path);
    assert!(partial.exists() && !path.exists());
    // Flip one byte of the first block's first sample (plane 0).
    let (o, _) = bl[0];
    let bytes = std::fs::read(&partial).unwrap();
    let data_start = bytes.len() - SHAPE.iter().product::<usize>() * 4;
    let at = data_start + ((o[1] * SHAPE[2] + o[2]) * 4);
    let mut bytes = bytes;
    bytes[at] ^= 0x55;
    std::fs::write(&partial, bytes).unwrap();

    sp.resume = true;
    let mut sink = create_sink(&sp).unwrap();
    assert!(!sink.has_block(bl[0].0, bl[0].1).unwrap());
    assert!(sink.has_block(bl[1].0, bl[1].1).unwrap());
    // An overlapping block is refused.
    let b = vol.slice(ndarray::s![.., 0..4, 0..4]);
    let (o1, _) = bl[1];
    let err = sink.write_block(o1, b).unwrap_err().to_string();
    assert!(err.contains("overlaps"), "{err}");
    assert_eq!(write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO), 1);
    sink.finish().unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        std::fs::read(&reference).unwrap()
    );
}

#[test]
fn nan_is_refused_with_its_voxel_and_bad_meta_with_its_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dn.tif");
    let mut sp = spec(&path, grid(), OutputFormat::Tiff, CHUNK);
    let mut sink = create_sink(&sp).unwrap();
    let mut b = volume([5, 16, 12]);
    b[[2, 3, 4]] = f32::NAN;
    let err = sink
        .write_block([0, 16, 12], b.view())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("[2, 19, 16]") && err.contains("not finite"),
        "{err}"
    );
    sp.meta.insert("slices".into(), "3".into());
    let err = create_sink(&sp).err().unwrap().to_string();
    assert!(err.contains("slices=3"), "{err}");
}

/// Write throughput of both streaming sinks against one plain `write_all` (+ `sync_all`)
/// of the same bytes, in this process, at 64 × 1024 × 1024 float32 (256 MiB) in 256 × 256
/// blocks. A measurement, not a check: run with
/// `cargo test -p qobm-core --test sink_tiff -- --ignored --nocapture throughput`.
#[test]
#[ignore = "benchmark: writes 256 MiB per sink and a plain copy; run with --ignored --nocapture"]
fn throughput_against_plain_write_all() {
    use rand::Rng;
    use rand_xoshiro::rand_core::SeedableRng;
    use std::io::Write;
    use std::time::Instant;
    let shape = [64, 1024, 1024];
    let chunk = [256, 256];
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
    // A smooth field plus noise at 1e-4, like a reconstructed Δn (not all-compressible).
    let vol = ndarray::Array3::from_shape_fn(shape, |(z, y, x)| {
        pattern(z, y, x) + rng.gen_range(-1e-4f32..1e-4)
    });
    let mb = (vol.len() * 4) as f64 / 1e6;
    let dir = tempfile::tempdir_in(std::env::temp_dir()).unwrap();
    let g = Grid::new(shape, [0.5, 0.1, 0.1]).unwrap();

    let t = Instant::now();
    let bytes: Vec<u8> = vol.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let mut f = std::fs::File::create(dir.path().join("plain.raw")).unwrap();
    f.write_all(&bytes).unwrap();
    f.sync_all().unwrap();
    let plain = mb / t.elapsed().as_secs_f64();
    drop(bytes);
    println!("plain write_all + sync_all: {plain:.0} MB/s ({mb:.0} MB)");

    for (name, format) in [
        ("tiff", OutputFormat::Tiff),
        ("ome-zarr", OutputFormat::OmeZarr),
    ] {
        let path = dir.path().join(format!("out.{name}"));
        let t = Instant::now();
        let mut sink = create_sink(&spec(&path, g, format, chunk)).unwrap();
        write_all(sink.as_mut(), &vol, chunk, Duration::ZERO);
        sink.finish().unwrap();
        let rate = mb / t.elapsed().as_secs_f64();
        let on_disk = du(&path) as f64 / 1e6;
        println!(
            "{name} sink: {rate:.0} MB/s = {:.2} x plain; {on_disk:.0} MB on disk",
            rate / plain
        );
    }
}

/// Bytes of a file or of every file under a folder.
fn du(p: &std::path::Path) -> u64 {
    if p.is_dir() {
        std::fs::read_dir(p)
            .unwrap()
            .map(|e| du(&e.unwrap().path()))
            .sum()
    } else {
        std::fs::metadata(p).unwrap().len()
    }
}
