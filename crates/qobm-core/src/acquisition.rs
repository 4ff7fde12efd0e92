//! The acquisition folder (DESIGN.md, "The acquisition folder"): one TIFF stack per LED,
//! an optional `source.tif`, and `acquisition.toml`, written **last and atomically**.
//!
//! * [`Acquisition::read`] parses the manifest, requires `complete = true`, and loads stacks
//!   lazily ([`Acquisition::load_led`]). [`Acquisition::read_manifest`] accepts any state
//!   (for watchers that wait for an acquisition to finish).
//! * Missing required fields are an error naming the field (`optics.na`, `leds[1].stack`);
//!   unknown fields are kept in [`Acquisition::raw`] and otherwise ignored.
//! * [`AcquisitionWriter`] first replaces any manifest in the folder by one with
//!   `complete = false`, then writes the stacks (each TIFF itself written under a temporary
//!   name and renamed), and [`AcquisitionWriter::finish`] writes the complete manifest to a
//!   temporary file, syncs it and renames it into place. A writer that fails, is cancelled or
//!   is dropped midway leaves `complete = false`: no reader ever sees a complete manifest
//!   without every stack.
//!
//! ```
//! use qobm_core::acquisition::{Acquisition, AcquisitionWriter};
//! use qobm_core::tiff::PixelFormat;
//! use qobm_core::{Grid, Optics, Volume};
//! let dir = std::env::temp_dir().join(format!("qobm-acq-doc-{}", std::process::id()));
//! let optics = Optics::new(0.72, 1.4, 0.7).unwrap();
//! let g = Grid::new([2, 4, 4], [0.5, 0.108, 0.108]).unwrap();
//! let mut w = AcquisitionWriter::create(&dir, optics, g.voxel_um()).unwrap();
//! for (name, az) in [("a", 0.0), ("b", 180.0)] {
//!     w.write_led(name, az, &Volume::<f32>::zeros(g), PixelFormat::F32).unwrap();
//! }
//! w.extra_mut().insert("model".into(), "born".into());
//! let acq = w.finish().unwrap();
//! assert!(acq.complete && acq.leds.len() == 2);
//! let back = Acquisition::read(&dir).unwrap();
//! assert_eq!(back.load_led(1).unwrap().shape(), [2, 4, 4]);
//! assert_eq!(back.extra["model"].as_str(), Some("born"));
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::path::{Path, PathBuf};

use toml::{Table, Value};

use crate::tiff::{self, PixelFormat, WriteOptions};
use crate::{CoreError, Grid, Optics, Result, Volume};

/// The `format` string this module writes and reads.
pub const FORMAT: &str = "qobm-acquisition/1";
/// The manifest's file name inside the folder.
pub const MANIFEST: &str = "acquisition.toml";

/// One LED of an acquisition.
#[derive(Debug, Clone, PartialEq)]
pub struct Led {
    /// A short name (`a`, `b`, ...).
    pub name: String,
    /// Direction of the source's centroid in (u_x, u_y): along (cos φ, sin φ), degrees.
    pub azimuth_deg: f64,
    /// The stack's file name, relative to the folder.
    pub stack: String,
}

/// A parsed `acquisition.toml` plus the folder it lives in.
#[derive(Debug, Clone)]
pub struct Acquisition {
    /// The acquisition folder.
    pub dir: PathBuf,
    /// The `format` string (`qobm-acquisition/1`).
    pub format: String,
    /// Whether every stack was written (`false` while acquiring or after an abort).
    pub complete: bool,
    /// Vacuum wavelength (µm), background index and detection NA.
    pub optics: Optics,
    /// Voxel size `[dz, dy, dx]` in µm (focal-plane step, pixel pitch in the sample plane).
    pub voxel_um: [f64; 3],
    /// The LEDs, in file order.
    pub leds: Vec<Led>,
    /// `[source] file`, relative to the folder: S for azimuth 0 (fftshift order).
    pub source_file: Option<String>,
    /// `[source] model`: the tissue and fibre a Monte Carlo source is computed from
    /// (`{ tissue = ..., fibre = ... }`, read by `qobm_mc::McSourceOptions::from_model`),
    /// kept as written. At most one of `source_file` and `source_model` is set.
    pub source_model: Option<Table>,
    /// `[camera] offset_adu`, subtracted by [`Acquisition::load_led`] before anything else.
    pub camera_offset_adu: Option<f64>,
    /// The free `[extra]` table (e.g. the simulation model and why it was chosen).
    pub extra: Table,
    /// The whole parsed document, unknown fields included.
    pub raw: Table,
}

/// Identity of the manifest file: the writer replaces it by rename, so a rewrite changes
/// its modification time (and, on Unix, its inode).
fn manifest_stamp(path: &Path) -> Result<(Option<std::time::SystemTime>, u64, u64)> {
    let m = std::fs::metadata(path).map_err(|source| CoreError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    #[cfg(unix)]
    let ino = std::os::unix::fs::MetadataExt::ino(&m);
    #[cfg(not(unix))]
    let ino = 0;
    Ok((m.modified().ok(), m.len(), ino))
}

fn bad(path: &Path, reason: impl Into<String>) -> CoreError {
    CoreError::BadFile {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn table<'a>(t: &'a Table, key: &str, path: &Path) -> Result<&'a Table> {
    match t.get(key) {
        Some(Value::Table(x)) => Ok(x),
        Some(v) => Err(bad(
            path,
            format!("field `{key}` must be a table, found {}", v.type_str()),
        )),
        None => Err(bad(path, format!("missing required field `{key}`"))),
    }
}

fn num(t: &Table, key: &str, full: &str, path: &Path) -> Result<f64> {
    match t.get(key) {
        Some(Value::Float(x)) => Ok(*x),
        Some(Value::Integer(x)) => Ok(*x as f64),
        Some(v) => Err(bad(
            path,
            format!("field `{full}` must be a number, found {}", v.type_str()),
        )),
        None => Err(bad(path, format!("missing required field `{full}`"))),
    }
}

fn string(t: &Table, key: &str, full: &str, path: &Path) -> Result<String> {
    match t.get(key) {
        Some(Value::String(x)) => Ok(x.clone()),
        Some(v) => Err(bad(
            path,
            format!("field `{full}` must be a string, found {}", v.type_str()),
        )),
        None => Err(bad(path, format!("missing required field `{full}`"))),
    }
}

/// A stack or source file name must stay inside the folder.
fn check_rel(name: &str, full: &str, path: &Path) -> Result<()> {
    let p = Path::new(name);
    if name.is_empty()
        || p.is_absolute()
        || p.components()
            .any(|c| !matches!(c, std::path::Component::Normal(_)))
    {
        return Err(bad(
            path,
            format!("field `{full}` = {name:?} must be a plain file name inside the folder"),
        ));
    }
    Ok(())
}

impl Acquisition {
    /// Reads `dir/acquisition.toml`; an error if it is missing, invalid or `complete = false`.
    pub fn read(dir: &Path) -> Result<Acquisition> {
        let a = Acquisition::read_manifest(dir)?;
        if !a.complete {
            return Err(bad(
                &dir.join(MANIFEST),
                "complete = false: the acquisition is still being written or was aborted",
            ));
        }
        Ok(a)
    }

    /// Reads `dir/acquisition.toml` whatever its `complete` flag.
    pub fn read_manifest(dir: &Path) -> Result<Acquisition> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|source| CoreError::Io {
            path: path.clone(),
            source,
        })?;
        Acquisition::parse(&text, dir)
    }

    /// Parses manifest text; `dir` is the folder it describes (used for paths and messages).
    pub fn parse(text: &str, dir: &Path) -> Result<Acquisition> {
        let path = dir.join(MANIFEST);
        let raw: Table = text
            .parse()
            .map_err(|e: toml::de::Error| bad(&path, format!("not valid TOML: {e}")))?;
        let format = string(&raw, "format", "format", &path)?;
        if !format.starts_with("qobm-acquisition/") {
            return Err(bad(
                &path,
                format!("field `format` = {format:?}: expected \"{FORMAT}\""),
            ));
        }
        if format != FORMAT {
            tracing::warn!(%format, "acquisition format newer than {FORMAT}; reading the fields it knows");
        }
        let complete = match raw.get("complete") {
            Some(Value::Boolean(b)) => *b,
            Some(v) => {
                return Err(bad(
                    &path,
                    format!("field `complete` must be a boolean, found {}", v.type_str()),
                ))
            }
            None => return Err(bad(&path, "missing required field `complete`")),
        };
        let o = table(&raw, "optics", &path)?;
        let wl = num(o, "wavelength_um", "optics.wavelength_um", &path)?;
        let n0 = num(o, "n0", "optics.n0", &path)?;
        let na = num(o, "na", "optics.na", &path)?;
        let optics = Optics::new(wl, n0, na).map_err(|e| bad(&path, format!("[optics]: {e}")))?;
        let g = table(&raw, "grid", &path)?;
        let dx = num(g, "dx_um", "grid.dx_um", &path)?;
        let dy = num(g, "dy_um", "grid.dy_um", &path)?;
        let dz = num(g, "dz_um", "grid.dz_um", &path)?;
        for (v, f) in [(dx, "grid.dx_um"), (dy, "grid.dy_um"), (dz, "grid.dz_um")] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(
                    &path,
                    format!("field `{f}` = {v} must be finite and > 0 µm"),
                ));
            }
        }
        let leds_v = match raw.get("leds") {
            Some(Value::Array(a)) => a,
            Some(v) => {
                return Err(bad(
                    &path,
                    format!(
                        "field `leds` must be an array of tables, found {}",
                        v.type_str()
                    ),
                ))
            }
            None => return Err(bad(&path, "missing required field `leds`")),
        };
        let mut leds = Vec::with_capacity(leds_v.len());
        for (i, l) in leds_v.iter().enumerate() {
            let Value::Table(t) = l else {
                return Err(bad(&path, format!("field `leds[{i}]` must be a table")));
            };
            let name = string(t, "name", &format!("leds[{i}].name"), &path)?;
            let azimuth_deg = num(t, "azimuth_deg", &format!("leds[{i}].azimuth_deg"), &path)?;
            if !azimuth_deg.is_finite() {
                return Err(bad(
                    &path,
                    format!("field `leds[{i}].azimuth_deg` = {azimuth_deg} must be finite"),
                ));
            }
            let stack = string(t, "stack", &format!("leds[{i}].stack"), &path)?;
            check_rel(&stack, &format!("leds[{i}].stack"), &path)?;
            leds.push(Led {
                name,
                azimuth_deg,
                stack,
            });
        }
        if complete && !(leds.len() == 2 || leds.len() == 4) {
            return Err(bad(
                &path,
                format!("field `leds` has {} entries; 2 or 4 expected", leds.len()),
            ));
        }
        let (source_file, source_model) = match raw.get("source") {
            None => (None, None),
            Some(Value::Table(t)) => match (t.get("file"), t.get("model")) {
                (Some(_), Some(_)) => {
                    return Err(bad(
                        &path,
                        "`[source]` has both `file` and `model`: give one",
                    ))
                }
                (None, Some(Value::Table(m))) => (None, Some(m.clone())),
                (None, Some(v)) => {
                    return Err(bad(
                        &path,
                        format!(
                            "field `source.model` must be a table {{ tissue = ..., fibre = ... }}, found {}",
                            v.type_str()
                        ),
                    ))
                }
                (_, None) => {
                    let f = string(t, "file", "source.file", &path)?;
                    check_rel(&f, "source.file", &path)?;
                    (Some(f), None)
                }
            },
            Some(v) => {
                return Err(bad(
                    &path,
                    format!("field `source` must be a table, found {}", v.type_str()),
                ))
            }
        };
        let camera_offset_adu = match raw.get("camera") {
            None => None,
            Some(Value::Table(t)) if !t.contains_key("offset_adu") => None,
            Some(Value::Table(t)) => {
                let v = num(t, "offset_adu", "camera.offset_adu", &path)?;
                if !v.is_finite() {
                    return Err(bad(
                        &path,
                        format!("field `camera.offset_adu` = {v} must be finite"),
                    ));
                }
                Some(v)
            }
            Some(v) => {
                return Err(bad(
                    &path,
                    format!("field `camera` must be a table, found {}", v.type_str()),
                ))
            }
        };
        let extra = match raw.get("extra") {
            None => Table::new(),
            Some(Value::Table(t)) => t.clone(),
            Some(v) => {
                return Err(bad(
                    &path,
                    format!("field `extra` must be a table, found {}", v.type_str()),
                ))
            }
        };
        Ok(Acquisition {
            dir: dir.to_path_buf(),
            format,
            complete,
            optics,
            voxel_um: [dz, dy, dx],
            leds,
            source_file,
            source_model,
            camera_offset_adu,
            extra,
            raw,
        })
    }

    /// Path of LED `i`'s stack.
    pub fn led_path(&self, i: usize) -> Option<PathBuf> {
        self.leds.get(i).map(|l| self.dir.join(&l.stack))
    }

    /// Path of `source.tif` (or whatever `[source] file` names), if any.
    pub fn source_path(&self) -> Option<PathBuf> {
        self.source_file.as_ref().map(|f| self.dir.join(f))
    }

    /// LED `i`'s stack as stored (ADU for 16-bit files), with the manifest's voxel size.
    pub fn load_led_raw(&self, i: usize) -> Result<Volume<f32>> {
        let path = self.led_path(i).ok_or_else(|| {
            CoreError::invalid(
                "led",
                i,
                format!("the acquisition has {} LEDs", self.leds.len()),
            )
        })?;
        let v = tiff::read_volume(&path)?;
        let grid = Grid::new(v.shape(), self.voxel_um)?;
        let mut v = v.with_grid(grid)?;
        v.set_meta("led", self.leds[i].name.clone());
        v.set_meta("azimuth_deg", self.leds[i].azimuth_deg.to_string());
        Ok(v)
    }

    /// LED `i`'s stack with `[camera] offset_adu` subtracted (allocates a copy when an
    /// offset is set).
    pub fn load_led(&self, i: usize) -> Result<Volume<f32>> {
        let v = self.load_led_raw(i)?;
        Ok(match self.camera_offset_adu {
            Some(off) if off != 0.0 => v.map(|&x| x - off as f32),
            _ => v,
        })
    }

    /// Every LED's stack (offset subtracted); an error if their shapes differ, or if the
    /// folder was rewritten while the stacks were read (the manifest must be complete,
    /// unchanged from this one, and the same file before and after), so the stacks
    /// returned always belong to one complete acquisition.
    pub fn load_all(&self) -> Result<Vec<Volume<f32>>> {
        let path = self.dir.join(MANIFEST);
        let changed = || {
            bad(
                &path,
                "the acquisition was rewritten while its stacks were read; read it again",
            )
        };
        let before = manifest_stamp(&path)?;
        // A manifest being rewritten is incomplete (and may lack the LED list).
        match Acquisition::read_manifest(&self.dir) {
            Ok(now) if now.complete && now.raw == self.raw => {}
            _ => return Err(changed()),
        }
        let out = self.load_stacks()?;
        if manifest_stamp(&path)? != before {
            return Err(changed());
        }
        Ok(out)
    }

    fn load_stacks(&self) -> Result<Vec<Volume<f32>>> {
        let mut out: Vec<Volume<f32>> = Vec::with_capacity(self.leds.len());
        for i in 0..self.leds.len() {
            let v = self.load_led(i)?;
            if let Some(first) = out.first() {
                if first.shape() != v.shape() {
                    return Err(CoreError::ShapeMismatch {
                        context: format!(
                            "acquisition stack {} vs {}",
                            self.leds[i].stack, self.leds[0].stack
                        ),
                        expected: first.shape().to_vec(),
                        got: v.shape().to_vec(),
                    });
                }
            }
            out.push(v);
        }
        Ok(out)
    }

    /// The manifest text (format and complete first, then the known tables and `[extra]`).
    pub fn to_toml(&self) -> String {
        manifest_text(
            self.complete,
            &self.optics,
            self.voxel_um,
            &self.leds,
            (self.source_file.as_deref(), self.source_model.as_ref()),
            self.camera_offset_adu,
            &self.extra,
        )
    }
}

fn manifest_text(
    complete: bool,
    optics: &Optics,
    voxel_um: [f64; 3],
    leds: &[Led],
    (source, model): (Option<&str>, Option<&Table>),
    offset: Option<f64>,
    extra: &Table,
) -> String {
    let mut s = format!(
        "format = {}\ncomplete = {complete}\n\n",
        Value::from(FORMAT)
    );
    let mut sect = |key: &str, v: Value| {
        let mut t = Table::new();
        t.insert(key.into(), v);
        s.push_str(&toml::to_string(&t).unwrap_or_default());
        s.push('\n');
    };
    let mut o = Table::new();
    o.insert("wavelength_um".into(), optics.wavelength_um().into());
    o.insert("n0".into(), optics.n0().into());
    o.insert("na".into(), optics.na().into());
    sect("optics", Value::Table(o));
    let mut g = Table::new();
    g.insert("dx_um".into(), voxel_um[2].into());
    g.insert("dy_um".into(), voxel_um[1].into());
    g.insert("dz_um".into(), voxel_um[0].into());
    sect("grid", Value::Table(g));
    let arr: Vec<Value> = leds
        .iter()
        .map(|l| {
            let mut t = Table::new();
            t.insert("name".into(), l.name.clone().into());
            t.insert("azimuth_deg".into(), l.azimuth_deg.into());
            t.insert("stack".into(), l.stack.clone().into());
            Value::Table(t)
        })
        .collect();
    if !arr.is_empty() {
        sect("leds", Value::Array(arr));
    }
    if let Some(f) = source {
        let mut t = Table::new();
        t.insert("file".into(), f.into());
        sect("source", Value::Table(t));
    } else if let Some(m) = model {
        let mut t = Table::new();
        t.insert("model".into(), Value::Table(m.clone()));
        sect("source", Value::Table(t));
    }
    if let Some(off) = offset {
        let mut t = Table::new();
        t.insert("offset_adu".into(), off.into());
        sect("camera", Value::Table(t));
    }
    if !extra.is_empty() {
        sect("extra", Value::Table(extra.clone()));
    }
    s
}

/// Writes an acquisition folder: stacks first, `acquisition.toml` with `complete = true`
/// last and atomically (see the [module docs](self)).
#[derive(Debug)]
pub struct AcquisitionWriter {
    dir: PathBuf,
    optics: Optics,
    voxel_um: [f64; 3],
    leds: Vec<Led>,
    shape: Option<[usize; 3]>,
    source_file: Option<String>,
    source_model: Option<Table>,
    camera_offset_adu: Option<f64>,
    extra: Table,
}

impl AcquisitionWriter {
    /// Creates `dir` (and parents) and replaces any manifest in it by `complete = false`
    /// before anything else is written. `voxel_um` is `[dz, dy, dx]` in µm.
    pub fn create(dir: &Path, optics: Optics, voxel_um: [f64; 3]) -> Result<AcquisitionWriter> {
        Grid::new([1, 1, 1], voxel_um)?;
        std::fs::create_dir_all(dir).map_err(|source| CoreError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let w = AcquisitionWriter {
            dir: dir.to_path_buf(),
            optics,
            voxel_um,
            leds: Vec::new(),
            shape: None,
            source_file: None,
            source_model: None,
            camera_offset_adu: None,
            extra: Table::new(),
        };
        w.write_manifest(false)?;
        Ok(w)
    }

    /// The folder being written.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes one LED's stack as `led_<name>.tif` (`name`: letters, digits, `-`, `_`).
    /// Every stack must have the same shape; the stack's voxel size is set to the writer's.
    /// With [`PixelFormat::U16`] values are rounded and clamped to 0..=65535.
    pub fn write_led(
        &mut self,
        name: &str,
        azimuth_deg: f64,
        stack: &Volume<f32>,
        format: PixelFormat,
    ) -> Result<PathBuf> {
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(CoreError::invalid(
                "led name",
                format!("{name:?}"),
                "letters, digits, '-' and '_' only",
            ));
        }
        if self.leds.iter().any(|l| l.name == name) {
            return Err(CoreError::invalid(
                "led name",
                format!("{name:?}"),
                "already written",
            ));
        }
        if !azimuth_deg.is_finite() {
            return Err(CoreError::invalid(
                "azimuth_deg",
                azimuth_deg,
                "must be finite",
            ));
        }
        if let Some(s) = self.shape {
            if s != stack.shape() {
                return Err(CoreError::ShapeMismatch {
                    context: format!("acquisition stack for LED {name}"),
                    expected: s.to_vec(),
                    got: stack.shape().to_vec(),
                });
            }
        }
        let file = format!("led_{name}.tif");
        let path = self.dir.join(&file);
        let grid = Grid::new(stack.shape(), self.voxel_um)?;
        let vol = stack.clone().with_grid(grid)?;
        let opts = WriteOptions {
            format,
            ..WriteOptions::default()
        };
        tiff::write(&path, &[&vol], &opts)?;
        self.shape = Some(stack.shape());
        self.leds.push(Led {
            name: name.to_string(),
            azimuth_deg,
            stack: file,
        });
        self.write_manifest(false)?;
        Ok(path)
    }

    /// Writes `source.tif`: S(u) for azimuth 0 as a `[1, ny, nx]` image in fftshift order
    /// (DC at the centre), 32-bit float.
    pub fn write_source(&mut self, shifted: &Volume<f32>) -> Result<PathBuf> {
        if shifted.shape()[0] != 1 {
            return Err(CoreError::invalid(
                "source",
                format!("{:?}", shifted.shape()),
                "must be a single plane [1, ny, nx]",
            ));
        }
        let path = self.dir.join("source.tif");
        tiff::write_f32(&path, shifted)?;
        self.source_file = Some("source.tif".into());
        self.source_model = None;
        Ok(path)
    }

    /// Registers a source file that the caller wrote into the folder itself (e.g. with
    /// `qobm_optics::Source::write`); [`AcquisitionWriter::finish`] checks that it exists.
    pub fn set_source_file(&mut self, name: &str) -> Result<()> {
        check_rel(name, "source.file", &self.dir.join(MANIFEST))?;
        self.source_file = Some(name.to_string());
        self.source_model = None;
        Ok(())
    }

    /// Records `[source] model` (the tissue and fibre of a Monte Carlo source, see
    /// [`Acquisition::source_model`]) instead of a source file.
    pub fn set_source_model(&mut self, model: Table) {
        self.source_file = None;
        self.source_model = Some(model);
    }

    /// Records `[camera] offset_adu`.
    pub fn set_camera_offset(&mut self, offset_adu: f64) -> Result<()> {
        if !offset_adu.is_finite() {
            return Err(CoreError::invalid(
                "offset_adu",
                offset_adu,
                "must be finite",
            ));
        }
        self.camera_offset_adu = Some(offset_adu);
        Ok(())
    }

    /// The free `[extra]` table written into the manifest.
    pub fn extra_mut(&mut self) -> &mut Table {
        &mut self.extra
    }

    fn write_manifest(&self, complete: bool) -> Result<()> {
        let text = manifest_text(
            complete,
            &self.optics,
            self.voxel_um,
            &self.leds,
            (self.source_file.as_deref(), self.source_model.as_ref()),
            self.camera_offset_adu,
            &self.extra,
        );
        crate::atomic::write_bytes(&self.dir.join(MANIFEST), text.as_bytes())
    }

    /// Checks that 2 or 4 LEDs were written and every file exists, then writes the manifest
    /// with `complete = true` atomically and returns it as read back.
    pub fn finish(self) -> Result<Acquisition> {
        let path = self.dir.join(MANIFEST);
        if !(self.leds.len() == 2 || self.leds.len() == 4) {
            return Err(bad(
                &path,
                format!(
                    "{} LEDs written; an acquisition has 2 or 4",
                    self.leds.len()
                ),
            ));
        }
        for f in self
            .leds
            .iter()
            .map(|l| &l.stack)
            .chain(self.source_file.iter())
        {
            let p = self.dir.join(f);
            if !p.is_file() {
                return Err(bad(&p, "listed in the manifest but missing"));
            }
        }
        self.write_manifest(true)?;
        Acquisition::read(&self.dir)
    }
}
