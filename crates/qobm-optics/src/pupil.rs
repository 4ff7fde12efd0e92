//! The detection pupil P(f) (DESIGN.md: P = 1 for |f| ≤ NA/λ0, else 0).

use num_complex::Complex64;
use qobm_core::Optics;

/// The detection pupil: a binary disc of radius NA/λ0 (cycles/µm).
///
/// The struct is `#[non_exhaustive]` so that a pupil phase (defocus, aberrations) can be
/// added later; the OTF kernels currently require a real, binary pupil (P² = P, P* = P).
///
/// ```
/// let o = qobm_core::Optics::new(0.72, 1.4, 0.7).unwrap();
/// let p = qobm_optics::Pupil::binary(&o);
/// assert!(p.contains(0.0, 0.9) && !p.contains(0.0, 1.0));
/// assert_eq!(p.value(0.0, 0.0).re, 1.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct Pupil {
    /// Cut-off frequency NA/λ0 in cycles/µm.
    pub cutoff: f64,
}

impl Pupil {
    /// The aberration-free pupil of `optics`.
    pub fn binary(optics: &Optics) -> Pupil {
        Pupil {
            cutoff: optics.cutoff_freq(),
        }
    }

    /// Whether the transverse frequency (fy, fx) (cycles/µm) passes: fy² + fx² ≤ (NA/λ0)².
    pub fn contains(&self, fy: f64, fx: f64) -> bool {
        fy * fy + fx * fx <= self.cutoff * self.cutoff
    }

    /// P(f): 1 inside, 0 outside.
    pub fn value(&self, fy: f64, fx: f64) -> Complex64 {
        if self.contains(fy, fx) {
            Complex64::new(1.0, 0.0)
        } else {
            Complex64::new(0.0, 0.0)
        }
    }
}
