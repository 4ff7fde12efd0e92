//! `acquire`: a through-focus acquisition of a plan on a rig, written as the acquisition
//! folder of DESIGN.md ("The acquisition folder", "Rig, plan and mosaic").
//!
//! * The whole plan is checked against the rig's soft limits before anything is opened or
//!   moved ([`Plan::check_against`]); every move then goes through the stage guards.
//! * Frames stream to disk as they arrive: one [`StackWriter`] per LED, one page per plane
//!   (16-bit for `frames = 1`; with `frames > 1` the mean of the frames, 32-bit float,
//!   accumulated in one u32 frame). Nothing larger than a frame per LED is held.
//! * `acquisition.toml` says `complete = false` from the start (written atomically through
//!   `qobm_core::atomic`), and is rewritten with `complete = true` after the last frame.
//!   On an error, or when the job is cancelled (Ctrl-C), every LED is switched off, the
//!   stages are stopped, the manifest is rewritten with `complete = false`, the status
//!   (`aborted` / `cancelled`), the reason and the planes each stack holds — and every
//!   frame taken is in its stack, readable.
//! * A mosaic (`[[xy]]` in the plan) writes one such folder per field, named by its stage
//!   position (`x+100.0_y-50.0`), and `mosaic.toml` last (field name, stage x/y in µm,
//!   field size, overlap).
//! * The manifest's `[acquire]` table records the rig, the plan, the in-sample focal step
//!   and the stage step that realised it, the focal-shift model, timings and status.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use qobm_core::progress::Job;
use qobm_core::tiff::{StackWriter, StreamKind};
use qobm_optics::Source;
use toml::{Table, Value};

use crate::guard::{GuardedXy, GuardedZ};
use crate::plan::{Order, Plan};
use crate::rig::RigFile;
use crate::sim::SimCamera;
use crate::{Camera, HwError, Leds, Result};

/// The opened devices of a rig.
pub struct Devices {
    /// LED controller.
    pub leds: Box<dyn Leds>,
    /// Focus behind its guard.
    pub focus: GuardedZ,
    /// Optional xy stage behind its guard.
    pub xy: Option<GuardedXy>,
    /// Camera.
    pub camera: Box<dyn Camera>,
    /// S(u) at azimuth 0 to write as `source.tif` (the sim camera's), if known.
    pub source: Option<Source>,
    /// Camera offset (ADU) for the manifest, if known.
    pub offset_adu: Option<f64>,
}

impl Devices {
    /// Opens every device of `rig` (the sim camera precomputes its forward model).
    pub fn open(rig: &RigFile, job: &Job) -> Result<Devices> {
        let world = rig.sim_world();
        let leds = rig.open_leds(&world)?;
        let focus = rig.open_focus(&world)?;
        let xy = rig.open_xy(&world)?;
        let (camera, source, offset): (Box<dyn Camera>, _, _) = if rig.camera.driver == "sim" {
            let c = SimCamera::new(rig, &world, job)?;
            let s = c.source().clone();
            (
                Box::new(c),
                Some(s),
                Some(rig.camera.offset_adu.unwrap_or(100.0)),
            )
        } else {
            (rig.open_camera(&world, job)?, None, rig.camera.offset_adu)
        };
        Ok(Devices {
            leds,
            focus,
            xy,
            camera,
            source,
            offset_adu: offset,
        })
    }

    /// Every LED off and every stage stopped; errors are logged, not returned (this runs
    /// on the error path).
    pub fn safe_stop(&mut self) {
        if let Err(e) = self.leds.all_off() {
            tracing::error!("switching the LEDs off failed: {e}");
        }
        if let Err(e) = self.focus.stop() {
            tracing::error!("stopping the focus failed: {e}");
        }
        if let Some(xy) = self.xy.as_mut() {
            if let Err(e) = xy.stop() {
                tracing::error!("stopping the xy stage failed: {e}");
            }
        }
    }
}

/// One field (acquisition folder) written.
#[derive(Debug, Clone)]
pub struct FieldReport {
    /// Its folder.
    pub dir: PathBuf,
    /// Its name (`x+0.0_y+0.0`, or `-` for a single field).
    pub name: String,
    /// Stage position, µm, if there is an xy stage.
    pub xy_um: Option<[f64; 2]>,
}

/// What [`acquire`] wrote.
#[derive(Debug, Clone)]
pub struct AcquireReport {
    /// Every field, in order.
    pub fields: Vec<FieldReport>,
    /// `mosaic.toml`, for a mosaic.
    pub mosaic: Option<PathBuf>,
    /// Frames (positions × LEDs × frames) taken.
    pub frames: usize,
    /// Wall time, s.
    pub seconds: f64,
    /// Frame shape `[height, width]`, pixels.
    pub shape: [usize; 2],
}

/// What a dry run found: the moves and the expected time.
#[derive(Debug, Clone)]
pub struct DryRun {
    /// One line per move or exposure group, in order.
    pub steps: Vec<String>,
    /// Expected duration, s (travel at the rig's speeds, settle and exposure times).
    pub seconds: f64,
    /// Frames that would be taken.
    pub frames: usize,
}

/// A field's folder name from its stage position.
pub fn field_name(p: [f64; 2]) -> String {
    format!("x{:+.1}_y{:+.1}", p[0], p[1])
}

fn fields(plan: &Plan) -> Vec<Option<[f64; 2]>> {
    if plan.xy.is_empty() {
        vec![None]
    } else {
        plan.xy.iter().map(|p| Some([p.x_um, p.y_um])).collect()
    }
}

/// The (plane, LED index) visits of one field, in order.
fn visits(plan: &Plan) -> Vec<(usize, usize)> {
    let (np, nl) = (plan.z.planes, plan.leds.len());
    match plan.order {
        Order::ZMajor => (0..np).flat_map(|k| (0..nl).map(move |l| (k, l))).collect(),
        Order::LedMajor => (0..nl).flat_map(|l| (0..np).map(move |k| (k, l))).collect(),
    }
}

/// Lists the moves and estimates the time without touching any device (the plan is
/// checked against the soft limits first).
pub fn dry_run(rig: &RigFile, plan: &Plan) -> Result<DryRun> {
    plan.check_against(rig)?;
    let ratio = rig.focal_ratio()?;
    let exp = plan.exposure(rig);
    let (zs, xys) = (
        rig.focus.speed_um_per_s,
        rig.xy.as_ref().map_or(1.0, |x| x.speed_um_per_s),
    );
    let mut steps = Vec::new();
    let mut t = 0.0;
    let mut frames = 0;
    let mut at_xy: Option<[f64; 2]> = None;
    for f in fields(plan) {
        let mut at_z: Option<f64> = None;
        if let Some(p) = f {
            let d = at_xy.map_or(0.0, |a| {
                ((p[0] - a[0]).powi(2) + (p[1] - a[1]).powi(2)).sqrt()
            });
            t += d / xys + rig.xy.as_ref().map_or(0, |x| x.settle_ms) as f64 / 1e3;
            steps.push(format!(
                "xy -> ({:.1}, {:.1}) um  field {}",
                p[0],
                p[1],
                field_name(p)
            ));
            at_xy = Some(p);
        }
        let mut lit: Option<usize> = None;
        for (k, l) in visits(plan) {
            let z = plan.stage_z_um(k, ratio);
            if at_z != Some(z) {
                let d = at_z.map_or(0.0, |a| (z - a).abs());
                t += d / zs + rig.focus.settle_ms as f64 / 1e3;
                steps.push(format!(
                    "z -> {z:.4} um (stage)  depth {:.3} um in the sample",
                    plan.depth_um(k)
                ));
                at_z = Some(z);
            }
            if lit != Some(l) {
                steps.push(format!("led {} on", plan.leds[l]));
                lit = Some(l);
            }
            t += plan.settle_ms as f64 / 1e3 + plan.frames as f64 * exp / 1e3;
            frames += plan.frames;
            steps.push(format!(
                "  snap {} x {exp} ms (plane {k}, led {})",
                plan.frames, plan.leds[l]
            ));
        }
        steps.push("leds off".into());
    }
    Ok(DryRun {
        steps,
        seconds: t,
        frames,
    })
}

/// Opens the rig's devices and runs [`acquire_with`] (the plan is checked against the soft
/// limits before anything is opened).
pub fn acquire(rig: &RigFile, plan: &Plan, out: &Path, job: &Job) -> Result<AcquireReport> {
    plan.check_against(rig)?;
    let dev = Devices::open(rig, job)?;
    acquire_with(rig, plan, dev, out, job)
}

/// Runs the plan on already opened devices (tests inject failing ones here). `out` is the
/// acquisition folder, or for a mosaic the folder that holds one folder per field.
pub fn acquire_with(
    rig: &RigFile,
    plan: &Plan,
    mut dev: Devices,
    out: &Path,
    job: &Job,
) -> Result<AcquireReport> {
    plan.check_against(rig)?;
    let t0 = Instant::now();
    let mosaic = !plan.xy.is_empty();
    let mut report = AcquireReport {
        fields: Vec::new(),
        mosaic: None,
        frames: 0,
        seconds: 0.0,
        shape: dev.camera.shape(),
    };
    let result = (|| -> Result<()> {
        dev.leds.all_off()?;
        dev.camera.set_exposure_ms(plan.exposure(rig))?;
        for f in fields(plan) {
            let (dir, name) = match f {
                Some(p) => (out.join(field_name(p)), field_name(p)),
                None => (out.to_path_buf(), "-".to_string()),
            };
            if let (Some(p), Some(xy)) = (f, dev.xy.as_mut()) {
                job.check().map_err(|_| HwError::Cancelled)?;
                xy.move_to_um(p)?;
                sleep_ms(rig.xy.as_ref().map_or(0, |x| x.settle_ms));
            }
            report.fields.push(FieldReport {
                dir: dir.clone(),
                name,
                xy_um: f,
            });
            report.frames += run_field(rig, plan, &mut dev, &dir, f, job)?;
        }
        Ok(())
    })();
    if mosaic {
        let done = result.is_ok();
        let path = out.join("mosaic.toml");
        let text = mosaic_text(rig, plan, &report, done, result.as_ref().err());
        std::fs::create_dir_all(out).map_err(|source| core_io(out, source))?;
        qobm_core::atomic::write_bytes(&path, text.as_bytes())?;
        report.mosaic = Some(path);
    }
    if let Err(e) = result {
        dev.safe_stop();
        return Err(e);
    }
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

fn core_io(p: &Path, source: std::io::Error) -> HwError {
    HwError::from(qobm_core::CoreError::Io {
        path: p.to_path_buf(),
        source,
    })
}

fn sleep_ms(ms: u64) {
    if ms > 0 {
        std::thread::sleep(Duration::from_millis(ms));
    }
}

/// The state of one field being written, for its manifest.
struct FieldState<'a> {
    rig: &'a RigFile,
    plan: &'a Plan,
    dir: PathBuf,
    xy_um: Option<[f64; 2]>,
    done: Vec<usize>,
    source: bool,
    offset_adu: Option<f64>,
    started: u64,
}

fn unix_s() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

impl FieldState<'_> {
    fn manifest(&self, complete: bool, status: &str, reason: Option<&str>) -> Result<()> {
        let (rig, plan) = (self.rig, self.plan);
        let ratio = rig.focal_ratio()?;
        let px = rig.camera.pixel_um;
        let mut t = Table::new();
        t.insert("format".into(), qobm_core::acquisition::FORMAT.into());
        t.insert("complete".into(), complete.into());
        let mut o = Table::new();
        o.insert("wavelength_um".into(), rig.optics.wavelength_um.into());
        o.insert("n0".into(), rig.optics.n0.into());
        o.insert("na".into(), rig.optics.na.into());
        t.insert("optics".into(), o.into());
        let mut g = Table::new();
        g.insert("dx_um".into(), px.into());
        g.insert("dy_um".into(), px.into());
        g.insert("dz_um".into(), plan.z.step_um.abs().into());
        t.insert("grid".into(), g.into());
        let leds: Vec<Value> = plan
            .leds
            .iter()
            .map(|n| {
                let mut l = Table::new();
                l.insert("name".into(), n.clone().into());
                let az = rig.channel(n).map_or(0.0, |c| c.azimuth_deg);
                l.insert("azimuth_deg".into(), az.into());
                l.insert("stack".into(), format!("led_{n}.tif").into());
                l.into()
            })
            .collect();
        t.insert("leds".into(), leds.into());
        if self.source {
            let mut s = Table::new();
            s.insert("file".into(), "source.tif".into());
            t.insert("source".into(), s.into());
        }
        if let Some(off) = self.offset_adu {
            let mut c = Table::new();
            c.insert("offset_adu".into(), off.into());
            t.insert("camera".into(), c.into());
        }
        let mut a = Table::new();
        a.insert("status".into(), status.into());
        if let Some(r) = reason {
            a.insert("reason".into(), r.into());
        }
        a.insert("rig".into(), rig.file.clone().into());
        if let Some(n) = &rig.name {
            a.insert("rig_name".into(), n.clone().into());
        }
        a.insert("plan".into(), plan.file.clone().into());
        a.insert("order".into(), plan.order.name().into());
        a.insert("frames_averaged".into(), (plan.frames as i64).into());
        a.insert("planes_planned".into(), (plan.z.planes as i64).into());
        let mut d = Table::new();
        for (n, k) in plan.leds.iter().zip(&self.done) {
            d.insert(n.clone(), (*k as i64).into());
        }
        a.insert("planes_done".into(), d.into());
        a.insert("focal_step_um".into(), plan.z.step_um.into());
        a.insert("focal_start_um".into(), plan.z.start_um.into());
        a.insert("stage_step_um".into(), (plan.z.step_um / ratio).into());
        a.insert("stage_z_first_um".into(), plan.stage_z_um(0, ratio).into());
        a.insert(
            "stage_z_last_um".into(),
            plan.stage_z_um(plan.z.planes - 1, ratio).into(),
        );
        a.insert("focal_ratio".into(), ratio.into());
        a.insert(
            "focal_shift_model".into(),
            format!(
                "least-squares focal shift (qobm_optics::focal_shift), n_immersion {} -> n0 {} at NA {}",
                rig.optics.n_immersion, rig.optics.n0, rig.optics.na
            )
            .into(),
        );
        a.insert("exposure_ms".into(), plan.exposure(rig).into());
        a.insert("settle_ms".into(), (plan.settle_ms as i64).into());
        if let Some(p) = self.xy_um {
            a.insert("stage_x_um".into(), p[0].into());
            a.insert("stage_y_um".into(), p[1].into());
        }
        a.insert("camera".into(), rig.camera.driver.clone().into());
        a.insert("started_unix_s".into(), (self.started as i64).into());
        a.insert("updated_unix_s".into(), (unix_s() as i64).into());
        if let Some(s) = &rig.source {
            a.insert("source_model".into(), s.clone().into());
        }
        t.insert("acquire".into(), a.into());
        let text = toml::to_string(&t).map_err(|e| {
            HwError::from(qobm_core::CoreError::BadFile {
                path: self.dir.join(qobm_core::acquisition::MANIFEST),
                reason: format!("cannot serialise the manifest: {e}"),
            })
        })?;
        qobm_core::atomic::write_bytes(
            &self.dir.join(qobm_core::acquisition::MANIFEST),
            text.as_bytes(),
        )?;
        Ok(())
    }
}

/// Acquires one field into `dir`; returns the frames taken.
fn run_field(
    rig: &RigFile,
    plan: &Plan,
    dev: &mut Devices,
    dir: &Path,
    xy_um: Option<[f64; 2]>,
    job: &Job,
) -> Result<usize> {
    let manifest = dir.join(qobm_core::acquisition::MANIFEST);
    if manifest.exists() {
        return Err(HwError::from(qobm_core::CoreError::BadFile {
            path: manifest,
            reason: "the folder already holds an acquisition; choose another output folder".into(),
        }));
    }
    std::fs::create_dir_all(dir).map_err(|source| core_io(dir, source))?;
    let ratio = rig.focal_ratio()?;
    let [h, w] = dev.camera.shape();
    let px = rig.camera.pixel_um;
    let kind = if plan.frames == 1 {
        StreamKind::U16
    } else {
        StreamKind::F32
    };
    let mut st = FieldState {
        rig,
        plan,
        dir: dir.to_path_buf(),
        xy_um,
        done: vec![0; plan.leds.len()],
        source: dev.source.is_some(),
        offset_adu: dev.offset_adu,
        started: unix_s(),
    };
    let mut writers = Vec::new();
    for n in &plan.leds {
        writers.push(StackWriter::create(
            &dir.join(format!("led_{n}.tif")),
            [h, w],
            kind,
            [plan.z.step_um.abs().max(1e-6), px, px],
            plan.z.planes,
        )?);
    }
    st.manifest(false, "acquiring", None)?;
    if let Some(s) = &dev.source {
        s.write(&dir.join("source.tif")).map_err(|e| {
            HwError::from(qobm_core::CoreError::BadFile {
                path: dir.join("source.tif"),
                reason: e.to_string(),
            })
        })?;
    }
    let order = visits(plan);
    job.start(
        &format!("{} planes x {} LEDs", plan.z.planes, plan.leds.len()),
        order.len() as u64,
    );
    let mut acc = vec![0u32; h * w];
    let mut taken = 0usize;
    let result = (|| -> Result<()> {
        let mut lit: Option<usize> = None;
        for &(k, l) in &order {
            job.check().map_err(|_| HwError::Cancelled)?;
            let z = plan.stage_z_um(k, ratio);
            if dev.focus.position_um().ok() != Some(z) {
                dev.focus.move_to_um(z)?;
                sleep_ms(rig.focus.settle_ms);
            }
            if lit != Some(l) {
                let bit = rig.channel(&plan.leds[l]).map_or(0, |c| c.bit);
                dev.leds.set_pattern(1 << bit)?;
                lit = Some(l);
            }
            sleep_ms(plan.settle_ms);
            acc.iter_mut().for_each(|a| *a = 0);
            let mut single = None;
            for _ in 0..plan.frames {
                job.check().map_err(|_| HwError::Cancelled)?;
                let fr = dev.camera.snap()?;
                if fr.pixels.len() != h * w || fr.height != h || fr.width != w {
                    return Err(HwError::Protocol {
                        device: dev.camera.id().clone(),
                        command: "snap".into(),
                        detail: format!(
                            "frame of {}×{} ({} pixels), {h}×{w} expected",
                            fr.height,
                            fr.width,
                            fr.pixels.len()
                        ),
                    });
                }
                taken += 1;
                if plan.frames == 1 {
                    single = Some(fr);
                } else {
                    acc.iter_mut()
                        .zip(&fr.pixels)
                        .for_each(|(a, &p)| *a += p as u32);
                }
            }
            match single {
                Some(fr) => writers[l].push_u16(&fr.pixels)?,
                None => {
                    let n = plan.frames as f32;
                    let mean: Vec<f32> = acc.iter().map(|&a| a as f32 / n).collect();
                    writers[l].push_f32(&mean)?;
                }
            }
            st.done[l] += 1;
            job.inc(1);
        }
        dev.leds.all_off()?;
        Ok(())
    })();
    job.finish();
    match result {
        Ok(()) => {
            for w in writers {
                w.finish()?;
            }
            st.manifest(true, "complete", None)?;
            tracing::info!(dir = %dir.display(), frames = taken, "acquisition complete");
            Ok(taken)
        }
        Err(e) => {
            // LEDs off and stages stopped before anything else.
            dev.safe_stop();
            let status = if matches!(e, HwError::Cancelled) {
                "cancelled"
            } else {
                "aborted"
            };
            drop(writers);
            if let Err(m) = st.manifest(false, status, Some(&e.to_string())) {
                tracing::error!("writing the aborted manifest failed: {m}");
            }
            tracing::warn!(dir = %dir.display(), frames = taken, "acquisition {status}: {e}");
            Err(e)
        }
    }
}

fn mosaic_text(
    rig: &RigFile,
    plan: &Plan,
    report: &AcquireReport,
    complete: bool,
    err: Option<&HwError>,
) -> String {
    let px = rig.camera.pixel_um;
    let size = [report.shape[1] as f64 * px, report.shape[0] as f64 * px];
    let overlap = |axis: usize| {
        let mut v: Vec<f64> = plan
            .xy
            .iter()
            .map(|p| if axis == 0 { p.x_um } else { p.y_um })
            .collect();
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
        let d = v
            .windows(2)
            .map(|p| p[1] - p[0])
            .fold(f64::INFINITY, f64::min);
        if d.is_finite() && size[axis] > 0.0 {
            ((size[axis] - d) / size[axis]).max(0.0)
        } else {
            0.0
        }
    };
    let mut t = Table::new();
    t.insert("format".into(), "qobm-mosaic/1".into());
    t.insert("complete".into(), complete.into());
    if let Some(e) = err {
        t.insert("reason".into(), e.to_string().into());
    }
    t.insert(
        "field_size_um".into(),
        Value::Array(vec![size[0].into(), size[1].into()]),
    );
    t.insert(
        "overlap".into(),
        Value::Array(vec![overlap(0).into(), overlap(1).into()]),
    );
    let fields: Vec<Value> = report
        .fields
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let mut x = Table::new();
            x.insert("name".into(), f.name.clone().into());
            x.insert("dir".into(), f.name.clone().into());
            let p = f.xy_um.unwrap_or([0.0, 0.0]);
            x.insert("x_um".into(), p[0].into());
            x.insert("y_um".into(), p[1].into());
            x.insert(
                "complete".into(),
                (complete || i + 1 < report.fields.len()).into(),
            );
            x.into()
        })
        .collect();
    t.insert("fields".into(), fields.into());
    toml::to_string(&t).unwrap_or_default()
}
