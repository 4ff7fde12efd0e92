//! The block journal of a resumable output: one JSON line per block written and verified
//! (origin, shape, SHA-256 of the block's stored bytes, value range), appended and synced
//! after the block's data was written. A line is a claim, not a proof: a resume re-hashes
//! each journaled block's bytes on disk against its line (the sinks' `has_block`), so a
//! block whose data had not reached the disk at a crash is rewritten. The first line identifies the output; a resumed run with a different
//! output (shape, voxel size, layout) is refused. A torn last line (the crash hit while
//! appending) is dropped on opening.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use super::io;
use crate::{CoreError, Result};

/// One verified block.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Entry {
    /// `[z, y, x]` of its first voxel.
    pub origin: [usize; 3],
    /// `[z, y, x]` size in voxels.
    pub shape: [usize; 3],
    /// SHA-256 (hex) of the block's stored bytes (what each sink hashes is its own: the
    /// TIFF's sample bytes as written, or the zarr chunk files as re-read).
    pub sha256: String,
    /// Smallest and largest value of the block.
    pub range: [f32; 2],
}

/// An open journal: the verified blocks by origin, and the file lines are appended to.
#[derive(Debug)]
pub(crate) struct Journal {
    path: PathBuf,
    file: File,
    entries: BTreeMap<[usize; 3], Entry>,
}

fn bad(path: &Path, line: usize, reason: impl Into<String>) -> CoreError {
    CoreError::invalid(
        "journal",
        format!("{}:{line}", path.display()),
        reason.into(),
    )
}

/// The finished digest as 64 lower-case hex digits.
pub(crate) fn hex(digest: Sha256) -> String {
    digest
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl Journal {
    /// A new, empty journal at `path` (truncating any old one) for the output `identity`.
    pub fn create(path: &Path, identity: &str) -> Result<Journal> {
        let mut file = File::create(path).map_err(io(path))?;
        let head = json!({ "qobm_block_journal": 1, "output": identity });
        writeln!(file, "{head}").map_err(io(path))?;
        file.sync_all().map_err(io(path))?;
        Ok(Journal {
            path: path.to_path_buf(),
            file,
            entries: BTreeMap::new(),
        })
    }

    /// Opens the journal at `path` written for `identity`, dropping a torn last line.
    /// `Ok(None)` when there is no journal (or only a torn first line) to resume from.
    pub fn open(path: &Path, identity: &str) -> Result<Option<Journal>> {
        let mut text = String::new();
        match File::open(path) {
            Ok(mut f) => f.read_to_string(&mut text).map_err(io(path))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io(path)(e)),
        };
        // Only lines ending in '\n' were completely appended; the rest is a torn tail.
        let complete = text.rfind('\n').map_or(0, |i| i + 1);
        let lines: Vec<&str> = text[..complete].lines().collect();
        let Some(first) = lines.first() else {
            return Ok(None);
        };
        let head: Value = serde_json::from_str(first)
            .map_err(|e| bad(path, 1, format!("not a block journal header: {e}")))?;
        let found = head.get("output").and_then(Value::as_str).unwrap_or("");
        if head.get("qobm_block_journal").and_then(Value::as_u64) != Some(1) {
            return Err(bad(path, 1, "not a qobm block journal (version 1)"));
        }
        if found != identity {
            return Err(bad(
                path,
                1,
                format!(
                    "written for another output ({found}), not this one ({identity}): \
                     delete it and the partial file beside it, or run without resume"
                ),
            ));
        }
        let mut entries = BTreeMap::new();
        for (i, line) in lines.iter().enumerate().skip(1) {
            let e = parse_entry(line).map_err(|r| bad(path, i + 1, r))?;
            entries.insert(e.origin, e);
        }
        let file = OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(io(path))?;
        file.set_len(complete as u64).map_err(io(path))?;
        let mut file = file;
        std::io::Seek::seek(&mut file, std::io::SeekFrom::End(0)).map_err(io(path))?;
        if complete < text.len() {
            tracing::warn!(journal = %path.display(), bytes = text.len() - complete, "dropped a torn last journal line");
        }
        Ok(Some(Journal {
            path: path.to_path_buf(),
            file,
            entries,
        }))
    }

    /// The verified blocks, by origin (a block written twice: the last line wins).
    pub fn entries(&self) -> &BTreeMap<[usize; 3], Entry> {
        &self.entries
    }

    /// Appends `e` and syncs the journal (after the block's data was written).
    pub fn append(&mut self, e: Entry) -> Result<()> {
        let line = json!({
            "origin": e.origin,
            "shape": e.shape,
            "sha256": e.sha256,
            "min": e.range[0],
            "max": e.range[1],
        });
        // one write of the whole line, so a crash tears at most this line
        self.file
            .write_all(format!("{line}\n").as_bytes())
            .map_err(io(&self.path))?;
        self.file.sync_data().map_err(io(&self.path))?;
        self.entries.insert(e.origin, e);
        Ok(())
    }

    /// The journal's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn parse_entry(line: &str) -> std::result::Result<Entry, String> {
    let v: Value = serde_json::from_str(line).map_err(|e| format!("bad line: {e}"))?;
    let triple = |key: &str| -> std::result::Result<[usize; 3], String> {
        let a = v
            .get(key)
            .and_then(Value::as_array)
            .filter(|a| a.len() == 3)
            .ok_or_else(|| format!("`{key}` is not an array of 3 integers"))?;
        let mut out = [0usize; 3];
        for (o, x) in out.iter_mut().zip(a) {
            *o = x
                .as_u64()
                .and_then(|x| usize::try_from(x).ok())
                .ok_or_else(|| format!("`{key}` is not an array of 3 integers"))?;
        }
        Ok(out)
    };
    let num = |key: &str| -> std::result::Result<f32, String> {
        v.get(key)
            .and_then(Value::as_f64)
            .map(|x| x as f32)
            .ok_or_else(|| format!("`{key}` is not a number"))
    };
    let sha256 = v
        .get("sha256")
        .and_then(Value::as_str)
        .filter(|s| s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit()))
        .ok_or("`sha256` is not 64 hex digits")?
        .to_string();
    Ok(Entry {
        origin: triple("origin")?,
        shape: triple("shape")?,
        sha256,
        range: [num("min")?, num("max")?],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(x: usize) -> Entry {
        Entry {
            origin: [0, 0, x],
            shape: [2, 3, 4],
            sha256: "ab".repeat(32),
            range: [-1.5, 1e-7],
        }
    }

    #[test]
    fn entries_survive_reopening_and_a_torn_tail_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("j");
        let mut j = Journal::create(&p, "out A").unwrap();
        j.append(entry(0)).unwrap();
        j.append(entry(4)).unwrap();
        drop(j);
        // A crash mid-append leaves half a line.
        let mut f = OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(b"{\"origin\":[0,0,8],\"sha").unwrap();
        drop(f);
        let mut j = Journal::open(&p, "out A").unwrap().unwrap();
        assert_eq!(j.entries().len(), 2);
        assert_eq!(j.entries()[&[0, 0, 4]], entry(4));
        j.append(entry(8)).unwrap();
        drop(j);
        let j = Journal::open(&p, "out A").unwrap().unwrap();
        assert_eq!(j.entries().len(), 3);
        // Another output's journal is refused, naming both.
        let err = Journal::open(&p, "out B").unwrap_err().to_string();
        assert!(err.contains("out A") && err.contains("out B"), "{err}");
        assert!(Journal::open(&dir.path().join("none"), "x")
            .unwrap()
            .is_none());
    }

    #[test]
    fn a_corrupt_middle_line_is_an_error_with_its_line_number() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("j");
        let mut j = Journal::create(&p, "o").unwrap();
        j.append(entry(0)).unwrap();
        drop(j);
        let mut text = std::fs::read_to_string(&p).unwrap();
        let sha = "0".repeat(64);
        text.push_str(&format!(
            "{{\"origin\":[0,0],\"shape\":[1,1,1],\"sha256\":\"{sha}\",\"min\":0,\"max\":0}}\n"
        ));
        let good = std::fs::read_to_string(&p).unwrap();
        text.push_str(good.lines().nth(1).unwrap());
        text.push('\n');
        std::fs::write(&p, text).unwrap();
        let err = Journal::open(&p, "o").unwrap_err().to_string();
        assert!(err.contains(":3") && err.contains("origin"), "{err}");
    }
}
