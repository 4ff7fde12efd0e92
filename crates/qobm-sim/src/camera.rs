//! Camera and noise model: photons at background, Poisson shot noise, Gaussian read noise,
//! gain, offset, 16-bit saturation, optional frame averaging.
//!
//! The expected photo-electron count of a pixel is `photons_bg · I/I0`. Each frame draws
//! **exact** Poisson shot noise (rand_distr's Poisson: inversion for small means, the PTRS
//! rejection method for large ones — exact at every mean, no normal approximation), adds
//! Gaussian read noise (e⁻ RMS), converts with the gain (e⁻/ADU), adds the offset (ADU),
//! rounds and clamps to [0, 65535]. With `frames > 1` the frames are averaged (each frame
//! quantised and clamped on its own, as a camera does) and the average is rounded.
//!
//! RNG: one Xoshiro256++ stream per (seed, LED, plane), so the result is the same for any
//! thread count.
//!
//! ```
//! use ndarray::Array3;
//! use qobm_sim::camera::{expose, Camera};
//! let flat = Array3::<f32>::from_elem((2, 16, 16), 0.8);
//! let cam = Camera { photons_bg: 1000.0, ..Camera::default() };
//! let (adu, stats) = expose(flat.view(), 0.8, &cam, 0).unwrap();
//! let mean = adu.iter().map(|&x| x as f64).sum::<f64>() / adu.len() as f64;
//! assert!((mean - (1000.0 / cam.gain_e_per_adu + cam.offset_adu)).abs() < 5.0);
//! assert_eq!(stats.saturated, 0);
//! ```

use ndarray::{Array3, ArrayView3, Axis, Zip};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal, Poisson};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;

use crate::{Result, SimError};

/// Camera parameters. Defaults resemble an sCMOS (pco.edge 4.2 LT class) at a well-exposed
/// background.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Photo-electrons per pixel at the background intensity I0 (e⁻).
    pub photons_bg: f64,
    /// Read noise, e⁻ RMS.
    pub read_noise_e: f64,
    /// Conversion gain, e⁻ per ADU.
    pub gain_e_per_adu: f64,
    /// Offset added to every pixel (ADU).
    pub offset_adu: f64,
    /// Frames averaged per focal plane (≥ 1).
    pub frames: usize,
    /// RNG seed.
    pub seed: u64,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            photons_bg: 20_000.0,
            read_noise_e: 1.6,
            gain_e_per_adu: 0.46,
            offset_adu: 100.0,
            frames: 1,
            seed: 1,
        }
    }
}

impl Camera {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        if !(self.photons_bg.is_finite() && self.photons_bg > 0.0) {
            return Err(SimError::invalid(
                "camera.photons_bg",
                self.photons_bg,
                "must be finite and > 0 e⁻",
            ));
        }
        if !(self.read_noise_e.is_finite() && self.read_noise_e >= 0.0) {
            return Err(SimError::invalid(
                "camera.read_noise_e",
                self.read_noise_e,
                "must be finite and ≥ 0 e⁻",
            ));
        }
        if !(self.gain_e_per_adu.is_finite() && self.gain_e_per_adu > 0.0) {
            return Err(SimError::invalid(
                "camera.gain_e_per_adu",
                self.gain_e_per_adu,
                "must be finite and > 0",
            ));
        }
        if !(self.offset_adu.is_finite() && (0.0..=65535.0).contains(&self.offset_adu)) {
            return Err(SimError::invalid(
                "camera.offset_adu",
                self.offset_adu,
                "must be in [0, 65535] ADU",
            ));
        }
        if self.frames == 0 {
            return Err(SimError::invalid(
                "camera.frames",
                self.frames,
                "must be ≥ 1",
            ));
        }
        Ok(())
    }
}

/// Pixels clamped by the 16-bit range.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExposureStats {
    /// Frame pixels clamped at 65535 ADU.
    pub saturated: u64,
    /// Frame pixels clamped at 0 ADU.
    pub clipped_low: u64,
}

/// SplitMix64 finaliser: a well-mixed 64-bit hash.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of the RNG stream of one (seed, LED, plane).
pub fn stream_seed(seed: u64, led: u32, plane: u32) -> u64 {
    mix(mix(mix(seed) ^ led as u64) ^ ((plane as u64) << 1 | 1))
}

/// Renders a noisy 16-bit exposure (values are integer ADU stored as f32) of the intensity
/// stack `intensity` whose background is `i0` (same units), for LED number `led`.
/// Allocates one output stack; parallel over planes.
pub fn expose(
    intensity: ArrayView3<f32>,
    i0: f64,
    cam: &Camera,
    led: u32,
) -> Result<(Array3<f32>, ExposureStats)> {
    cam.validate()?;
    if !(i0.is_finite() && i0 > 0.0) {
        return Err(SimError::invalid(
            "i0",
            i0,
            "background intensity must be finite and > 0",
        ));
    }
    if let Some(bad) = intensity.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
        return Err(SimError::invalid(
            "intensity",
            bad,
            "must be finite and ≥ 0",
        ));
    }
    let scale = cam.photons_bg / i0;
    let read = Normal::new(0.0, cam.read_noise_e.max(0.0))
        .map_err(|e| SimError::invalid("camera.read_noise_e", cam.read_noise_e, e.to_string()))?;
    let mut out = Array3::<f32>::zeros(intensity.raw_dim());
    let stats: Vec<ExposureStats> = out
        .axis_iter_mut(Axis(0))
        .into_par_iter()
        .zip(intensity.axis_iter(Axis(0)).into_par_iter())
        .enumerate()
        .map(|(j, (mut o, i))| {
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(stream_seed(cam.seed, led, j as u32));
            let mut st = ExposureStats::default();
            Zip::from(&mut o).and(&i).for_each(|o, &v| {
                let mean = v as f64 * scale;
                let pois = if mean > 0.0 {
                    Poisson::new(mean).ok()
                } else {
                    None
                };
                let mut sum = 0.0;
                for _ in 0..cam.frames {
                    let e = match &pois {
                        Some(p) => p.sample(&mut rng),
                        None => 0.0,
                    };
                    let e = if cam.read_noise_e > 0.0 {
                        e + read.sample(&mut rng)
                    } else {
                        e
                    };
                    let adu = (e / cam.gain_e_per_adu + cam.offset_adu).round();
                    let adu = if adu > 65535.0 {
                        st.saturated += 1;
                        65535.0
                    } else if adu < 0.0 {
                        st.clipped_low += 1;
                        0.0
                    } else {
                        adu
                    };
                    sum += adu;
                }
                *o = (sum / cam.frames as f64).round() as f32;
            });
            st
        })
        .collect();
    let total = stats
        .iter()
        .fold(ExposureStats::default(), |a, b| ExposureStats {
            saturated: a.saturated + b.saturated,
            clipped_low: a.clipped_low + b.clipped_low,
        });
    if total.saturated > 0 || total.clipped_low > 0 {
        tracing::warn!(
            led,
            saturated = total.saturated,
            clipped_low = total.clipped_low,
            "camera: pixels clamped to the 16-bit range"
        );
    }
    Ok((out, total))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Flat field, gain 1, no read noise: mean and variance both equal λ (Poisson), checked
    /// within 5 standard errors: SE(mean) = sqrt(λ/N), SE(var) ≈ λ·sqrt(2/N).
    #[test]
    fn flat_field_shot_noise_has_poisson_mean_and_variance() {
        for &lam in &[3.0, 20_000.0] {
            let flat = Array3::<f32>::from_elem((4, 128, 128), 1.0);
            let cam = Camera {
                photons_bg: lam,
                read_noise_e: 0.0,
                gain_e_per_adu: 1.0,
                offset_adu: 0.0,
                frames: 1,
                seed: 7,
            };
            let (a, st) = expose(flat.view(), 1.0, &cam, 0).unwrap();
            assert_eq!(st, ExposureStats::default());
            let n = a.len() as f64;
            let mean = a.iter().map(|&x| x as f64).sum::<f64>() / n;
            let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
            assert!(
                (mean - lam).abs() < 5.0 * (lam / n).sqrt(),
                "λ={lam}: mean {mean}"
            );
            assert!(
                (var - lam).abs() < 5.0 * lam * (2.0 / n).sqrt(),
                "λ={lam}: var {var}"
            );
            if lam == 3.0 {
                // Exact Poisson at small means: P(0) = e^−3.
                let p0 = a.iter().filter(|&&x| x == 0.0).count() as f64 / n;
                let e = (-3.0f64).exp();
                assert!(
                    (p0 - e).abs() < 5.0 * (e * (1.0 - e) / n).sqrt(),
                    "P(0) = {p0} vs {e}"
                );
            }
        }
    }

    /// With gain g, read noise σ and offset o: mean = λ/g + o, variance = (λ + σ²)/g² (+1/12
    /// from rounding).
    #[test]
    fn gain_offset_and_read_noise_scale_as_expected() {
        let flat = Array3::<f32>::from_elem((4, 128, 128), 2.0);
        let cam = Camera {
            photons_bg: 5000.0,
            read_noise_e: 30.0,
            gain_e_per_adu: 2.0,
            offset_adu: 100.0,
            frames: 1,
            seed: 3,
        };
        let (a, _) = expose(flat.view(), 2.0, &cam, 1).unwrap();
        let n = a.len() as f64;
        let mean = a.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let ev = (5000.0 + 900.0) / 4.0 + 1.0 / 12.0;
        assert!((mean - 2600.0).abs() < 5.0 * (ev / n).sqrt(), "{mean}");
        assert!(
            (var - ev).abs() < 5.0 * ev * (2.0 / n).sqrt(),
            "{var} vs {ev}"
        );
    }

    #[test]
    fn saturation_is_counted_and_streams_do_not_depend_on_threads() {
        let mut s = Array3::<f32>::from_elem((3, 8, 8), 1.0);
        s[[1, 2, 2]] = 10.0;
        let cam = Camera {
            photons_bg: 20_000.0,
            gain_e_per_adu: 1.0,
            ..Camera::default()
        };
        let (a, st) = expose(s.view(), 1.0, &cam, 2).unwrap();
        assert_eq!(st.saturated, 1);
        assert_eq!(a[[1, 2, 2]], 65535.0);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let (b, _) = pool.install(|| expose(s.view(), 1.0, &cam, 2).unwrap());
        assert_eq!(a, b);
        let (c, _) = expose(s.view(), 1.0, &cam, 3).unwrap();
        assert_ne!(a, c, "another LED gets another stream");
    }
}
