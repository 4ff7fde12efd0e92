//! Provenance records: what a run needs to be reproduced bit for bit — qobm's one
//! `provenance.json` format (`qobm-provenance/1`), written by the reconstruction pipeline
//! ([`crate::pipeline::write_outputs`]) and by scripts (qobm-script re-exports this module).
//!
//! A record holds the tool, qobm version and commit, the script (if any), parameters,
//! input and output files with their SHA-256 and size, seeds, timings, the thread count,
//! and tool-specific fields ([`Provenance::extra`], written at the top level).
//!
//! ```
//! let mut p = qobm_recon::provenance::Provenance::new("0.1.0", "abc1234");
//! p.set_script(Some("demo.rhai".as_ref()), "print(1);");
//! p.param("alpha", serde_json::json!(0.01));
//! p.seed("noise", 42);
//! let json = p.to_json();
//! assert_eq!(json["seeds"]["noise"], 42);
//! assert_eq!(json["script"]["sha256"].as_str().unwrap().len(), 64);
//! ```

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::{ReconError, Result};

/// Hex SHA-256 of a byte string.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Streams a file through SHA-256 (constant memory). Returns (hex digest, size in bytes).
pub fn sha256_file(path: &Path) -> std::io::Result<(String, u64)> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut n = 0u64;
    loop {
        let k = f.read(&mut buf)?;
        if k == 0 {
            break;
        }
        h.update(&buf[..k]);
        n += k as u64;
    }
    Ok((hex(&h.finalize()), n))
}

/// The script that ran.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ScriptRecord {
    /// Path as given on the command line, if from a file.
    pub path: Option<PathBuf>,
    /// SHA-256 of the text.
    pub sha256: String,
    /// Full text.
    pub text: String,
}

/// One file read or written.
#[derive(Debug, Clone, Serialize)]
pub struct FileRecord {
    /// Path as the script named it.
    pub path: PathBuf,
    /// SHA-256 of the content.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// One timed step.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    /// Step name (usually the primitive).
    pub name: String,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// The provenance record of one run.
#[derive(Debug, Clone, Serialize)]
pub struct Provenance {
    /// Always `qobm-provenance/1`.
    pub format: &'static str,
    /// What wrote the record (`qobm run`, `qobm reconstruct`, ...).
    pub tool: String,
    /// qobm version (crate version).
    pub qobm_version: String,
    /// Git commit qobm was built from (`unknown` outside a git checkout).
    pub qobm_commit: String,
    /// Seconds since the Unix epoch when the record was started.
    pub started_unix_s: f64,
    /// The script.
    pub script: ScriptRecord,
    /// Parameters: `--set` values and whatever primitives record.
    pub parameters: BTreeMap<String, serde_json::Value>,
    /// Input files, in the order they were read (duplicates removed).
    pub inputs: Vec<FileRecord>,
    /// Output files, in the order they were written.
    pub outputs: Vec<FileRecord>,
    /// Named RNG seeds.
    pub seeds: BTreeMap<String, u64>,
    /// Timings, in order.
    pub timings: Vec<Timing>,
    /// Rayon worker threads.
    pub threads: usize,
    /// Tool-specific fields (e.g. the reconstruction's α, source, warnings), written at the
    /// top level of the JSON object beside the common ones.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl Provenance {
    /// An empty record for a given qobm version and commit.
    pub fn new(version: &str, commit: &str) -> Self {
        Provenance {
            format: "qobm-provenance/1",
            tool: "qobm".to_string(),
            qobm_version: version.to_string(),
            qobm_commit: commit.to_string(),
            started_unix_s: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_secs_f64())
                .unwrap_or(0.0),
            script: ScriptRecord::default(),
            parameters: BTreeMap::new(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            seeds: BTreeMap::new(),
            timings: Vec::new(),
            threads: rayon::current_num_threads(),
            extra: BTreeMap::new(),
        }
    }
    /// Records a tool-specific field (replaces an earlier value of the same name; a name
    /// of a common field is kept apart by prefixing `extra.`).
    pub fn extra(&mut self, name: impl Into<String>, value: serde_json::Value) {
        const COMMON: [&str; 12] = [
            "format",
            "tool",
            "qobm_version",
            "qobm_commit",
            "started_unix_s",
            "script",
            "parameters",
            "inputs",
            "outputs",
            "seeds",
            "timings",
            "threads",
        ];
        let mut name = name.into();
        if COMMON.contains(&name.as_str()) {
            name = format!("extra.{name}");
        }
        self.extra.insert(name, value);
    }
    /// Records the script text (and hashes it).
    pub fn set_script(&mut self, path: Option<&Path>, text: &str) {
        self.script = ScriptRecord {
            path: path.map(Path::to_path_buf),
            sha256: sha256_hex(text.as_bytes()),
            text: text.to_string(),
        };
    }
    /// Records a parameter (replaces an earlier value of the same name).
    pub fn param(&mut self, name: impl Into<String>, value: serde_json::Value) {
        self.parameters.insert(name.into(), value);
    }
    /// Records a seed.
    pub fn seed(&mut self, name: impl Into<String>, seed: u64) {
        self.seeds.insert(name.into(), seed);
    }
    /// Records a timing.
    pub fn timing(&mut self, name: impl Into<String>, seconds: f64) {
        self.timings.push(Timing {
            name: name.into(),
            seconds,
        });
    }
    /// Hashes and records an input file (skipped if already recorded with the same hash).
    pub fn input_file(&mut self, path: &Path) -> std::io::Result<()> {
        let (sha256, bytes) = sha256_file(path)?;
        if !self
            .inputs
            .iter()
            .any(|r| r.path == path && r.sha256 == sha256)
        {
            self.inputs.push(FileRecord {
                path: path.to_path_buf(),
                sha256,
                bytes,
            });
        }
        Ok(())
    }
    /// Hashes and records an output file.
    pub fn output_file(&mut self, path: &Path) -> std::io::Result<()> {
        let (sha256, bytes) = sha256_file(path)?;
        self.outputs.retain(|r| r.path != path);
        self.outputs.push(FileRecord {
            path: path.to_path_buf(),
            sha256,
            bytes,
        });
        Ok(())
    }
    /// The record as JSON.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }
    /// Writes pretty JSON atomically (`qobm_core::atomic`), creating the parent folder.
    pub fn write(&self, path: &Path) -> Result<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| qobm_core::CoreError::Io {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| ReconError::invalid("provenance", path.display(), e.to_string()))?;
        Ok(qobm_core::atomic::write_bytes(path, text.as_bytes())?)
    }
}
