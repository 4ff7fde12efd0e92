//! Validation mode: total specular, diffuse reflectance, absorption and transmittance of a
//! layered slab under a normally incident pencil beam, exactly as MCML reports them.

use qobm_core::progress::Job;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::medium::{Medium, Stack};
use crate::stats::{estimate, Estimate};
use crate::transport::{fresnel, trace, Photon, Rng, Tally};
use crate::{McError, Result};

/// Photons per batch in slab mode (each batch has its own random stream).
pub const SLAB_BATCH: u64 = 10_000;

/// Options of a slab run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlabOptions {
    /// Number of photon packets launched.
    pub photons: u64,
    /// Random seed; results are bitwise identical for equal seeds, whatever the thread count.
    pub seed: u64,
    /// Photons per batch (default [`SLAB_BATCH`]); the standard errors come from the spread of
    /// batch means, so use at least ~20 batches.
    pub batch_size: u64,
}

impl Default for SlabOptions {
    fn default() -> Self {
        SlabOptions {
            photons: 100_000,
            seed: 1,
            batch_size: SLAB_BATCH,
        }
    }
}

/// The MCML totals, each per incident photon, with standard errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlabResult {
    /// Specular reflectance Rsp (exact, MCML's launch formula; std_err 0).
    pub specular: Estimate,
    /// Diffuse reflectance Rd: all weight escaping through the top after launch (MCML Rd,
    /// which includes unscattered internal reflections).
    pub diffuse_reflectance: Estimate,
    /// Absorbed fraction A.
    pub absorbed: Estimate,
    /// Total transmittance Tt = Td + Tb through the bottom.
    pub total_transmittance: Estimate,
    /// Unscattered (ballistic) transmittance Tb.
    pub unscattered_transmittance: Estimate,
    /// Net weight created by Russian roulette per photon (survivors' gain minus the losers'
    /// loss): zero in expectation, and the exact closure term of the weight bookkeeping
    /// `Rsp + Rd + A + Tt − roulette_net = 1`.
    pub roulette_net: Estimate,
    /// Photons launched.
    pub photons: u64,
    /// Wall time in seconds.
    pub seconds: f64,
}

#[derive(Default, Clone, Copy)]
struct SlabTally {
    rd: f64,
    a: f64,
    tt: f64,
    tb: f64,
    rr: f64,
}

impl Tally for SlabTally {
    #[inline(always)]
    fn absorb(&mut self, _p: &Photon, dw: f64) {
        self.a += dw;
    }
    #[inline(always)]
    fn exit_top(&mut self, p: &Photon) {
        self.rd += p.w;
    }
    #[inline(always)]
    fn exit_bottom(&mut self, p: &Photon) {
        self.tt += p.w;
        if !p.scattered {
            self.tb += p.w;
        }
    }
    #[inline(always)]
    fn roulette(&mut self, before: f64, after: f64) {
        self.rr += after - before;
    }
}

/// MCML's specular reflectance at launch and the layer the photon starts in: one Fresnel
/// reflection at normal incidence, or, when the first layer is clear glass, the glass's two
/// interfaces with multiple reflections `r1 + (1−r1)² r2 / (1 − r1 r2)`.
pub(crate) fn launch_specular(stack: &Stack) -> (f64, usize) {
    let n0 = stack.n_above;
    let n1 = stack.layers[0].n;
    let (r1, _) = fresnel(n0, n1, 1.0);
    if stack.layers[0].is_clear() && stack.layers.len() > 1 {
        let (r2, _) = fresnel(n1, stack.layers[1].n, 1.0);
        (r1 + (1.0 - r1) * (1.0 - r1) * r2 / (1.0 - r1 * r2), 2)
    } else {
        (r1, 1)
    }
}

/// Runs the MCML pencil-beam simulation of `stack` and returns the totals.
///
/// Parallel over batches with rayon (the current pool); deterministic for any thread count.
///
/// ```
/// use qobm_mc::{run_slab, SlabOptions, Stack};
/// let s = Stack::parse("1.0,10,90,0.75,0.02", 1.0, 1.0).unwrap();
/// let opts = SlabOptions { photons: 20_000, seed: 7, batch_size: 1000 };
/// let r = run_slab(&s, &opts, &qobm_core::progress::Job::silent()).unwrap();
/// // van de Hulst (1980): Rd = 0.09739, Tt = 0.66096
/// assert!((r.diffuse_reflectance.mean - 0.09739).abs() < 5.0 * r.diffuse_reflectance.std_err);
/// assert!((r.total_transmittance.mean - 0.66096).abs() < 5.0 * r.total_transmittance.std_err);
/// ```
pub fn run_slab(stack: &Stack, opts: &SlabOptions, job: &Job) -> Result<SlabResult> {
    stack.validate()?;
    if opts.photons < 2 {
        return Err(McError::invalid(
            "photons",
            opts.photons,
            "need at least 2 photons",
        ));
    }
    if opts.batch_size == 0 {
        return Err(McError::invalid("batch_size", 0, "must be >= 1"));
    }
    let t0 = std::time::Instant::now();
    let medium = Medium::from_stack(stack);
    let (rsp, first) = launch_specular(stack);
    let bs = opts.batch_size;
    let nb = opts.photons.div_ceil(bs);
    job.start("mc slab", opts.photons);
    let mut per_batch: Vec<(SlabTally, u64)> = Vec::with_capacity(nb as usize);
    // Rounds of batches: cancellation and progress between rounds, results in batch order.
    let round = 64u64;
    let mut b0 = 0u64;
    while b0 < nb {
        job.check()?;
        let b1 = (b0 + round).min(nb);
        let res: Vec<(SlabTally, u64)> = (b0..b1)
            .into_par_iter()
            .map(|b| {
                let n = bs.min(opts.photons - b * bs);
                let mut rng = Rng::for_batch(opts.seed, 0, b);
                let mut t = SlabTally::default();
                for _ in 0..n {
                    let mut p = Photon::new(
                        [0.0, 0.0, medium.layers[first].z0],
                        [0.0, 0.0, 1.0],
                        1.0 - rsp,
                        first,
                    );
                    trace(&medium, &mut p, &mut rng, &mut t);
                }
                (t, n)
            })
            .collect();
        job.inc(res.iter().map(|r| r.1).sum());
        per_batch.extend(res);
        b0 = b1;
    }
    job.finish();
    let counts: Vec<u64> = per_batch.iter().map(|r| r.1).collect();
    let est = |f: fn(&SlabTally) -> f64| {
        let sums: Vec<f64> = per_batch.iter().map(|r| f(&r.0)).collect();
        estimate(&sums, &counts)
    };
    let result = SlabResult {
        specular: Estimate {
            mean: rsp,
            std_err: 0.0,
        },
        diffuse_reflectance: est(|t| t.rd),
        absorbed: est(|t| t.a),
        total_transmittance: est(|t| t.tt),
        unscattered_transmittance: est(|t| t.tb),
        roulette_net: est(|t| t.rr),
        photons: opts.photons,
        seconds: t0.elapsed().as_secs_f64(),
    };
    tracing::debug!(?result, "mc slab done");
    Ok(result)
}
