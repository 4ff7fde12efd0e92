//! `labview-bin`: the raw format of the seed authors' rig — one headerless file of 16-bit
//! samples per frame.
//!
//! * **Names** (`<ID>` may contain `_`; `<N>` is the frame counter; `<x>`, `<y>`, `<z>` are
//!   stage positions, signed decimals, `<z>` in the stage's z unit):
//!   - `<ID>_<N>__X<x>_Y<y>__Z<z>_<q>_<yy-mm-dd_HH-MM-SS>.bin`
//!   - `<ID>_<N>__X<x>_Y<y>__Z<z>_<yy-mm-dd_HH-MM-SS>.bin`
//!   - `<ID>_<N>__X<x>_Y<y>_Z<z>_time<t>.bin`
//!
//!   plus an optional `<ID>_angles.txt`. Every other entry is reported as unmatched.
//! * **Pixels**: width × height samples (2048 × 2048 by default), big-endian by default,
//!   stored column-major — MATLAB's `fread(fid, [height, width], 'uint16')` order, so sample
//!   `i` of the file is row `i % height`, column `i / height`. A file of any other size is
//!   an error naming it.
//! * **Order**: the frames of one ID sorted by time, then by N (two frames with the same
//!   time and N are duplicates, an error); each run of four consecutive
//!   frames is one focus position, the k-th frame belonging to LED `led_order[k]` (default
//!   1, 2, 3, 4; pairs 1–2 and 3–4 opposed). The four frames must share one Z; successive
//!   positions must step by one constant Z.
//! * **Z** is converted to µm with `z_um_per_unit`, then to the in-sample focal step with the
//!   [`FocalCorrection`](super::FocalCorrection) ratio; both are recorded in the manifest.
//! * **Azimuths**: `<ID>_angles.txt` holds numbers (whitespace, comma or semicolon
//!   separated; `#` starts a comment): two — the azimuths (degrees) of LEDs 1 and 3, LEDs 2
//!   and 4 being opposite — or four, one per LED. Without it: 0°, 180°, 90°, 270°.
//!
//! ```
//! use qobm_core::import::labview::{parse_name, Stamp};
//! let f = parse_name("cellA_12__X-10.5_Y3__Z105.25_7_24-03-01_14-05-09.bin").unwrap();
//! assert_eq!((f.id.as_str(), f.n, f.x, f.y, f.z), ("cellA", 12, -10.5, 3.0, 105.25));
//! assert_eq!(f.q.as_deref(), Some("7"));
//! assert_eq!(f.time, Stamp::Clock("24-03-01_14-05-09".into()));
//! let g = parse_name("cellA_13__X0_Y0_Z-2_time12.5.bin").unwrap();
//! assert_eq!((g.z, g.time), (-2.0, Stamp::Seconds(12.5)));
//! assert!(parse_name("notes.txt").is_none());
//! ```

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use toml::Value;

use super::{
    bad, default_azimuths, extra_with, focal_step_um, import_table, io, need_dx, out_dir,
    Calibration, ImportReport, StackSpec, Staged,
};
use crate::progress::Job;
use crate::tiff::StreamKind;
use crate::{CoreError, Result};

/// Byte order of the samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ByteOrder {
    /// Most significant byte first (LabVIEW's default).
    Big,
    /// Least significant byte first.
    Little,
}

/// How to read a `labview-bin` folder.
#[derive(Debug, Clone, PartialEq)]
pub struct LabviewOptions {
    /// Frame width (columns), pixels.
    pub width: usize,
    /// Frame height (rows), pixels.
    pub height: usize,
    /// Byte order of the samples.
    pub byte_order: ByteOrder,
    /// Entry k: the LED (1-based) of the k-th frame of each focus position.
    pub led_order: Vec<usize>,
    /// µm per stage z unit.
    pub z_um_per_unit: f64,
    /// The z unit's name, as recorded (e.g. `um`, `nm`, `steps of 0.1 µm`).
    pub z_unit: String,
}

impl Default for LabviewOptions {
    /// 2048 × 2048, big-endian, LEDs 1–4 in frame order, z in µm.
    fn default() -> Self {
        LabviewOptions {
            width: 2048,
            height: 2048,
            byte_order: ByteOrder::Big,
            led_order: vec![1, 2, 3, 4],
            z_um_per_unit: 1.0,
            z_unit: "um".into(),
        }
    }
}

/// A frame's time stamp, from its name.
#[derive(Debug, Clone, PartialEq)]
pub enum Stamp {
    /// `yy-mm-dd_HH-MM-SS` (sorts as text).
    Clock(String),
    /// `time<t>`, seconds.
    Seconds(f64),
}

/// What a frame's file name says.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameName {
    /// The acquisition ID.
    pub id: String,
    /// The frame counter.
    pub n: u64,
    /// Stage x, y (the rig's units) and z (the stage's z unit).
    pub x: f64,
    /// Stage y.
    pub y: f64,
    /// Stage z.
    pub z: f64,
    /// The `<q>` field of the first pattern, if present.
    pub q: Option<String>,
    /// When the frame was taken.
    pub time: Stamp,
}

fn number(s: &str) -> Option<f64> {
    let ok = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_digit() || matches!(c, '-' | '+' | '.' | 'e' | 'E'));
    let v: f64 = if ok { s.parse().ok()? } else { return None };
    v.is_finite().then_some(v)
}

fn is_clock(s: &str) -> bool {
    let b = s.as_bytes();
    b.len() == 17
        && b.iter().enumerate().all(|(i, &c)| match i {
            2 | 5 | 11 | 14 => c == b'-',
            8 => c == b'_',
            _ => c.is_ascii_digit(),
        })
}

/// Parses a frame's file name by the three patterns (module docs); `None` if it matches
/// none.
pub fn parse_name(name: &str) -> Option<FrameName> {
    let stem = name.strip_suffix(".bin")?;
    let i = stem.rfind("__X")?;
    let (head, rest) = (&stem[..i], &stem[i + 3..]);
    let j = head.rfind('_')?;
    let (id, n) = (&head[..j], &head[j + 1..]);
    if id.is_empty() || n.is_empty() || !n.bytes().all(|c| c.is_ascii_digit()) {
        return None;
    }
    let n: u64 = n.parse().ok()?;
    let k = rest.find("_Y")?;
    let x = number(&rest[..k])?;
    let rest = &rest[k + 2..];
    let (y, tail, double) = match rest.find("__Z") {
        Some(p) => (&rest[..p], &rest[p + 3..], true),
        None => {
            let p = rest.find("_Z")?;
            (&rest[..p], &rest[p + 2..], false)
        }
    };
    let y = number(y)?;
    let (z, q, time) = if double {
        let cut = tail.len().checked_sub(18)?;
        let (before, clock) = (&tail[..cut], &tail[cut..]);
        let clock = clock.strip_prefix('_')?;
        if !is_clock(clock) {
            return None;
        }
        let (z, q) = match before.split_once('_') {
            Some((z, q)) if !q.is_empty() && !q.contains('_') => (z, Some(q.to_string())),
            Some(_) => return None,
            None => (before, None),
        };
        (number(z)?, q, Stamp::Clock(clock.to_string()))
    } else {
        let p = tail.find("_time")?;
        (
            number(&tail[..p])?,
            None,
            Stamp::Seconds(number(&tail[p + 5..])?),
        )
    };
    Some(FrameName {
        id: id.to_string(),
        n,
        x,
        y,
        z,
        q,
        time,
    })
}

/// One ID's frames (sorted) and its angles file.
#[derive(Debug, Default)]
struct Group {
    frames: Vec<(FrameName, PathBuf)>,
    angles: Option<PathBuf>,
}

/// A source folder sorted into IDs and unmatched entries.
#[derive(Debug)]
struct Scan {
    groups: BTreeMap<String, Group>,
    unmatched: Vec<String>,
}

fn scan(src: &Path) -> Result<Scan> {
    let mut names = Vec::new();
    for e in std::fs::read_dir(src).map_err(io(src))? {
        let e = e.map_err(io(src))?;
        names.push((e.file_name().to_string_lossy().into_owned(), e.path()));
    }
    names.sort();
    let mut groups: BTreeMap<String, Group> = BTreeMap::new();
    let mut angles = Vec::new();
    let mut unmatched = Vec::new();
    for (name, path) in names {
        if !path.is_file() {
            unmatched.push(format!("{name}/"));
        } else if let Some(f) = parse_name(&name) {
            groups
                .entry(f.id.clone())
                .or_default()
                .frames
                .push((f, path));
        } else if let Some(id) = name.strip_suffix("_angles.txt") {
            angles.push((id.to_string(), name, path));
        } else {
            unmatched.push(name);
        }
    }
    for (id, name, path) in angles {
        match groups.get_mut(&id) {
            Some(g) => g.angles = Some(path),
            None => unmatched.push(name),
        }
    }
    unmatched.sort();
    Ok(Scan { groups, unmatched })
}

/// LED azimuths from `<ID>_angles.txt` (module docs).
fn read_angles(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let mut v = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for tok in line
            .split(|c: char| c.is_whitespace() || c == ',' || c == ';')
            .filter(|t| !t.is_empty())
        {
            match tok.parse::<f64>() {
                Ok(a) if a.is_finite() => v.push(a),
                _ => {
                    return Err(bad(
                        path,
                        format!("line {}: {tok:?} is not an angle in degrees", i + 1),
                    ))
                }
            }
        }
    }
    match v.len() {
        2 => Ok(vec![v[0], v[0] + 180.0, v[1], v[1] + 180.0]),
        4 => Ok(v),
        n => Err(bad(
            path,
            format!(
                "{n} angles; expected 2 (LEDs 1 and 3, their pairs opposite) or 4 (one per LED)"
            ),
        )),
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Sorts one ID's frames and checks them: one time kind, no duplicate N, four frames per
/// focus position at one Z, one constant Z step. Returns the focus positions' Z and the
/// stage step (z units).
fn check_group(id: &str, g: &mut Group, leds: usize) -> Result<(Vec<f64>, f64)> {
    let frames = &mut g.frames;
    if let Some(w) = frames
        .windows(2)
        .find(|w| std::mem::discriminant(&w[0].0.time) != std::mem::discriminant(&w[1].0.time))
    {
        return Err(bad(
            &w[1].1,
            format!(
                "ID {id}: mixes `time<t>` names and clock-stamped names (e.g. {}); their order is unknown",
                file_name(&w[0].1)
            ),
        ));
    }
    frames.sort_by(|(a, _), (b, _)| {
        let t = match (&a.time, &b.time) {
            (Stamp::Clock(x), Stamp::Clock(y)) => x.cmp(y),
            (Stamp::Seconds(x), Stamp::Seconds(y)) => x.total_cmp(y),
            _ => std::cmp::Ordering::Equal,
        };
        t.then(a.n.cmp(&b.n))
    });
    // sorted: a duplicate (same time and N, so no order between them) sits next to its twin
    if let Some(w) = frames
        .windows(2)
        .find(|w| w[0].0.time == w[1].0.time && w[0].0.n == w[1].0.n)
    {
        return Err(bad(
            &w[1].1,
            format!(
                "duplicate frame: ID {id} frame number {} at the same time as {}",
                w[1].0.n,
                file_name(&w[0].1)
            ),
        ));
    }
    let mut zs = Vec::with_capacity(frames.len() / leds + 1);
    for (k, chunk) in frames.chunks(leds).enumerate() {
        let z0 = chunk[0].0.z;
        if let Some((f, p)) = chunk.iter().find(|(f, _)| f.z != z0) {
            return Err(bad(
                p,
                format!(
                    "missing LED at a focus position: focus position {k} (Z = {z0}, from {}) has {} frame(s) before Z changes to {}; {leds} consecutive frames per position expected",
                    file_name(&chunk[0].1),
                    chunk.iter().position(|(g, _)| g.z != z0).unwrap_or(0),
                    f.z
                ),
            ));
        }
        if chunk.len() < leds {
            return Err(bad(
                &chunk[chunk.len() - 1].1,
                format!(
                    "missing LED at a focus position: the last focus position (Z = {z0}) has {} of {leds} frames",
                    chunk.len()
                ),
            ));
        }
        zs.push(z0);
    }
    if zs.len() < 2 {
        return Err(bad(
            &frames[0].1,
            format!("ID {id}: one focus position only: no Z step to make a stack from"),
        ));
    }
    let step = zs[1] - zs[0];
    let tol = 1e-3 * step.abs();
    for k in 1..zs.len() {
        let s = zs[k] - zs[k - 1];
        if s == 0.0 || (s - step).abs() > tol {
            let what = if s == 0.0 {
                "duplicate focus position".to_string()
            } else {
                "inconsistent Z step".to_string()
            };
            return Err(bad(
                &frames[k * leds].1,
                format!(
                    "{what}: ID {id} focus position {k} is at Z = {} after Z = {} (step {s}; the first step was {step})",
                    zs[k],
                    zs[k - 1]
                ),
            ));
        }
    }
    Ok((zs, step))
}

/// A frame file must hold exactly width × height 16-bit samples; returns that length.
fn check_size(path: &Path, len: u64, opts: &LabviewOptions) -> Result<u64> {
    let want = (opts.width * opts.height * 2) as u64;
    if len == want {
        return Ok(want);
    }
    Err(bad(
        path,
        format!(
            "{} frame: {len} bytes, expected {want} ({} × {} 16-bit samples; see --width/--height)",
            if len < want { "truncated" } else { "odd-size" },
            opts.width,
            opts.height
        ),
    ))
}

/// Reads one frame into `page` (row-major `[height, width]`), reusing `buf`.
fn read_frame(
    path: &Path,
    opts: &LabviewOptions,
    buf: &mut Vec<u8>,
    page: &mut [u16],
) -> Result<()> {
    let (w, h) = (opts.width, opts.height);
    let mut f = File::open(path).map_err(io(path))?;
    let want = check_size(path, f.metadata().map_err(io(path))?.len(), opts)?;
    buf.resize(want as usize, 0);
    f.read_exact(buf).map_err(|e| {
        bad(
            path,
            format!("truncated frame while reading ({e}): the file shrank"),
        )
    })?;
    for c in 0..w {
        for r in 0..h {
            let i = 2 * (c * h + r);
            let b = [buf[i], buf[i + 1]];
            page[r * w + c] = match opts.byte_order {
                ByteOrder::Big => u16::from_be_bytes(b),
                ByteOrder::Little => u16::from_le_bytes(b),
            };
        }
    }
    Ok(())
}

/// Imports every ID in `src` (a folder): into `out` when it holds one ID, else into
/// `out/<ID>` each. The order of work: every ID is checked (names, sizes, Z steps) before
/// anything is written; then frames are streamed one at a time. Unmatched entries are
/// logged as a warning and recorded in every manifest.
pub fn import(
    src: &Path,
    out: &Path,
    opts: &LabviewOptions,
    cal: &Calibration,
    job: &Job,
) -> Result<ImportReport> {
    let leds = opts.led_order.len();
    super::check_led_order(&opts.led_order, 4)?;
    if opts.width == 0 || opts.height == 0 {
        return Err(CoreError::invalid(
            "frame size",
            format!("{} × {}", opts.width, opts.height),
            "width and height must be > 0",
        ));
    }
    if !(opts.z_um_per_unit.is_finite() && opts.z_um_per_unit > 0.0) {
        return Err(CoreError::invalid(
            "z unit",
            opts.z_um_per_unit,
            "µm per stage unit must be finite and > 0",
        ));
    }
    let dx = need_dx(cal, src, "labview .bin files carry no pixel size")?;
    let Scan {
        mut groups,
        unmatched,
    } = scan(src)?;
    if !unmatched.is_empty() {
        tracing::warn!(
            "{}: {} entr{} matching no labview-bin pattern (recorded in the manifest, not imported): {}",
            src.display(),
            unmatched.len(),
            if unmatched.len() == 1 { "y" } else { "ies" },
            unmatched.join(", ")
        );
    }
    if groups.is_empty() {
        return Err(bad(
            src,
            format!(
                "no file matches the labview-bin patterns (<ID>_<N>__X<x>_Y<y>__Z<z>[_<q>]_<yy-mm-dd_HH-MM-SS>.bin or <ID>_<N>__X<x>_Y<y>_Z<z>_time<t>.bin); found: {}",
                if unmatched.is_empty() { "nothing".to_string() } else { unmatched.join(", ") }
            ),
        ));
    }
    // check everything before writing anything
    let mut plans = Vec::new();
    for (id, g) in groups.iter_mut() {
        let (zs, step) = check_group(id, g, leds)?;
        for (_, p) in &g.frames {
            check_size(p, std::fs::metadata(p).map_err(io(p))?.len(), opts)?;
        }
        let azimuths = match &g.angles {
            Some(p) => read_angles(p)?,
            None => default_azimuths(leds),
        };
        let step_um = step * opts.z_um_per_unit;
        let dz = focal_step_um(step_um, cal, &g.frames[0].1)?;
        plans.push((id.clone(), zs, step, step_um, dz, azimuths));
    }
    let several = plans.len() > 1;
    let mut report = ImportReport {
        acquisitions: Vec::new(),
        unmatched: unmatched.clone(),
    };
    let total: u64 = groups.values().map(|g| g.frames.len() as u64).sum();
    job.start("importing labview-bin frames", total);
    let mut buf = Vec::new();
    let mut page = vec![0u16; opts.width * opts.height];
    for (id, zs, step, step_um, dz, azimuths) in plans {
        let g = &groups[&id];
        let first = &g.frames[0].0;
        let mut t = import_table("labview-bin", src, cal, &unmatched);
        t.insert("id".into(), id.clone().into());
        t.insert("frames".into(), (g.frames.len() as i64).into());
        t.insert(
            "byte_order".into(),
            match opts.byte_order {
                ByteOrder::Big => "big-endian",
                ByteOrder::Little => "little-endian",
            }
            .into(),
        );
        t.insert(
            "layout".into(),
            "column-major (MATLAB fread order), transposed to row-major".into(),
        );
        t.insert("width".into(), (opts.width as i64).into());
        t.insert("height".into(), (opts.height as i64).into());
        t.insert(
            "led_order".into(),
            Value::Array(opts.led_order.iter().map(|&l| (l as i64).into()).collect()),
        );
        t.insert("z_unit".into(), opts.z_unit.clone().into());
        t.insert("z_um_per_unit".into(), opts.z_um_per_unit.into());
        t.insert("stage_z_first".into(), zs[0].into());
        t.insert("stage_z_last".into(), zs[zs.len() - 1].into());
        t.insert("stage_step".into(), step.into());
        t.insert("stage_step_um".into(), step_um.into());
        t.insert("focal_step_um".into(), dz.into());
        t.insert("stage_x".into(), first.x.into());
        t.insert("stage_y".into(), first.y.into());
        if let Some(a) = &g.angles {
            t.insert("angles_file".into(), file_name(a).into());
        }
        let names: Vec<(String, f64)> = (0..leds)
            .map(|i| ((i + 1).to_string(), azimuths[i]))
            .collect();
        let dir = out_dir(out, &id, several);
        let mut staged = Staged::create(
            &dir,
            cal,
            &names,
            StackSpec {
                voxel_um: [dz, dx, dx],
                page: [opts.height, opts.width],
                kind: StreamKind::U16,
                planes: zs.len(),
            },
            extra_with(t),
        )?;
        for chunk in g.frames.chunks(leds) {
            for (k, (_, path)) in chunk.iter().enumerate() {
                job.check()?;
                read_frame(path, opts, &mut buf, &mut page)?;
                staged.push_u16(opts.led_order[k] - 1, &page)?;
                job.inc(1);
            }
        }
        let imported = staged.finish(&id)?;
        tracing::info!(
            "{}: ID {id}, {} planes × {leds} LEDs, dz {dz:.4} µm (stage step {step_um} µm × focal ratio {:.5})",
            dir.display(),
            imported.planes,
            cal.focal.ratio
        );
        report.acquisitions.push(imported);
    }
    job.finish();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_of_all_three_patterns_and_near_misses() {
        let a = parse_name("s_1_0__X1_Y2__Z3.5_q1_21-12-31_23-59-58.bin").unwrap();
        assert_eq!((a.id.as_str(), a.n, a.z), ("s_1", 0, 3.5));
        assert_eq!(a.q.as_deref(), Some("q1"));
        let b = parse_name("s_4__X1_Y2__Z-3_21-12-31_23-59-58.bin").unwrap();
        assert_eq!((b.n, b.z, b.q), (4, -3.0, None));
        let c = parse_name("s_5__X1_Y2_Z3_time0.25.bin").unwrap();
        assert_eq!(c.time, Stamp::Seconds(0.25));
        for miss in [
            "s_5__X1_Y2_Z3_time.bin",
            "s_x__X1_Y2_Z3_time1.bin",
            "_5__X1_Y2_Z3_time1.bin",
            "s_5__X1_Y2__Z3_21-12-31-23-59-58.bin",
            "s_5__Xa_Y2__Z3_21-12-31_23-59-58.bin",
            "s_5__X1_Y2__Z3_a_b_21-12-31_23-59-58.bin",
            "s_5__X1_Y2__Z3_21-12-31_23-59-58.tif",
            "s_5__X1_Y2_Z3_timeinf.bin",
        ] {
            assert!(parse_name(miss).is_none(), "{miss}");
        }
    }
}
