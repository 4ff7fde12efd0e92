//! The `folder` camera: for cameras qobm cannot drive (a pco.edge under its vendor
//! software), frames are TIFF files written into a folder. Each [`Camera::snap`] takes the
//! next new file in arrival order (modification time, then name), ignoring files that were
//! there when the camera opened, hidden and temporary names, and anything not `.tif` /
//! `.tiff`. A file is read once its size has stopped changing and it decodes as one
//! page of the expected size; no frame within `timeout_ms` is a [`HwError::Timeout`] naming
//! the frame number and the folder.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use crate::rig::{config, RigFile};
use crate::{Camera, DeviceId, Frame, HwError, Result};

/// A camera that reads the frames another program writes into a folder.
pub struct FolderCamera {
    id: DeviceId,
    dir: PathBuf,
    shape: [usize; 2],
    timeout_ms: u64,
    seen: HashSet<PathBuf>,
    taken: usize,
}

fn is_frame(p: &Path) -> bool {
    let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if name.starts_with('.') || qobm_core::atomic::is_temp_name(name) {
        return false;
    }
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("tif" | "tiff")
    )
}

impl FolderCamera {
    /// Watches `camera.dir` for frames of `camera.roi`'s width × height.
    pub fn new(rig: &RigFile) -> Result<FolderCamera> {
        let c = &rig.camera;
        let dir = PathBuf::from(c.dir.clone().unwrap_or_default());
        let [_, _, w, h] = c.roi.ok_or_else(|| {
            config(
                &rig.file,
                "camera.roi",
                "a folder camera needs the frame size",
            )
        })?;
        let id = DeviceId::new("camera", "folder", &dir.display().to_string());
        if !dir.is_dir() {
            return Err(HwError::Open {
                device: id,
                reason: "the folder does not exist".into(),
            });
        }
        let mut cam = FolderCamera {
            id,
            dir,
            shape: [h, w],
            timeout_ms: c.timeout_ms,
            seen: HashSet::new(),
            taken: 0,
        };
        cam.seen = cam.scan()?.into_iter().map(|(_, p)| p).collect();
        Ok(cam)
    }

    fn scan(&self) -> Result<Vec<(SystemTime, PathBuf)>> {
        let rd = std::fs::read_dir(&self.dir).map_err(|source| HwError::Io {
            device: self.id.clone(),
            source,
        })?;
        let mut v = Vec::new();
        for e in rd.flatten() {
            let p = e.path();
            if !is_frame(&p) || self.seen.contains(&p) {
                continue;
            }
            let t = e
                .metadata()
                .and_then(|m| m.modified())
                .unwrap_or(SystemTime::UNIX_EPOCH);
            v.push((t, p));
        }
        v.sort();
        Ok(v)
    }

    fn read(&self, p: &Path) -> std::result::Result<Frame, String> {
        let s = qobm_core::tiff::read(p).map_err(|e| e.to_string())?;
        let v = s.channels.first().ok_or("no image")?;
        let [nz, h, w] = v.shape();
        if nz != 1 || [h, w] != self.shape {
            return Err(format!(
                "{} is {nz}×{h}×{w}; one {}×{} frame expected",
                p.display(),
                self.shape[0],
                self.shape[1]
            ));
        }
        let mut pixels = Vec::with_capacity(h * w);
        for &x in v.view().iter() {
            if !(x.is_finite() && (0.0..=65535.0).contains(&x)) {
                return Err(format!("{}: pixel {x} is not a 16-bit value", p.display()));
            }
            pixels.push(x.round() as u16);
        }
        Ok(Frame {
            height: h,
            width: w,
            pixels,
        })
    }
}

impl Camera for FolderCamera {
    fn id(&self) -> &DeviceId {
        &self.id
    }
    fn shape(&self) -> [usize; 2] {
        self.shape
    }
    fn set_exposure_ms(&mut self, _ms: f64) -> Result<()> {
        // The vendor software sets the exposure; nothing to send.
        Ok(())
    }
    fn snap(&mut self) -> Result<Frame> {
        let t0 = Instant::now();
        let mut last: Option<(PathBuf, u64, String)> = None;
        loop {
            if let Some((_, p)) = self.scan()?.into_iter().next() {
                let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
                match &last {
                    // Same size twice in a row: the writer is done with it.
                    Some((lp, ll, _)) if *lp == p && *ll == len => match self.read(&p) {
                        Ok(f) => {
                            self.seen.insert(p);
                            self.taken += 1;
                            return Ok(f);
                        }
                        Err(e) => last = Some((p, len, e)),
                    },
                    _ => last = Some((p, len, String::new())),
                }
            }
            if t0.elapsed() >= Duration::from_millis(self.timeout_ms) {
                let got = match &last {
                    Some((p, _, e)) if !e.is_empty() => {
                        format!("; {} unreadable: {e}", p.display())
                    }
                    _ => String::new(),
                };
                return Err(HwError::Timeout {
                    device: self.id.clone(),
                    command: format!(
                        "frame {} (file number {} in {})",
                        self.taken,
                        self.taken + 1,
                        self.dir.display()
                    ),
                    timeout_ms: self.timeout_ms,
                    got,
                });
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}
