//! A writer of the LabVIEW rig's raw format, written here from the format's description
//! (headerless 16-bit samples, column-major like MATLAB's `fread(fid, [h, w], 'uint16')`,
//! one file per frame, four frames per focus position = LEDs 1–4), independently of
//! `qobm_core::import::labview`, so an import round trip checks the importer against it.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use qobm_core::acquisition::Acquisition;
use qobm_core::tiff::StackReader;

/// A simulated acquisition folder `dir/name` (a sphere of Δn 0.01 in n0 = 1.4, first
/// Born, camera noise: u16 stacks; λ 0.72 µm, NA 0.7, voxel `voxel_um`).
pub fn simulated(dir: &Path, name: &str, shape: [usize; 3], radius_um: f64) -> PathBuf {
    let scene = dir.join(format!("{name}_scene.tif"));
    let script = crate::common::script(
        dir,
        &format!("{name}_scene.rhai"),
        &format!(
            "save(sphere(grid({shape:?}, [0.5, 0.2, 0.2]), #{{ radius_um: {radius_um:?}, dn: 0.01 }}), \"{}\");",
            scene.display()
        ),
    );
    assert!(crate::common::qobm(&["run", &script]).status.success());
    let t = dir.join(name);
    let o = crate::common::qobm(&[
        "simulate",
        "--scene",
        scene.to_str().unwrap(),
        "--out",
        t.to_str().unwrap(),
        "--model",
        "born",
        "--n0",
        "1.4",
    ]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    t
}

/// Which file-name pattern to write.
#[derive(Clone, Copy, Debug)]
pub enum Naming {
    /// `<ID>_<N>__X<x>_Y<y>__Z<z>_<q>_<yy-mm-dd_HH-MM-SS>.bin`, 3 frames per second, N
    /// counting from 0 again each second (so only time-then-N gives the right order).
    ClockQ,
    /// The same without `_<q>`.
    Clock,
    /// `<ID>_<N>__X<x>_Y<y>_Z<z>_time<t>.bin`.
    Time,
}

/// The original stacks of `acq` as u16 `[z][y*x]`, in LabVIEW LED order: LED 1..4 = the
/// LEDs at azimuth 0, 180, 90, 270.
pub fn stacks_in_led_order(acq: &Path) -> (Vec<Vec<Vec<u16>>>, [usize; 3]) {
    let a = Acquisition::read(acq).unwrap();
    let mut out = Vec::new();
    let mut shape = [0; 3];
    for want in [0.0, 180.0, 90.0, 270.0] {
        let i = a
            .leds
            .iter()
            .position(|l| l.azimuth_deg == want)
            .unwrap_or_else(|| panic!("no LED at {want}°"));
        let mut r = StackReader::open(&a.led_path(i).unwrap()).unwrap();
        shape = r.header().shape;
        let planes = (0..shape[0])
            .map(|z| r.read_plane_u16(z).unwrap())
            .collect();
        out.push(planes);
    }
    (out, shape)
}

/// Writes one frame: row-major `page` `[h][w]` stored column-major.
pub fn write_frame(path: &Path, page: &[u16], h: usize, w: usize, big_endian: bool) {
    let mut bytes = Vec::with_capacity(2 * h * w);
    for c in 0..w {
        for r in 0..h {
            let v = page[r * w + c];
            bytes.extend_from_slice(&if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            });
        }
    }
    std::fs::write(path, bytes).unwrap();
}

/// Writes the stacks of `acq` as LabVIEW frames of ID `id` into `dir`, stage Z of plane k
/// = `z0 + k * step` (stage units). Returns the frame files in acquisition order.
pub fn write_acq(
    acq: &Path,
    dir: &Path,
    id: &str,
    naming: Naming,
    big_endian: bool,
    z0: f64,
    step: f64,
) -> Vec<PathBuf> {
    std::fs::create_dir_all(dir).unwrap();
    let (stacks, [nz, h, w]) = stacks_in_led_order(acq);
    let mut files = Vec::new();
    let mut frame = 0usize;
    for z in 0..nz {
        let zs = z0 + z as f64 * step;
        for (led, stack) in stacks.iter().enumerate() {
            let (sec, n) = (frame / 3, frame % 3);
            let name = match naming {
                Naming::ClockQ => format!(
                    "{id}_{n}__X-12.5_Y40__Z{zs}_{led}_24-03-01_14-{:02}-{:02}.bin",
                    sec / 60,
                    sec % 60
                ),
                Naming::Clock => format!(
                    "{id}_{n}__X-12.5_Y40__Z{zs}_24-03-01_14-{:02}-{:02}.bin",
                    sec / 60,
                    sec % 60
                ),
                Naming::Time => {
                    format!("{id}_{frame}__X0_Y0_Z{zs}_time{}.bin", frame as f64 * 0.25)
                }
            };
            let p = dir.join(name);
            write_frame(&p, &stack[z], h, w, big_endian);
            files.push(p);
            frame += 1;
        }
    }
    files
}
