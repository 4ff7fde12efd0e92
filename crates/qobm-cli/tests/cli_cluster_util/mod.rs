//! Shared by the cluster tests: a 3 × 2 mosaic of simulated fields with overlaps, and
//! comparisons of stores.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use qobm_cluster::state::Event;

/// The reconstruction flags of every plan in the tests: 64 × 64 cores, 16 tiles a field.
/// α is fixed relative to the OTF's peak: on these 8-plane, one-pair fields GCV picks so small
/// an α that Δn is noise (std 1.5) and neighbouring fields share no structure to register.
/// The budget (each task's Slurm `--mem`) is small so the one-node cluster runs every task at once.
pub const RECON: [&str; 6] = [
    "--tile",
    "64,64",
    "--alpha-rel",
    "0.05",
    "--max-memory",
    "1G",
];
/// Tiles per field with [`RECON`] on a 256 × 256 field.
pub const TILES: usize = 16;

/// `qobm args...` with logs at error level and one thread (the tasks run the plan's one).
pub fn q(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_qobm"))
        .args(args)
        .env("RUST_LOG", "error")
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("cannot start the qobm binary")
}

/// Asserts `o` succeeded and returns its stdout.
pub fn ok(o: &Output, what: &str) -> String {
    assert!(
        o.status.success(),
        "{what}: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Asserts `o` failed with exit code 1 and returns its stderr.
pub fn fails(o: &Output, what: &str) -> String {
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{what} should fail: {e}");
    e
}

/// Acquires a 3 × 2 mosaic (stage steps of 15 µm, fields of 38.4 µm: 60 % overlap) of
/// 8 × 256 × 256 fields of the tissue scene on the sim rig into `dir/mosaic`.
pub fn mosaic(dir: &Path) -> PathBuf {
    let mut plan = String::from(
        "format = \"qobm-plan/1\"\nleds = [\"a\", \"c\"]\norder = \"led-major\"\nframes = 1\nsettle_ms = 0\n\
         [z]\nstart_um = 0.0\nstep_um = 0.5\nplanes = 8\n",
    );
    for y in [0.0, 15.0] {
        for x in [0.0, 15.0, 30.0] {
            plan.push_str(&format!("[[xy]]\nx_um = {x:.1}\ny_um = {y:.1}\n"));
        }
    }
    let pp = dir.join("plan.toml");
    std::fs::write(&pp, plan).unwrap();
    let out = dir.join("mosaic");
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/rigs/sim.toml");
    ok(
        &q(&[
            "-q",
            "acquire",
            "--rig",
            &rig.display().to_string(),
            "--plan",
            &pp.display().to_string(),
            "--out",
            &out.display().to_string(),
            // The tissue scene: texture in every overlap, so stitching can register the
            // fields (a lone bead leaves most overlaps empty).
            "--set",
            "sample.scene=tissue",
            "--set",
            "sample.scale=1.3333333333",
            "--set",
            "camera.real_time=false",
        ]),
        "acquire the mosaic",
    );
    out
}

/// `qobm cluster plan MOSAIC --out STORE <extra> -- RECON`.
pub fn plan(mosaic: &Path, store: &Path, extra: &[&str]) -> Output {
    let (m, s) = (mosaic.display().to_string(), store.display().to_string());
    let mut a = vec!["cluster", "plan", m.as_str(), "--out", s.as_str()];
    a.extend_from_slice(extra);
    a.push("--");
    a.extend_from_slice(&RECON);
    q(&a)
}

/// The field names of a store's plan.
pub fn fields(store: &Path) -> Vec<String> {
    let p = qobm_cluster::plan::read_plan(store).unwrap();
    p.fields.into_iter().map(|f| f.name).collect()
}

/// Asserts that every field image of `a` equals `b`'s file for file (every chunk of every
/// level and the metadata; the journals record how, not what) and array for array.
pub fn assert_same_fields(a: &Path, b: &Path) {
    let names = fields(a);
    assert_eq!(names.len(), 6);
    for n in &names {
        let (fa, fb) = (
            qobm_cluster::task::field_path(a, n),
            qobm_cluster::task::field_path(b, n),
        );
        let files = qobm_cluster::task::image_files(&fa).unwrap();
        assert_eq!(files, qobm_cluster::task::image_files(&fb).unwrap(), "{n}");
        assert!(files.len() > 4, "{n}: {files:?}");
        for f in files {
            assert!(
                std::fs::read(fa.join(&f)).unwrap() == std::fs::read(fb.join(&f)).unwrap(),
                "{n}/{}: the bytes differ",
                f.display()
            );
        }
        let (sa, va) = qobm_cluster::task::read_level0(&fa).unwrap();
        let (sb, vb) = qobm_cluster::task::read_level0(&fb).unwrap();
        assert_eq!(sa, vec![8, 256, 256]);
        assert_eq!((sa, bits(&va)), (sb, bits(&vb)), "{n}: level 0 differs");
    }
}

/// The bit patterns of `v`.
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The events of task `t` of `store`.
pub fn events(store: &Path, t: usize) -> Vec<Event> {
    qobm_cluster::state::read_events(store, t).unwrap()
}

/// Distinct block origins in a partial field's journal (0 when there is none).
pub fn journal_blocks(store: &Path, field: &str) -> usize {
    let p = store
        .join("fields")
        .join(format!(".{field}.tmp-partial"))
        .join(qobm_core::sink::zarr::JOURNAL);
    let Ok(text) = std::fs::read_to_string(p) else {
        return 0;
    };
    let complete = text.rfind('\n').map_or(0, |i| i + 1);
    let mut origins: Vec<String> = text[..complete]
        .lines()
        .skip(1)
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| v["origin"].to_string())
        .collect();
    origins.sort();
    origins.dedup();
    origins.len()
}

/// Polls `cond` every 10 ms until it holds; panics after `secs` with `what`.
pub fn wait_for(secs: u64, what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out after {secs} s waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Checks that the restart of a task redid no finished work: per field, what the field
/// was when the task restarted (`before`: `Some(blocks)` = partial with that many journaled
/// blocks, `None` = complete image, absent = not begun) against what the restart logged.
pub fn assert_restart_reused(after: &[Event], before: &[(String, Option<Option<usize>>)]) {
    for (field, state) in before {
        let ev = after.iter().find(|e| match e {
            Event::FieldDone { field: f, .. } | Event::FieldSkipped { field: f, .. } => f == field,
            _ => false,
        });
        match (state, ev) {
            (Some(None), Some(Event::FieldSkipped { .. })) => {}
            (
                Some(Some(k)),
                Some(Event::FieldDone {
                    tiles_written,
                    tiles_resumed,
                    ..
                }),
            ) => {
                assert_eq!((*tiles_resumed, *tiles_written), (*k, TILES - k), "{field}");
            }
            (
                None,
                Some(Event::FieldDone {
                    tiles_written,
                    tiles_resumed,
                    ..
                }),
            ) => {
                assert_eq!((*tiles_resumed, *tiles_written), (0, TILES), "{field}");
            }
            (s, e) => panic!("{field}: before the restart {s:?}, after it {e:?}"),
        }
    }
}

/// Per field of `names`: `Some(None)` complete, `Some(Some(k))` partial with k journaled
/// blocks, `None` not begun.
pub fn field_states(store: &Path, names: &[String]) -> Vec<(String, Option<Option<usize>>)> {
    names
        .iter()
        .map(|n| {
            let st = if qobm_cluster::task::field_path(store, n).is_dir() {
                Some(None)
            } else if store
                .join("fields")
                .join(format!(".{n}.tmp-partial"))
                .is_dir()
            {
                Some(Some(journal_blocks(store, n)))
            } else {
                None
            };
            (n.clone(), st)
        })
        .collect()
}
