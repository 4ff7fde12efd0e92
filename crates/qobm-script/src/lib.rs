//! # qobm-script
//!
//! The Rhai layer of qobm: typed script values ([`values`]), the **primitive registry**
//! ([`registry`]) that `qobm primitives` prints, the primitives themselves ([`prims`],
//! one module per domain), a [`Runtime`] that runs a script with `--set` parameters and
//! Ctrl-C cancellation, and [`Provenance`] records.
//!
//! ```
//! use qobm_script::Runtime;
//! let mut rt = Runtime::new();
//! let job = qobm_core::progress::Job::silent();
//! let src = r#"
//!     let g = grid([8, 8, 8], [0.5, 0.25, 0.25]);
//!     let v = sphere(g, #{ radius_um: 1.0, dn: 0.02 });
//!     let back = real(ifft(fft(v)));
//!     stats(back - v).rms
//! "#;
//! let rms = rt.run_source("example", src, &[], &job).unwrap().value.as_float().unwrap();
//! assert!(rms < 1e-6);
//! ```
//!
//! Errors carry `file:line:column`; an unknown option key lists the accepted keys:
//!
//! ```
//! let mut rt = qobm_script::Runtime::new();
//! let job = qobm_core::progress::Job::silent();
//! let e = rt.run_source("bad.rhai", "let o = optics(#{ n0: 1.33, na: 0.7, lambda: 0.5 });", &[], &job).unwrap_err();
//! assert!(e.to_string().starts_with("bad.rhai:1:9: optics: unknown option 'lambda'"), "{e}");
//! assert!(e.to_string().contains("wavelength_um, n0, na"), "{e}");
//! ```
//!
//! Kernels know nothing of Rhai: primitives are thin wrappers that convert, validate
//! (options only through [`PrimitiveSpec::parse`]) and forward. See [`prims`] for how
//! to add one.

#![warn(missing_docs)]

mod ctx;
pub mod prims;
pub mod provenance;
pub mod registry;
mod runtime;
pub mod stats;
pub mod values;
pub mod watch;

pub use ctx::Ctx;
pub use provenance::Provenance;
pub use registry::{
    FloatOr, OptEnum, OptType, OptionError, OptionSpec, Opts, PrimitiveSpec, Range, Registry,
    RhaiResult,
};
/// The Rhai version this crate is built on (for callers building option maps).
pub use rhai;
pub use runtime::{
    dynamic_to_json, parse_set, parse_set_value, run_script, ErrorKind, Limits, RunReport, Runtime,
    ScriptError, Session,
};
pub use values::{rust_err, script_err, CVol, Vol};
