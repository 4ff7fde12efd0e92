//! The one helper for handing a file over atomically: write to a temporary name in the
//! same folder, flush and sync it, then rename it onto the final name (and sync the
//! folder), so a reader — the watch mode, a cluster task, Fiji — sees either the old file
//! or the complete new one, never a half-written one, whatever instant a crash hits.
//!
//! ```
//! use std::io::Write;
//! let dir = std::env::temp_dir().join(format!("qobm-atomic-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("note.txt");
//! qobm_core::atomic::write_with(&path, |w| w.write_all(b"hello")).unwrap();
//! assert_eq!(std::fs::read(&path).unwrap(), b"hello");
//! qobm_core::atomic::write_bytes(&path, b"again").unwrap();
//! assert_eq!(std::fs::read(&path).unwrap(), b"again");
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::CoreError;

/// A temporary name beside `path` that no other process, thread or call shares:
/// `.<file name>.tmp<pid>-<counter>` (a leading dot, so folder scans skip it).
pub fn temp_path(path: &Path) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".to_string());
    path.with_file_name(format!(".{name}.tmp{}-{n}", std::process::id()))
}

/// True when `name` is a temporary name made by [`temp_path`] (for scanners that must
/// leave files being written alone).
pub fn is_temp_name(name: &str) -> bool {
    name.starts_with('.') && name.contains(".tmp")
}

/// Writes `path` atomically through a buffered writer handed to `fill`. On any error the
/// temporary file is removed and `path` is left as it was. Does not allocate beyond the
/// writer's buffer.
pub fn write_with<F>(path: &Path, fill: F) -> Result<(), CoreError>
where
    F: FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
{
    let tmp = temp_path(path);
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| CoreError::Io { path: p, source }
    };
    let result = (|| {
        let file = File::create(&tmp).map_err(io(&tmp))?;
        let mut w = BufWriter::new(file);
        fill(&mut w).map_err(io(&tmp))?;
        w.flush().map_err(io(&tmp))?;
        let file = w.into_inner().map_err(|e| CoreError::Io {
            path: tmp.clone(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(io(&tmp))?;
        std::fs::rename(&tmp, path).map_err(io(path))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return result;
    }
    sync_parent(path);
    Ok(())
}

/// Writes `bytes` to `path` atomically (see [`write_with`]).
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), CoreError> {
    write_with(path, |w| w.write_all(bytes))
}

/// Renames `from` onto `to` and syncs the destination's folder, so the rename survives a
/// power cut. Used to hand over whole folders (written under a temporary name) too.
pub fn rename_synced(from: &Path, to: &Path) -> Result<(), CoreError> {
    std::fs::rename(from, to).map_err(|source| CoreError::Io {
        path: to.to_path_buf(),
        source,
    })?;
    sync_parent(to);
    Ok(())
}

/// Best-effort fsync of a path's parent folder (a no-op where folders cannot be opened).
fn sync_parent(path: &Path) {
    if let Some(parent) = path.parent() {
        let parent = if parent.as_os_str().is_empty() {
            Path::new(".")
        } else {
            parent
        };
        if let Ok(d) = File::open(parent) {
            let _ = d.sync_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_fill_leaves_old_file_and_no_debris() {
        let dir = std::env::temp_dir().join(format!("qobm-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.bin");
        write_bytes(&path, b"old").unwrap();
        let err = write_with(&path, |w| {
            w.write_all(b"partial")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("disk full"), "{err}");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["a.bin".to_string()]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn temp_names_differ_between_threads() {
        let p = Path::new("/x/out.tif");
        let names: Vec<PathBuf> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..4).map(|_| s.spawn(|| temp_path(p))).collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (i, a) in names.iter().enumerate() {
            assert!(is_temp_name(&a.file_name().unwrap().to_string_lossy()));
            for b in &names[i + 1..] {
                assert_ne!(a, b);
            }
        }
    }
}
