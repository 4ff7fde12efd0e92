//! The in-sample focal step for a stage (objective) step across an index mismatch.

use crate::{OpticsError, Result};

/// In-sample focal steps (µm) for one stage step, by four estimates.
///
/// With ρ = n·sin θ the pupil coordinate in NA units (ρ ∈ [0, NA], uniform over the pupil
/// area), a ray at ρ focuses after a stage step Δs at Δz(ρ) = Δs · tan θ_imm / tan θ_0 =
/// Δs · √(n0² − ρ²)/√(n_imm² − ρ²) (Snell's law at a flat interface).
///
/// ```
/// let f = qobm_optics::focal_shift(1.0, 1.0, 1.37, 0.7).unwrap();
/// assert!((f.paraxial_um - 1.37).abs() < 1e-12);
/// assert!(f.paraxial_um < f.least_squares_um && f.least_squares_um < f.marginal_um);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocalShift {
    /// Paraxial Δs·n0/n_imm (ρ → 0).
    pub paraxial_um: f64,
    /// Marginal ray, ρ = NA: Δs·√(n0² − NA²)/√(n_imm² − NA²).
    pub marginal_um: f64,
    /// Mean of Δz(ρ) over the pupil area.
    pub pupil_mean_um: f64,
    /// Least-squares defocus (the Stallinga/Visser-style estimate): the Δz that minimises
    /// the pupil-area variance of the wavefront W(ρ) = Δz·√(n0² − ρ²) − Δs·√(n_imm² − ρ²),
    /// i.e. Δs·Cov(√(n_imm² − ρ²), √(n0² − ρ²))/Var(√(n0² − ρ²)). The recommended value.
    pub least_squares_um: f64,
}

/// Focal steps inside a sample of index `n0` for a stage step `stage_step_um` (µm, signed)
/// of an objective with immersion index `n_immersion` (1 for dry) and numerical aperture
/// `na` (< both indices). Midpoint quadrature over ρ² with 20 000 nodes (relative error
/// < 1e-8).
pub fn focal_shift(stage_step_um: f64, n_immersion: f64, n0: f64, na: f64) -> Result<FocalShift> {
    if !stage_step_um.is_finite() {
        return Err(OpticsError::invalid(
            "stage_step_um",
            stage_step_um,
            "must be finite",
        ));
    }
    for (f, v) in [("n_immersion", n_immersion), ("n0", n0)] {
        if !(v.is_finite() && (1.0..=5.0).contains(&v)) {
            return Err(OpticsError::invalid(f, v, "must be in [1, 5]"));
        }
    }
    if !(na.is_finite() && na > 0.0 && na < n_immersion.min(n0)) {
        return Err(OpticsError::invalid(
            "na",
            na,
            format!(
                "must be in (0, min(n_immersion, n0) = {})",
                n_immersion.min(n0)
            ),
        ));
    }
    const N: usize = 20_000;
    let (mut sa, mut sb, mut sab, mut sbb, mut sr) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..N {
        let t = (i as f64 + 0.5) / N as f64 * na * na; // ρ², uniform over the pupil area
        let a = (n_immersion * n_immersion - t).sqrt();
        let b = (n0 * n0 - t).sqrt();
        sa += a;
        sb += b;
        sab += a * b;
        sbb += b * b;
        sr += b / a;
    }
    let n = N as f64;
    let cov = sab / n - (sa / n) * (sb / n);
    let var = sbb / n - (sb / n) * (sb / n);
    Ok(FocalShift {
        paraxial_um: stage_step_um * n0 / n_immersion,
        marginal_um: stage_step_um * (n0 * n0 - na * na).sqrt()
            / (n_immersion * n_immersion - na * na).sqrt(),
        pupil_mean_um: stage_step_um * sr / n,
        least_squares_um: stage_step_um * cov / var,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matched_index_is_identity_and_values_match_closed_forms() {
        let f = focal_shift(2.0, 1.33, 1.33, 1.0).unwrap();
        for v in [
            f.paraxial_um,
            f.marginal_um,
            f.pupil_mean_um,
            f.least_squares_um,
        ] {
            assert!((v - 2.0).abs() < 1e-9, "{v}");
        }
        // Dry 0.7 NA into n0 = 1.33: marginal ratio √(1.33² − 0.49)/√(0.51) = 1.58356
        let f = focal_shift(1.0, 1.0, 1.33, 0.7).unwrap();
        assert!(
            (f.marginal_um - 1.583_555).abs() < 1e-5,
            "{}",
            f.marginal_um
        );
        // Pupil mean in closed form: ∫ √(n0²−t)/√(1−t) dt / NA², evaluated independently
        // with Simpson's rule on 2001 nodes.
        let g = |t: f64| (1.33f64 * 1.33 - t).sqrt() / (1.0 - t).sqrt();
        let (m, h) = (2000, 0.49 / 2000.0);
        let mut s = g(0.0) + g(0.49);
        for i in 1..m {
            s += if i % 2 == 1 { 4.0 } else { 2.0 } * g(i as f64 * h);
        }
        let mean = s * h / 3.0 / 0.49;
        assert!(
            (f.pupil_mean_um - mean).abs() < 1e-7,
            "{} vs {mean}",
            f.pupil_mean_um
        );
        assert!(focal_shift(1.0, 1.0, 1.4, 1.0).is_err());
    }
}
