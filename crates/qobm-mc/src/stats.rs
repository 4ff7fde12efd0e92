//! Batch statistics: the mean per photon and its standard error from batch-to-batch variance.

use serde::{Deserialize, Serialize};

/// A Monte Carlo estimate: mean per launched photon and its standard error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// Mean per launched photon.
    pub mean: f64,
    /// Standard error of the mean (from the spread of batch means).
    pub std_err: f64,
}

/// Ratio estimator over batches of possibly unequal size: `sums[b]` is the total score of
/// batch b and `counts[b]` its photon count. The standard error is the usual cluster
/// (ratio) estimate `sqrt(B/(B−1) Σ_b (S_b − m N_b)²) / N`.
pub(crate) fn estimate(sums: &[f64], counts: &[u64]) -> Estimate {
    let n: u64 = counts.iter().sum();
    if n == 0 {
        return Estimate {
            mean: 0.0,
            std_err: f64::INFINITY,
        };
    }
    let nf = n as f64;
    let mean = sums.iter().sum::<f64>() / nf;
    let b = sums.len();
    if b < 2 {
        return Estimate {
            mean,
            std_err: f64::INFINITY,
        };
    }
    let ss: f64 = sums
        .iter()
        .zip(counts)
        .map(|(&s, &c)| (s - mean * c as f64).powi(2))
        .sum();
    let std_err = (ss * b as f64 / (b as f64 - 1.0)).sqrt() / nf;
    Estimate { mean, std_err }
}
