//! The plan file (TOML, `format = "qobm-plan/1"`): what to take. See `examples/plans/`.
//!
//! ```toml
//! format = "qobm-plan/1"
//! leds = ["a", "b", "c", "d"]   # names from the rig's [[leds.channel]]; 2 or 4
//! order = "z-major"             # all LEDs per plane; "led-major": a whole stack per LED
//! frames = 1                    # frames averaged per position
//! settle_ms = 0                 # wait before each position's frames
//! exposure_ms = 10.0            # default: the rig's camera.exposure_ms
//! [z]
//! start_um = 0.0                # in-sample focal depth of the first plane
//! step_um = 0.5                 # in-sample focal step (the stage step follows from the
//! planes = 32                   #   rig's focal-shift model)
//! origin_um = 0.0               # stage z (µm) where the focus is at depth 0
//! [[xy]]                        # optional: a mosaic, one folder per field
//! x_um = 0.0
//! y_um = 0.0
//! ```

use std::path::Path;

use serde::Deserialize;
use toml::{Table, Value};

use crate::rig::{apply_sets, config, range, section, RigFile};
use crate::{DeviceId, HwError, Result};

/// The `format` string of a plan file.
pub const FORMAT: &str = "qobm-plan/1";

/// The order in which positions and LEDs are visited.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Order {
    /// Every LED at each plane, then the next plane.
    #[default]
    ZMajor,
    /// A whole stack under one LED, then the next LED.
    LedMajor,
}

impl Order {
    /// `z-major` or `led-major`.
    pub fn name(self) -> &'static str {
        match self {
            Order::ZMajor => "z-major",
            Order::LedMajor => "led-major",
        }
    }
}

/// `[z]` of a plan.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZPlan {
    /// In-sample focal depth of the first plane, µm.
    pub start_um: f64,
    /// In-sample focal step, µm (may be negative).
    pub step_um: f64,
    /// Number of planes.
    pub planes: usize,
    /// Stage z (µm) at which the focus is at in-sample depth 0.
    #[serde(default)]
    pub origin_um: f64,
}

/// One `[[xy]]` field of a mosaic, stage µm.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct XyPos {
    /// Stage x, µm.
    pub x_um: f64,
    /// Stage y, µm.
    pub y_um: f64,
}

/// A parsed, checked plan.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The focus planes.
    pub z: ZPlan,
    /// LED names, in the order they are taken.
    pub leds: Vec<String>,
    /// Visiting order.
    pub order: Order,
    /// Frames averaged per position.
    pub frames: usize,
    /// Wait before each position's frames, ms.
    pub settle_ms: u64,
    /// Exposure, ms (`None`: the rig's).
    pub exposure_ms: Option<f64>,
    /// Mosaic fields (empty: one acquisition where the xy stage is).
    pub xy: Vec<XyPos>,
    /// The file it came from.
    pub file: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Top {
    format: String,
    leds: Vec<String>,
    #[serde(default)]
    order: Order,
    #[serde(default = "one")]
    frames: usize,
    #[serde(default)]
    settle_ms: u64,
    #[serde(default)]
    exposure_ms: Option<f64>,
}

fn one() -> usize {
    1
}

impl Plan {
    /// Reads and checks a plan file, `--set` overrides applied first.
    pub fn load(path: &Path, sets: &[String]) -> Result<Plan> {
        let f = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| config(&f, "-", format!("cannot read the plan file: {e}")))?;
        Plan::parse(&text, &f, sets)
    }

    /// Parses and checks plan text (`file` names it in errors).
    pub fn parse(text: &str, file: &str, sets: &[String]) -> Result<Plan> {
        let mut doc: Table = text
            .parse()
            .map_err(|e: toml::de::Error| config(file, "-", format!("not valid TOML: {e}")))?;
        apply_sets(&mut doc, sets)?;
        let z: ZPlan = section(
            doc.remove("z")
                .ok_or_else(|| config(file, "z", "missing required table [z]"))?,
            file,
            "z",
        )?;
        let xy: Vec<XyPos> = match doc.remove("xy") {
            Some(v) => section(v, file, "xy")?,
            None => Vec::new(),
        };
        let top: Top = Value::Table(doc).try_into().map_err(|e: toml::de::Error| {
            let msg = e.message().to_string();
            let key = msg.split('`').nth(1).unwrap_or("-").to_string();
            config(file, key, msg)
        })?;
        if top.format != FORMAT {
            return Err(config(
                file,
                "format",
                format!("{:?} is not \"{FORMAT}\"", top.format),
            ));
        }
        let p = Plan {
            z,
            leds: top.leds,
            order: top.order,
            frames: top.frames,
            settle_ms: top.settle_ms,
            exposure_ms: top.exposure_ms,
            xy,
            file: file.to_string(),
        };
        p.validate()?;
        Ok(p)
    }

    fn validate(&self) -> Result<()> {
        let f = self.file.as_str();
        range(f, "z.start_um", self.z.start_um, -1e5, 1e5)?;
        range(f, "z.step_um", self.z.step_um, -100.0, 100.0)?;
        if self.z.step_um == 0.0 && self.z.planes > 1 {
            return Err(config(
                f,
                "z.step_um",
                "must not be 0 with more than one plane",
            ));
        }
        range(f, "z.planes", self.z.planes as f64, 1.0, 100_000.0)?;
        range(f, "z.origin_um", self.z.origin_um, -1e5, 1e5)?;
        if !(self.leds.len() == 2 || self.leds.len() == 4) {
            return Err(config(
                f,
                "leds",
                format!(
                    "{} LEDs: an acquisition has 2 or 4 (opposed pairs)",
                    self.leds.len()
                ),
            ));
        }
        for (i, l) in self.leds.iter().enumerate() {
            if self.leds[..i].contains(l) {
                return Err(config(f, "leds", format!("{l:?} is listed twice")));
            }
        }
        range(f, "frames", self.frames as f64, 1.0, 65_536.0)?;
        range(f, "settle_ms", self.settle_ms as f64, 0.0, 600_000.0)?;
        if let Some(e) = self.exposure_ms {
            range(f, "exposure_ms", e, 0.0, 60_000.0)?;
        }
        for (i, p) in self.xy.iter().enumerate() {
            range(f, &format!("xy[{i}].x_um"), p.x_um, -1e6, 1e6)?;
            range(f, &format!("xy[{i}].y_um"), p.y_um, -1e6, 1e6)?;
        }
        Ok(())
    }

    /// In-sample focal depth of plane `k`, µm.
    pub fn depth_um(&self, k: usize) -> f64 {
        self.z.start_um + k as f64 * self.z.step_um
    }

    /// Stage z of plane `k` for a rig with focal ratio `ratio` (in-sample µm per stage µm).
    pub fn stage_z_um(&self, k: usize, ratio: f64) -> f64 {
        self.z.origin_um + self.depth_um(k) / ratio
    }

    /// The exposure actually used, ms.
    pub fn exposure(&self, rig: &RigFile) -> f64 {
        self.exposure_ms.unwrap_or(rig.camera.exposure_ms)
    }

    /// Checks the whole plan against the rig before anything moves: every LED is in the
    /// rig's channel map, every focus plane and xy field lies inside the soft limits
    /// (refused with [`HwError::Limit`] naming the limit), and a mosaic has an xy stage.
    pub fn check_against(&self, rig: &RigFile) -> Result<()> {
        for l in &self.leds {
            if rig.channel(l).is_none() {
                let known: Vec<&str> = rig.leds.channel.iter().map(|c| c.name.as_str()).collect();
                return Err(config(
                    &self.file,
                    "leds",
                    format!(
                        "{l:?} is not in {}'s [[leds.channel]] ({})",
                        rig.file,
                        known.join(", ")
                    ),
                ));
            }
        }
        let ratio = rig.focal_ratio()?;
        let z = &rig.focus;
        let zid = DeviceId::new("focus", &z.driver, z.port.as_deref().unwrap_or("-"));
        for k in [0, self.z.planes - 1] {
            let s = self.stage_z_um(k, ratio);
            if !(s >= z.min_um && s <= z.max_um) {
                return Err(HwError::Limit {
                    device: zid,
                    what: format!(
                        "plan plane {k} (depth {:.3} µm) at stage z",
                        self.depth_um(k)
                    ),
                    value_um: s,
                    limit: format!(
                        "[min_um = {}, max_um = {}] of {}",
                        z.min_um, z.max_um, rig.file
                    ),
                });
            }
        }
        if !self.xy.is_empty() {
            let Some(xy) = &rig.xy else {
                return Err(config(
                    &self.file,
                    "xy",
                    format!("a mosaic needs an [xy] stage in {}", rig.file),
                ));
            };
            let id = DeviceId::new("xy", &xy.driver, xy.port.as_deref().unwrap_or("-"));
            for (i, p) in self.xy.iter().enumerate() {
                for (v, lo, hi, axis) in [
                    (p.x_um, xy.min_x_um, xy.max_x_um, "x"),
                    (p.y_um, xy.min_y_um, xy.max_y_um, "y"),
                ] {
                    if !(v >= lo && v <= hi) {
                        return Err(HwError::Limit {
                            device: id,
                            what: format!("plan field xy[{i}] {axis}"),
                            value_um: v,
                            limit: format!(
                                "[min_{axis}_um = {lo}, max_{axis}_um = {hi}] of {}",
                                rig.file
                            ),
                        });
                    }
                }
            }
        }
        Ok(())
    }
}
