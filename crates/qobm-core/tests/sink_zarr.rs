//! The OME-Zarr sink: Python's `zarr` reads the arrays (every level) and the OME-NGFF
//! metadata back; qobm's own metadata reader agrees; a child process killed with SIGKILL
//! midway and resumed gives the same store, file for file and byte for byte, as an
//! uninterrupted run.

mod sink_common;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use qobm_core::blocks::{create_sink, OutputFormat};
use qobm_core::sink::{partial_path, zarr};
use qobm_core::Grid;
use sink_common::*;

const SHAPE: [usize; 3] = [6, 40, 56];
const CHUNK: [usize; 2] = [16, 16];

fn grid() -> Grid {
    Grid::new(SHAPE, [0.5, 0.25, 0.2]).unwrap()
}

/// Every file under `dir` (relative path → bytes).
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn python_zarr_reads_levels_and_ngff_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dn.zarr");
    let vol = volume(SHAPE);
    let mut sp = spec(&path, grid(), OutputFormat::OmeZarr, CHUNK);
    sp.meta.insert("quantity".into(), "dn".into());
    let mut sink = create_sink(&sp).unwrap();
    write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO);
    assert!(
        !path.exists(),
        "the store appeared under its name before finish"
    );
    assert_eq!(sink.finish().unwrap(), vec![path.clone()]);
    assert!(!partial_path(&path).exists());
    assert!(!path.join(zarr::JOURNAL).exists());

    // qobm's metadata reader.
    let info = zarr::read_info(&path).unwrap();
    assert_eq!(info.version, "0.5");
    assert_eq!(info.axes, ["z", "y", "x"]);
    assert_eq!(info.units, ["micrometer"; 3]);
    assert_eq!(info.levels.len(), 2);
    assert_eq!(info.levels[0].shape, [6, 40, 56]);
    assert_eq!(info.levels[1].shape, [6, 20, 28]);
    assert_eq!(info.levels[0].chunks, [6, 16, 16]);
    assert_eq!(info.levels[1].chunks, [6, 8, 8]);
    assert_eq!(info.levels[1].scale, [0.5, 0.5, 0.4]);

    let py = python("zarr, numpy");
    let raw = dir.path().join("raw.f32");
    let bytes: Vec<u8> = vol.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&raw, bytes).unwrap();
    let script = r#"
import sys, numpy, zarr
g = zarr.open_group(sys.argv[1], mode='r')
ome = g.attrs['ome']
ms = ome['multiscales'][0]
print(g.metadata.zarr_format, ome['version'], [(a['name'], a['type'], a['unit']) for a in ms['axes']], g.attrs['qobm'])
want = numpy.fromfile(sys.argv[2], dtype='<f4').reshape(6, 40, 56)
# Level 1 computed here, independently: the mean of each 2 x 2 group in y and x.
half = want.astype('f8').reshape(6, 20, 2, 28, 2).mean(axis=(2, 4))
for ds, ref in zip(ms['datasets'], [want, half]):
    a = g[ds['path']]
    t = ds['coordinateTransformations']
    print(ds['path'], a.shape, a.chunks, a.dtype, [c.to_dict()['name'] for c in a.compressors],
          list(a.metadata.dimension_names), t[0]['scale'], t[1]['translation'],
          float(numpy.abs(a[...].astype('f8') - ref).max()))
"#;
    let out = run_python(&py, script, &[&path, &raw]);
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(
        lines[0],
        "3 0.5 [('z', 'space', 'micrometer'), ('y', 'space', 'micrometer'), ('x', 'space', 'micrometer')] {'quantity': 'dn'}"
    );
    let level = |l: &str| -> (String, f64) {
        let (head, err) = l.rsplit_once(' ').unwrap();
        (head.to_string(), err.parse().unwrap())
    };
    let (l0, e0) = level(lines[1]);
    assert_eq!(
        l0,
        "0 (6, 40, 56) (6, 16, 16) float32 ['zstd'] ['z', 'y', 'x'] [0.5, 0.25, 0.2] [0.0, 0.0, 0.0]"
    );
    assert_eq!(e0, 0.0, "level 0 must be exact");
    let (l1, e1) = level(lines[2]);
    assert_eq!(
        l1,
        "1 (6, 20, 28) (6, 8, 8) float32 ['zstd'] ['z', 'y', 'x'] [0.5, 0.5, 0.4] [0.0, 0.125, 0.1]"
    );
    assert!(e1 <= 1e-8, "level 1 differs from the 2 x 2 mean by {e1}");
}

#[test]
fn child_for_resume() {
    // Only does something when run as the child of `killed_run_resumes_to_an_identical_store`.
    if let Some(out) = std::env::var_os(CHILD_ENV) {
        child_writes_forever(&spec(out.as_ref(), grid(), OutputFormat::OmeZarr, CHUNK));
    }
}

#[test]
fn killed_run_resumes_to_an_identical_store() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume(SHAPE);
    // Same name in another folder (the multiscale's name is the store's).
    std::fs::create_dir(dir.path().join("ref")).unwrap();
    let reference = dir.path().join("ref/dn.zarr");
    let mut sink = create_sink(&spec(&reference, grid(), OutputFormat::OmeZarr, CHUNK)).unwrap();
    write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO);
    sink.finish().unwrap();

    let path = dir.path().join("dn.zarr");
    let journal = partial_path(&path).join(zarr::JOURNAL);
    run_child_and_kill("child_for_resume", &path, &journal, 3);
    assert!(
        !path.exists(),
        "a killed run left a store that looks complete"
    );

    let mut sp = spec(&path, grid(), OutputFormat::OmeZarr, CHUNK);
    sp.resume = true;
    let mut sink = create_sink(&sp).unwrap();
    let skipped = write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO);
    let total = blocks(&grid(), CHUNK).len();
    assert!(
        (3..=total).contains(&skipped),
        "skipped {skipped} of {total}"
    );
    sink.finish().unwrap();
    let (a, b) = (tree(&path), tree(&reference));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(v == &b[k], "{k} differs after resuming");
    }
    // 12 blocks x (level 0 + level 1) chunk files, plus the group's and the two arrays'
    // metadata.
    assert_eq!(a.len(), 12 * 2 + 3);
}
