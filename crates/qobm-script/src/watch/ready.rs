//! When an acquisition folder is ready, and the hashes that key its versions.
//!
//! A folder is **ready** when its `acquisition.toml` says `complete = true`, no temporary
//! file ([`is_temp_name`]) is in it, and the sizes and modification times of the manifest
//! and of every file it names have not changed between two looks at least `settle` apart
//! ([`Tracker`]). A manifest that does not parse is ready on the same terms (its run fails
//! with the parser's message); `complete = false` and a missing manifest never are.
//!
//! A **source folder** for an importer (e.g. a LabVIEW folder of `.bin` frames, which has no
//! manifest) is looked at with [`look_source`]: it is ready when it holds files, none of
//! them temporary, and their names, sizes and modification times have stopped changing;
//! its version key is the hash of those files.
//!
//! ```
//! use std::time::{Duration, Instant};
//! use qobm_script::watch::ready::{look, Look, Tracker};
//! let dir = tempfile::tempdir().unwrap();
//! let acq = dir.path().join("acq1");
//! std::fs::create_dir(&acq).unwrap();
//! let (l, _) = look(&acq);
//! assert_eq!(l, Look::NoManifest);
//! std::fs::write(acq.join("acquisition.toml"), "format = \"qobm-acquisition/1\"\ncomplete = true\n").unwrap();
//! let (l, fp) = look(&acq);
//! assert!(matches!(l, Look::Invalid(ref why) if why.contains("optics")), "{l:?}");
//! let mut t = Tracker::new(Duration::from_millis(100));
//! let t0 = Instant::now();
//! assert!(!t.observe("acq1", &fp, t0));
//! assert!(t.observe("acq1", &fp, t0 + Duration::from_millis(150)));
//! ```

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::Path;
use std::time::{Duration, Instant, SystemTime};

use qobm_core::acquisition::{Acquisition, MANIFEST};
use qobm_core::atomic::is_temp_name;
use sha2::{Digest, Sha256};

use super::{io_err, WatchError};

/// What one look at an acquisition folder found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Look {
    /// No `acquisition.toml` yet (stacks may still be arriving).
    NoManifest,
    /// `complete = false`: still acquiring, or aborted.
    Incomplete,
    /// A temporary file (named here) is in the folder: something is being written.
    Busy(String),
    /// The manifest does not parse (the reason); its run will fail with it.
    Invalid(String),
    /// `complete = true`; the files it names (stacks, then the source file if any).
    Complete(Vec<String>),
    /// A source folder without a manifest, for an importer: its files, sorted by name.
    Source(Vec<String>),
}

impl Look {
    /// True for the looks that may become ready (complete or invalid manifests).
    pub fn is_candidate(&self) -> bool {
        matches!(self, Look::Complete(_) | Look::Invalid(_) | Look::Source(_))
    }
}

/// Size and modification time of the manifest and of each file it names (`None`: missing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fingerprint(Vec<(String, Option<(u64, SystemTime)>)>);

/// Looks at one acquisition folder (reads the manifest and stats the files it names).
pub fn look(dir: &Path) -> (Look, Fingerprint) {
    let stat = |name: &str| {
        std::fs::metadata(dir.join(name))
            .ok()
            .map(|m| (m.len(), m.modified().unwrap_or(SystemTime::UNIX_EPOCH)))
    };
    let mut fp = vec![(MANIFEST.to_string(), stat(MANIFEST))];
    if fp[0].1.is_none() {
        return (Look::NoManifest, Fingerprint(fp));
    }
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if is_temp_name(&name) {
                return (Look::Busy(name), Fingerprint(fp));
            }
        }
    }
    let look = match Acquisition::read_manifest(dir) {
        Err(e) => Look::Invalid(e.to_string()),
        Ok(a) if !a.complete => Look::Incomplete,
        Ok(a) => {
            let mut files: Vec<String> = a.leds.iter().map(|l| l.stack.clone()).collect();
            files.extend(a.source_file.clone());
            for f in &files {
                fp.push((f.clone(), stat(f)));
            }
            Look::Complete(files)
        }
    };
    (look, Fingerprint(fp))
}

/// Looks at a folder that is either an acquisition (it has `acquisition.toml`: as [`look`])
/// or an importer's source: then every file directly in it is named in the look and the
/// fingerprint ([`Look::Source`]; [`Look::NoManifest`] while it is empty, [`Look::Busy`]
/// while a temporary file is in it).
pub fn look_source(dir: &Path) -> (Look, Fingerprint) {
    if dir.join(MANIFEST).exists() {
        return look(dir);
    }
    let mut files = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if is_temp_name(&name) {
                return (Look::Busy(name), Fingerprint(Vec::new()));
            }
            if let Ok(m) = e.metadata() {
                if m.is_file() {
                    let t = m.modified().unwrap_or(SystemTime::UNIX_EPOCH);
                    files.push((name, Some((m.len(), t))));
                }
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return (Look::NoManifest, Fingerprint(files));
    }
    let names = files.iter().map(|(n, _)| n.clone()).collect();
    (Look::Source(names), Fingerprint(files))
}

/// The acquisition folders directly inside `in_dir`, sorted by name; hidden and temporary
/// names (a leading `.`, [`is_temp_name`]) are skipped.
pub fn scan(in_dir: &Path) -> Result<Vec<String>, WatchError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(in_dir).map_err(io_err(in_dir))? {
        let e = e.map_err(io_err(in_dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || is_temp_name(&name) {
            continue;
        }
        if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
            out.push(name);
        }
    }
    out.sort();
    Ok(out)
}

/// Remembers each folder's last fingerprint, to tell when it has stopped changing, and the
/// inputs hash computed for it (so an unchanged folder is not read again).
#[derive(Debug)]
pub struct Tracker {
    settle: Duration,
    seen: HashMap<String, (Fingerprint, Instant)>,
    hashes: HashMap<String, (Fingerprint, String)>,
}

impl Tracker {
    /// A tracker that calls a folder stable after `settle` without change.
    pub fn new(settle: Duration) -> Tracker {
        Tracker {
            settle,
            seen: HashMap::new(),
            hashes: HashMap::new(),
        }
    }

    /// Records a look at `name` taken at `now`; true when `fp` is the same as at a look at
    /// least `settle` earlier (two looks, nothing changed in between).
    pub fn observe(&mut self, name: &str, fp: &Fingerprint, now: Instant) -> bool {
        match self.seen.get(name) {
            Some((old, since)) if old == fp => now.duration_since(*since) >= self.settle,
            _ => {
                self.seen.insert(name.to_string(), (fp.clone(), now));
                false
            }
        }
    }

    /// The inputs hash of `dir` (see [`inputs_sha256`]), reused while `fp` is unchanged.
    pub fn inputs_sha256(
        &mut self,
        name: &str,
        dir: &Path,
        look: &Look,
        fp: &Fingerprint,
    ) -> Result<String, WatchError> {
        if let Some((f, h)) = self.hashes.get(name) {
            if f == fp {
                return Ok(h.clone());
            }
        }
        let h = inputs_sha256(dir, look)?;
        self.hashes
            .insert(name.to_string(), (fp.clone(), h.clone()));
        Ok(h)
    }
}

/// SHA-256 (hex) over the manifest and every file the look names, each framed by its name
/// and length (a missing file hashes as missing), in manifest order: the version key. For
/// a [`Look::Source`], over its files alone, in name order.
pub fn inputs_sha256(dir: &Path, look: &Look) -> Result<String, WatchError> {
    let mut h = Sha256::new();
    let mut names = vec![MANIFEST.to_string()];
    match look {
        Look::Complete(files) => names.extend(files.iter().cloned()),
        Look::Source(files) => names = files.clone(),
        _ => {}
    }
    for n in &names {
        hash_file(&mut h, n, &dir.join(n), true)?;
    }
    Ok(hex(&h.finalize()))
}

/// SHA-256 (hex) over every file under `dir` except the top-level names in `skip`, in
/// sorted order of their `/`-separated relative paths, each framed by path and length.
pub fn tree_sha256(dir: &Path, skip: &[&str]) -> Result<String, WatchError> {
    let mut files = Vec::new();
    walk(dir, "", &mut files)?;
    files.sort();
    let mut h = Sha256::new();
    for rel in files {
        if skip.contains(&rel.as_str()) {
            continue;
        }
        hash_file(&mut h, &rel, &dir.join(&rel), false)?;
    }
    Ok(hex(&h.finalize()))
}

fn walk(dir: &Path, prefix: &str, out: &mut Vec<String>) -> Result<(), WatchError> {
    for e in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let e = e.map_err(io_err(dir))?;
        let rel = format!("{prefix}{}", e.file_name().to_string_lossy());
        if e.file_type().map_err(io_err(&e.path()))?.is_dir() {
            walk(&e.path(), &format!("{rel}/"), out)?;
        } else {
            out.push(rel);
        }
    }
    Ok(())
}

fn hash_file(h: &mut Sha256, name: &str, path: &Path, missing_ok: bool) -> Result<(), WatchError> {
    h.update(name.as_bytes());
    h.update([0]);
    let mut f = match File::open(path) {
        Ok(f) => f,
        Err(e) if missing_ok && e.kind() == std::io::ErrorKind::NotFound => {
            h.update(b"missing\0");
            return Ok(());
        }
        Err(e) => return Err(io_err(path)(e)),
    };
    let len = f.metadata().map_err(io_err(path))?.len();
    h.update(len.to_le_bytes());
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).map_err(io_err(path))?;
        if n == 0 {
            return Ok(());
        }
        h.update(&buf[..n]);
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MANIFEST_TEXT: &str = r#"format = "qobm-acquisition/1"
complete = COMPLETE
[optics]
wavelength_um = 0.72
n0 = 1.4
na = 0.7
[grid]
dx_um = 0.2
dy_um = 0.2
dz_um = 0.5
[[leds]]
name = "a"
azimuth_deg = 0.0
stack = "a.tif"
[[leds]]
name = "b"
azimuth_deg = 180.0
stack = "b.tif"
"#;

    fn manifest(dir: &Path, complete: bool) {
        let t = MANIFEST_TEXT.replace("COMPLETE", &complete.to_string());
        std::fs::write(dir.join(MANIFEST), t).unwrap();
    }

    #[test]
    fn readiness_follows_the_manifest_and_the_named_files() {
        let d = tempfile::tempdir().unwrap();
        let acq = d.path();
        std::fs::write(acq.join("a.tif"), b"aaaa").unwrap();
        manifest(acq, false);
        assert_eq!(look(acq).0, Look::Incomplete);
        manifest(acq, true);
        let (l, fp1) = look(acq);
        assert_eq!(l, Look::Complete(vec!["a.tif".into(), "b.tif".into()]));
        // b.tif arrives: the fingerprint changes, the tracker starts over
        std::fs::write(acq.join("b.tif"), b"bb").unwrap();
        let (_, fp2) = look(acq);
        assert_ne!(fp1, fp2);
        let mut t = Tracker::new(Duration::from_millis(50));
        let t0 = Instant::now();
        assert!(!t.observe("x", &fp1, t0));
        assert!(!t.observe("x", &fp2, t0 + Duration::from_millis(60)));
        assert!(!t.observe("x", &fp2, t0 + Duration::from_millis(80)));
        assert!(t.observe("x", &fp2, t0 + Duration::from_millis(120)));
        // a temporary file in the folder: being written
        std::fs::write(acq.join(".b.tif.tmp12-0"), b"").unwrap();
        assert_eq!(look(acq).0, Look::Busy(".b.tif.tmp12-0".into()));
    }

    #[test]
    fn inputs_hash_changes_with_any_named_file_and_counts_missing_ones() {
        let d = tempfile::tempdir().unwrap();
        let acq = d.path();
        manifest(acq, true);
        std::fs::write(acq.join("a.tif"), b"aaaa").unwrap();
        let (l, _) = look(acq);
        let missing_b = inputs_sha256(acq, &l).unwrap();
        std::fs::write(acq.join("b.tif"), b"").unwrap();
        let empty_b = inputs_sha256(acq, &l).unwrap();
        assert_ne!(missing_b, empty_b);
        std::fs::write(acq.join("b.tif"), b"b").unwrap();
        let b = inputs_sha256(acq, &l).unwrap();
        assert_ne!(b, empty_b);
        // files the manifest does not name do not change the version
        std::fs::write(acq.join("notes.txt"), b"hello").unwrap();
        assert_eq!(inputs_sha256(acq, &l).unwrap(), b);
        // an independent hash of the same framing (sha2 over the concatenation)
        let mut h = Sha256::new();
        for (n, bytes) in [
            (MANIFEST, std::fs::read(acq.join(MANIFEST)).unwrap()),
            ("a.tif", b"aaaa".to_vec()),
            ("b.tif", b"b".to_vec()),
        ] {
            let framed = [
                n.as_bytes(),
                &[0],
                &(bytes.len() as u64).to_le_bytes(),
                &bytes,
            ]
            .concat();
            h.update(framed);
        }
        assert_eq!(b, hex(&h.finalize()));
    }

    #[test]
    fn tree_hash_covers_nested_files_and_skips_named_ones() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir(d.path().join("sub")).unwrap();
        std::fs::write(d.path().join("sub/x"), b"1").unwrap();
        std::fs::write(d.path().join("watch.json"), b"{}").unwrap();
        let a = tree_sha256(d.path(), &["watch.json"]).unwrap();
        std::fs::write(d.path().join("watch.json"), b"{\"changed\":1}").unwrap();
        assert_eq!(tree_sha256(d.path(), &["watch.json"]).unwrap(), a);
        std::fs::write(d.path().join("sub/x"), b"2").unwrap();
        assert_ne!(tree_sha256(d.path(), &["watch.json"]).unwrap(), a);
    }

    #[test]
    fn a_source_folder_is_its_files_and_hashes_them() {
        let d = tempfile::tempdir().unwrap();
        let src = d.path();
        assert_eq!(look_source(src).0, Look::NoManifest);
        std::fs::write(src.join("b.bin"), b"22").unwrap();
        std::fs::write(src.join("a.bin"), b"1").unwrap();
        let (l, fp1) = look_source(src);
        assert_eq!(l, Look::Source(vec!["a.bin".into(), "b.bin".into()]));
        let h1 = inputs_sha256(src, &l).unwrap();
        // the same framing over the files alone, computed here
        let mut h = Sha256::new();
        for (n, b) in [("a.bin", &b"1"[..]), ("b.bin", &b"22"[..])] {
            h.update([n.as_bytes(), &[0], &(b.len() as u64).to_le_bytes(), b].concat());
        }
        assert_eq!(h1, hex(&h.finalize()));
        // a new frame changes the fingerprint; a temporary one makes the folder busy
        std::fs::write(src.join("c.bin"), b"3").unwrap();
        assert_ne!(look_source(src).1, fp1);
        std::fs::write(src.join(".d.bin.tmp1-0"), b"").unwrap();
        assert!(matches!(look_source(src).0, Look::Busy(_)));
        std::fs::remove_file(src.join(".d.bin.tmp1-0")).unwrap();
        // with a manifest it is an acquisition again
        manifest(src, false);
        assert_eq!(look_source(src).0, Look::Incomplete);
    }

    #[test]
    fn scan_lists_folders_but_not_hidden_or_temporary_ones() {
        let d = tempfile::tempdir().unwrap();
        for n in ["b", "a", ".tmp-a-12", ".hidden"] {
            std::fs::create_dir(d.path().join(n)).unwrap();
        }
        std::fs::write(d.path().join("file.txt"), b"").unwrap();
        assert_eq!(
            scan(d.path()).unwrap(),
            vec!["a".to_string(), "b".to_string()]
        );
    }
}
