//! Provenance records: what a run needs to be reproduced bit for bit — qobm's one
//! `provenance.json` format (`qobm-provenance/1`), written by the reconstruction pipeline
//! ([`crate::pipeline::write_outputs`]) and by scripts (qobm-script re-exports this module).
//!
//! A record holds the tool, qobm version and commit, the command line and working
//! folder of the process, the script (if any, with its `--set` arguments as given),
//! parameters, input and output files with their SHA-256 and size, seeds, timings, the
//! thread count, and tool-specific fields ([`Provenance::extra`], written at the top
//! level). [`Provenance::read`] loads one back (what `qobm reproduce` does).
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

use serde::{Deserialize, Serialize};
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
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ScriptRecord {
    /// Path as given on the command line, if from a file.
    pub path: Option<PathBuf>,
    /// SHA-256 of the text.
    pub sha256: String,
    /// Full text.
    pub text: String,
    /// The `--set` arguments, `key=value` exactly as given, in order.
    #[serde(default)]
    pub sets: Vec<String>,
}

/// One file read or written.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FileRecord {
    /// Path as the script named it.
    pub path: PathBuf,
    /// SHA-256 of the content.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// One timed step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Timing {
    /// Step name (usually the primitive).
    pub name: String,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// The format tag of every record.
pub const FORMAT: &str = "qobm-provenance/1";

fn format_tag() -> &'static str {
    FORMAT
}

/// The provenance record of one run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Provenance {
    /// Always `qobm-provenance/1` ([`Provenance::read`] checks it).
    #[serde(skip_deserializing, default = "format_tag")]
    pub format: &'static str,
    /// What wrote the record (`qobm run`, `qobm reconstruct`, ...).
    pub tool: String,
    /// qobm version (crate version).
    pub qobm_version: String,
    /// Git commit qobm was built from (`unknown` outside a git checkout).
    pub qobm_commit: String,
    /// Seconds since the Unix epoch when the record was started.
    pub started_unix_s: f64,
    /// The process's command line (`qobm reconstruct ACQ --out DIR ...`), as given.
    #[serde(default)]
    pub command: Vec<String>,
    /// The process's working folder: relative paths in `command`, `inputs` and
    /// `outputs` are relative to it.
    #[serde(default)]
    pub cwd: Option<PathBuf>,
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
    #[serde(default)]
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
            command: std::env::args_os()
                .map(|a| a.to_string_lossy().into_owned())
                .collect(),
            cwd: std::env::current_dir().ok(),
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
        const COMMON: [&str; 14] = [
            "format",
            "tool",
            "qobm_version",
            "qobm_commit",
            "started_unix_s",
            "command",
            "cwd",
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
    /// Records the script text (and hashes it); its `--set` arguments stay as they were.
    pub fn set_script(&mut self, path: Option<&Path>, text: &str) {
        self.script = ScriptRecord {
            path: path.map(Path::to_path_buf),
            sha256: sha256_hex(text.as_bytes()),
            text: text.to_string(),
            sets: std::mem::take(&mut self.script.sets),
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
    /// Hashes `inputs` and `outputs` in parallel (one file per rayon task) and records them
    /// in the order given, as [`Provenance::input_file`] and [`Provenance::output_file`]
    /// would one by one; the first error (in that order) is returned with its path.
    pub fn files(
        &mut self,
        inputs: &[std::path::PathBuf],
        outputs: &[std::path::PathBuf],
    ) -> std::result::Result<(), (std::path::PathBuf, std::io::Error)> {
        use rayon::prelude::*;
        let all: Vec<&std::path::PathBuf> = inputs.iter().chain(outputs).collect();
        let hashed: Vec<std::io::Result<(String, u64)>> =
            all.par_iter().map(|p| sha256_file(p)).collect();
        for (i, (p, h)) in all.into_iter().zip(hashed).enumerate() {
            let (sha256, bytes) = h.map_err(|e| (p.clone(), e))?;
            let rec = FileRecord {
                path: p.clone(),
                sha256,
                bytes,
            };
            if i < inputs.len() {
                if !self
                    .inputs
                    .iter()
                    .any(|r| r.path == rec.path && r.sha256 == rec.sha256)
                {
                    self.inputs.push(rec);
                }
            } else {
                self.outputs.retain(|r| r.path != rec.path);
                self.outputs.push(rec);
            }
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
    /// Reads a record written by [`Provenance::write`]; an error names the file and
    /// what is wrong (not JSON, another format, a field of the wrong type).
    ///
    /// ```
    /// let path = std::env::temp_dir().join(format!("qobm-doc-{}.json", std::process::id()));
    /// let mut p = qobm_recon::provenance::Provenance::new("0.1.0", "abc1234");
    /// p.set_script(None, "print(1);");
    /// p.write(&path).unwrap();
    /// let back = qobm_recon::provenance::Provenance::read(&path).unwrap();
    /// assert_eq!(back.script.text, "print(1);");
    /// std::fs::write(&path, r#"{"format": "other/2"}"#).unwrap();
    /// assert!(qobm_recon::provenance::Provenance::read(&path).is_err());
    /// std::fs::remove_file(&path).unwrap();
    /// ```
    pub fn read(path: &Path) -> Result<Provenance> {
        let bad = |reason: String| ReconError::invalid("provenance", path.display(), reason);
        let text = std::fs::read_to_string(path).map_err(|source| qobm_core::CoreError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
        match v.get("format").and_then(|f| f.as_str()) {
            Some(FORMAT) => {}
            Some(f) => return Err(bad(format!("field `format` is {f:?}, not {FORMAT:?}"))),
            None => return Err(bad(format!("no field `format` (expected {FORMAT:?})"))),
        }
        serde_json::from_value(v).map_err(|e| bad(e.to_string()))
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
