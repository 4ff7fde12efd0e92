//! Layered media: the public layer description and the precomputed form the kernel uses.

use serde::{Deserialize, Serialize};

use crate::{McError, Result};

/// One homogeneous, laterally infinite layer (MCML conventions: lengths in cm, coefficients
/// in 1/cm).
///
/// A layer with `mua_per_cm == 0` and `mus_per_cm == 0` is *clear* (glass): photons cross it
/// in one straight step, as MCML's `StepSizeInGlass`.
///
/// ```
/// let l = qobm_mc::Layer::new(1.37, 0.22, 80.0, 0.9, f64::INFINITY).unwrap();
/// assert!((l.mut_per_cm() - 80.22).abs() < 1e-12);
/// assert!(qobm_mc::Layer::new(1.37, 0.22, 80.0, 1.2, 0.1).is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    /// Refractive index (≥ 1 is not required, but must be > 0).
    pub n: f64,
    /// Absorption coefficient µa in 1/cm.
    pub mua_per_cm: f64,
    /// Scattering coefficient µs in 1/cm.
    pub mus_per_cm: f64,
    /// Henyey–Greenstein anisotropy g in (−1, 1).
    pub g: f64,
    /// Thickness in cm; `f64::INFINITY` for a semi-infinite last layer.
    pub thickness_cm: f64,
}

impl Layer {
    /// A validated layer (see the field docs for units and ranges).
    pub fn new(
        n: f64,
        mua_per_cm: f64,
        mus_per_cm: f64,
        g: f64,
        thickness_cm: f64,
    ) -> Result<Layer> {
        let l = Layer {
            n,
            mua_per_cm,
            mus_per_cm,
            g,
            thickness_cm,
        };
        l.validate("layer")?;
        Ok(l)
    }

    /// Total attenuation µt = µa + µs (1/cm).
    pub fn mut_per_cm(&self) -> f64 {
        self.mua_per_cm + self.mus_per_cm
    }

    /// Whether the layer neither absorbs nor scatters (glass).
    pub fn is_clear(&self) -> bool {
        self.mua_per_cm == 0.0 && self.mus_per_cm == 0.0
    }

    pub(crate) fn validate(&self, name: &str) -> Result<()> {
        if !(self.n.is_finite() && self.n > 0.0 && self.n <= 10.0) {
            return Err(McError::invalid(
                format!("{name}.n"),
                self.n,
                "refractive index must be in (0, 10]",
            ));
        }
        if !(self.mua_per_cm.is_finite() && self.mua_per_cm >= 0.0) {
            return Err(McError::invalid(
                format!("{name}.mua"),
                self.mua_per_cm,
                "must be finite and >= 0 (1/cm)",
            ));
        }
        if !(self.mus_per_cm.is_finite() && self.mus_per_cm >= 0.0) {
            return Err(McError::invalid(
                format!("{name}.mus"),
                self.mus_per_cm,
                "must be finite and >= 0 (1/cm)",
            ));
        }
        if !(self.g.is_finite() && self.g > -1.0 && self.g < 1.0) {
            return Err(McError::invalid(
                format!("{name}.g"),
                self.g,
                "anisotropy must be in (-1, 1)",
            ));
        }
        if self.thickness_cm.is_nan() || self.thickness_cm <= 0.0 {
            return Err(McError::invalid(
                format!("{name}.thickness_cm"),
                self.thickness_cm,
                "must be > 0 cm or inf",
            ));
        }
        Ok(())
    }
}

/// A stack of layers between two clear half-spaces, z increasing into the medium (downward),
/// the top surface at z = 0.
///
/// ```
/// let s = qobm_mc::Stack::parse("1.0,10,90,0.75,0.02", 1.0, 1.0).unwrap();
/// assert_eq!(s.layers.len(), 1);
/// let semi = qobm_mc::Stack::parse("1.4,1,100,0.9,0.01; 1.37,0.2,80,0.9,inf", 1.0, 1.0).unwrap();
/// assert!(semi.layers[1].thickness_cm.is_infinite());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stack {
    /// Refractive index of the medium above (z < 0).
    pub n_above: f64,
    /// Refractive index of the medium below the last layer (unused if it is semi-infinite).
    pub n_below: f64,
    /// Layers from the top down.
    pub layers: Vec<Layer>,
}

impl Stack {
    /// A validated stack: at least one layer, only the last may be infinitely thick, and a
    /// semi-infinite last layer must scatter or absorb.
    pub fn new(n_above: f64, n_below: f64, layers: Vec<Layer>) -> Result<Stack> {
        let s = Stack {
            n_above,
            n_below,
            layers,
        };
        s.validate()?;
        Ok(s)
    }

    /// Parses `"n,mua,mus,g,thickness_cm;..."` (thickness `inf` for a semi-infinite last layer).
    pub fn parse(spec: &str, n_above: f64, n_below: f64) -> Result<Stack> {
        let mut layers = Vec::new();
        for part in spec.split(';').map(str::trim).filter(|p| !p.is_empty()) {
            let vals: Vec<&str> = part.split(',').map(str::trim).collect();
            if vals.len() != 5 {
                return Err(McError::BadLayerSpec {
                    spec: part.to_string(),
                    reason: format!(
                        "expected 5 comma-separated values n,mua,mus,g,thickness_cm, got {}",
                        vals.len()
                    ),
                });
            }
            let mut v = [0.0f64; 5];
            for (i, s) in vals.iter().enumerate() {
                v[i] = if i == 4
                    && (s.eq_ignore_ascii_case("inf") || s.eq_ignore_ascii_case("infinity"))
                {
                    f64::INFINITY
                } else {
                    s.parse::<f64>().map_err(|e| McError::BadLayerSpec {
                        spec: part.to_string(),
                        reason: format!("value {s:?}: {e}"),
                    })?
                };
            }
            layers.push(Layer {
                n: v[0],
                mua_per_cm: v[1],
                mus_per_cm: v[2],
                g: v[3],
                thickness_cm: v[4],
            });
        }
        Stack::new(n_above, n_below, layers)
    }

    pub(crate) fn validate(&self) -> Result<()> {
        for (name, n) in [("n_above", self.n_above), ("n_below", self.n_below)] {
            if !(n.is_finite() && n > 0.0 && n <= 10.0) {
                return Err(McError::invalid(
                    name,
                    n,
                    "refractive index must be in (0, 10]",
                ));
            }
        }
        if self.layers.is_empty() {
            return Err(McError::invalid("layers", 0, "need at least one layer"));
        }
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            l.validate(&format!("layers[{i}]"))?;
            if l.thickness_cm.is_infinite() && i != last {
                return Err(McError::invalid(
                    format!("layers[{i}].thickness_cm"),
                    "inf",
                    "only the last layer may be semi-infinite",
                ));
            }
            if l.thickness_cm.is_infinite() && l.is_clear() {
                return Err(McError::invalid(
                    format!("layers[{i}]"),
                    "clear",
                    "a semi-infinite layer must absorb or scatter",
                ));
            }
        }
        Ok(())
    }

    /// Whether the last layer is semi-infinite.
    pub fn semi_infinite(&self) -> bool {
        self.layers
            .last()
            .is_some_and(|l| l.thickness_cm.is_infinite())
    }
}

/// Kernel form of one layer; index 0 and N+1 are the clear ambient half-spaces.
#[derive(Debug, Clone, Copy)]
pub(crate) struct KLayer {
    pub z0: f64,
    pub z1: f64,
    pub n: f64,
    pub mut_: f64,
    /// µa/µt, the absorbed fraction at each interaction (MCML's Drop).
    pub absorb_frac: f64,
    pub g: f64,
    pub clear: bool,
}

/// The precomputed medium the transport kernel walks through. Lengths are in whatever unit
/// the coefficients' inverse is (cm for [`Stack`]).
#[derive(Debug, Clone)]
pub(crate) struct Medium {
    pub layers: Vec<KLayer>,
    /// Number of tissue layers N (layers[1..=N]).
    pub n_layers: usize,
    /// Russian roulette threshold weight (MCML: 1e-4).
    pub roulette_w: f64,
}

impl Medium {
    pub fn from_stack(s: &Stack) -> Medium {
        let mut layers = Vec::with_capacity(s.layers.len() + 2);
        let ambient = |n: f64, z0: f64, z1: f64| KLayer {
            z0,
            z1,
            n,
            mut_: 0.0,
            absorb_frac: 0.0,
            g: 0.0,
            clear: true,
        };
        layers.push(ambient(s.n_above, f64::NEG_INFINITY, 0.0));
        let mut z = 0.0;
        for l in &s.layers {
            let mut_ = l.mut_per_cm();
            layers.push(KLayer {
                z0: z,
                z1: z + l.thickness_cm,
                n: l.n,
                mut_,
                absorb_frac: if mut_ > 0.0 { l.mua_per_cm / mut_ } else { 0.0 },
                g: l.g,
                clear: l.is_clear(),
            });
            z += l.thickness_cm;
        }
        layers.push(ambient(s.n_below, z, f64::INFINITY));
        Medium {
            n_layers: s.layers.len(),
            layers,
            roulette_w: crate::transport::ROULETTE_THRESHOLD,
        }
    }
}
