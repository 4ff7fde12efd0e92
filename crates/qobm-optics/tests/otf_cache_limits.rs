//! The OTF cache's limits: an entry over the size limit is neither stored nor looked up
//! (and a log line says so), the directory's total is capped by evicting the oldest entries
//! (a hit makes an entry young), the limits come from the environment, and a hit returns
//! the OTF bit for bit.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::{
    otf3d, otf3d_cached, pair, Illumination, OtfCache, OtfOptions, Source, DEFAULT_MAX_ENTRY_BYTES,
    DEFAULT_MAX_TOTAL_BYTES, ENV_MAX_ENTRY, ENV_MAX_TOTAL,
};

fn setup() -> (Grid, Optics, OtfOptions) {
    let g = Grid::new([4, 16, 16], [0.4, 0.15, 0.15]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    (g, o, opts)
}

fn illum(g: &Grid, o: &Optics, az: f64) -> Illumination {
    pair(&Source::lobe(g, o, 0.5, 0.0, 0.2).unwrap(), az)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qobm-otf-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn entries(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|r| r.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

fn age(path: &Path, secs: u64) {
    let f = std::fs::File::options().append(true).open(path).unwrap();
    f.set_modified(SystemTime::now() - Duration::from_secs(secs))
        .unwrap();
}

#[test]
fn entry_over_the_limit_is_not_stored_nor_read_and_a_log_says_so() {
    let (g, o, opts) = setup();
    let il = illum(&g, &o, 0.0);
    let bytes = OtfCache::entry_bytes(&g, &o, &opts);
    // header + 8 bytes per voxel + checksum
    assert_eq!(bytes, 8 * 4 * 16 * 16 + 136 + 32);
    let dir = tmp("limit");
    let small = OtfCache::at(&dir).with_limits(bytes - 1, u64::MAX);
    let direct = otf3d(&g, &o, &il, &opts, &Job::silent()).unwrap();
    let (r, log) = common::capture_logs(tracing::Level::INFO, || {
        otf3d_cached(&g, &o, &il, &opts, Some(&small), &Job::silent()).unwrap()
    });
    assert_eq!(r.data, direct.data);
    assert!(entries(&dir).is_empty(), "{:?}", entries(&dir));
    assert!(log.contains("not stored"), "log: {log}");
    // at exactly the limit it is stored; the small cache then still does not read it
    let fits = OtfCache::at(&dir).with_limits(bytes, u64::MAX);
    otf3d_cached(&g, &o, &il, &opts, Some(&fits), &Job::silent()).unwrap();
    assert_eq!(entries(&dir).len(), 1);
    assert_eq!(std::fs::metadata(&entries(&dir)[0]).unwrap().len(), bytes);
    assert!(fits.lookup(&g, &o, &il, &opts).is_some());
    assert!(small.lookup(&g, &o, &il, &opts).is_none());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_cap_evicts_the_oldest_entries_and_a_hit_is_identical() {
    let (g, o, opts) = setup();
    let bytes = OtfCache::entry_bytes(&g, &o, &opts);
    let dir = tmp("cap");
    // room for two entries, not three
    let c = OtfCache::at(&dir).with_limits(u64::MAX, 2 * bytes + bytes / 2);
    let il: Vec<Illumination> = [0.0, 30.0, 60.0, 90.0]
        .iter()
        .map(|&a| illum(&g, &o, a))
        .collect();
    let path_of = |il: &Illumination| {
        dir.join(format!(
            "{}.otf",
            OtfCache::key(&g, &o, il, &opts)
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        ))
    };
    let store = |k: usize| otf3d_cached(&g, &o, &il[k], &opts, Some(&c), &Job::silent()).unwrap();
    store(0);
    age(&path_of(&il[0]), 300);
    let b = store(1);
    age(&path_of(&il[1]), 200);
    store(2);
    // three entries over the cap: the oldest (0) went
    assert!(!path_of(&il[0]).exists());
    assert!(path_of(&il[1]).exists() && path_of(&il[2]).exists());
    // a hit on 1 makes it the youngest, so storing 3 evicts 2
    age(&path_of(&il[2]), 100);
    let hit = c.lookup(&g, &o, &il[1], &opts).expect("entry 1 is cached");
    assert_eq!(hit.data, b.data);
    assert_eq!(
        (
            hit.pad,
            hit.input_shape,
            hit.i0,
            hit.pair,
            hit.target,
            hit.method
        ),
        (b.pad, b.input_shape, b.i0, b.pair, b.target, b.method)
    );
    store(3);
    assert_eq!(entries(&dir), {
        let mut v = vec![path_of(&il[1]), path_of(&il[3])];
        v.sort();
        v
    });
    // a hit equals a fresh computation bit for bit
    let fresh = otf3d(&g, &o, &il[3], &opts, &Job::silent()).unwrap();
    assert_eq!(c.lookup(&g, &o, &il[3], &opts).unwrap().data, fresh.data);
    // a cap below one entry keeps nothing but the entry just written
    let tiny = OtfCache::at(&dir).with_limits(u64::MAX, 1);
    otf3d_cached(&g, &o, &il[0], &opts, Some(&tiny), &Job::silent()).unwrap();
    assert_eq!(entries(&dir), vec![path_of(&il[0])]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn limits_come_from_the_environment() {
    let dir = tmp("env");
    std::env::set_var("QOBM_CACHE", &dir);
    std::env::set_var(ENV_MAX_ENTRY, "3M");
    std::env::set_var(ENV_MAX_TOTAL, "12345");
    let c = OtfCache::from_env().unwrap();
    assert_eq!(c.dir(), dir.as_path());
    assert_eq!((c.max_entry_bytes(), c.max_total_bytes()), (3 << 20, 12345));
    std::env::set_var(ENV_MAX_ENTRY, "2GiB");
    std::env::set_var(ENV_MAX_TOTAL, "lots");
    let (c, log) = common::capture_warnings(|| OtfCache::from_env().unwrap());
    assert_eq!(
        (c.max_entry_bytes(), c.max_total_bytes()),
        (2 << 30, DEFAULT_MAX_TOTAL_BYTES)
    );
    assert!(
        log.contains(ENV_MAX_TOTAL) && log.contains("lots"),
        "log: {log}"
    );
    std::env::remove_var(ENV_MAX_ENTRY);
    std::env::remove_var(ENV_MAX_TOTAL);
    let c = OtfCache::from_env().unwrap();
    assert_eq!(
        (c.max_entry_bytes(), c.max_total_bytes()),
        (DEFAULT_MAX_ENTRY_BYTES, DEFAULT_MAX_TOTAL_BYTES)
    );
}
