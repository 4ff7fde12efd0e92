//! The qOBM scene: tissue presets at 720 nm and the LED-coupled fibre.

use serde::{Deserialize, Serialize};

use crate::{McError, Result};

/// Bulk optical properties of a tissue (MCML units: 1/cm).
///
/// Presets at λ0 = 720 nm ([`Tissue::preset`]):
///
/// | name | µs (1/cm) | µa (1/cm) | g | n | source |
/// |---|---|---|---|---|---|
/// | `grey_matter` | 80 | 0.22 | 0.90 | 1.37 | native human grey matter in the red/NIR, Yaroslavsky et al., *Phys. Med. Biol.* 47:2059 (2002), the bulk values the qOBM papers use (Ledwig & Robles 2021, refs. 6, 33, 34) |
/// | `white_matter` | 390 | 0.8 | 0.86 | 1.37 | native human white matter, same source; n assumed equal to grey matter |
/// | `intralipid_1pct` | 35.2 | 0.02 | 0.68 | 1.33 | 1 % lipid (Intralipid-10 % diluted 10×): µs = 0.016 λ^−2.4 mm⁻¹ per ml/L (λ in µm) and g = 1.1 − 0.58 λ (van Staveren et al., *Appl. Opt.* 30:4507, 1991); µa ≈ water at 720 nm (Hale & Querry 1973, ~0.02–0.03 /cm) |
///
/// ```
/// let t = qobm_mc::Tissue::preset("grey_matter").unwrap();
/// assert_eq!((t.mus_per_cm, t.mua_per_cm, t.g, t.n), (80.0, 0.22, 0.90, 1.37));
/// let il = qobm_mc::Tissue::preset("intralipid_1pct").unwrap();
/// assert_eq!((il.mus_per_cm, il.g), (35.2, 0.68)); // van Staveren at 0.72 µm, 1 % lipid
/// assert!(qobm_mc::Tissue::preset("bone").is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tissue {
    /// Name (a preset name or `custom`).
    pub name: String,
    /// Refractive index.
    pub n: f64,
    /// Absorption coefficient µa (1/cm).
    pub mua_per_cm: f64,
    /// Scattering coefficient µs (1/cm).
    pub mus_per_cm: f64,
    /// Henyey–Greenstein anisotropy g.
    pub g: f64,
}

impl Tissue {
    /// Names accepted by [`Tissue::preset`].
    pub const PRESETS: [&'static str; 3] = ["grey_matter", "white_matter", "intralipid_1pct"];

    /// A preset at 720 nm (see the table above).
    pub fn preset(name: &str) -> Result<Tissue> {
        let (n, mua, mus, g) = match name {
            "grey_matter" | "gray_matter" => (1.37, 0.22, 80.0, 0.90),
            "white_matter" => (1.37, 0.8, 390.0, 0.86),
            "intralipid_1pct" | "intralipid" => {
                let lam_um: f64 = 0.72;
                // van Staveren 1991: per ml Intralipid-10% per litre, 1/mm; 1% lipid = 100 ml/L
                let mus = 0.016 * lam_um.powf(-2.4) * 100.0 * 10.0;
                (
                    1.33,
                    0.02,
                    (mus * 10.0).round() / 10.0,
                    ((1.1 - 0.58 * lam_um) * 100.0f64).round() / 100.0,
                )
            }
            _ => {
                return Err(McError::invalid(
                    "tissue",
                    name,
                    format!(
                        "unknown preset; one of {:?} or custom values",
                        Tissue::PRESETS
                    ),
                ))
            }
        };
        Ok(Tissue {
            name: name.to_string(),
            n,
            mua_per_cm: mua,
            mus_per_cm: mus,
            g,
        })
    }

    /// Custom properties (validated like a [`crate::Layer`]).
    pub fn custom(n: f64, mua_per_cm: f64, mus_per_cm: f64, g: f64) -> Result<Tissue> {
        crate::Layer::new(n, mua_per_cm, mus_per_cm, g, f64::INFINITY)?;
        Ok(Tissue {
            name: "custom".into(),
            n,
            mua_per_cm,
            mus_per_cm,
            g,
        })
    }
}

/// An LED-coupled multimode fibre delivering the light (qOBM: core 1 mm, NA 0.39, canted 45°,
/// 7 mm from the objective axis).
///
/// Geometry: the objective axis is the z axis (z into the sample, the sample surface at
/// z = 0). The fibre face's centre sits at (−`offset_mm`, 0, −`height_mm`), its axis in the
/// x–z plane tilted by `cant_deg` from the surface normal toward the objective axis
/// (direction (sin c, 0, cos c)). The face emits uniform radiance (a filled multimode fibre)
/// into every direction within its NA, measured in the medium above the sample. With the
/// fibre on the −x side, light reaching the focal region travels toward +x, so S(u) has its
/// centroid along +u_x: azimuth 0 in DESIGN.md's convention.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Fibre {
    /// Core diameter in mm.
    pub core_diameter_mm: f64,
    /// Numerical aperture (n_above · sin θmax).
    pub na: f64,
    /// Tilt of the fibre axis from the surface normal, degrees.
    pub cant_deg: f64,
    /// Lateral distance of the face centre from the objective axis, mm.
    pub offset_mm: f64,
    /// Height of the face centre above the sample surface, mm; `None`: the face's lowest
    /// edge touches the surface (r·sin c).
    pub height_mm: Option<f64>,
}

impl Default for Fibre {
    fn default() -> Self {
        Fibre {
            core_diameter_mm: 1.0,
            na: 0.39,
            cant_deg: 45.0,
            offset_mm: 7.0,
            height_mm: None,
        }
    }
}

type V3 = [f64; 3];

#[inline(always)]
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Kernel form of the fibre, lengths in cm.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FibreGeom {
    pub c: V3,
    pub a: V3,
    pub e1: V3,
    pub r: f64,
    pub cos_max: f64,
    pub sin_max: f64,
    /// Centre and radius (cm) of a disc on the surface containing every point from which a
    /// ray can enter the fibre within its acceptance cone.
    pub fp_center: [f64; 2],
    pub fp_radius: f64,
}

impl FibreGeom {
    pub fn new(f: &Fibre, n_above: f64) -> Result<FibreGeom> {
        if !(f.core_diameter_mm.is_finite() && f.core_diameter_mm > 0.0) {
            return Err(McError::invalid(
                "fibre_core_mm",
                f.core_diameter_mm,
                "must be > 0 mm",
            ));
        }
        if !(f.na.is_finite() && f.na > 0.0 && f.na < n_above) {
            return Err(McError::invalid(
                "fibre_na",
                f.na,
                format!("must be in (0, n_above = {n_above})"),
            ));
        }
        if !(f.offset_mm.is_finite() && f.offset_mm >= 0.0) {
            return Err(McError::invalid(
                "fibre_offset_mm",
                f.offset_mm,
                "must be >= 0 mm",
            ));
        }
        let sin_max = f.na / n_above;
        let theta_max = sin_max.asin().to_degrees();
        if !(f.cant_deg.is_finite() && f.cant_deg >= 0.0 && f.cant_deg + theta_max < 89.0) {
            return Err(McError::invalid(
                "fibre_cant_deg",
                f.cant_deg,
                format!("cant + acceptance half-angle ({theta_max:.1}°) must stay below 89°"),
            ));
        }
        let cr = f.cant_deg.to_radians();
        let r = 0.05 * f.core_diameter_mm; // mm diameter -> cm radius
        let h_min = r * cr.sin();
        let h = match f.height_mm {
            Some(h) => {
                let h = 0.1 * h;
                if !(h.is_finite() && h >= h_min - 1e-12) {
                    return Err(McError::invalid(
                        "fibre_height_mm",
                        10.0 * h,
                        format!(
                            "the face must stay above the surface: >= {:.4} mm",
                            10.0 * h_min
                        ),
                    ));
                }
                h
            }
            None => h_min,
        };
        let a = [cr.sin(), 0.0, cr.cos()];
        let e1 = [cr.cos(), 0.0, -cr.sin()];
        let c = [-0.1 * f.offset_mm, 0.0, -h];
        let cos_max = (1.0 - sin_max * sin_max).sqrt();
        let land = |p: V3, d: V3| {
            let t = -p[2] / d[2];
            [p[0] + t * d[0], p[1] + t * d[1]]
        };
        let fc = land(c, a);
        let mut rad: f64 = 0.0;
        let m = 72;
        for i in 0..m {
            let pa = 2.0 * std::f64::consts::PI * i as f64 / m as f64;
            let p = [
                c[0] + r * (pa.cos() * e1[0]),
                c[1] + r * pa.sin(),
                c[2] + r * (pa.cos() * e1[2]),
            ];
            for j in 0..m {
                let da = 2.0 * std::f64::consts::PI * j as f64 / m as f64;
                let d = [
                    cos_max * a[0] + sin_max * da.cos() * e1[0],
                    sin_max * da.sin(),
                    cos_max * a[2] + sin_max * da.cos() * e1[2],
                ];
                let q = land(p, d);
                rad = rad.max(((q[0] - fc[0]).powi(2) + (q[1] - fc[1]).powi(2)).sqrt());
            }
        }
        Ok(FibreGeom {
            c,
            a,
            e1,
            r,
            cos_max,
            sin_max,
            fp_center: fc,
            fp_radius: rad * 1.05 + 1e-9,
        })
    }

    /// A forward photon: uniform on the face, uniform radiance within the cone (sin²θ uniform
    /// in [0, sin²θmax]), carried in a straight line to the surface z = 0.
    /// Returns the landing point and direction in the medium above.
    #[inline]
    pub fn emit(&self, u: &mut impl FnMut() -> f64) -> ([f64; 2], V3) {
        let rho = self.r * u().sqrt();
        let pa = 2.0 * std::f64::consts::PI * u();
        let (ps, pc) = pa.sin_cos();
        let p = [
            self.c[0] + rho * pc * self.e1[0],
            self.c[1] + rho * ps,
            self.c[2] + rho * pc * self.e1[2],
        ];
        let st = self.sin_max * u().sqrt();
        let ct = (1.0 - st * st).sqrt();
        let da = 2.0 * std::f64::consts::PI * u();
        let (ds, dc) = da.sin_cos();
        let d = [
            ct * self.a[0] + st * dc * self.e1[0],
            st * ds,
            ct * self.a[2] + st * dc * self.e1[2],
        ];
        let t = -p[2] / d[2];
        ([p[0] + t * d[0], p[1] + t * d[1]], d)
    }

    /// Whether a ray leaving the surface at (x, y, 0) with direction `d` (d_z < 0, in the
    /// medium above) enters the fibre core within its acceptance cone.
    #[inline]
    pub fn accepts(&self, x: f64, y: f64, d: V3) -> bool {
        let da = dot(d, self.a);
        if -da < self.cos_max {
            return false;
        }
        let cp = [self.c[0] - x, self.c[1] - y, self.c[2]];
        let t = dot(cp, self.a) / da;
        if t <= 0.0 {
            return false;
        }
        let q = [
            x + t * d[0] - self.c[0],
            y + t * d[1] - self.c[1],
            t * d[2] - self.c[2],
        ];
        dot(q, q) <= self.r * self.r
    }

    /// Basic étendue of the fibre's emission, n² A π sin²θmax = A π NA² (cm²·sr).
    pub fn etendue(&self, n_above: f64) -> f64 {
        std::f64::consts::PI
            * self.r
            * self.r
            * std::f64::consts::PI
            * (n_above * self.sin_max).powi(2)
    }
}
