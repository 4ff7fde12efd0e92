//! The rig file (`format = "qobm-rig/1"`, TOML): every device with its driver, port and
//! timeouts, the LED channel map, stage soft limits, settle times, the camera, the optics,
//! and for the simulated rig its virtual sample. See `examples/rigs/` for complete files.
//!
//! Reading is strict: an unknown key is an error naming the file and the dotted key, a
//! missing one names the key, and every number is checked against its range (the error
//! says the range). `--set key.path=value` overrides are applied to the parsed document
//! before it is checked ([`RigFile::load`]).
//!
//! The one place that turns a rig's driver names into devices is here:
//! [`RigFile::open_leds`], [`RigFile::open_focus`], [`RigFile::open_xy`],
//! [`RigFile::open_camera`].
//!
//! ```
//! let text = r#"
//! format = "qobm-rig/1"
//! [leds]
//! driver = "sim"
//! [[leds.channel]]
//! bit = 0
//! name = "a"
//! azimuth_deg = 0.0
//! [focus]
//! driver = "sim"
//! min_um = -100.0
//! max_um = 100.0
//! max_step_um = 20.0
//! [camera]
//! driver = "sim"
//! exposure_ms = 1.0
//! pixel_um = 0.15
//! [optics]
//! wavelength_um = 0.72
//! n0 = 1.533
//! na = 0.7
//! [sample]
//! scene = "weak-bead"
//! "#;
//! let rig = qobm_hw::rig::RigFile::parse(text, "doc.toml", &["focus.max_um=50".into()]).unwrap();
//! assert_eq!(rig.focus.max_um, 50.0);
//! let err = qobm_hw::rig::RigFile::parse(text, "doc.toml", &["focus.speed=1".into()]).unwrap_err();
//! assert!(err.to_string().contains("focus.speed"), "{err}");
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::{Table, Value};

use crate::guard::{GuardedXy, GuardedZ};
use crate::serial;
use crate::sim::{SimCamera, SimLeds, SimWorld, SimXy, SimZ};
use crate::{Camera, HwError, Leds, Result, XyStage, ZStage};

/// The `format` string of a rig file.
pub const FORMAT: &str = "qobm-rig/1";

/// A parsed, checked rig file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// A free name for the rig (logs and the manifest).
    #[serde(default)]
    pub name: Option<String>,
    /// The LED controller.
    pub leds: LedsConfig,
    /// The focus (z) stage.
    pub focus: FocusConfig,
    /// The optional xy stage.
    #[serde(default)]
    pub xy: Option<XyConfig>,
    /// The camera.
    pub camera: CameraConfig,
    /// The optics.
    pub optics: OpticsConfig,
    /// The sim rig's virtual sample (required when the camera driver is `sim`).
    #[serde(default)]
    pub sample: Option<SampleConfig>,
    /// Fibre geometry and tissue for `mc_source` (kept as given, copied to the manifest).
    #[serde(default)]
    pub source: Option<Table>,
    /// The file it was read from (not a key).
    #[serde(skip)]
    pub file: String,
}

/// `[leds]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LedsConfig {
    /// `mm-arduino` (Micro-Manager Arduino firmware) or `sim`.
    pub driver: String,
    /// Serial port.
    #[serde(default)]
    pub port: Option<String>,
    /// Baud rate (MM Arduino: 57600).
    #[serde(default = "baud_arduino")]
    pub baud: u32,
    /// Reply timeout, ms.
    #[serde(default = "timeout_default")]
    pub timeout_ms: u64,
    /// Inverted logic (the board drives an LED with a low pin; Micro-Manager's default).
    #[serde(default)]
    pub inverted: bool,
    /// Wait after opening the port (the board resets), ms.
    #[serde(default = "reset_wait_default")]
    pub reset_wait_ms: u64,
    /// The LED channel map.
    pub channel: Vec<LedChannel>,
}

/// `[[leds.channel]]`: output bit → LED name → azimuth.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LedChannel {
    /// Output bit 0..=5 (MM Arduino pins 8–13).
    pub bit: u8,
    /// Name used by plans and the manifest (letters, digits, `-`, `_`).
    pub name: String,
    /// Direction of the LED's source centroid in (u_x, u_y), degrees.
    pub azimuth_deg: f64,
}

/// `[focus]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FocusConfig {
    /// `mcm3000` (Thorlabs MCM3000/MCM3001) or `sim`.
    pub driver: String,
    /// Serial port.
    #[serde(default)]
    pub port: Option<String>,
    /// Baud rate (MCM3000: 460800).
    #[serde(default = "baud_mcm")]
    pub baud: u32,
    /// Reply timeout, ms.
    #[serde(default = "timeout_default")]
    pub timeout_ms: u64,
    /// Controller channel 0..=2.
    #[serde(default)]
    pub channel: u16,
    /// Stage µm per encoder count (ZFM2020: 0.2116667).
    #[serde(default = "um_per_count_default")]
    pub um_per_count: f64,
    /// Soft limits, µm of stage travel.
    pub min_um: f64,
    /// Soft limits, µm of stage travel.
    pub max_um: f64,
    /// Largest single move command, µm (longer moves are split).
    pub max_step_um: f64,
    /// Wait after each move, ms.
    #[serde(default)]
    pub settle_ms: u64,
    /// Longest wait for a move to finish, ms.
    #[serde(default = "move_timeout_default")]
    pub move_timeout_ms: u64,
    /// No progress for this long is a stall, ms.
    #[serde(default = "stall_default")]
    pub stall_ms: u64,
    /// Position poll period, ms.
    #[serde(default = "poll_default")]
    pub poll_ms: u64,
    /// Travel speed, µm/s: the sim stage's speed and the dry run's estimate.
    #[serde(default = "speed_default")]
    pub speed_um_per_s: f64,
}

/// `[xy]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct XyConfig {
    /// `asi-ms2000` (ASI MS-2000) or `sim`.
    pub driver: String,
    /// Serial port.
    #[serde(default)]
    pub port: Option<String>,
    /// Baud rate.
    #[serde(default = "baud_asi")]
    pub baud: u32,
    /// Reply timeout, ms.
    #[serde(default = "timeout_default")]
    pub timeout_ms: u64,
    /// Soft limits, µm.
    pub min_x_um: f64,
    /// Soft limits, µm.
    pub max_x_um: f64,
    /// Soft limits, µm.
    pub min_y_um: f64,
    /// Soft limits, µm.
    pub max_y_um: f64,
    /// Largest single move (Euclidean), µm; longer moves are split.
    pub max_step_um: f64,
    /// Wait after each move, ms.
    #[serde(default)]
    pub settle_ms: u64,
    /// Longest wait for a move to finish, ms.
    #[serde(default = "move_timeout_default")]
    pub move_timeout_ms: u64,
    /// No progress for this long is a stall, ms.
    #[serde(default = "stall_default")]
    pub stall_ms: u64,
    /// Position poll period, ms.
    #[serde(default = "poll_default")]
    pub poll_ms: u64,
    /// Travel speed, µm/s (sim stage and dry-run estimate).
    #[serde(default = "speed_default")]
    pub speed_um_per_s: f64,
}

/// `[camera]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// `sim` or `folder`.
    pub driver: String,
    /// Default exposure, ms (a plan may set its own).
    pub exposure_ms: f64,
    /// Pixel pitch in the sample plane, µm.
    pub pixel_um: f64,
    /// Region of interest `[x0, y0, width, height]` in pixels (sim: a crop of the rendered
    /// field; folder: the frame size expected).
    #[serde(default)]
    pub roi: Option<[usize; 4]>,
    /// Folder camera: the folder the vendor software writes frames into.
    #[serde(default)]
    pub dir: Option<String>,
    /// Folder camera: longest wait for one frame, ms.
    #[serde(default = "frame_timeout_default")]
    pub timeout_ms: u64,
    /// Camera offset (ADU), recorded in the manifest and subtracted by readers.
    #[serde(default)]
    pub offset_adu: Option<f64>,
    /// Sim camera: photo-electrons per pixel at the background.
    #[serde(default = "photons_default")]
    pub photons: f64,
    /// Sim camera: read noise, e⁻ RMS.
    #[serde(default = "read_noise_default")]
    pub read_noise_e: f64,
    /// Sim camera: gain, e⁻/ADU.
    #[serde(default = "gain_default")]
    pub gain_e_per_adu: f64,
    /// Sim camera: noise seed.
    #[serde(default = "seed_default")]
    pub seed: u64,
    /// Sim camera: sleep for the exposure time on each frame (a realistic clock).
    #[serde(default = "yes")]
    pub real_time: bool,
}

/// `[optics]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpticsConfig {
    /// Vacuum wavelength, µm.
    pub wavelength_um: f64,
    /// Background index of the sample.
    pub n0: f64,
    /// Detection NA.
    pub na: f64,
    /// Immersion index of the objective (1 for a dry objective): with n0 it sets the focal
    /// shift between a stage step and the focal step inside the sample.
    #[serde(default = "one")]
    pub n_immersion: f64,
}

/// `[sample]` of the sim rig.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleConfig {
    /// A named scene of qobm-sim (`weak-bead` is the 3 µm bead of Δn 0.01).
    #[serde(default)]
    pub scene: Option<String>,
    /// Scale of the named scene's grid (qobm-sim's `named_scene_scaled`).
    #[serde(default = "one")]
    pub scale: f64,
    /// A Δn TIFF (relative paths: from the rig file's folder).
    #[serde(default)]
    pub dn: Option<String>,
    /// Voxel size `[dz, dy, dx]` µm of the Δn TIFF (default: from the file).
    #[serde(default)]
    pub voxel_um: Option<[f64; 3]>,
    /// Stage z (µm) at which the focus lies on the sample's voxel-0 plane.
    #[serde(default)]
    pub surface_um: f64,
}

fn baud_arduino() -> u32 {
    57_600
}
fn baud_mcm() -> u32 {
    460_800
}
fn baud_asi() -> u32 {
    9_600
}
fn timeout_default() -> u64 {
    1_000
}
fn reset_wait_default() -> u64 {
    2_000
}
fn um_per_count_default() -> f64 {
    0.211_666_7
}
fn move_timeout_default() -> u64 {
    10_000
}
fn stall_default() -> u64 {
    1_000
}
fn poll_default() -> u64 {
    10
}
fn speed_default() -> f64 {
    1_000.0
}
fn frame_timeout_default() -> u64 {
    10_000
}
fn photons_default() -> f64 {
    20_000.0
}
fn read_noise_default() -> f64 {
    1.6
}
fn gain_default() -> f64 {
    0.46
}
fn seed_default() -> u64 {
    1
}
fn yes() -> bool {
    true
}
fn one() -> f64 {
    1.0
}

pub(crate) fn config(file: &str, key: impl Into<String>, reason: impl Into<String>) -> HwError {
    HwError::Config {
        file: file.to_string(),
        key: key.into(),
        reason: reason.into(),
    }
}

/// Parses a `--set` value: TOML syntax if it parses (numbers, booleans, arrays, quoted
/// strings), else the text itself as a string.
fn parse_value(text: &str) -> Value {
    let doc = format!("v = {text}");
    match doc.parse::<Table>() {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| Value::String(text.into())),
        Err(_) => Value::String(text.to_string()),
    }
}

/// Applies `key.path=value` overrides to a parsed TOML document (tables are created as
/// needed; a value keeps the kind of the one it replaces where that is unambiguous: an
/// integer replacing a float becomes a float, anything replacing a string stays text).
/// `[[array]]` elements are addressed by index: `leds.channel.0.bit=3`.
pub fn apply_sets(doc: &mut Table, sets: &[String]) -> Result<()> {
    for s in sets {
        let Some((key, text)) = s.split_once('=') else {
            return Err(config("--set", s, "expected key.path=value"));
        };
        let key = key.trim();
        let parts: Vec<&str> = key.split('.').collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(config("--set", key, "empty key component"));
        }
        let mut new = parse_value(text.trim());
        let mut cur: &mut Table = doc;
        for (i, p) in parts.iter().enumerate() {
            let last = i + 1 == parts.len();
            if last {
                match (cur.get(*p), &new) {
                    (Some(Value::Float(_)), Value::Integer(n)) => new = Value::Float(*n as f64),
                    (Some(Value::String(_)), v) if !v.is_str() => {
                        new = Value::String(text.trim().to_string())
                    }
                    _ => {}
                }
                cur.insert(p.to_string(), new);
                break;
            }
            let entry = cur
                .entry(p.to_string())
                .or_insert_with(|| Value::Table(Table::new()));
            cur = match entry {
                Value::Table(t) => t,
                Value::Array(a) => {
                    let idx: usize = parts[i + 1].parse().map_err(|_| {
                        config(
                            "--set",
                            key,
                            format!("`{p}` is an array: index it with a number"),
                        )
                    })?;
                    let len = a.len();
                    let rest = &parts[i + 2..];
                    let Some(Value::Table(t)) = a.get_mut(idx) else {
                        return Err(config(
                            "--set",
                            key,
                            format!("`{p}` has {len} entries (index {idx})"),
                        ));
                    };
                    let sub = format!("{}={}", rest.join("."), text);
                    if rest.is_empty() {
                        return Err(config("--set", key, "cannot replace a whole array entry"));
                    }
                    apply_sets(t, &[sub])?;
                    break;
                }
                _ => {
                    return Err(config(
                        "--set",
                        key,
                        format!("`{p}` is a value, not a table"),
                    ))
                }
            };
        }
    }
    Ok(())
}

/// Deserialises one section, naming `prefix.<field>` in the error.
pub(crate) fn section<T: serde::de::DeserializeOwned>(
    v: Value,
    file: &str,
    prefix: &str,
) -> Result<T> {
    v.try_into().map_err(|e: toml::de::Error| {
        let msg = e.message().to_string();
        let field = msg
            .split('`')
            .nth(1)
            .map(|f| format!("{prefix}.{f}"))
            .unwrap_or_else(|| prefix.to_string());
        config(file, field, msg)
    })
}

/// Checks `v` is finite and inside `[lo, hi]`.
pub(crate) fn range(file: &str, key: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if !(v.is_finite() && v >= lo && v <= hi) {
        return Err(config(
            file,
            key,
            format!("{v} is outside the allowed range [{lo}, {hi}]"),
        ));
    }
    Ok(())
}

/// Checks `v` is finite and > `lo` (and ≤ `hi`).
pub(crate) fn above(file: &str, key: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if !(v.is_finite() && v > lo && v <= hi) {
        return Err(config(
            file,
            key,
            format!("{v} is outside the allowed range ({lo}, {hi}]"),
        ));
    }
    Ok(())
}

impl RigFile {
    /// Reads and checks a rig file, with `--set` overrides applied first.
    pub fn load(path: &Path, sets: &[String]) -> Result<RigFile> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            config(
                &path.display().to_string(),
                "-",
                format!("cannot read the rig file: {e}"),
            )
        })?;
        let mut rig = RigFile::parse(&text, &path.display().to_string(), sets)?;
        // Relative sample paths are relative to the rig file.
        if let Some(s) = rig.sample.as_mut() {
            if let Some(dn) = &s.dn {
                let p = Path::new(dn);
                if p.is_relative() {
                    let base = path.parent().unwrap_or(Path::new("."));
                    s.dn = Some(base.join(p).display().to_string());
                }
            }
        }
        Ok(rig)
    }

    /// Parses and checks rig text; `file` names it in errors.
    pub fn parse(text: &str, file: &str, sets: &[String]) -> Result<RigFile> {
        let mut doc: Table = text
            .parse()
            .map_err(|e: toml::de::Error| config(file, "-", format!("not valid TOML: {e}")))?;
        apply_sets(&mut doc, sets)?;
        const KEYS: [&str; 9] = [
            "format", "name", "leds", "focus", "xy", "camera", "optics", "sample", "source",
        ];
        for k in doc.keys() {
            if !KEYS.contains(&k.as_str()) {
                return Err(config(
                    file,
                    k,
                    format!("unknown key; known: {}", KEYS.join(", ")),
                ));
            }
        }
        match doc.get("format") {
            Some(Value::String(f)) if f == FORMAT => {}
            Some(v) => return Err(config(file, "format", format!("{v} is not \"{FORMAT}\""))),
            None => return Err(config(file, "format", format!("missing (\"{FORMAT}\")"))),
        }
        let take = |doc: &mut Table, k: &str| doc.remove(k);
        let need =
            |v: Option<Value>, k: &str| v.ok_or_else(|| config(file, k, "missing required table"));
        let leds: LedsConfig = section(need(take(&mut doc, "leds"), "leds")?, file, "leds")?;
        let focus: FocusConfig = section(need(take(&mut doc, "focus"), "focus")?, file, "focus")?;
        let camera: CameraConfig =
            section(need(take(&mut doc, "camera"), "camera")?, file, "camera")?;
        let optics: OpticsConfig =
            section(need(take(&mut doc, "optics"), "optics")?, file, "optics")?;
        let xy: Option<XyConfig> = match take(&mut doc, "xy") {
            Some(v) => Some(section(v, file, "xy")?),
            None => None,
        };
        let sample: Option<SampleConfig> = match take(&mut doc, "sample") {
            Some(v) => Some(section(v, file, "sample")?),
            None => None,
        };
        let source = match take(&mut doc, "source") {
            Some(Value::Table(t)) => Some(t),
            Some(v) => {
                return Err(config(
                    file,
                    "source",
                    format!("must be a table, found {}", v.type_str()),
                ))
            }
            None => None,
        };
        let name = match take(&mut doc, "name") {
            Some(Value::String(s)) => Some(s),
            Some(v) => return Err(config(file, "name", format!("must be a string, found {v}"))),
            None => None,
        };
        let rig = RigFile {
            format: FORMAT.into(),
            name,
            leds,
            focus,
            xy,
            camera,
            optics,
            sample,
            source,
            file: file.to_string(),
        };
        rig.validate()?;
        Ok(rig)
    }

    fn validate(&self) -> Result<()> {
        let f = self.file.as_str();
        let l = &self.leds;
        check_driver(f, "leds.driver", &l.driver, &["sim", "mm-arduino"])?;
        if l.channel.is_empty() {
            return Err(config(f, "leds.channel", "at least one [[leds.channel]]"));
        }
        for (i, c) in l.channel.iter().enumerate() {
            if c.bit > 5 {
                return Err(config(
                    f,
                    format!("leds.channel[{i}].bit"),
                    format!("{} is outside the allowed range [0, 5] (pins 8–13)", c.bit),
                ));
            }
            if c.name.is_empty()
                || !c
                    .name
                    .chars()
                    .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_')
            {
                return Err(config(
                    f,
                    format!("leds.channel[{i}].name"),
                    format!("{:?}: letters, digits, '-' and '_' only", c.name),
                ));
            }
            range(
                f,
                &format!("leds.channel[{i}].azimuth_deg"),
                c.azimuth_deg,
                -360.0,
                360.0,
            )?;
            for (j, d) in l.channel.iter().enumerate().take(i) {
                if d.bit == c.bit || d.name == c.name {
                    return Err(config(
                        f,
                        format!("leds.channel[{i}]"),
                        format!("repeats the bit or name of leds.channel[{j}]"),
                    ));
                }
            }
        }
        serial_checks(f, "leds", &l.driver, "mm-arduino", &l.port, l.timeout_ms)?;
        range(
            f,
            "leds.reset_wait_ms",
            l.reset_wait_ms as f64,
            0.0,
            60_000.0,
        )?;

        let z = &self.focus;
        check_driver(f, "focus.driver", &z.driver, &["sim", "mcm3000"])?;
        serial_checks(f, "focus", &z.driver, "mcm3000", &z.port, z.timeout_ms)?;
        range(f, "focus.channel", z.channel as f64, 0.0, 2.0)?;
        above(f, "focus.um_per_count", z.um_per_count, 0.0, 1_000.0)?;
        range(f, "focus.min_um", z.min_um, -1e5, 1e5)?;
        range(f, "focus.max_um", z.max_um, z.min_um, 1e5)?;
        above(f, "focus.max_step_um", z.max_step_um, 0.0, 1e5)?;
        motion_checks(
            f,
            "focus",
            z.settle_ms,
            z.move_timeout_ms,
            z.stall_ms,
            z.poll_ms,
            z.speed_um_per_s,
        )?;

        if let Some(xy) = &self.xy {
            check_driver(f, "xy.driver", &xy.driver, &["sim", "asi-ms2000"])?;
            serial_checks(f, "xy", &xy.driver, "asi-ms2000", &xy.port, xy.timeout_ms)?;
            range(f, "xy.min_x_um", xy.min_x_um, -1e6, 1e6)?;
            range(f, "xy.max_x_um", xy.max_x_um, xy.min_x_um, 1e6)?;
            range(f, "xy.min_y_um", xy.min_y_um, -1e6, 1e6)?;
            range(f, "xy.max_y_um", xy.max_y_um, xy.min_y_um, 1e6)?;
            above(f, "xy.max_step_um", xy.max_step_um, 0.0, 1e6)?;
            motion_checks(
                f,
                "xy",
                xy.settle_ms,
                xy.move_timeout_ms,
                xy.stall_ms,
                xy.poll_ms,
                xy.speed_um_per_s,
            )?;
        }

        let c = &self.camera;
        check_driver(f, "camera.driver", &c.driver, &["sim", "folder"])?;
        range(f, "camera.exposure_ms", c.exposure_ms, 0.0, 60_000.0)?;
        above(f, "camera.pixel_um", c.pixel_um, 0.0, 100.0)?;
        if let Some([_, _, w, h]) = c.roi {
            if w == 0 || h == 0 {
                return Err(config(f, "camera.roi", "width and height must be ≥ 1"));
            }
        }
        if c.driver == "folder" {
            if c.dir.is_none() {
                return Err(config(f, "camera.dir", "a folder camera needs `dir`"));
            }
            if c.roi.is_none() {
                return Err(config(
                    f,
                    "camera.roi",
                    "a folder camera needs `roi = [x0, y0, width, height]` (the frame size)",
                ));
            }
        }
        range(f, "camera.timeout_ms", c.timeout_ms as f64, 1.0, 3.6e6)?;
        if let Some(o) = c.offset_adu {
            range(f, "camera.offset_adu", o, 0.0, 65_535.0)?;
        }
        above(f, "camera.photons", c.photons, 0.0, 1e9)?;
        range(f, "camera.read_noise_e", c.read_noise_e, 0.0, 1e4)?;
        above(f, "camera.gain_e_per_adu", c.gain_e_per_adu, 0.0, 1e4)?;

        let o = &self.optics;
        above(f, "optics.wavelength_um", o.wavelength_um, 0.0, 10.0)?;
        range(f, "optics.n0", o.n0, 1.0, 5.0)?;
        range(f, "optics.n_immersion", o.n_immersion, 1.0, 5.0)?;
        let na_max = o.n0.min(o.n_immersion);
        if !(o.na.is_finite() && o.na > 0.0 && o.na < na_max) {
            return Err(config(
                f,
                "optics.na",
                format!(
                    "{} is outside the allowed range (0, min(n0, n_immersion) = {na_max})",
                    o.na
                ),
            ));
        }
        qobm_core::Optics::new(o.wavelength_um, o.n0, o.na)
            .map_err(|e| config(f, "optics", e.to_string()))?;

        if c.driver == "sim" {
            let Some(s) = &self.sample else {
                return Err(config(
                    f,
                    "sample",
                    "a sim camera needs a [sample] (scene or dn)",
                ));
            };
            match (&s.scene, &s.dn) {
                (Some(_), None) | (None, Some(_)) => {}
                _ => {
                    return Err(config(
                        f,
                        "sample",
                        "give exactly one of `scene` (a named scene) or `dn` (a Δn TIFF)",
                    ))
                }
            }
            if let Some(sc) = &s.scene {
                if !qobm_sim::simulate::SCENES.contains(&sc.as_str()) {
                    return Err(config(
                        f,
                        "sample.scene",
                        format!(
                            "{sc:?}: known scenes are {}",
                            qobm_sim::simulate::SCENES.join(", ")
                        ),
                    ));
                }
            }
            above(f, "sample.scale", s.scale, 0.0, 4.0)?;
            range(f, "sample.surface_um", s.surface_um, -1e5, 1e5)?;
            if let Some(v) = s.voxel_um {
                for (i, x) in v.iter().enumerate() {
                    above(f, &format!("sample.voxel_um[{i}]"), *x, 0.0, 100.0)?;
                }
            }
        }
        Ok(())
    }

    /// The optics as qobm-core's type.
    pub fn core_optics(&self) -> Result<qobm_core::Optics> {
        let o = &self.optics;
        qobm_core::Optics::new(o.wavelength_um, o.n0, o.na)
            .map_err(|e| config(&self.file, "optics", e.to_string()))
    }

    /// In-sample focal µm per µm of stage travel (the least-squares focal-shift estimate of
    /// `qobm_optics::focal_shift` for `n_immersion` → `n0` at the detection NA).
    pub fn focal_ratio(&self) -> Result<f64> {
        let o = &self.optics;
        let f = qobm_optics::focal_shift(1.0, o.n_immersion, o.n0, o.na)
            .map_err(|e| config(&self.file, "optics", e.to_string()))?;
        Ok(f.least_squares_um)
    }

    /// The channel named `name`.
    pub fn channel(&self, name: &str) -> Option<&LedChannel> {
        self.leds.channel.iter().find(|c| c.name == name)
    }

    /// The world shared by the simulated devices of this rig (one per acquisition).
    pub fn sim_world(&self) -> SimWorld {
        SimWorld::new(self.focus_start_um())
    }

    fn focus_start_um(&self) -> f64 {
        0.0f64.clamp(self.focus.min_um, self.focus.max_um)
    }

    /// Opens the LED controller.
    pub fn open_leds(&self, world: &SimWorld) -> Result<Box<dyn Leds>> {
        match self.leds.driver.as_str() {
            "sim" => Ok(Box::new(SimLeds::new(world))),
            "mm-arduino" => {
                let l = &self.leds;
                let s = serial_settings(&self.file, "leds", &l.port, l.baud, l.timeout_ms)?;
                Ok(Box::new(serial::MmArduinoLeds::open(
                    &s,
                    l.inverted,
                    l.reset_wait_ms,
                )?))
            }
            d => Err(config(
                &self.file,
                "leds.driver",
                format!("unknown driver {d:?}"),
            )),
        }
    }

    /// Opens the focus stage behind its soft-limit guard.
    pub fn open_focus(&self, world: &SimWorld) -> Result<GuardedZ> {
        let z = &self.focus;
        let dev: Box<dyn ZStage> = match z.driver.as_str() {
            "sim" => Box::new(SimZ::new(world, z.speed_um_per_s)),
            "mcm3000" => {
                let s = serial_settings(&self.file, "focus", &z.port, z.baud, z.timeout_ms)?;
                let motion = serial::MotionSettings {
                    move_timeout_ms: z.move_timeout_ms,
                    stall_ms: z.stall_ms,
                    poll_ms: z.poll_ms,
                };
                Box::new(serial::Mcm3000::open(
                    &s,
                    z.channel,
                    z.um_per_count,
                    motion,
                )?)
            }
            d => {
                return Err(config(
                    &self.file,
                    "focus.driver",
                    format!("unknown driver {d:?}"),
                ))
            }
        };
        Ok(GuardedZ::new(dev, z.min_um, z.max_um, z.max_step_um))
    }

    /// Opens the xy stage behind its soft-limit guard (`None` without `[xy]`).
    pub fn open_xy(&self, world: &SimWorld) -> Result<Option<GuardedXy>> {
        let Some(xy) = &self.xy else {
            return Ok(None);
        };
        let dev: Box<dyn XyStage> = match xy.driver.as_str() {
            "sim" => Box::new(SimXy::new(world, xy.speed_um_per_s)),
            "asi-ms2000" => {
                let s = serial_settings(&self.file, "xy", &xy.port, xy.baud, xy.timeout_ms)?;
                let motion = serial::MotionSettings {
                    move_timeout_ms: xy.move_timeout_ms,
                    stall_ms: xy.stall_ms,
                    poll_ms: xy.poll_ms,
                };
                Box::new(serial::AsiMs2000::open(&s, motion)?)
            }
            d => {
                return Err(config(
                    &self.file,
                    "xy.driver",
                    format!("unknown driver {d:?}"),
                ))
            }
        };
        Ok(Some(GuardedXy::new(
            dev,
            [xy.min_x_um, xy.max_x_um],
            [xy.min_y_um, xy.max_y_um],
            xy.max_step_um,
        )))
    }

    /// Opens the camera (the sim camera precomputes its forward model here).
    pub fn open_camera(
        &self,
        world: &SimWorld,
        job: &qobm_core::progress::Job,
    ) -> Result<Box<dyn Camera>> {
        match self.camera.driver.as_str() {
            "sim" => Ok(Box::new(SimCamera::new(self, world, job)?)),
            "folder" => Ok(Box::new(crate::folder::FolderCamera::new(self)?)),
            d => Err(config(
                &self.file,
                "camera.driver",
                format!("unknown driver {d:?}"),
            )),
        }
    }

    /// The folder a folder camera watches.
    pub fn camera_dir(&self) -> Option<PathBuf> {
        self.camera.dir.as_ref().map(PathBuf::from)
    }
}

/// The port settings of a serial device; its `port` key is required.
fn serial_settings(
    file: &str,
    sect: &str,
    port: &Option<String>,
    baud: u32,
    timeout_ms: u64,
) -> Result<serial::SerialSettings> {
    let Some(port) = port.clone() else {
        return Err(config(
            file,
            format!("{sect}.port"),
            "a serial driver needs a port (e.g. /dev/ttyACM0, or --set {sect}.port=...)"
                .replace("{sect}", sect),
        ));
    };
    Ok(serial::SerialSettings {
        port,
        baud,
        timeout_ms,
    })
}

fn check_driver(file: &str, key: &str, d: &str, known: &[&str]) -> Result<()> {
    if !known.contains(&d) {
        return Err(config(
            file,
            key,
            format!("{d:?} is not a driver here; known: {}", known.join(", ")),
        ));
    }
    Ok(())
}

fn serial_checks(
    file: &str,
    sect: &str,
    driver: &str,
    serial: &str,
    port: &Option<String>,
    timeout_ms: u64,
) -> Result<()> {
    if driver == serial && port.as_deref().is_none_or(str::is_empty) {
        return Err(config(
            file,
            format!("{sect}.port"),
            format!("driver {serial} needs a serial port"),
        ));
    }
    range(
        file,
        &format!("{sect}.timeout_ms"),
        timeout_ms as f64,
        1.0,
        600_000.0,
    )
}

fn motion_checks(
    file: &str,
    sect: &str,
    settle: u64,
    mv: u64,
    stall: u64,
    poll: u64,
    speed: f64,
) -> Result<()> {
    range(
        file,
        &format!("{sect}.settle_ms"),
        settle as f64,
        0.0,
        600_000.0,
    )?;
    range(
        file,
        &format!("{sect}.move_timeout_ms"),
        mv as f64,
        1.0,
        3_600_000.0,
    )?;
    range(
        file,
        &format!("{sect}.stall_ms"),
        stall as f64,
        1.0,
        600_000.0,
    )?;
    range(file, &format!("{sect}.poll_ms"), poll as f64, 1.0, 10_000.0)?;
    above(file, &format!("{sect}.speed_um_per_s"), speed, 0.0, 1e7)
}

/// Splits `--set` overrides into rig keys and plan keys (those prefixed `plan.`, returned
/// without the prefix).
pub fn split_sets(sets: &[String]) -> (Vec<String>, Vec<String>) {
    let mut rig = Vec::new();
    let mut plan = Vec::new();
    for s in sets {
        match s.strip_prefix("plan.") {
            Some(p) => plan.push(p.to_string()),
            None => rig.push(s.clone()),
        }
    }
    (rig, plan)
}
