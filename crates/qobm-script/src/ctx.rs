//! The per-run context primitives capture: job (progress + cancellation), provenance
//! record and `--set` parameters.

use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::Instant;

use qobm_core::progress::Job;
use rhai::{Dynamic, Map};

use crate::Provenance;

/// Shared, cheap-to-clone handle to the state of the current run.
///
/// A primitive's Rhai closure captures a `Ctx` at registration time; the
/// [`Runtime`](crate::Runtime) resets the state at the start of each run, so the same
/// engine serves many runs (one at a time).
#[derive(Clone)]
pub struct Ctx {
    job: Arc<RwLock<Job>>,
    prov: Arc<Mutex<Provenance>>,
    params: Arc<RwLock<Map>>,
}

impl std::fmt::Debug for Ctx {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ctx").finish_non_exhaustive()
    }
}

impl Default for Ctx {
    fn default() -> Self {
        Ctx::new()
    }
}

impl Ctx {
    /// A context with a silent job, an empty provenance record and no parameters.
    pub fn new() -> Self {
        Ctx {
            job: Arc::new(RwLock::new(Job::silent())),
            prov: Arc::new(Mutex::new(Provenance::new(
                env!("CARGO_PKG_VERSION"),
                "unknown",
            ))),
            params: Arc::new(RwLock::new(Map::new())),
        }
    }
    /// The job of the current run: pass `&ctx.job()` to long kernels.
    pub fn job(&self) -> Job {
        match self.job.read() {
            Ok(j) => j.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }
    /// The provenance record of the current run (locked; keep the guard short-lived).
    pub fn provenance(&self) -> MutexGuard<'_, Provenance> {
        match self.prov.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        }
    }
    /// The `--set` parameter `name`, if given.
    pub fn param(&self, name: &str) -> Option<Dynamic> {
        match self.params.read() {
            Ok(m) => m.get(name).cloned(),
            Err(p) => p.into_inner().get(name).cloned(),
        }
    }
    /// Every `--set` parameter.
    pub fn params(&self) -> Map {
        match self.params.read() {
            Ok(m) => m.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }
    /// Runs `f`, records its wall time under `name` in the provenance, returns its value.
    pub fn timed<T>(&self, name: &str, f: impl FnOnce() -> T) -> T {
        let t = Instant::now();
        let out = f();
        let s = t.elapsed().as_secs_f64();
        tracing::debug!(step = name, seconds = s, "primitive done");
        self.provenance().timing(name, s);
        out
    }

    pub(crate) fn reset(&self, job: Job, prov: Provenance, params: Map) {
        match self.job.write() {
            Ok(mut j) => *j = job,
            Err(p) => *p.into_inner() = job,
        }
        *self.provenance() = prov;
        match self.params.write() {
            Ok(mut m) => *m = params,
            Err(p) => *p.into_inner() = params,
        }
    }
}
