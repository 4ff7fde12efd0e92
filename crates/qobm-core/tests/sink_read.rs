//! `BlockSink::read_block`: every sink (streaming TIFF, OME-Zarr level 0, memory) reads back
//! bit for bit what was written in this run, and — after an interrupted run (the sink
//! dropped without `finish`) and a resume — what the interrupted run journaled; a block
//! never written, or one whose bytes changed on disk, is an error naming the output.

mod sink_common;

use std::time::Duration;

use ndarray::{s, Array3};
use qobm_core::blocks::{create_sink, BlockSink, MemSink, OutputFormat};
use qobm_core::sink::partial_path;
use qobm_core::Grid;
use sink_common::*;

const SHAPE: [usize; 3] = [5, 40, 48];
const CHUNK: [usize; 2] = [16, 16];

fn grid() -> Grid {
    Grid::new(SHAPE, [0.5, 0.25, 0.2]).unwrap()
}

/// Reads every block of the tiling back and compares it with `vol`, bit for bit.
fn assert_reads_back(sink: &dyn BlockSink, vol: &Array3<f32>, only: &[([usize; 3], [usize; 3])]) {
    for &(o, sh) in only {
        let mut out = Array3::from_elem(sh, f32::NAN);
        sink.read_block(o, out.view_mut()).unwrap();
        let want = vol.slice(s![.., o[1]..o[1] + sh[1], o[2]..o[2] + sh[2]]);
        let same = out
            .iter()
            .zip(want.iter())
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "block {o:?} + {sh:?} reads back different bits");
    }
}

#[test]
fn every_sink_reads_back_what_it_wrote_and_refuses_blocks_it_never_had() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume(SHAPE);
    let all = blocks(&grid(), CHUNK);
    let mut sinks: Vec<(String, Box<dyn BlockSink>)> =
        vec![("MemSink".into(), Box::new(MemSink::new(grid())))];
    for (fmt, ext) in [(OutputFormat::Tiff, "tif"), (OutputFormat::OmeZarr, "zarr")] {
        let path = dir.path().join(format!("dn.{ext}"));
        sinks.push((
            path.display().to_string(),
            create_sink(&spec(&path, grid(), fmt, CHUNK)).unwrap(),
        ));
    }
    for (name, mut sink) in sinks {
        // Half the blocks written: those read back, the others are refused by name.
        let (done, todo) = all.split_at(all.len() / 2);
        for &(o, sh) in done {
            let b = vol.slice(s![.., o[1]..o[1] + sh[1], o[2]..o[2] + sh[2]]);
            sink.write_block(o, b).unwrap();
        }
        assert_reads_back(sink.as_ref(), &vol, done);
        let (o, sh) = todo[0];
        let err = sink
            .read_block(o, Array3::zeros(sh).view_mut())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&name) && err.contains(&format!("{o:?}")),
            "{err}"
        );
        // A written origin read with another shape is not that block either.
        let (o, sh) = done[0];
        let err = sink
            .read_block(o, Array3::zeros([sh[0], sh[1], sh[2] - 1]).view_mut())
            .unwrap_err()
            .to_string();
        assert!(err.contains("no block"), "{err}");
    }
}

#[test]
fn journaled_blocks_of_an_interrupted_run_read_back_after_resume() {
    let dir = tempfile::tempdir().unwrap();
    let vol = volume(SHAPE);
    let all = blocks(&grid(), CHUNK);
    for (fmt, ext) in [(OutputFormat::Tiff, "tif"), (OutputFormat::OmeZarr, "zarr")] {
        let path = dir.path().join(format!("ri.{ext}"));
        let mut sp = spec(&path, grid(), fmt, CHUNK);
        let first = &all[..all.len() / 2 + 1];
        {
            let mut sink = create_sink(&sp).unwrap();
            for &(o, sh) in first {
                let b = vol.slice(s![.., o[1]..o[1] + sh[1], o[2]..o[2] + sh[2]]);
                sink.write_block(o, b).unwrap();
            }
            // Interrupted: dropped without finish.
        }
        assert!(!path.exists());
        sp.resume = true;
        let mut sink = create_sink(&sp).unwrap();
        // Journaled blocks read back before and after has_block verified them.
        assert_reads_back(sink.as_ref(), &vol, &first[..1]);
        assert_eq!(
            write_all(sink.as_mut(), &vol, CHUNK, Duration::ZERO),
            first.len()
        );
        assert_reads_back(sink.as_ref(), &vol, &all);
        // A journaled block whose bytes changed on disk is refused, not returned.
        let (o, sh) = first[1];
        let mut evil = vol
            .slice(s![.., o[1]..o[1] + sh[1], o[2]..o[2] + sh[2]])
            .to_owned();
        evil[[0, 0, 0]] += 1.0;
        match fmt {
            OutputFormat::Tiff => {
                use std::os::unix::fs::FileExt;
                let f = std::fs::OpenOptions::new()
                    .read(true)
                    .write(true)
                    .open(partial_path(&path))
                    .unwrap();
                // The first voxel of the block: pixel data starts at a 4 KiB boundary past
                // the header (one page of IFDs here), rows of 48 float32.
                let at = 4096 + ((o[1] * SHAPE[2] + o[2]) * 4) as u64;
                let mut old = [0u8; 4];
                f.read_exact_at(&mut old, at).unwrap();
                assert_eq!(
                    f32::from_ne_bytes(old),
                    vol[[0, o[1], o[2]]],
                    "layout assumed by the test"
                );
                f.write_all_at(&evil[[0, 0, 0]].to_ne_bytes(), at).unwrap();
            }
            OutputFormat::OmeZarr => {
                let chunk = partial_path(&path)
                    .join("0/c/0")
                    .join((o[1] / CHUNK[0]).to_string())
                    .join((o[2] / CHUNK[1]).to_string());
                assert!(chunk.is_file(), "{}", chunk.display());
                std::fs::write(&chunk, b"not zstd").unwrap();
            }
        }
        let err = sink
            .read_block(o, Array3::zeros(sh).view_mut())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("checksum") && err.contains(&format!("{o:?}")),
            "{err}"
        );
    }
}
