//! The simulated rig (`driver = "sim"`): LEDs, z and xy stages that share one [`SimWorld`],
//! and a camera that renders each frame with qobm-sim's first-Born forward model of the
//! rig's virtual sample for the LEDs lit and the focus position at that instant, through
//! qobm-sim's camera model (Poisson shot noise, read noise, gain, offset, 16-bit clamp).
//!
//! **Plane by plane.** What depends only on the sample is computed once, when the camera
//! opens: for every LED channel the first-Born intensity I/I0 of the sample embedded in
//! `2·DOF` of empty medium above and below (qobm-optics' depth of field: beyond it the
//! object's defocused image has spread below the PSF padding's tolerance, so the frame is
//! the bare background). Each frame then costs O(frame): the two precomputed planes nearest
//! the in-sample focus, interpolated linearly, shifted by the xy stage position (whole
//! pixels, periodic), cropped to the ROI and exposed. Memory does not grow with the
//! number of planes acquired.
//!
//! **Focus.** The stage position z maps to the in-sample focal depth
//! `(z − sample.surface_um) · ratio` with the rig's focal-shift ratio
//! ([`crate::rig::RigFile::focal_ratio`]); depth 0 is the sample's voxel-0 plane.
//!
//! **Determinism.** Frame `k` of the camera's life uses the noise stream
//! `stream_seed(seed, pattern, k)`: the same rig, plan and seed give the same frames.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use ndarray::{s, Array2, Array3};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics, Volume};
use qobm_optics::Source;
use qobm_sim::camera::{expose, stream_seed, Camera as CamModel};

use crate::rig::{config, RigFile};
use crate::{Camera, DeviceId, Frame, HwError, Leds, Result, XyStage, ZStage};

#[derive(Debug, Default)]
struct State {
    z_um: f64,
    xy_um: [f64; 2],
    pattern: u8,
}

/// The state the simulated devices share: the focus and xy positions and the LED pattern.
#[derive(Debug, Clone, Default)]
pub struct SimWorld(Arc<Mutex<State>>);

impl SimWorld {
    /// A world with the focus at `z_um`, xy at the origin, every LED off.
    pub fn new(z_um: f64) -> SimWorld {
        SimWorld(Arc::new(Mutex::new(State {
            z_um,
            ..State::default()
        })))
    }

    fn with<T>(&self, f: impl FnOnce(&mut State) -> T) -> T {
        match self.0.lock() {
            Ok(mut g) => f(&mut g),
            Err(p) => f(&mut p.into_inner()),
        }
    }

    /// The LED pattern now lit (bit i = channel i).
    pub fn pattern(&self) -> u8 {
        self.with(|s| s.pattern)
    }

    /// The focus stage position, µm.
    pub fn z_um(&self) -> f64 {
        self.with(|s| s.z_um)
    }

    /// The xy stage position, µm.
    pub fn xy_um(&self) -> [f64; 2] {
        self.with(|s| s.xy_um)
    }
}

fn sim_id(role: &str) -> DeviceId {
    DeviceId::new(role, "sim", "-")
}

/// Simulated LED controller.
pub struct SimLeds {
    id: DeviceId,
    world: SimWorld,
}

impl SimLeds {
    /// LEDs of `world`.
    pub fn new(world: &SimWorld) -> SimLeds {
        SimLeds {
            id: sim_id("leds"),
            world: world.clone(),
        }
    }
}

impl Leds for SimLeds {
    fn id(&self) -> &DeviceId {
        &self.id
    }
    fn set_pattern(&mut self, mask: u8) -> Result<()> {
        self.world.with(|s| s.pattern = mask & 0x3F);
        Ok(())
    }
    fn pattern(&mut self) -> Result<u8> {
        Ok(self.world.pattern())
    }
}

fn travel(dist_um: f64, speed_um_per_s: f64) {
    let secs = dist_um.abs() / speed_um_per_s;
    if secs > 0.0 && secs.is_finite() {
        std::thread::sleep(Duration::from_secs_f64(secs.min(60.0)));
    }
}

/// Simulated focus stage: moves at `speed_um_per_s` (the call sleeps for the travel time).
pub struct SimZ {
    id: DeviceId,
    world: SimWorld,
    speed: f64,
}

impl SimZ {
    /// The focus of `world`.
    pub fn new(world: &SimWorld, speed_um_per_s: f64) -> SimZ {
        SimZ {
            id: sim_id("focus"),
            world: world.clone(),
            speed: speed_um_per_s,
        }
    }
}

impl ZStage for SimZ {
    fn id(&self) -> &DeviceId {
        &self.id
    }
    fn position_um(&mut self) -> Result<f64> {
        Ok(self.world.z_um())
    }
    fn move_to_um(&mut self, z_um: f64) -> Result<()> {
        travel(z_um - self.world.z_um(), self.speed);
        self.world.with(|s| s.z_um = z_um);
        Ok(())
    }
    fn stop(&mut self) -> Result<()> {
        Ok(())
    }
}

/// Simulated xy stage (moves at `speed_um_per_s`).
pub struct SimXy {
    id: DeviceId,
    world: SimWorld,
    speed: f64,
}

impl SimXy {
    /// The xy stage of `world`.
    pub fn new(world: &SimWorld, speed_um_per_s: f64) -> SimXy {
        SimXy {
            id: sim_id("xy"),
            world: world.clone(),
            speed: speed_um_per_s,
        }
    }
}

impl XyStage for SimXy {
    fn id(&self) -> &DeviceId {
        &self.id
    }
    fn position_um(&mut self) -> Result<[f64; 2]> {
        Ok(self.world.xy_um())
    }
    fn move_to_um(&mut self, xy: [f64; 2]) -> Result<()> {
        let p = self.world.xy_um();
        travel(
            ((xy[0] - p[0]).powi(2) + (xy[1] - p[1]).powi(2)).sqrt(),
            self.speed,
        );
        self.world.with(|s| s.xy_um = xy);
        Ok(())
    }
    fn stop(&mut self) -> Result<()> {
        Ok(())
    }
}

/// The simulated camera (see the [module docs](self)).
pub struct SimCamera {
    id: DeviceId,
    world: SimWorld,
    /// (bit, I/I0 on the extended grid `[nz + 2m, ny, nx]`) per channel.
    planes: Vec<(u8, Array3<f32>)>,
    margin: usize,
    dz_um: f64,
    dxy_um: [f64; 2],
    surface_um: f64,
    ratio: f64,
    roi: [usize; 4],
    model: CamModel,
    exposure_ms: f64,
    ref_exposure_ms: f64,
    real_time: bool,
    frame_no: u32,
    source: Source,
}

fn sample_scene(rig: &RigFile, optics: Optics) -> Result<Volume<f32>> {
    let f = rig.file.as_str();
    let Some(s) = &rig.sample else {
        return Err(config(f, "sample", "a sim camera needs a [sample]"));
    };
    let sim = |e: qobm_sim::SimError| config(f, "sample", e.to_string());
    let dn = match (&s.scene, &s.dn) {
        (Some(name), _) => {
            qobm_sim::simulate::named_scene_scaled(name, s.scale)
                .map_err(sim)?
                .dn
        }
        (None, Some(path)) => {
            qobm_sim::simulate::scene_from_tiff(std::path::Path::new(path), optics)
                .map_err(sim)?
                .dn
        }
        (None, None) => return Err(config(f, "sample", "give `scene` or `dn`")),
    };
    match s.voxel_um {
        Some(v) => {
            let g = Grid::new(dn.shape(), v)
                .map_err(|e| config(f, "sample.voxel_um", e.to_string()))?;
            dn.with_grid(g)
                .map_err(|e| config(f, "sample.voxel_um", e.to_string()))
        }
        None => Ok(dn),
    }
}

impl SimCamera {
    /// Renders the sample's per-LED first-Born planes (the precomputation; checks `job`).
    pub fn new(rig: &RigFile, world: &SimWorld, job: &Job) -> Result<SimCamera> {
        let f = rig.file.as_str();
        let optics = rig.core_optics()?;
        let dn = sample_scene(rig, optics)?;
        let [nz, ny, nx] = dn.shape();
        let [dz, dy, dx] = dn.grid().voxel_um();
        let px = rig.camera.pixel_um;
        if (px - dx).abs() > 1e-3 * dx || (px - dy).abs() > 1e-3 * dy {
            return Err(config(
                f,
                "camera.pixel_um",
                format!("{px} µm must equal the sample's lateral voxel size [{dy}, {dx}] µm"),
            ));
        }
        let roi = rig.camera.roi.unwrap_or([0, 0, nx, ny]);
        if roi[0] + roi[2] > nx || roi[1] + roi[3] > ny {
            return Err(config(
                f,
                "camera.roi",
                format!("{roi:?} does not fit the sample's {nx}×{ny} pixels"),
            ));
        }
        let margin = (2.0 * qobm_optics::depth_of_field_um(&optics) / dz).ceil() as usize;
        let ext = Grid::new([nz + 2 * margin, ny, nx], [dz, dy, dx])
            .map_err(|e| config(f, "sample", e.to_string()))?;
        let mut big = Array3::<f32>::zeros((nz + 2 * margin, ny, nx));
        big.slice_mut(s![margin..margin + nz, .., ..])
            .assign(&dn.view());
        let sim = |e: qobm_sim::SimError| config(f, "sample", format!("forward model: {e}"));
        let source = qobm_sim::simulate::default_source(&ext, &optics, 0.4, 0.5).map_err(sim)?;
        let mut planes = Vec::new();
        job.start("sim camera: forward model", rig.leds.channel.len() as u64);
        for c in &rig.leds.channel {
            job.check().map_err(|_| HwError::Cancelled)?;
            let st = qobm_sim::born::born_stack(
                big.view(),
                &ext,
                &optics,
                &source.rotated(c.azimuth_deg),
                job,
            )
            .map_err(sim)?;
            planes.push((c.bit, st.mapv(|v| v.max(0.0))));
            job.inc(1);
        }
        job.finish();
        let roi_grid = Grid::new([1, roi[3], roi[2]], [dz, dy, dx])
            .map_err(|e| config(f, "camera.roi", e.to_string()))?;
        let source = source
            .resampled(&roi_grid)
            .map_err(|e| config(f, "camera.roi", e.to_string()))?;
        let c = &rig.camera;
        let model = CamModel {
            photons_bg: c.photons,
            read_noise_e: c.read_noise_e,
            gain_e_per_adu: c.gain_e_per_adu,
            offset_adu: c.offset_adu.unwrap_or(100.0),
            frames: 1,
            seed: c.seed,
        };
        model
            .validate()
            .map_err(|e| config(f, "camera", e.to_string()))?;
        Ok(SimCamera {
            id: sim_id("camera"),
            world: world.clone(),
            planes,
            margin,
            dz_um: dz,
            dxy_um: [dy, dx],
            surface_um: rig.sample.as_ref().map_or(0.0, |s| s.surface_um),
            ratio: rig.focal_ratio()?,
            roi,
            model,
            exposure_ms: c.exposure_ms,
            ref_exposure_ms: c.exposure_ms,
            real_time: c.real_time,
            frame_no: 0,
            source,
        })
    }

    /// S(u) of the LED at azimuth 0 that the frames are rendered with, on the frame's lateral
    /// frequency grid (for the acquisition's `source.tif`).
    pub fn source(&self) -> &Source {
        &self.source
    }

    /// The noiseless I/I0 of the LEDs in `pattern` at the current focus and xy, `[h, w]`.
    fn intensity(&self, pattern: u8) -> Array2<f32> {
        let [x0, y0, w, h] = self.roi;
        let depth = (self.world.z_um() - self.surface_um) * self.ratio;
        let p = depth / self.dz_um + self.margin as f64;
        let [sx, sy] = {
            let xy = self.world.xy_um();
            [
                (xy[0] / self.dxy_um[1]).round() as i64,
                (xy[1] / self.dxy_um[0]).round() as i64,
            ]
        };
        let mut out = Array2::<f32>::zeros((h, w));
        for (bit, st) in &self.planes {
            if pattern & (1 << bit) == 0 {
                continue;
            }
            let (nz, ny, nx) = st.dim();
            let (k0, t) = if p < 0.0 || p > (nz - 1) as f64 || !p.is_finite() {
                (None, 0.0)
            } else {
                let k = (p.floor() as usize).min(nz - 1);
                (Some(k), (p - k as f64) as f32)
            };
            for j in 0..h {
                let yy = (j as i64 + y0 as i64 + sy).rem_euclid(ny as i64) as usize;
                for i in 0..w {
                    let xx = (i as i64 + x0 as i64 + sx).rem_euclid(nx as i64) as usize;
                    out[[j, i]] += match k0 {
                        None => 1.0,
                        Some(k) if k + 1 < nz && t > 0.0 => {
                            (1.0 - t) * st[[k, yy, xx]] + t * st[[k + 1, yy, xx]]
                        }
                        Some(k) => st[[k, yy, xx]],
                    };
                }
            }
        }
        out
    }
}

impl Camera for SimCamera {
    fn id(&self) -> &DeviceId {
        &self.id
    }
    fn shape(&self) -> [usize; 2] {
        [self.roi[3], self.roi[2]]
    }
    fn set_exposure_ms(&mut self, ms: f64) -> Result<()> {
        if !(ms.is_finite() && ms >= 0.0) {
            return Err(HwError::Protocol {
                device: self.id.clone(),
                command: "set exposure".into(),
                detail: format!("{ms} ms must be finite and ≥ 0"),
            });
        }
        self.exposure_ms = ms;
        Ok(())
    }
    fn snap(&mut self) -> Result<Frame> {
        if self.real_time && self.exposure_ms > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(self.exposure_ms / 1e3));
        }
        let pattern = self.world.pattern();
        let i = self.intensity(pattern);
        let [h, w] = self.shape();
        let mut model = self.model.clone();
        if self.ref_exposure_ms > 0.0 {
            model.photons_bg *= (self.exposure_ms / self.ref_exposure_ms).max(1e-9);
        }
        model.seed = stream_seed(self.model.seed, pattern as u32, self.frame_no);
        self.frame_no = self.frame_no.wrapping_add(1);
        let i3 = i
            .into_shape_with_order((1, h, w))
            .map_err(|e| HwError::Protocol {
                device: self.id.clone(),
                command: "snap".into(),
                detail: e.to_string(),
            })?;
        let (adu, _) = expose(i3.view(), 1.0, &model, 0).map_err(|e| HwError::Protocol {
            device: self.id.clone(),
            command: "snap".into(),
            detail: e.to_string(),
        })?;
        Ok(Frame {
            height: h,
            width: w,
            pixels: adu.iter().map(|&v| v as u16).collect(),
        })
    }
}
