//! Helpers shared by the integration tests. Everything here is written independently of
//! the OTF code under test (only qobm-core's FFT and the Source weights are used).
#![allow(dead_code)]

use std::f64::consts::PI;

use ndarray::{Array2, Array3};
use num_complex::Complex64;
use qobm_core::fft::{self, Direction};
use qobm_core::{fftfreq, Grid, Optics, C32};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// max |a − b| / max |b|.
pub fn rel_max_err(a: &Array3<f32>, b: &Array3<f32>) -> f64 {
    let m = b.iter().fold(0f64, |m, v| m.max(v.abs() as f64));
    let e = a
        .iter()
        .zip(b.iter())
        .fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
    e / m
}

/// ‖a − b‖₂ / ‖b‖₂.
pub fn rel_l2_err(a: &Array3<f32>, b: &Array3<f32>) -> f64 {
    let n: f64 = b.iter().map(|v| (*v as f64).powi(2)).sum();
    let e: f64 = a
        .iter()
        .zip(b.iter())
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum();
    (e / n).sqrt()
}

/// max |a − b| / max |b| for complex arrays of any dimension.
pub fn rel_max_err_c<'a>(
    a: impl Iterator<Item = &'a C32>,
    b: impl Iterator<Item = &'a C32> + Clone,
) -> f64 {
    let m = b.clone().fold(0f64, |m, v| m.max(v.norm() as f64));
    let e = a
        .zip(b)
        .fold(0f64, |m, (x, y)| m.max((x - y).norm() as f64));
    e / m
}

/// A real random volume whose lateral spectrum is confined to |q| ≤ qmax (cycles/µm) and
/// axial spectrum to |q_z| ≤ qzmax; Gaussian coefficients, fixed seed, unit max.
pub fn band_limited_object(grid: &Grid, qmax: f64, qzmax: f64, seed: u64) -> Array3<f32> {
    let s = grid.shape();
    let (fz, fy, fx) = (grid.freq_z(), grid.freq_y(), grid.freq_x());
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut c = Array3::<C32>::zeros((s[0], s[1], s[2]));
    for ((z, y, x), v) in c.indexed_iter_mut() {
        let r = rng.gen::<f32>() - 0.5;
        let i = rng.gen::<f32>() - 0.5;
        if fy[y] * fy[y] + fx[x] * fx[x] <= qmax * qmax && fz[z].abs() <= qzmax {
            *v = C32::new(r, i);
        }
    }
    fft::fft3(&mut c, Direction::Inverse);
    let o = c.map(|v| v.re);
    let m = o.iter().fold(0f32, |m, v| m.max(v.abs()));
    o.map(|v| v / m)
}

/// Inverse FFT along z only (1/Nz).
pub fn ifft_z(t: &Array3<C32>) -> Array3<C32> {
    let mut a = t.clone();
    fft::fft_axes(&mut a, &[0], Direction::Inverse);
    a
}

/// Signed index of FFT-order index i.
pub fn signed(i: usize, n: usize) -> i64 {
    if i < n.div_ceil(2) {
        i as i64
    } else {
        i as i64 - n as i64
    }
}

/// First-Born angular-spectrum model of the epi-mode image stack (light toward −z),
/// linearised in V: for every source point u (plane wave e^{2πi(u·x − η(u)z)}), the field
/// scattered by every slice z' is propagated as outgoing waves toward −z,
///   A(f) = −(i/4π)/η(f) · Σ_z' Δz e^{2πi(η(f) − η(u)) z'} FFT2[V(z') e^{2πiu·x}](f),
/// imaged at the focus plane z_f with P(f) e^{−2πiη(f) z_f}, and ΔI = 2 Re(E0* E_s) with
/// E0 = e^{2πi(u·x − η(u) z_f)}. Returns Σ_u w ΔI / Σ_u w (over u in the pupil) on the
/// object's own planes: the prediction of I/I0 − 1 (or, with signed weights w = S1 − S2
/// and norm I0[S1] + I0[S2], of the normalised difference).
pub fn born_epi_model(
    grid: &Grid,
    optics: &Optics,
    w: &Array2<f64>,
    norm: f64,
    dn: &Array3<f32>,
) -> Array3<f32> {
    let s = grid.shape();
    let v = grid.voxel_um();
    let (nz, ny, nx) = (s[0], s[1], s[2]);
    let (fy, fx) = (fftfreq(ny, v[1]), fftfreq(nx, v[2]));
    let fc = optics.na() / optics.wavelength_um();
    let r = optics.n0() / optics.wavelength_um();
    let eta = |y: f64, x: f64| (r * r - y * y - x * x).max(0.0).sqrt();
    let inp = |y: f64, x: f64| y * y + x * x <= fc * fc;
    let k0 = 2.0 * PI / optics.wavelength_um();
    let vscale = -2.0 * k0 * k0 * optics.n0(); // V = −2 k0² n0 Δn
    let mut total = Array3::<f64>::zeros((nz, ny, nx));
    for ((iy, ix), &wt) in w.indexed_iter() {
        if wt == 0.0 || !inp(fy[iy], fx[ix]) {
            continue;
        }
        let (uy, ux) = (fy[iy], fx[ix]);
        let eu = eta(uy, ux);
        // A(f) accumulated over slices
        let mut a = Array2::<Complex64>::zeros((ny, nx));
        for z in 0..nz {
            let zp = z as f64 * v[0];
            let mut sl = Array3::<C32>::zeros((1, ny, nx));
            for y in 0..ny {
                for x in 0..nx {
                    let ph = 2.0 * PI * (uy * y as f64 * v[1] + ux * x as f64 * v[2]);
                    let val = vscale * dn[[z, y, x]] as f64;
                    sl[[0, y, x]] = C32::new((val * ph.cos()) as f32, (val * ph.sin()) as f32);
                }
            }
            fft::fft2_planes(&mut sl, Direction::Forward);
            for y in 0..ny {
                for x in 0..nx {
                    if !inp(fy[y], fx[x]) {
                        continue;
                    }
                    let ef = eta(fy[y], fx[x]);
                    let ph = 2.0 * PI * (ef - eu) * zp;
                    let c = sl[[0, y, x]];
                    a[[y, x]] +=
                        Complex64::new(c.re as f64, c.im as f64) * Complex64::from_polar(v[0], ph);
                }
            }
        }
        for zf in 0..nz {
            let z = zf as f64 * v[0];
            let mut e = Array3::<C32>::zeros((1, ny, nx));
            for y in 0..ny {
                for x in 0..nx {
                    if !inp(fy[y], fx[x]) {
                        continue;
                    }
                    let ef = eta(fy[y], fx[x]);
                    let c = a[[y, x]]
                        * Complex64::new(0.0, -1.0 / (4.0 * PI * ef))
                        * Complex64::from_polar(1.0, -2.0 * PI * ef * z);
                    e[[0, y, x]] = C32::new(c.re as f32, c.im as f32);
                }
            }
            fft::fft2_planes(&mut e, Direction::Inverse);
            for y in 0..ny {
                for x in 0..nx {
                    let ph = 2.0 * PI * (uy * y as f64 * v[1] + ux * x as f64 * v[2] - eu * z);
                    let e0 = Complex64::from_polar(1.0, ph);
                    let es = Complex64::new(e[[0, y, x]].re as f64, e[[0, y, x]].im as f64);
                    total[[zf, y, x]] += wt * 2.0 * (e0.conj() * es).re;
                }
            }
        }
    }
    total.map(|v| (v / norm) as f32)
}

/// Σ of the weights inside the pupil.
pub fn i0(grid: &Grid, optics: &Optics, w: &Array2<f64>) -> f64 {
    let v = grid.voxel_um();
    let s = grid.shape();
    let (fy, fx) = (fftfreq(s[1], v[1]), fftfreq(s[2], v[2]));
    let fc = optics.na() / optics.wavelength_um();
    w.indexed_iter()
        .filter(|((y, x), _)| fy[*y] * fy[*y] + fx[*x] * fx[*x] <= fc * fc)
        .map(|(_, v)| *v)
        .sum()
}

/// Runs `f` with a tracing subscriber that captures WARN+ output; returns (result, log).
pub fn capture_warnings<R>(f: impl FnOnce() -> R) -> (R, String) {
    capture_logs(tracing::Level::WARN, f)
}

/// Runs `f` with a subscriber recording events at `level` and above; returns the log text.
pub fn capture_logs<R>(level: tracing::Level, f: impl FnOnce() -> R) -> (R, String) {
    use std::sync::{Arc, Mutex};
    #[derive(Clone, Default)]
    struct Buf(Arc<Mutex<Vec<u8>>>);
    impl std::io::Write for Buf {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buf = Buf::default();
    let b2 = buf.clone();
    let sub = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_ansi(false)
        .with_writer(move || b2.clone())
        .finish();
    let r = tracing::subscriber::with_default(sub, f);
    let log = String::from_utf8_lossy(&buf.0.lock().unwrap()).to_string();
    (r, log)
}
