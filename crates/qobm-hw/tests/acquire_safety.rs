//! Safety of `acquire`: a plan outside the soft limits sends nothing to any device; an
//! acquisition aborted by a failing camera or by cancellation leaves every LED off,
//! `complete = false` with the reason, and every frame taken readable on disk.

use std::path::Path;
use std::sync::{Arc, Mutex};

use qobm_core::acquisition::Acquisition;
use qobm_core::progress::Job;
use qobm_hw::acquire::{acquire_with, Devices};
use qobm_hw::guard::GuardedZ;
use qobm_hw::plan::Plan;
use qobm_hw::rig::RigFile;
use qobm_hw::{Camera, DeviceId, Frame, HwError, Leds, ZStage};

fn rig() -> RigFile {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/rigs/sim.toml");
    // A small field keeps the forward model fast.
    RigFile::load(
        &p,
        &["sample.scale=0.25".into(), "camera.real_time=false".into()],
    )
    .unwrap()
}

fn plan(planes: usize, extra: &str) -> Plan {
    let text = format!(
        "format = \"qobm-plan/1\"\nleds = [\"a\", \"b\", \"c\", \"d\"]\n{extra}\n[z]\nstart_um = 0.0\nstep_um = 0.5\nplanes = {planes}\n"
    );
    Plan::parse(&text, "test-plan.toml", &[]).unwrap()
}

/// Every device call, in order.
type Log = Arc<Mutex<Vec<String>>>;

struct LogLeds(DeviceId, Log, u8);
impl Leds for LogLeds {
    fn id(&self) -> &DeviceId {
        &self.0
    }
    fn set_pattern(&mut self, m: u8) -> qobm_hw::Result<()> {
        self.1.lock().unwrap().push(format!("leds {m}"));
        self.2 = m;
        Ok(())
    }
    fn pattern(&mut self) -> qobm_hw::Result<u8> {
        Ok(self.2)
    }
}

struct LogZ(DeviceId, Log, f64);
impl ZStage for LogZ {
    fn id(&self) -> &DeviceId {
        &self.0
    }
    fn position_um(&mut self) -> qobm_hw::Result<f64> {
        self.1.lock().unwrap().push("z?".into());
        Ok(self.2)
    }
    fn move_to_um(&mut self, z: f64) -> qobm_hw::Result<()> {
        self.1.lock().unwrap().push(format!("z {z}"));
        self.2 = z;
        Ok(())
    }
    fn stop(&mut self) -> qobm_hw::Result<()> {
        self.1.lock().unwrap().push("z stop".into());
        Ok(())
    }
}

/// A camera that fails (or cancels the job) at frame `fail_at`.
struct Faulty {
    id: DeviceId,
    log: Log,
    n: usize,
    fail_at: usize,
    cancel: Option<Job>,
}
impl Camera for Faulty {
    fn id(&self) -> &DeviceId {
        &self.id
    }
    fn shape(&self) -> [usize; 2] {
        [4, 6]
    }
    fn set_exposure_ms(&mut self, _: f64) -> qobm_hw::Result<()> {
        Ok(())
    }
    fn snap(&mut self) -> qobm_hw::Result<Frame> {
        self.log.lock().unwrap().push("snap".into());
        if self.n == self.fail_at {
            match &self.cancel {
                Some(j) => j.cancel(),
                None => {
                    return Err(HwError::Timeout {
                        device: self.id.clone(),
                        command: "snap".into(),
                        timeout_ms: 5,
                        got: String::new(),
                    })
                }
            }
        }
        self.n += 1;
        Ok(Frame {
            height: 4,
            width: 6,
            pixels: vec![self.n as u16; 24],
        })
    }
}

fn devices(log: &Log, fail_at: usize, cancel: Option<Job>) -> (Devices, Arc<Mutex<u8>>) {
    let leds = LogLeds(DeviceId::new("leds", "log", "-"), log.clone(), 0);
    let z = LogZ(DeviceId::new("focus", "log", "-"), log.clone(), 0.0);
    let d = Devices {
        leds: Box::new(leds),
        focus: GuardedZ::new(Box::new(z), -50.0, 50.0, 10.0),
        xy: None,
        camera: Box::new(Faulty {
            id: DeviceId::new("camera", "faulty", "-"),
            log: log.clone(),
            n: 0,
            fail_at,
            cancel,
        }),
        source: None,
        offset_adu: None,
    };
    (d, Arc::new(Mutex::new(0)))
}

#[test]
fn a_plan_outside_the_soft_limits_sends_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let log: Log = Arc::default();
    let (d, _) = devices(&log, usize::MAX, None);
    // 200 planes of 0.5 µm in the sample = 59 µm of stage travel > max_um = 50.
    let e = acquire_with(
        &rig(),
        &plan(200, ""),
        d,
        &tmp.path().join("acq"),
        &Job::silent(),
    )
    .unwrap_err();
    assert!(matches!(e, HwError::Limit { .. }), "{e}");
    assert!(e.to_string().contains("max_um = 50"), "{e}");
    assert!(log.lock().unwrap().is_empty(), "{:?}", log.lock().unwrap());
    assert!(!tmp.path().join("acq").exists(), "nothing written");
}

fn check_aborted(dir: &Path, status: &str, planes_taken: &[usize], log: &Log) {
    let a = Acquisition::read_manifest(dir).unwrap();
    assert!(!a.complete);
    let acq = a.raw["acquire"].as_table().unwrap();
    assert_eq!(acq["status"].as_str(), Some(status));
    assert!(acq.contains_key("reason"));
    for (i, &n) in planes_taken.iter().enumerate() {
        let done = acq["planes_done"][&a.leds[i].name].as_integer().unwrap() as usize;
        assert_eq!(done, n, "LED {i}");
        let p = a.led_path(i).unwrap();
        if n == 0 {
            assert!(qobm_core::tiff::read(&p).is_err());
        } else {
            let v = qobm_core::tiff::read_volume(&p).unwrap();
            assert_eq!(v.shape(), [n, 4, 6]);
        }
    }
    assert!(
        Acquisition::read(dir).is_err(),
        "an incomplete folder is refused"
    );
    // The last LED command switched everything off, after the failing snap.
    let log = log.lock().unwrap();
    let last_led = log.iter().rposition(|c| c.starts_with("leds")).unwrap();
    assert_eq!(log[last_led], "leds 0", "{log:?}");
    let last_snap = log.iter().rposition(|c| c == "snap").unwrap();
    assert!(last_led > last_snap, "{log:?}");
    assert!(log.iter().any(|c| c == "z stop"), "{log:?}");
}

#[test]
fn an_error_mid_stack_leaves_leds_off_and_every_frame_on_disk() {
    let tmp = tempfile::tempdir().unwrap();
    let log: Log = Arc::default();
    let (d, _) = devices(&log, 9, None);
    let dir = tmp.path().join("acq");
    let e = acquire_with(&rig(), &plan(5, ""), d, &dir, &Job::silent()).unwrap_err();
    assert!(e.to_string().contains("no reply to snap"), "{e}");
    // z-major: frames 0..9 are planes 0, 1 (4 LEDs each) and plane 2 of LED a.
    check_aborted(&dir, "aborted", &[3, 2, 2, 2], &log);
    let v = qobm_core::tiff::read_volume(&dir.join("led_a.tif")).unwrap();
    assert_eq!(
        v.view()[[2, 0, 0]],
        9.0,
        "the ninth frame is plane 2 of LED a"
    );
}

#[test]
fn cancelling_mid_stack_leaves_leds_off_and_every_frame_on_disk() {
    let tmp = tempfile::tempdir().unwrap();
    let log: Log = Arc::default();
    let job = Job::silent();
    let (d, _) = devices(&log, 6, Some(job.clone()));
    let dir = tmp.path().join("acq");
    // LED-major: a whole stack of a, then b; the cancel lands during b's second plane.
    let e = acquire_with(&rig(), &plan(4, "order = \"led-major\""), d, &dir, &job).unwrap_err();
    assert!(matches!(e, HwError::Cancelled), "{e}");
    check_aborted(&dir, "cancelled", &[4, 3, 0, 0], &log);
}

#[test]
fn sim_rig_acquisition_is_deterministic_and_depends_on_the_led() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let p = plan(3, "frames = 2");
    let run = |name: &str| {
        let dir = tmp.path().join(name);
        let rep = qobm_hw::acquire::acquire(&r, &p, &dir, &Job::silent()).unwrap();
        assert_eq!(rep.frames, 3 * 4 * 2);
        let a = Acquisition::read(&dir).unwrap();
        assert!((a.voxel_um[0] - 0.5).abs() < 1e-12);
        a.load_all().unwrap()
    };
    let (x, y) = (run("one"), run("two"));
    assert_eq!(x.len(), 4);
    for (a, b) in x.iter().zip(&y) {
        assert_eq!(a.view(), b.view(), "same rig, plan and seed: same frames");
        assert_eq!(a.shape()[0], 3);
    }
    // Opposed LEDs see the bead differently (the frames depend on the lit LED).
    assert_ne!(x[0].view(), x[2].view());
}
