//! Provenance records: what a run needs to be reproduced bit for bit.
//!
//! A run writes nothing by default. Primitives append to the run's [`Provenance`]
//! (through [`crate::Ctx::provenance`]): input files with their SHA-256, seeds, timings,
//! parameters. A pipeline (e.g. `reconstruct`) or the `write_provenance(path)` primitive
//! writes it as `provenance.json` beside its outputs.
//!
//! The type and its writer live in qobm-recon ([`qobm_recon::provenance`]), so the
//! reconstruction pipeline and scripts write one format (`qobm-provenance/1`).
//!
//! ```
//! let mut p = qobm_script::Provenance::new("0.1.0", "abc1234");
//! p.set_script(Some("demo.rhai".as_ref()), "print(1);");
//! p.param("alpha", serde_json::json!(0.01));
//! p.seed("noise", 42);
//! let json = p.to_json();
//! assert_eq!(json["seeds"]["noise"], 42);
//! assert_eq!(json["script"]["sha256"].as_str().unwrap().len(), 64);
//! ```

pub use qobm_recon::provenance::{
    sha256_file, sha256_hex, FileRecord, Provenance, ScriptRecord, Timing,
};
