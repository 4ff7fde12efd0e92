//! What the streaming-sink tests share: a test pattern, writing a volume block by block,
//! the independent Python reader, and a real child process killed with SIGKILL midway.

#![allow(dead_code)]

#[path = "../pyenv/mod.rs"]
mod pyenv;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ndarray::{s, Array3};
use qobm_core::blocks::{create_sink, BlockSink, OutputFormat, SinkSpec};
use qobm_core::Grid;

/// A smooth, sign-changing, non-repeating value per voxel.
pub fn pattern(z: usize, y: usize, x: usize) -> f32 {
    ((z as f32 * 0.7 + y as f32 * 0.13).sin() + 0.01 * x as f32 - 0.3 * (x % 3) as f32) * 1e-2
}

pub fn volume(shape: [usize; 3]) -> Array3<f32> {
    Array3::from_shape_fn(shape, |(z, y, x)| pattern(z, y, x))
}

pub fn spec(path: &Path, grid: Grid, format: OutputFormat, chunk_yx: [usize; 2]) -> SinkSpec {
    SinkSpec {
        path: path.to_path_buf(),
        grid,
        format,
        chunk_yx,
        resume: false,
        meta: BTreeMap::new(),
    }
}

/// The block origins `[0, y, x]` and shapes of a lateral tiling at `chunk_yx`, in an order
/// that is not raster order (so the sink cannot rely on it).
pub fn blocks(grid: &Grid, chunk_yx: [usize; 2]) -> Vec<([usize; 3], [usize; 3])> {
    let [nz, ny, nx] = grid.shape();
    let mut out = Vec::new();
    for y in (0..ny).step_by(chunk_yx[0]) {
        for x in (0..nx).step_by(chunk_yx[1]) {
            out.push((
                [0, y, x],
                [nz, chunk_yx[0].min(ny - y), chunk_yx[1].min(nx - x)],
            ));
        }
    }
    let n = out.len();
    (0..n).map(|i| out[(i * 7 + 3) % n]).collect::<Vec<_>>()
}

/// Writes `vol` through `sink` block by block, skipping blocks the sink already has;
/// returns how many were skipped.
pub fn write_all(
    sink: &mut dyn BlockSink,
    vol: &Array3<f32>,
    chunk_yx: [usize; 2],
    pause: Duration,
) -> usize {
    let grid = *sink.grid();
    let mut skipped = 0;
    for (o, sh) in blocks(&grid, chunk_yx) {
        if sink.has_block(o, sh).unwrap() {
            skipped += 1;
            continue;
        }
        let b = vol.slice(s![.., o[1]..o[1] + sh[1], o[2]..o[2] + sh[2]]);
        sink.write_block(o, b).unwrap();
        std::thread::sleep(pause);
    }
    skipped
}

/// Python for the independent readers that imports `modules` (see `pyenv`: created when
/// missing, never skipped).
pub fn python(modules: &str) -> PathBuf {
    pyenv::python(modules)
}

/// Runs a Python `script` with `args`; its stdout, trimmed (panics with stderr on failure).
pub fn run_python(py: &Path, script: &str, args: &[&Path]) -> String {
    let out = Command::new(py)
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// Env var telling the test binary, re-run as a child, to write an output and never finish.
pub const CHILD_ENV: &str = "QOBM_SINK_TEST_CHILD";

/// Starts this test binary again running only `test_name`, with `CHILD_ENV=out`, and kills
/// it with SIGKILL once its journal (`journal`) lists at least `lines` blocks.
pub fn run_child_and_kill(test_name: &str, out: &Path, journal: &Path, lines: usize) {
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(exe)
        .args([test_name, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, out)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let start = Instant::now();
    loop {
        let n = std::fs::read_to_string(journal)
            // complete lines only: a torn last line is dropped when the journal is opened
            .map(|t| t.matches('\n').count().saturating_sub(1))
            .unwrap_or(0);
        if n >= lines {
            break;
        }
        if let Some(st) = child.try_wait().unwrap() {
            panic!("the child ended ({st}) before it was killed");
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the child wrote {n} blocks in 60 s"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    // std's Child::kill sends SIGKILL on Unix.
    child.kill().unwrap();
    let st = child.wait().unwrap();
    assert!(!st.success(), "the child was not killed: {st}");
}

/// The child's side: write every block of `spec` slowly and never call `finish`.
pub fn child_writes_forever(spec: &SinkSpec) {
    let mut sink = create_sink(spec).unwrap();
    let vol = volume(spec.grid.shape());
    write_all(
        sink.as_mut(),
        &vol,
        spec.chunk_yx,
        Duration::from_millis(15),
    );
    // Every block is written; wait to be killed (never looks complete).
    std::thread::sleep(Duration::from_secs(60));
    panic!("child was not killed");
}
