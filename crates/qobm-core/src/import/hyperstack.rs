//! `hyperstack`: an ImageJ / Micro-Manager hyperstack TIFF with the LEDs as channels and
//! focus as slices (one time point), or one single-channel TIFF stack per LED.
//!
//! * Channel (or file, in the order given) k is LED `led_order[k]`; 2 or 4 LEDs.
//! * 8- and 16-bit files are imported as 16-bit stacks, values kept exactly; other sample
//!   types as 32-bit float.
//! * The pixel pitch is the calibration's, else the file's (when its ImageJ description
//!   names a length unit); the stage z step is the given one, else the file's ImageJ
//!   `spacing` (in its unit). The in-sample focal step is the stage step times the focal
//!   ratio. A value found nowhere is an error naming the field.
//! * Planes are read and written one at a time ([`StackReader::read_plane`]).

use std::path::{Path, PathBuf};

use toml::Value;

use super::{
    bad, default_azimuths, extra_with, focal_step_um, import_table, Calibration, ImportReport,
    StackSpec, Staged,
};
use crate::progress::Job;
use crate::tiff::{SampleType, StackReader, StreamKind};
use crate::{CoreError, Result};

/// How to read hyperstack sources.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HyperstackOptions {
    /// Entry k: the LED (1-based) of channel / file k (`None`: 1, 2, ...).
    pub led_order: Option<Vec<usize>>,
    /// Azimuth (degrees) of each LED, 1-based order (`None`: 0, 180, 90, 270 / 0, 180).
    pub azimuths_deg: Option<Vec<f64>>,
    /// Stage z step, µm (`None`: the file's ImageJ spacing).
    pub stage_step_um: Option<f64>,
    /// The acquisition's ID (`None`: the first file's stem).
    pub id: Option<String>,
}

/// One opened source: (reader, channel) per LED in file/channel order.
struct Sources {
    readers: Vec<StackReader>,
    /// `(reader index, channel)` per LED, in source order.
    planes: Vec<(usize, usize)>,
}

fn open(files: &[PathBuf]) -> Result<Sources> {
    let mut readers = Vec::new();
    let mut planes = Vec::new();
    for (i, f) in files.iter().enumerate() {
        let r = StackReader::open(f)?;
        let h = r.header();
        if h.frames > 1 {
            return Err(bad(
                f,
                format!(
                    "{} time points (ImageJ frames); a qOBM acquisition is one: split the file first",
                    h.frames
                ),
            ));
        }
        if files.len() > 1 && h.channels != 1 {
            return Err(bad(
                f,
                format!(
                    "{} channels; with one file per LED each file must hold one channel",
                    h.channels
                ),
            ));
        }
        for c in 0..h.channels {
            planes.push((i, c));
        }
        readers.push(r);
    }
    let first = readers[0].header();
    for r in &readers[1..] {
        if r.header().shape != first.shape {
            return Err(CoreError::ShapeMismatch {
                context: format!(
                    "hyperstack {} vs {}",
                    r.path().display(),
                    readers[0].path().display()
                ),
                expected: first.shape.to_vec(),
                got: r.header().shape.to_vec(),
            });
        }
    }
    Ok(Sources { readers, planes })
}

/// The file's `[dz, dx]` in µm where its ImageJ description says them (unit and spacing).
fn file_voxel(r: &StackReader) -> (Option<f64>, Option<f64>) {
    let h = r.header();
    let Some(ij) = &h.imagej else {
        return (None, None);
    };
    let has_unit = ij.unit_um().is_some();
    let dz = ij.spacing.and(has_unit.then_some(h.voxel_um[0]));
    let dx = has_unit.then_some(h.voxel_um[2]);
    (dz, dx)
}

/// Imports `files` (one hyperstack, or one stack per LED) into the acquisition folder
/// `out`. Every header is read and checked before anything is written.
pub fn import(
    files: &[PathBuf],
    out: &Path,
    opts: &HyperstackOptions,
    cal: &Calibration,
    unmatched: &[String],
    job: &Job,
) -> Result<ImportReport> {
    let Some(first) = files.first() else {
        return Err(CoreError::invalid(
            "hyperstack sources",
            "none",
            "give one hyperstack TIFF or one TIFF per LED",
        ));
    };
    let mut src = open(files)?;
    let leds = src.planes.len();
    if !(leds == 2 || leds == 4) {
        return Err(bad(
            first,
            format!("{leds} LEDs (channels or files); a qOBM acquisition has 2 or 4"),
        ));
    }
    let order = opts
        .led_order
        .clone()
        .unwrap_or_else(|| (1..=leds).collect());
    super::check_led_order(&order, leds)?;
    let azimuths = opts
        .azimuths_deg
        .clone()
        .unwrap_or_else(|| default_azimuths(leds));
    if azimuths.len() != leds || azimuths.iter().any(|a| !a.is_finite()) {
        return Err(CoreError::invalid(
            "azimuths_deg",
            format!("{azimuths:?}"),
            format!("{leds} finite angles in degrees, one per LED"),
        ));
    }
    let (file_dz, file_dx) = file_voxel(&src.readers[0]);
    let dx = match (cal.dx_um, file_dx) {
        (Some(_), _) => super::need_dx(cal, first, "")?,
        (None, Some(d)) => d,
        (None, None) => {
            return Err(bad(
                first,
                "missing grid.dx_um (the pixel pitch in the sample plane): the file names no length unit; give --dx-um or [grid] dx_um in --optics FILE",
            ))
        }
    };
    let (step_um, step_from) = match (opts.stage_step_um, file_dz) {
        (Some(s), _) => (s, "given"),
        (None, Some(s)) => (s, "the file's ImageJ spacing"),
        (None, None) => {
            return Err(bad(
                first,
                "missing the stage z step: the file has no ImageJ spacing; give --z-step",
            ))
        }
    };
    let dz = focal_step_um(step_um, cal, first)?;
    let h = src.readers[0].header().clone();
    let [nz, ny, nx] = h.shape;
    let kind = match h.sample {
        SampleType::U8 | SampleType::U16 => StreamKind::U16,
        _ => StreamKind::F32,
    };
    let id = opts.id.clone().unwrap_or_else(|| {
        first
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "hyperstack".into())
    });
    let mut t = import_table("hyperstack", first, cal, unmatched);
    t.insert(
        "files".into(),
        Value::Array(
            files
                .iter()
                .map(|f| f.display().to_string().into())
                .collect(),
        ),
    );
    t.insert("sample_type".into(), h.sample.name().into());
    t.insert(
        "led_order".into(),
        Value::Array(order.iter().map(|&l| (l as i64).into()).collect()),
    );
    t.insert("stage_step_um".into(), step_um.into());
    t.insert("stage_step_from".into(), step_from.into());
    t.insert("focal_step_um".into(), dz.into());
    let names: Vec<(String, f64)> = (0..leds)
        .map(|i| ((i + 1).to_string(), azimuths[i]))
        .collect();
    let mut staged = Staged::create(
        out,
        cal,
        &names,
        StackSpec {
            voxel_um: [dz, dx, dx],
            page: [ny, nx],
            kind,
            planes: nz,
        },
        extra_with(t),
    )?;
    job.start("importing hyperstack planes", (nz * leds) as u64);
    for z in 0..nz {
        for (k, &(ri, c)) in src.planes.iter().enumerate() {
            job.check()?;
            let r = &mut src.readers[ri];
            let led = order[k] - 1;
            match kind {
                StreamKind::U16 => staged.push_u16(led, &r.read_plane::<u16>(c, z)?)?,
                _ => staged.push_f32(led, &r.read_plane::<f32>(c, z)?)?,
            }
            job.inc(1);
        }
    }
    job.finish();
    Ok(ImportReport {
        acquisitions: vec![staged.finish(&id)?],
        unmatched: unmatched.to_vec(),
    })
}
