//! Importers: formats labs already have, turned into qobm acquisition folders
//! (DESIGN.md, "The acquisition folder").
//!
//! * [`labview`]: the seed authors' raw rig format, one headerless 16-bit `.bin` file per
//!   frame (see its module docs for the names, byte order and layout).
//! * [`hyperstack`]: an ImageJ / Micro-Manager hyperstack TIFF with the LEDs as channels and
//!   focus as slices, or one TIFF stack per LED.
//!
//! Both stream: frames are read and appended one at a time to one
//! [`StackWriter`] per LED, so no stack is ever held in memory. The
//! folder's `acquisition.toml` is first written with `complete = false` and rewritten with
//! `complete = true` last, atomically, through [`Acquisition::to_toml`] and
//! [`crate::atomic::write_bytes`]: a reader never sees a complete manifest before every
//! stack is. What the source files do not say (optics, pixel pitch, the focal-shift
//! correction) comes in a [`Calibration`]; the importer records it, and how each number
//! was obtained, in the manifest's `[extra.import]` table, together with every source file
//! that matched no pattern (reported, never silently dropped).
//!
//! The focal-shift model lives in `qobm-optics`, above this crate: the caller computes the
//! ratio (in-sample µm per stage µm) and passes it in a [`FocalCorrection`].

use std::path::{Path, PathBuf};

use toml::{Table, Value};

use crate::acquisition::{Acquisition, Led, FORMAT, MANIFEST};
use crate::tiff::{StackWriter, StreamKind};
use crate::{CoreError, Optics, Result};

pub mod hyperstack;
pub mod labview;

/// Stage-to-sample focus conversion: a stage (objective) step of `s` µm moves the focus
/// `s · ratio` µm inside the sample.
#[derive(Debug, Clone, PartialEq)]
pub struct FocalCorrection {
    /// In-sample µm per µm of stage travel (1 when the immersion matches the sample).
    pub ratio: f64,
    /// How the ratio was obtained (recorded in the manifest), e.g. the model and indices.
    pub model: String,
}

impl FocalCorrection {
    /// No correction (ratio 1), recorded as `model`.
    pub fn identity(model: &str) -> FocalCorrection {
        FocalCorrection {
            ratio: 1.0,
            model: model.to_string(),
        }
    }
}

/// What an importer needs that the source files do not carry.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Vacuum wavelength (µm), background index and detection NA.
    pub optics: Optics,
    /// Pixel pitch in the sample plane, µm (`None`: from the file, where it has one).
    pub dx_um: Option<f64>,
    /// Stage step → in-sample focal step.
    pub focal: FocalCorrection,
    /// `[camera] offset_adu`, if known.
    pub camera_offset_adu: Option<f64>,
}

/// The `--optics FILE` of `qobm import`: a small TOML with `[optics] wavelength_um, n0, na,
/// n_immersion`, `[grid] dx_um` and `[camera] offset_adu`, every field optional (a rig
/// file's `[optics]` has the same fields; other tables are ignored). Which of them a
/// format needs is the caller's to say.
///
/// ```
/// let f = qobm_core::import::OpticsFile::parse("[optics]\nn0 = 1.4\n[grid]\ndx_um = 0.1\n", "x.toml".as_ref()).unwrap();
/// assert_eq!((f.n0, f.dx_um, f.na), (Some(1.4), Some(0.1), None));
/// ```
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OpticsFile {
    /// `optics.wavelength_um`: vacuum wavelength, µm.
    pub wavelength_um: Option<f64>,
    /// `optics.n0`: background index of the sample.
    pub n0: Option<f64>,
    /// `optics.na`: detection NA.
    pub na: Option<f64>,
    /// `optics.n_immersion`: immersion index of the objective.
    pub n_immersion: Option<f64>,
    /// `grid.dx_um`: pixel pitch in the sample plane, µm.
    pub dx_um: Option<f64>,
    /// `camera.offset_adu`.
    pub offset_adu: Option<f64>,
}

impl OpticsFile {
    /// Reads and parses `path`.
    pub fn read(path: &Path) -> Result<OpticsFile> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        OpticsFile::parse(&text, path)
    }

    /// Parses TOML text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<OpticsFile> {
        let t: Table = text
            .parse()
            .map_err(|e: toml::de::Error| bad(path, format!("not valid TOML: {e}")))?;
        let get = |table: &str, key: &str| -> Result<Option<f64>> {
            let Some(tv) = t.get(table) else {
                return Ok(None);
            };
            let Value::Table(tt) = tv else {
                return Err(bad(path, format!("field `{table}` must be a table")));
            };
            match tt.get(key) {
                None => Ok(None),
                Some(Value::Float(x)) if x.is_finite() => Ok(Some(*x)),
                Some(Value::Integer(x)) => Ok(Some(*x as f64)),
                Some(v) => Err(bad(
                    path,
                    format!("field `{table}.{key}` must be a finite number, found {v}"),
                )),
            }
        };
        Ok(OpticsFile {
            wavelength_um: get("optics", "wavelength_um")?,
            n0: get("optics", "n0")?,
            na: get("optics", "na")?,
            n_immersion: get("optics", "n_immersion")?,
            dx_um: get("grid", "dx_um")?,
            offset_adu: get("camera", "offset_adu")?,
        })
    }
}

/// One acquisition folder an importer wrote.
#[derive(Debug, Clone)]
pub struct Imported {
    /// The acquisition's ID (from the file names, or the source file's stem).
    pub id: String,
    /// The manifest as read back from the folder (complete).
    pub acquisition: Acquisition,
    /// Focus planes per LED.
    pub planes: usize,
}

/// What an import did.
#[derive(Debug, Clone, Default)]
pub struct ImportReport {
    /// The acquisition folders written, in ID order.
    pub acquisitions: Vec<Imported>,
    /// Source entries (file or folder names, relative to the source) that matched no
    /// pattern; also listed in each manifest's `extra.import.unmatched`.
    pub unmatched: Vec<String>,
}

fn bad(path: &Path, reason: impl Into<String>) -> CoreError {
    CoreError::BadFile {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CoreError + '_ {
    move |source| CoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Default azimuths (degrees) of LEDs 1–4 (pairs 1–2 and 3–4 opposed) or 1–2.
pub fn default_azimuths(leds: usize) -> Vec<f64> {
    if leds == 4 {
        vec![0.0, 180.0, 90.0, 270.0]
    } else {
        vec![0.0, 180.0]
    }
}

/// Parses an LED order such as `2,1,4,3` (or `2143`): entry k is the LED (1-based) that
/// the k-th frame / channel of each focus position belongs to. Must be a permutation of
/// `1..=n`, n the number of entries.
pub fn parse_led_order(text: &str) -> Result<Vec<usize>> {
    let parts: Vec<&str> = if text.contains(',') {
        text.split(',').map(str::trim).collect()
    } else {
        text.trim()
            .char_indices()
            .map(|(i, c)| &text.trim()[i..i + c.len_utf8()])
            .collect()
    };
    let order: Option<Vec<usize>> = parts.iter().map(|p| p.parse().ok()).collect();
    let leds = parts.len();
    match order {
        Some(o) if leds > 0 && check_led_order(&o, leds).is_ok() => Ok(o),
        _ => Err(led_order_error(text, leds.max(2))),
    }
}

fn led_order_error(text: &str, leds: usize) -> CoreError {
    CoreError::invalid(
        "led order",
        format!("{text:?}"),
        format!("a permutation of 1..={leds}, e.g. \"2,1,4,3\""),
    )
}

/// Checks that `order` is a permutation of `1..=leds`.
pub fn check_led_order(order: &[usize], leds: usize) -> Result<()> {
    let mut s = order.to_vec();
    s.sort_unstable();
    if s == (1..=leds).collect::<Vec<_>>() {
        Ok(())
    } else {
        Err(led_order_error(&format!("{order:?}"), leds))
    }
}

/// The stacks an import writes: voxel size `[dz, dy, dx]` µm, page `[height, width]`,
/// pixel type and planned planes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StackSpec {
    pub(crate) voxel_um: [f64; 3],
    pub(crate) page: [usize; 2],
    pub(crate) kind: StreamKind,
    pub(crate) planes: usize,
}

/// An acquisition folder being filled frame by frame: one [`StackWriter`] per LED named
/// `led_<name>.tif`, the manifest `complete = false` until [`Staged::finish`].
pub(crate) struct Staged {
    acq: Acquisition,
    writers: Vec<StackWriter>,
}

impl Staged {
    /// Refuses a folder that already holds a manifest (an import never replaces an
    /// acquisition), writes `complete = false`, and opens the LED stacks.
    pub(crate) fn create(
        dir: &Path,
        cal: &Calibration,
        leds: &[(String, f64)],
        spec: StackSpec,
        extra: Table,
    ) -> Result<Staged> {
        let StackSpec {
            voxel_um,
            page,
            kind,
            planes,
        } = spec;
        let manifest = dir.join(MANIFEST);
        if manifest.exists() {
            return Err(bad(
                &manifest,
                "the output folder already holds an acquisition; remove it or choose another --out",
            ));
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let acq = Acquisition {
            dir: dir.to_path_buf(),
            format: FORMAT.to_string(),
            complete: false,
            optics: cal.optics,
            voxel_um,
            leds: leds
                .iter()
                .map(|(name, az)| Led {
                    name: name.clone(),
                    azimuth_deg: *az,
                    stack: format!("led_{name}.tif"),
                })
                .collect(),
            source_file: None,
            source_model: None,
            camera_offset_adu: cal.camera_offset_adu,
            extra,
            raw: Table::new(),
        };
        crate::atomic::write_bytes(&manifest, acq.to_toml().as_bytes())?;
        let mut writers = Vec::with_capacity(leds.len());
        for l in &acq.leds {
            writers.push(StackWriter::create(
                &dir.join(&l.stack),
                page,
                kind,
                voxel_um,
                planes,
            )?);
        }
        Ok(Staged { acq, writers })
    }

    pub(crate) fn push_u16(&mut self, led: usize, page: &[u16]) -> Result<()> {
        self.writers[led].push_u16(page)
    }

    pub(crate) fn push_f32(&mut self, led: usize, page: &[f32]) -> Result<()> {
        self.writers[led].push_f32(page)
    }

    /// Syncs every stack, then writes the manifest with `complete = true` atomically and
    /// returns it as read back.
    pub(crate) fn finish(mut self, id: &str) -> Result<Imported> {
        let mut planes = None;
        for w in self.writers.drain(..) {
            let path = w.path().to_path_buf();
            let n = w.finish()?;
            if *planes.get_or_insert(n) != n {
                return Err(bad(&path, "LED stacks of different lengths were written"));
            }
        }
        self.acq.complete = true;
        let dir = self.acq.dir.clone();
        crate::atomic::write_bytes(&dir.join(MANIFEST), self.acq.to_toml().as_bytes())?;
        Ok(Imported {
            id: id.to_string(),
            acquisition: Acquisition::read(&dir)?,
            planes: planes.unwrap_or(0),
        })
    }
}

/// The `[extra.import]` table every importer starts from: the format, the source, the
/// focal correction and the unmatched files.
pub(crate) fn import_table(
    format: &str,
    src: &Path,
    cal: &Calibration,
    unmatched: &[String],
) -> Table {
    let mut t = Table::new();
    t.insert("format".into(), format.into());
    t.insert("source".into(), src.display().to_string().into());
    t.insert("focal_ratio".into(), cal.focal.ratio.into());
    t.insert("focal_shift_model".into(), cal.focal.model.clone().into());
    t.insert(
        "unmatched".into(),
        Value::Array(unmatched.iter().map(|u| u.clone().into()).collect()),
    );
    t
}

/// Wraps `[extra.import]` into the `[extra]` table.
pub(crate) fn extra_with(import: Table) -> Table {
    let mut e = Table::new();
    e.insert("import".into(), Value::Table(import));
    e
}

/// The in-sample focal step for a stage step of `stage_step_um`; an error naming `what`
/// when it is zero or not finite.
pub(crate) fn focal_step_um(stage_step_um: f64, cal: &Calibration, what: &Path) -> Result<f64> {
    let dz = stage_step_um.abs() * cal.focal.ratio;
    if !(dz.is_finite() && dz > 0.0) {
        return Err(bad(
            what,
            format!(
                "focal step {dz} µm (stage step {stage_step_um} µm × focal ratio {}): must be finite and > 0",
                cal.focal.ratio
            ),
        ));
    }
    Ok(dz)
}

/// A missing pixel pitch, named as the field a user gives.
pub(crate) fn need_dx(cal: &Calibration, src: &Path, why: &str) -> Result<f64> {
    match cal.dx_um {
        Some(dx) if dx.is_finite() && dx > 0.0 => Ok(dx),
        Some(dx) => Err(CoreError::invalid("dx_um", dx, "must be finite and > 0 µm")),
        None => Err(bad(
            src,
            format!("missing grid.dx_um (the pixel pitch in the sample plane): {why}"),
        )),
    }
}

/// `dir/<id>` when several acquisitions are imported at once, else `dir` itself.
pub(crate) fn out_dir(out: &Path, id: &str, several: bool) -> PathBuf {
    if several {
        out.join(id)
    } else {
        out.to_path_buf()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn led_orders_are_permutations() {
        assert_eq!(parse_led_order("2,1,4,3").unwrap(), vec![2, 1, 4, 3]);
        assert_eq!(parse_led_order("1324").unwrap(), vec![1, 3, 2, 4]);
        assert_eq!(parse_led_order("21").unwrap(), vec![2, 1]);
        for bad in ["1,1,2,3", "1,2,4", "1,2,3,5", "a,b,c,d", ""] {
            assert!(parse_led_order(bad).is_err(), "{bad}");
        }
        assert!(check_led_order(&[1, 2], 4).is_err());
    }
}
