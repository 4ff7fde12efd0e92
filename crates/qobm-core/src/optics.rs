use crate::{CoreError, Result};

/// Optical parameters: vacuum wavelength λ0 (µm), background index n0 and detection NA.
///
/// ```
/// let o = qobm_core::Optics::new(0.72, 1.533, 0.7).unwrap();
/// assert!((o.wavelength_medium_um() - 0.72 / 1.533).abs() < 1e-12);
/// let err = qobm_core::Optics::new(0.72, 1.0, 1.2).unwrap_err().to_string();
/// assert!(err.contains("na"), "{err}");
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Optics {
    wavelength_um: f64,
    n0: f64,
    na: f64,
}

impl Optics {
    /// Validates λ0 in (0, 100] µm, n0 in [1, 5], 0 < NA < n0.
    pub fn new(wavelength_um: f64, n0: f64, na: f64) -> Result<Optics> {
        if !(wavelength_um.is_finite() && wavelength_um > 0.0 && wavelength_um <= 100.0) {
            return Err(CoreError::invalid(
                "wavelength_um",
                wavelength_um,
                "must be in (0, 100] µm (vacuum wavelength)",
            ));
        }
        if !(n0.is_finite() && (1.0..=5.0).contains(&n0)) {
            return Err(CoreError::invalid("n0", n0, "must be in [1, 5]"));
        }
        if !(na.is_finite() && na > 0.0) {
            return Err(CoreError::invalid("na", na, "must be > 0"));
        }
        if na >= n0 {
            return Err(CoreError::invalid(
                "na",
                na,
                format!("must be below n0 = {n0}"),
            ));
        }
        Ok(Optics {
            wavelength_um,
            n0,
            na,
        })
    }
    /// Vacuum wavelength λ0 in µm.
    pub fn wavelength_um(&self) -> f64 {
        self.wavelength_um
    }
    /// Background refractive index n0.
    pub fn n0(&self) -> f64 {
        self.n0
    }
    /// Detection numerical aperture.
    pub fn na(&self) -> f64 {
        self.na
    }
    /// Wavelength in the medium λ = λ0/n0 (µm).
    pub fn wavelength_medium_um(&self) -> f64 {
        self.wavelength_um / self.n0
    }
    /// Vacuum wavenumber k0 = 2π/λ0 (rad/µm).
    pub fn k0(&self) -> f64 {
        2.0 * std::f64::consts::PI / self.wavelength_um
    }
    /// Pupil cut-off NA/λ0 in cycles/µm.
    pub fn cutoff_freq(&self) -> f64 {
        self.na / self.wavelength_um
    }
    /// Ewald-sphere radius n0/λ0 in cycles/µm.
    pub fn ewald_radius(&self) -> f64 {
        self.n0 / self.wavelength_um
    }
    /// η(f) = sqrt((n0/λ0)² − |f|²) (cycles/µm); 0 past the Ewald radius.
    pub fn eta(&self, fx: f64, fy: f64) -> f64 {
        let r = self.ewald_radius();
        (r * r - fx * fx - fy * fy).max(0.0).sqrt()
    }
}
