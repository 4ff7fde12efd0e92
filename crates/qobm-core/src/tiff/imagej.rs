//! The ImageJ ImageDescription: `key=value` lines starting with `ImageJ=`.
//!
//! Line order follows ImageJ's `FileSaver.getDescriptionString`: images, channels,
//! slices, frames, hyperstack, mode, unit, spacing, loop, min, max; counts equal to 1
//! and a spacing of 1.0 are left out, as ImageJ does.

use std::collections::BTreeMap;

/// Keys qobm writes itself (an `extra` key may not repeat them).
pub(crate) const RESERVED: &[&str] = &[
    "ImageJ",
    "images",
    "channels",
    "slices",
    "frames",
    "hyperstack",
    "mode",
    "unit",
    "spacing",
    "loop",
    "min",
    "max",
];

/// Parsed ImageJ description.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageJMeta {
    /// `images=`: total number of 2D planes.
    pub images: Option<u64>,
    /// `channels=`.
    pub channels: Option<u64>,
    /// `slices=`.
    pub slices: Option<u64>,
    /// `frames=`.
    pub frames: Option<u64>,
    /// `spacing=`: z step in `unit`.
    pub spacing: Option<f64>,
    /// `unit=` (unescaped: `\u00B5m` becomes `µm`).
    pub unit: Option<String>,
    /// Every other `key=value` line, in file order of first appearance.
    pub extra: BTreeMap<String, String>,
}

impl ImageJMeta {
    /// Parses a description; `None` if it does not start with `ImageJ=`.
    ///
    /// ```
    /// let m = qobm_core::tiff::ImageJMeta::parse("ImageJ=1.54f\nimages=6\nchannels=2\nslices=3\nunit=micron\nspacing=0.5\nfoo=bar\n").unwrap();
    /// assert_eq!((m.images, m.channels, m.slices), (Some(6), Some(2), Some(3)));
    /// assert_eq!(m.spacing, Some(0.5));
    /// assert_eq!(m.unit_um(), Some(1.0));
    /// assert_eq!(m.extra["foo"], "bar");
    /// ```
    pub fn parse(desc: &str) -> Option<ImageJMeta> {
        if !desc.starts_with("ImageJ=") {
            return None;
        }
        let mut m = ImageJMeta::default();
        for line in desc.lines() {
            let Some((k, v)) = line.split_once('=') else {
                continue;
            };
            let (k, v) = (k.trim(), v.trim());
            let int = || v.parse::<u64>().ok();
            match k {
                "images" => m.images = int(),
                "channels" => m.channels = int(),
                "slices" => m.slices = int(),
                "frames" => m.frames = int(),
                "spacing" => m.spacing = v.parse::<f64>().ok(),
                "unit" => m.unit = Some(v.replace("\\u00B5", "µ").replace("\\u00b5", "µ")),
                "ImageJ" | "hyperstack" | "mode" | "loop" | "min" | "max" => {}
                _ => {
                    m.extra
                        .entry(k.to_string())
                        .or_insert_with(|| v.to_string());
                }
            }
        }
        Some(m)
    }

    /// Length of one `unit` in µm, for the units ImageJ uses; `None` for `pixel`,
    /// `inch`-less unknowns or no unit at all.
    pub fn unit_um(&self) -> Option<f64> {
        self.unit.as_deref().and_then(unit_um)
    }
}

/// µm per unit for a length unit name.
pub(crate) fn unit_um(u: &str) -> Option<f64> {
    match u.trim() {
        "micron" | "microns" | "um" | "µm" | "μm" | "micrometer" | "micrometre" => Some(1.0),
        "nm" | "nanometer" | "nanometre" => Some(1e-3),
        "mm" | "millimeter" | "millimetre" => Some(1e3),
        "cm" => Some(1e4),
        "m" | "meter" | "metre" => Some(1e6),
        "inch" | "in" => Some(25_400.0),
        _ => None,
    }
}

/// Java's `Double.toString` for the values that occur here (`1.0`, `0.5`, `1.0E-4`).
pub(crate) fn java_double(v: f64) -> String {
    if !v.is_finite() {
        return if v.is_nan() {
            "NaN".into()
        } else if v > 0.0 {
            "Infinity".into()
        } else {
            "-Infinity".into()
        };
    }
    let a = v.abs();
    if a == 0.0 || (1e-3..1e7).contains(&a) {
        // Debug prints the shortest round-trip form with at least one decimal ("1.0").
        format!("{v:?}")
    } else {
        // Java: computerized scientific notation, mantissa with at least one decimal.
        let s = format!("{v:e}");
        let (mant, exp) = s.split_once('e').unwrap_or((&s, "0"));
        let mant = if mant.contains('.') {
            mant.to_string()
        } else {
            format!("{mant}.0")
        };
        format!("{mant}E{exp}")
    }
}

/// The description qobm writes (see the module docs for the line order).
pub(crate) fn description(
    channels: usize,
    nz: usize,
    dz_um: f64,
    min: f64,
    max: f64,
    extra: &BTreeMap<String, String>,
) -> String {
    let images = channels * nz;
    let mut s = String::from("ImageJ=1.11a\n");
    if images > 1 {
        s += &format!("images={images}\n");
    }
    if channels > 1 {
        s += &format!("channels={channels}\n");
    }
    if nz > 1 {
        s += &format!("slices={nz}\n");
    }
    s += "hyperstack=true\nmode=grayscale\nunit=micron\n";
    if images > 1 {
        if dz_um != 1.0 {
            s += &format!("spacing={}\n", java_double(dz_um));
        }
        s += "loop=false\n";
    }
    s += &format!("min={}\nmax={}\n", java_double(min), java_double(max));
    for (k, v) in extra {
        s += &format!("{k}={v}\n");
    }
    s
}

/// [`description`] padded with line breaks (which ImageJ and qobm's reader skip) to the
/// length of the longest one any display range can give, so a file's layout is fixed
/// before its range is known.
pub(crate) fn padded_description(
    nz: usize,
    dz_um: f64,
    min: f64,
    max: f64,
    extra: &BTreeMap<String, String>,
) -> String {
    let reserved = description(1, nz, dz_um, -f64::MAX, -f64::MAX, extra).len();
    let mut d = description(1, nz, dz_um, min, max, extra);
    while d.len() < reserved {
        d.push('\n');
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn java_double_matches_java() {
        assert_eq!(java_double(1.0), "1.0");
        assert_eq!(java_double(0.5), "0.5");
        assert_eq!(java_double(65535.0), "65535.0");
        assert_eq!(java_double(1e-4), "1.0E-4");
        assert_eq!(java_double(1.5e10), "1.5E10");
        assert_eq!(java_double(-2.0), "-2.0");
    }
}
