//! `simulate`: a scene (Δn volume + optics) → four LED stacks (0/90/180/270°), optionally
//! through the camera model, and the acquisition folder (DESIGN.md) that holds them.
//!
//! **Model choice.** [`Model::Auto`] uses first-Born when the scene's largest phase delay
//! φ_max = max over (x, y) of |k0 ∫ Δn dz| is below [`SimOptions::auto_threshold_rad`]
//! (default 0.5 rad) and multi-slice otherwise. Why 0.5 rad: the first-Born error in the
//! image contrast I/I0 − 1 is second order in the phase, so relative to the linear term it
//! grows like φ. Measured against multi-slice (tests/born_vs_multislice.rs, same source,
//! relative L2 of I/I0 − 1): 0.6 % at φ_max = 0.025 rad, 5.7 % at 0.25 rad (weak-bead),
//! 50–62 % at 4.2 rad (seed bead; BENCHMARKS.md) — about 0.23·φ while weak, so at
//! 0.5 rad first-Born is within ≈ 11 %, and the much faster model (BENCHMARKS.md,
//! "Simulation": 0.5 s vs 26 s for the seed bead) is used only where it is that close. The choice and its reason are logged and recorded in the manifest's `[extra]`.
//!
//! **Default source.** Unless a source is passed in (e.g. `qobm_mc`'s Monte Carlo source
//! through [`SimOptions::source`]), each LED's S(u) is a tilted
//! Gaussian lobe from qobm-optics, qobm's one default ([`qobm_optics::DEFAULT_LOBE`],
//! [`Source::lobe_in_pupil`]) pointing along the LED's azimuth, truncated to the detection
//! pupil (only S inside the pupil
//! enters the first-Born model; the multi-slice model would add dark-field terms for
//! weight outside it). The manifest says so.
//!
//! ```
//! use qobm_core::progress::Job;
//! use qobm_sim::simulate::{named_scene_scaled, simulate, Model, SimOptions};
//! let scene = named_scene_scaled("weak-bead", 0.25).unwrap();
//! let opts = SimOptions { model: Model::Multislice, stride: 4, ..SimOptions::default() };
//! let r = simulate(&scene, &opts, &Job::silent()).unwrap();
//! assert_eq!(r.stacks.len(), 4);
//! assert_eq!(r.model, Model::Multislice);
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ndarray::Axis;
use qobm_core::acquisition::{Acquisition, AcquisitionWriter};
use qobm_core::progress::Job;
use qobm_core::tiff::{self, PixelFormat};
use qobm_core::{Grid, Optics, Volume};
use qobm_optics::{LobeShape, Source, DEFAULT_LOBE};

use crate::camera::{expose, Camera, ExposureStats};
use crate::multislice::{bin_source_points, multislice, MultisliceOptions};
use crate::phantom::{self, center_of};
use crate::{born, Result, SimError};

/// Which forward model to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Model {
    /// First-Born: the single-source 3D OTF of each LED.
    Born,
    /// Multi-slice beam propagation.
    Multislice,
    /// Born if the largest phase delay is below the threshold, else multi-slice.
    Auto,
}

impl Model {
    /// `born`, `multislice` or `auto`.
    pub fn name(self) -> &'static str {
        match self {
            Model::Born => "born",
            Model::Multislice => "multislice",
            Model::Auto => "auto",
        }
    }
    /// Parses `born`, `multislice` or `auto`.
    pub fn parse(s: &str) -> Result<Model> {
        match s {
            "born" => Ok(Model::Born),
            "multislice" | "multi-slice" | "bpm" => Ok(Model::Multislice),
            "auto" => Ok(Model::Auto),
            _ => Err(SimError::invalid(
                "model",
                s,
                "one of born, multislice, auto",
            )),
        }
    }
}

/// A Δn volume with the optics it is imaged with.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Name (a named scene or the file it came from).
    pub name: String,
    /// Δn = n − n0 on its grid (µm voxels).
    pub dn: Volume<f32>,
    /// λ0, n0, NA.
    pub optics: Optics,
    /// One line saying what it is.
    pub description: String,
}

/// The named scenes [`named_scene`] knows.
pub const SCENES: [&str; 5] = ["seed-bead", "weak-bead", "weak-bead-6um", "cell", "tissue"];

/// A named scene at full size (see [`named_scene_scaled`]).
pub fn named_scene(name: &str) -> Result<Scene> {
    named_scene_scaled(name, 1.0)
}

/// A named scene with its lateral and axial extent scaled by `scale` (voxel size kept,
/// objects kept; `scale < 1` gives the small grids used in tests and doctests, and may crop
/// large objects):
///
/// * `seed-bead` — the seed's Fig. 2: 10 µm polystyrene bead, n = 1.581 in n0 = 1.533
///   (Δn = 0.048), λ0 = 0.72 µm, NA 0.7, grid 64×256×256 at dz 0.5 µm, dx = dy = 0.15 µm;
/// * `weak-bead` — 3 µm bead, Δn 0.01, same optics, 32×128×128;
/// * `weak-bead-6um` — 6 µm bead, Δn 0.005, 48×160×160;
/// * `cell` — ellipsoidal cell (18×14×8 µm) with nucleus and 40 granules in n0 = 1.337,
///   48×192×192;
/// * `tissue` — band-limited texture (RMS Δn 0.004, 1.5 µm correlation) with 12 axon-like
///   tubes in n0 = 1.40, 48×192×192.
pub fn named_scene_scaled(name: &str, scale: f64) -> Result<Scene> {
    if !(scale.is_finite() && scale > 0.0 && scale <= 4.0) {
        return Err(SimError::invalid("scale", scale, "must be in (0, 4]"));
    }
    let sz = |n: usize| qobm_core::fft::next_smooth(((n as f64 * scale).round() as usize).max(4));
    let bead_optics = Optics::new(0.72, 1.533, 0.7)?;
    let (d_xy, dz) = (0.15, 0.5);
    let g = |nz: usize, nxy: usize| Grid::new([sz(nz), sz(nxy), sz(nxy)], [dz, d_xy, d_xy]);
    Ok(match name {
        "seed-bead" => {
            let grid = g(64, 256)?;
            Scene {
                name: name.into(),
                dn: phantom::sphere(&grid, center_of(&grid), 5.0, 1.581 - 1.533),
                optics: bead_optics,
                description:
                    "10 um polystyrene bead (n 1.581) in Meltmount (n0 1.533), seed Fig. 2".into(),
            }
        }
        "weak-bead" => {
            let grid = g(32, 128)?;
            Scene {
                name: name.into(),
                dn: phantom::sphere(&grid, center_of(&grid), 1.5, 0.01),
                optics: bead_optics,
                description: "3 um bead, dn 0.01 (weak: first-Born regime)".into(),
            }
        }
        "weak-bead-6um" => {
            let grid = g(48, 160)?;
            Scene {
                name: name.into(),
                dn: phantom::sphere(&grid, center_of(&grid), 3.0, 0.005),
                optics: bead_optics,
                description: "6 um bead, dn 0.005 (weak: first-Born regime)".into(),
            }
        }
        "cell" => {
            let grid = g(48, 192)?;
            Scene {
                name: name.into(),
                dn: phantom::cell(&grid, &phantom::CellParams::default()),
                optics: Optics::new(0.72, 1.337, 0.7)?,
                description: "ellipsoidal cell with nucleus and granules in medium (n0 1.337)"
                    .into(),
            }
        }
        "tissue" => {
            let grid = g(48, 192)?;
            Scene {
                name: name.into(),
                dn: phantom::tissue(&grid, &phantom::TissueParams::default()),
                optics: Optics::new(0.72, 1.40, 0.7)?,
                description: "band-limited tissue texture with axon-like tubes (n0 1.40)".into(),
            }
        }
        _ => {
            return Err(SimError::UnknownScene {
                name: name.into(),
                known: SCENES.join(", "),
            })
        }
    })
}

/// A scene from a Δn TIFF (32-bit; voxel size from the file's ImageJ metadata, µm).
pub fn scene_from_tiff(path: &Path, optics: Optics) -> Result<Scene> {
    let dn = tiff::read_volume(path)?;
    if let Some(bad) = dn.view().iter().find(|v| !v.is_finite()) {
        return Err(SimError::invalid(
            "dn",
            bad,
            format!("{}: Δn must be finite", path.display()),
        ));
    }
    Ok(Scene {
        name: path.display().to_string(),
        description: format!("dn volume from {}", path.display()),
        dn,
        optics,
    })
}

/// The largest phase delay max over (x, y) of |k0 ∫ Δn dz| (rad) — the criterion of
/// [`Model::Auto`].
pub fn max_phase_delay_rad(dn: &Volume<f32>, optics: &Optics) -> f64 {
    let dz = dn.grid().voxel_um()[0];
    let proj = dn.view().mapv(|x| x as f64).sum_axis(Axis(0));
    proj.iter()
        .fold(0.0f64, |m, &p| m.max((optics.k0() * p * dz).abs()))
}

/// Options of [`simulate`].
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Forward model.
    pub model: Model,
    /// Phase-delay threshold of [`Model::Auto`] (rad).
    pub auto_threshold_rad: f64,
    /// S(u) of the LED at azimuth 0 (others are rotations); `None` = the default lobe.
    pub source: Option<Source>,
    /// Default lobe: centre off-axis in units of NA (default [`DEFAULT_LOBE`]).
    pub lobe_centre_frac: f64,
    /// Default lobe: Gaussian width in units of NA (default [`DEFAULT_LOBE`]).
    pub lobe_width_frac: f64,
    /// LED azimuths (degrees), named a, b, c, ... in order.
    pub azimuths_deg: Vec<f64>,
    /// Multi-slice source-grid stride (≥ 1; weights are binned so totals are preserved).
    pub stride: usize,
    /// Multi-slice sub-slices per voxel slab.
    pub substeps: usize,
    /// Multi-slice wide-angle (obliquity-corrected) phase screens (default true).
    pub wide_angle: bool,
    /// Camera parameters (used when `camera_on`).
    pub camera: Camera,
    /// Render through the camera (16-bit ADU with noise); false writes noiseless 32-bit
    /// I/I0 stacks.
    pub camera_on: bool,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            model: Model::Auto,
            auto_threshold_rad: 0.5,
            source: None,
            lobe_centre_frac: DEFAULT_LOBE.centre_frac,
            lobe_width_frac: DEFAULT_LOBE.width_frac,
            azimuths_deg: vec![0.0, 90.0, 180.0, 270.0],
            stride: 3,
            substeps: 2,
            wide_angle: true,
            camera: Camera::default(),
            camera_on: true,
        }
    }
}

fn parse_f64(key: &str, v: &str) -> Result<f64> {
    v.trim()
        .parse::<f64>()
        .map_err(|_| SimError::invalid(key, v, "expected a number"))
}

fn parse_usize(key: &str, v: &str) -> Result<usize> {
    v.trim()
        .parse::<usize>()
        .map_err(|_| SimError::invalid(key, v, "expected a non-negative integer"))
}

impl SimOptions {
    /// The keys [`SimOptions::set`] accepts (for `--set key=value` and script maps).
    pub const KEYS: [&'static str; 15] = [
        "wide_angle",
        "model",
        "auto_threshold_rad",
        "lobe_centre_frac",
        "lobe_width_frac",
        "stride",
        "substeps",
        "camera",
        "photons",
        "read_noise_e",
        "gain_e_per_adu",
        "offset_adu",
        "frames",
        "seed",
        "leds",
    ];

    /// Sets one option from text: `model` (born|multislice|auto), `auto_threshold_rad`,
    /// `lobe_centre_frac`, `lobe_width_frac`, `stride`, `substeps`, `camera` (true|false),
    /// `photons` (e⁻ at background), `read_noise_e`, `gain_e_per_adu`, `offset_adu`,
    /// `frames`, `seed`, `leds` (2 or 4: 0/180 or 0/90/180/270).
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        match key {
            "model" => self.model = Model::parse(value)?,
            "auto_threshold_rad" => self.auto_threshold_rad = parse_f64(key, value)?,
            "lobe_centre_frac" => self.lobe_centre_frac = parse_f64(key, value)?,
            "lobe_width_frac" => self.lobe_width_frac = parse_f64(key, value)?,
            "stride" => self.stride = parse_usize(key, value)?,
            "substeps" => self.substeps = parse_usize(key, value)?,
            "wide_angle" => {
                self.wide_angle = match value {
                    "true" | "on" | "1" => true,
                    "false" | "off" | "0" => false,
                    _ => return Err(SimError::invalid(key, value, "true or false")),
                }
            }
            "camera" => match value {
                "true" | "on" | "1" => self.camera_on = true,
                "false" | "off" | "0" => self.camera_on = false,
                _ => return Err(SimError::invalid(key, value, "true or false")),
            },
            "photons" => self.camera.photons_bg = parse_f64(key, value)?,
            "read_noise_e" => self.camera.read_noise_e = parse_f64(key, value)?,
            "gain_e_per_adu" => self.camera.gain_e_per_adu = parse_f64(key, value)?,
            "offset_adu" => self.camera.offset_adu = parse_f64(key, value)?,
            "frames" => self.camera.frames = parse_usize(key, value)?,
            "seed" => {
                let s = value
                    .trim()
                    .parse::<u64>()
                    .map_err(|_| SimError::invalid(key, value, "expected an integer"))?;
                self.camera.seed = s;
            }
            "leds" => {
                self.azimuths_deg = match parse_usize(key, value)? {
                    2 => vec![0.0, 180.0],
                    4 => vec![0.0, 90.0, 180.0, 270.0],
                    n => return Err(SimError::invalid(key, n, "2 or 4")),
                }
            }
            _ => {
                return Err(SimError::invalid(
                    key,
                    value,
                    format!("unknown option; known: {}", Self::KEYS.join(", ")),
                ))
            }
        }
        Ok(())
    }

    fn validate(&self) -> Result<()> {
        if !(self.auto_threshold_rad.is_finite() && self.auto_threshold_rad >= 0.0) {
            return Err(SimError::invalid(
                "auto_threshold_rad",
                self.auto_threshold_rad,
                "must be finite and ≥ 0 rad",
            ));
        }
        if self.stride == 0 {
            return Err(SimError::invalid("stride", self.stride, "must be ≥ 1"));
        }
        if self.substeps == 0 {
            return Err(SimError::invalid("substeps", self.substeps, "must be ≥ 1"));
        }
        if self.azimuths_deg.is_empty() {
            return Err(SimError::invalid("leds", 0, "at least one LED"));
        }
        if self.camera_on {
            self.camera.validate()?;
        }
        Ok(())
    }
}

/// What [`simulate`] produced.
#[derive(Debug, Clone)]
pub struct SimResult {
    /// One stack per LED: ADU (integer-valued) with the camera, I/I0 without.
    pub stacks: Vec<Volume<f32>>,
    /// `(name, azimuth_deg)` per LED.
    pub leds: Vec<(String, f64)>,
    /// The model that ran (never `Auto`).
    pub model: Model,
    /// Why that model (for the log and the manifest).
    pub reason: String,
    /// The largest phase delay of the scene (rad).
    pub max_phase_rad: f64,
    /// S(u) of the LED at azimuth 0.
    pub source: Source,
    /// Where the source came from.
    pub source_note: String,
    /// The camera used, if any.
    pub camera: Option<Camera>,
    /// Pixels clamped to the 16-bit range, per LED.
    pub exposure: Vec<ExposureStats>,
    /// The ground truth Δn.
    pub truth: Volume<f32>,
    /// The optics.
    pub optics: Optics,
    /// Key/value facts for the manifest's `[extra]` (model, reason, stride, ...).
    pub extra: BTreeMap<String, String>,
}

/// A tilted Gaussian lobe centred at `centre_frac·NA` toward azimuth 0, width
/// `width_frac·NA`, truncated to the detection pupil |u| ≤ NA/λ0
/// ([`Source::lobe_in_pupil`]; the default shape is [`qobm_optics::DEFAULT_LOBE`]).
pub fn default_source(
    grid: &Grid,
    optics: &Optics,
    centre_frac: f64,
    width_frac: f64,
) -> Result<Source> {
    Ok(Source::lobe_in_pupil(
        grid,
        optics,
        LobeShape {
            centre_frac,
            width_frac,
        },
    )?)
}

/// Runs the forward model for every LED of `opts` (see the module docs).
pub fn simulate(scene: &Scene, opts: &SimOptions, job: &Job) -> Result<SimResult> {
    opts.validate()?;
    let grid = *scene.dn.grid();
    let optics = scene.optics;
    let (source, source_note) = match &opts.source {
        Some(s) => (s.resampled(&grid)?, "given by the caller".to_string()),
        None => (
            default_source(&grid, &optics, opts.lobe_centre_frac, opts.lobe_width_frac)?,
            format!(
                "default: tilted Gaussian lobe from qobm_optics (not a Monte Carlo tissue source; pass source= for that), centre {}*NA, width {}*NA, truncated to the pupil",
                opts.lobe_centre_frac, opts.lobe_width_frac
            ),
        ),
    };
    let phi = max_phase_delay_rad(&scene.dn, &optics);
    let (model, reason) = match opts.model {
        Model::Auto if phi < opts.auto_threshold_rad => (
            Model::Born,
            format!(
                "auto: max phase delay {phi:.3} rad < {:.3} rad, first-Born is accurate",
                opts.auto_threshold_rad
            ),
        ),
        Model::Auto => (
            Model::Multislice,
            format!(
                "auto: max phase delay {phi:.3} rad >= {:.3} rad, multiple scattering matters",
                opts.auto_threshold_rad
            ),
        ),
        m => (m, format!("requested (max phase delay {phi:.3} rad)")),
    };
    tracing::info!(scene = %scene.name, model = model.name(), "{reason}");
    let sources: Vec<Source> = opts
        .azimuths_deg
        .iter()
        .map(|&a| source.rotated(a))
        .collect();
    let mut extra = BTreeMap::new();
    let camera = if opts.camera_on {
        Some(opts.camera.clone())
    } else {
        None
    };
    let intens: Vec<ndarray::Array3<f32>> = match model {
        Model::Born => {
            let mut v = Vec::new();
            for s in &sources {
                job.check()?;
                v.push(born::born_stack(scene.dn.view(), &grid, &optics, s, job)?);
            }
            v
        }
        _ => {
            let w: Vec<_> = sources.iter().map(|s| s.weights()).collect();
            let pts = bin_source_points(&w, &grid, &optics, opts.stride)?;
            extra.insert("source_points".into(), pts.points.len().to_string());
            let ms = MultisliceOptions {
                wide_angle: opts.wide_angle,
                substeps: opts.substeps,
                pupil: true,
            };
            let out = multislice(scene.dn.view(), &grid, &optics, &pts, &ms, job)?;
            let mut v = Vec::new();
            for (mut st, i0) in out.stacks.into_iter().zip(out.i0) {
                if i0.is_nan() || i0 <= 0.0 {
                    return Err(SimError::invalid(
                        "source",
                        i0,
                        "no source weight inside the pupil (I0 = 0)",
                    ));
                }
                st.mapv_inplace(|x| (x as f64 / i0) as f32);
                v.push(st);
            }
            v
        }
    };
    let mut stacks = Vec::new();
    let mut exposure = Vec::new();
    for (l, st) in intens.into_iter().enumerate() {
        job.check()?;
        let st = match &camera {
            Some(cam) => {
                let clamped = st.mapv(|x| x.max(0.0));
                let (adu, stats) = expose(clamped.view(), 1.0, cam, l as u32)?;
                exposure.push(stats);
                adu
            }
            None => st,
        };
        let mut v = Volume::new(grid, st)?;
        v.set_meta("model", model.name());
        stacks.push(v);
    }
    let leds: Vec<(String, f64)> = opts
        .azimuths_deg
        .iter()
        .enumerate()
        .map(|(i, &a)| (((b'a' + (i % 26) as u8) as char).to_string(), a))
        .collect();
    extra.insert("model".into(), model.name().into());
    extra.insert("model_reason".into(), reason.clone());
    extra.insert("max_phase_delay_rad".into(), format!("{phi:.6}"));
    extra.insert(
        "auto_threshold_rad".into(),
        opts.auto_threshold_rad.to_string(),
    );
    extra.insert("scene".into(), scene.name.clone());
    extra.insert("scene_description".into(), scene.description.clone());
    extra.insert("source".into(), source_note.clone());
    if model == Model::Multislice {
        extra.insert("stride".into(), opts.stride.to_string());
        extra.insert("substeps".into(), opts.substeps.to_string());
        extra.insert("wide_angle".into(), opts.wide_angle.to_string());
    }
    if let Some(c) = &camera {
        extra.insert("camera_photons_bg".into(), c.photons_bg.to_string());
        extra.insert("camera_read_noise_e".into(), c.read_noise_e.to_string());
        extra.insert("camera_gain_e_per_adu".into(), c.gain_e_per_adu.to_string());
        extra.insert("camera_frames".into(), c.frames.to_string());
        extra.insert("camera_seed".into(), c.seed.to_string());
        let sat: u64 = exposure.iter().map(|e| e.saturated).sum();
        extra.insert("camera_saturated_pixels".into(), sat.to_string());
    } else {
        extra.insert("stacks".into(), "noiseless I/I0, 32-bit".into());
    }
    Ok(SimResult {
        stacks,
        leds,
        model,
        reason,
        max_phase_rad: phi,
        source,
        source_note,
        camera,
        exposure,
        truth: scene.dn.clone(),
        optics,
        extra,
    })
}

/// The ground truth's file name inside the acquisition folder.
pub const TRUTH_FILE: &str = "truth_dn.tif";

/// Where [`write_acquisition`] puts the ground truth: `truth_dn.tif` inside the folder, so
/// sibling acquisitions never share (and overwrite) one truth.
pub fn truth_path(dir: &Path) -> PathBuf {
    dir.join(TRUTH_FILE)
}

/// Writes the acquisition folder `dir` (stacks, `source.tif`, then the manifest last and
/// atomically) and `truth_dn.tif` inside it ([`truth_path`]). Checks `job` between files: a cancelled or
/// failed write leaves `complete = false`.
pub fn write_acquisition(r: &SimResult, dir: &Path, job: &Job) -> Result<Acquisition> {
    let grid = *r.truth.grid();
    let mut w = AcquisitionWriter::create(dir, r.optics, grid.voxel_um())?;
    tiff::write_f32(&truth_path(dir), &r.truth)?;
    let format = if r.camera.is_some() {
        PixelFormat::U16
    } else {
        PixelFormat::F32
    };
    job.start("write acquisition", r.leds.len() as u64 + 1);
    for ((name, az), st) in r.leds.iter().zip(&r.stacks) {
        job.check()?;
        w.write_led(name, *az, st, format)?;
        job.inc(1);
    }
    job.check()?;
    r.source.write(&w.dir().join("source.tif"))?;
    w.set_source_file("source.tif")?;
    job.inc(1);
    if let Some(c) = &r.camera {
        w.set_camera_offset(c.offset_adu)?;
    }
    let ex = w.extra_mut();
    for (k, v) in &r.extra {
        ex.insert(k.clone(), v.clone().into());
    }
    ex.insert("truth".into(), TRUTH_FILE.into());
    job.check()?;
    let acq = w.finish()?;
    job.finish();
    tracing::info!(dir = %dir.display(), model = r.model.name(), "acquisition written");
    Ok(acq)
}
