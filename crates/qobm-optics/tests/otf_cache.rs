//! The OTF cache: a second identical request is a file read; a corrupt or truncated entry
//! is detected, logged and recomputed; different requests get different entries.

mod common;

use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::{otf3d_cached, pair, OtfCache, OtfOptions, Source, Target};

#[test]
fn cache_hit_corruption_and_truncation() {
    let dir = std::env::temp_dir().join(format!("qobm-otf-cache-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cache = OtfCache::at(&dir);
    let g = Grid::new([6, 24, 24], [0.4, 0.15, 0.15]).unwrap();
    let o = Optics::new(0.72, 1.4, 0.7).unwrap();
    let il = pair(&Source::lobe(&g, &o, 0.5, 0.0, 0.2).unwrap(), 0.0);
    let opts = OtfOptions::default();
    assert!(cache.lookup(&g, &o, &il, &opts).is_none());
    let a = otf3d_cached(&g, &o, &il, &opts, Some(&cache), &Job::silent()).unwrap();
    let hit = cache.lookup(&g, &o, &il, &opts).expect("entry written");
    assert_eq!(hit.data, a.data);
    assert_eq!(
        (hit.pad, hit.input_shape, hit.i0, hit.pair),
        (a.pad, a.input_shape, a.i0, a.pair)
    );
    // a cancelled job still gets the cached result: proof the second call does not compute
    let job = Job::silent();
    job.cancel();
    assert_eq!(
        otf3d_cached(&g, &o, &il, &opts, Some(&cache), &job)
            .unwrap()
            .data,
        a.data
    );
    // other requests: other keys
    let opts_v = OtfOptions {
        target: Target::V,
        ..opts
    };
    assert!(cache.lookup(&g, &o, &il, &opts_v).is_none());
    let il2 = pair(&Source::lobe(&g, &o, 0.5, 0.0, 0.21).unwrap(), 0.0);
    assert!(cache.lookup(&g, &o, &il2, &opts).is_none());

    let files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let f = &files[0];
    // flip one payload byte: checksum mismatch, logged, recomputed and rewritten
    let mut bytes = std::fs::read(f).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(f, &bytes).unwrap();
    let (r, log) = common::capture_warnings(|| cache.lookup(&g, &o, &il, &opts));
    assert!(r.is_none() && log.contains("checksum"), "log: {log}");
    let again = otf3d_cached(&g, &o, &il, &opts, Some(&cache), &Job::silent()).unwrap();
    assert_eq!(again.data, a.data);
    assert!(cache.lookup(&g, &o, &il, &opts).is_some());
    // truncate: size mismatch
    let bytes = std::fs::read(f).unwrap();
    std::fs::write(f, &bytes[..bytes.len() - 100]).unwrap();
    let (r, log) = common::capture_warnings(|| cache.lookup(&g, &o, &il, &opts));
    assert!(r.is_none() && log.contains("corrupt"), "log: {log}");
    std::fs::write(f, &bytes[..10]).unwrap();
    assert!(cache.lookup(&g, &o, &il, &opts).is_none());
    std::fs::remove_dir_all(&dir).unwrap();
}
