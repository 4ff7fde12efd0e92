//! `qobm import FORMAT SRC --out ACQ_DIR [optics flags | --optics FILE]`: the formats labs
//! already have, turned into qobm acquisition folders (`qobm_core::import`).
//!
//! * `labview-bin SRC_DIR`: one headerless 16-bit `.bin` file per frame (see
//!   `qobm_core::import::labview`). One ID → `ACQ_DIR` is the acquisition folder; several
//!   IDs → one folder per ID inside `ACQ_DIR`.
//! * `hyperstack FILE | FILE... | DIR`: an ImageJ / Micro-Manager hyperstack (LEDs as
//!   channels, focus as slices), or one TIFF per LED (several files, or every `.tif` in DIR
//!   in name order).
//!
//! Optics the files do not carry come from flags, else from `--optics FILE`:
//!
//! ```toml
//! [optics]
//! wavelength_um = 0.72   # vacuum
//! n0 = 1.40              # sample background index
//! na = 0.7               # detection NA
//! n_immersion = 1.0      # objective immersion (1 = dry, the default): the focal shift
//! [grid]
//! dx_um = 0.108          # pixel pitch in the sample plane
//! [camera]
//! offset_adu = 100       # optional
//! ```
//!
//! (a rig file's `[optics]` table has the same fields). The stage z step becomes the
//! in-sample focal step through the least-squares focal shift of `qobm_optics::focal_shift`
//! (`n_immersion` → `n0` at the NA); ratio and model are recorded in the manifest.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use qobm_core::import::{
    self, hyperstack, labview, Calibration, FocalCorrection, ImportReport, OpticsFile,
};
use qobm_core::Optics;

/// Arguments of `qobm import`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The source format.
    #[command(subcommand)]
    pub format: Format,
}

/// The formats `qobm import` reads.
#[derive(clap::Subcommand, Debug)]
pub enum Format {
    /// A folder of headerless 16-bit .bin frames (the seed authors' LabVIEW rig)
    #[command(name = "labview-bin")]
    LabviewBin(LabviewArgs),
    /// An ImageJ/Micro-Manager hyperstack TIFF (LEDs as channels, focus as slices), or one
    /// TIFF per LED
    Hyperstack(HyperstackArgs),
}

/// `qobm import labview-bin`.
#[derive(clap::Args, Debug)]
pub struct LabviewArgs {
    /// The folder holding the .bin frames (and optional <ID>_angles.txt).
    pub src: PathBuf,
    /// Frame width (columns), pixels.
    #[arg(long, default_value_t = 2048)]
    pub width: usize,
    /// Frame height (rows), pixels.
    #[arg(long, default_value_t = 2048)]
    pub height: usize,
    /// Samples are little-endian (default: big-endian, LabVIEW's).
    #[arg(long)]
    pub little_endian: bool,
    /// Unit of the Z in the file names: um, nm, mm, or the µm per stage unit (e.g. 0.1).
    #[arg(long, default_value = "um", value_name = "UNIT")]
    pub z_unit: ZUnit,
    /// LED of each of the four consecutive frames of a focus position, e.g. 2,1,4,3.
    #[arg(long, default_value = "1,2,3,4", value_name = "ORDER")]
    pub led_order: String,
    /// Optics and output.
    #[command(flatten)]
    pub common: Common,
}

/// `qobm import hyperstack`.
#[derive(clap::Args, Debug)]
pub struct HyperstackArgs {
    /// One hyperstack TIFF, one TIFF per LED, or a folder of one TIFF per LED.
    #[arg(required = true)]
    pub src: Vec<PathBuf>,
    /// Stage z step, µm (default: the file's ImageJ spacing).
    #[arg(long, value_name = "UM")]
    pub z_step: Option<f64>,
    /// LED azimuths in degrees, one per LED (default 0,180,90,270 or 0,180).
    #[arg(long, value_name = "DEG,...", value_delimiter = ',')]
    pub azimuths: Option<Vec<f64>>,
    /// LED of each channel (or file), e.g. 2,1,4,3 (default: in order).
    #[arg(long, value_name = "ORDER")]
    pub led_order: Option<String>,
    /// Optics and output.
    #[command(flatten)]
    pub common: Common,
}

/// Flags every format shares.
#[derive(clap::Args, Debug)]
pub struct Common {
    /// The acquisition folder to write (labview-bin with several IDs: their parent).
    #[arg(long, value_name = "ACQ_DIR")]
    pub out: PathBuf,
    /// A TOML with [optics] wavelength_um, n0, na, n_immersion, [grid] dx_um, [camera]
    /// offset_adu (flags override it).
    #[arg(long, value_name = "FILE")]
    pub optics: Option<PathBuf>,
    /// Vacuum wavelength, µm.
    #[arg(long, value_name = "UM")]
    pub wavelength_um: Option<f64>,
    /// Background index of the sample.
    #[arg(long)]
    pub n0: Option<f64>,
    /// Detection NA.
    #[arg(long)]
    pub na: Option<f64>,
    /// Immersion index of the objective (default 1, dry): sets the focal shift.
    #[arg(long)]
    pub n_immersion: Option<f64>,
    /// Pixel pitch in the sample plane, µm.
    #[arg(long, value_name = "UM")]
    pub dx_um: Option<f64>,
    /// Camera offset (ADU), recorded as [camera] offset_adu.
    #[arg(long, value_name = "ADU")]
    pub camera_offset_adu: Option<f64>,
}

/// The unit of stage Z in labview-bin names.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ZUnit {
    /// Micrometres.
    Um,
    /// Nanometres.
    Nm,
    /// Millimetres.
    Mm,
    /// Stage steps of this many µm.
    Steps(f64),
}

impl ZUnit {
    fn um_per_unit(self) -> f64 {
        match self {
            ZUnit::Um => 1.0,
            ZUnit::Nm => 1e-3,
            ZUnit::Mm => 1e3,
            ZUnit::Steps(s) => s,
        }
    }

    fn name(self) -> String {
        match self {
            ZUnit::Um => "um".into(),
            ZUnit::Nm => "nm".into(),
            ZUnit::Mm => "mm".into(),
            ZUnit::Steps(s) => format!("steps of {s} um"),
        }
    }
}

impl std::str::FromStr for ZUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<ZUnit, String> {
        match s {
            "um" | "µm" | "micron" => Ok(ZUnit::Um),
            "nm" => Ok(ZUnit::Nm),
            "mm" => Ok(ZUnit::Mm),
            _ => match s.parse::<f64>() {
                Ok(v) if v.is_finite() && v > 0.0 => Ok(ZUnit::Steps(v)),
                _ => Err(format!(
                    "{s:?}: expected um, nm, mm or the µm per stage unit (a number > 0)"
                )),
            },
        }
    }
}

/// Flags over the optics file; names every required field found in neither.
fn calibration(c: &Common, need_dx: bool) -> anyhow::Result<Calibration> {
    let file = match &c.optics {
        Some(p) => {
            OpticsFile::read(p).context("the --optics file")?
        }
        None => OpticsFile::default(),
    };
    let wl = c.wavelength_um.or(file.wavelength_um);
    let n0 = c.n0.or(file.n0);
    let na = c.na.or(file.na);
    let dx = c.dx_um.or(file.dx_um);
    let mut missing = Vec::new();
    for (v, field, flag) in [
        (wl, "optics.wavelength_um", "--wavelength-um"),
        (n0, "optics.n0", "--n0"),
        (na, "optics.na", "--na"),
        (dx.or((!need_dx).then_some(1.0)), "grid.dx_um", "--dx-um"),
    ] {
        if v.is_none() {
            missing.push(format!("{field} ({flag})"));
        }
    }
    let (Some(wl), Some(n0), Some(na), true) = (wl, n0, na, missing.is_empty()) else {
        bail!(
            "missing {}: the source files do not carry them; give the flags or put them in --optics FILE ([optics] wavelength_um, n0, na, n_immersion; [grid] dx_um)",
            missing.join(", ")
        );
    };
    let optics = Optics::new(wl, n0, na).context("optics")?;
    let n_imm = c.n_immersion.or(file.n_immersion).unwrap_or(1.0);
    let f = qobm_optics::focal_shift(1.0, n_imm, n0, na).context("the focal-shift correction")?;
    Ok(Calibration {
        optics,
        dx_um: dx,
        focal: FocalCorrection {
            ratio: f.least_squares_um,
            model: format!(
                "least-squares focal shift (qobm_optics::focal_shift), n_immersion {n_imm} -> n0 {n0} at NA {na}"
            ),
        },
        camera_offset_adu: c.camera_offset_adu.or(file.offset_adu),
    })
}

/// Runs `qobm import`.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let (report, out) = match args.format {
        Format::LabviewBin(a) => {
            let cal = calibration(&a.common, true)?;
            let opts = labview::LabviewOptions {
                width: a.width,
                height: a.height,
                byte_order: if a.little_endian {
                    labview::ByteOrder::Little
                } else {
                    labview::ByteOrder::Big
                },
                led_order: import::parse_led_order(&a.led_order)?,
                z_um_per_unit: a.z_unit.um_per_unit(),
                z_unit: a.z_unit.name(),
            };
            let r = labview::import(&a.src, &a.common.out, &opts, &cal, &g.job)
                .with_context(|| format!("importing {}", a.src.display()))?;
            (r, a.common.out)
        }
        Format::Hyperstack(a) => {
            let cal = calibration(&a.common, false)?;
            let (files, unmatched) = hyperstack_files(&a.src)?;
            let opts = hyperstack::HyperstackOptions {
                led_order: match &a.led_order {
                    Some(o) => Some(import::parse_led_order(o)?),
                    None => None,
                },
                azimuths_deg: a.azimuths.clone(),
                stage_step_um: a.z_step,
                id: None,
            };
            let r = hyperstack::import(&files, &a.common.out, &opts, &cal, &unmatched, &g.job)
                .with_context(|| format!("importing {}", files[0].display()))?;
            (r, a.common.out)
        }
    };
    summarise(&report, &out, g.quiet);
    Ok(())
}

/// The TIFF files of a hyperstack import, and the entries of a source folder that are not
/// TIFF files.
fn hyperstack_files(src: &[PathBuf]) -> anyhow::Result<(Vec<PathBuf>, Vec<String>)> {
    if src.len() != 1 || !src[0].is_dir() {
        return Ok((src.to_vec(), Vec::new()));
    }
    let dir = &src[0];
    let mut files = Vec::new();
    let mut unmatched = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let p = e?.path();
        let name = p.file_name().unwrap_or_default().to_string_lossy().into_owned();
        let tif = name.ends_with(".tif") || name.ends_with(".tiff");
        if tif && p.is_file() {
            files.push(p);
        } else {
            unmatched.push(name);
        }
    }
    files.sort();
    unmatched.sort();
    if files.is_empty() {
        bail!("{}: no .tif or .tiff file in the folder", dir.display());
    }
    if !unmatched.is_empty() {
        tracing::warn!(
            "{}: not TIFF files, not imported (recorded in the manifest): {}",
            dir.display(),
            unmatched.join(", ")
        );
    }
    Ok((files, unmatched))
}

/// One line per acquisition written (stdout); the unmatched entries as a warning (stderr,
/// also with `-q`).
fn summarise(r: &ImportReport, out: &Path, quiet: bool) {
    for a in r.acquisitions.iter().filter(|_| !quiet) {
        let acq = &a.acquisition;
        println!(
            "{}: ID {}, {} LEDs × {} planes, voxel [dz, dy, dx] = {:?} µm",
            acq.dir.display(),
            a.id,
            acq.leds.len(),
            a.planes,
            acq.voxel_um
        );
    }
    if !r.unmatched.is_empty() {
        eprintln!(
            "warning: {} entr{} in the source matched no pattern and were not imported (listed in {}'s manifest): {}",
            r.unmatched.len(),
            if r.unmatched.len() == 1 { "y" } else { "ies" },
            out.display(),
            r.unmatched.join(", ")
        );
    }
}
