//! Double-precision 2D FFT for the multi-slice propagator.
//!
//! The split-step method applies hundreds of transforms to the same field, so it runs in
//! f64 (qobm-core's engine is f32). Spectra are kept **transposed**: a spectrum buffer is
//! laid out `[fx][fy]` (row = x frequency), which saves one transpose per transform; all
//! spectral kernels are built in that layout with [`Fft2::spectral_index`].
//! Forward is unnormalised, inverse scaled by 1/N (the DESIGN.md convention).

use std::sync::Arc;

use num_complex::Complex;
use rustfft::{Fft, FftPlanner};

/// Complex double precision.
pub type C64 = Complex<f64>;

/// Plans for one `[ny, nx]` shape; cheap to share between threads (scratch is per call).
pub(crate) struct Fft2 {
    pub ny: usize,
    pub nx: usize,
    fx_fwd: Arc<dyn Fft<f64>>,
    fx_inv: Arc<dyn Fft<f64>>,
    fy_fwd: Arc<dyn Fft<f64>>,
    fy_inv: Arc<dyn Fft<f64>>,
}

/// Per-thread work buffers for [`Fft2`].
pub(crate) struct Work {
    pub tmp: Vec<C64>,
    pub scratch: Vec<C64>,
}

impl Fft2 {
    pub fn new(ny: usize, nx: usize) -> Fft2 {
        let mut p = FftPlanner::<f64>::new();
        Fft2 {
            ny,
            nx,
            fx_fwd: p.plan_fft_forward(nx),
            fx_inv: p.plan_fft_inverse(nx),
            fy_fwd: p.plan_fft_forward(ny),
            fy_inv: p.plan_fft_inverse(ny),
        }
    }

    pub fn work(&self) -> Work {
        let s = [&self.fx_fwd, &self.fx_inv, &self.fy_fwd, &self.fy_inv]
            .iter()
            .map(|f| f.get_inplace_scratch_len())
            .max()
            .unwrap_or(0);
        Work {
            tmp: vec![C64::new(0.0, 0.0); self.ny * self.nx],
            scratch: vec![C64::new(0.0, 0.0); s],
        }
    }

    /// Index of frequency `(iy, ix)` (FFT order) in a transposed spectrum buffer.
    #[inline]
    pub fn spectral_index(&self, iy: usize, ix: usize) -> usize {
        ix * self.ny + iy
    }

    /// Real-space `[y][x]` field in `buf` -> transposed spectrum `[fx][fy]` in `buf`.
    pub fn forward(&self, buf: &mut [C64], w: &mut Work) {
        let (ny, nx) = (self.ny, self.nx);
        self.fx_fwd.process_with_scratch(buf, &mut w.scratch);
        transpose(buf, &mut w.tmp, ny, nx);
        self.fy_fwd.process_with_scratch(&mut w.tmp, &mut w.scratch);
        buf.copy_from_slice(&w.tmp);
    }

    /// Transposed spectrum in `buf` -> real-space `[y][x]` field in `buf` (scaled by 1/N).
    ///
    /// `rows` limits the first stage to the x-frequency rows that may be nonzero (e.g. those
    /// inside the pupil); rows outside it must be zero in `buf`.
    pub fn inverse(&self, buf: &mut [C64], w: &mut Work, rows: Option<&[usize]>) {
        let (ny, nx) = (self.ny, self.nx);
        match rows {
            Some(rows) => {
                for &r in rows {
                    self.fy_inv
                        .process_with_scratch(&mut buf[r * ny..(r + 1) * ny], &mut w.scratch);
                }
            }
            None => self.fy_inv.process_with_scratch(buf, &mut w.scratch),
        }
        transpose(buf, &mut w.tmp, nx, ny);
        self.fx_inv.process_with_scratch(&mut w.tmp, &mut w.scratch);
        let s = 1.0 / (ny * nx) as f64;
        for (b, t) in buf.iter_mut().zip(w.tmp.iter()) {
            *b = t * s;
        }
    }
}

/// `dst[c][r] = src[r][c]` for a `rows × cols` source, cache-blocked.
fn transpose(src: &[C64], dst: &mut [C64], rows: usize, cols: usize) {
    const B: usize = 32;
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    dst[c * rows + r] = src[r * cols + c];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast 2D transform against a naive DFT (its slow, obviously-correct twin).
    #[test]
    fn fft2_matches_naive_dft() {
        let (ny, nx) = (6, 10);
        let f = Fft2::new(ny, nx);
        let mut w = f.work();
        let data: Vec<C64> = (0..ny * nx)
            .map(|i| C64::new((i as f64 * 0.37).sin(), (i as f64 * 0.11).cos()))
            .collect();
        let mut buf = data.clone();
        f.forward(&mut buf, &mut w);
        for ky in 0..ny {
            for kx in 0..nx {
                let mut s = C64::new(0.0, 0.0);
                for y in 0..ny {
                    for x in 0..nx {
                        let ph = -2.0 * std::f64::consts::PI * (ky * y) as f64 / ny as f64
                            - 2.0 * std::f64::consts::PI * (kx * x) as f64 / nx as f64;
                        s += data[y * nx + x] * C64::from_polar(1.0, ph);
                    }
                }
                let got = buf[f.spectral_index(ky, kx)];
                assert!((got - s).norm() < 1e-9, "({ky},{kx}): {got} vs {s}");
            }
        }
        f.inverse(&mut buf, &mut w, None);
        for (a, b) in buf.iter().zip(&data) {
            assert!((a - b).norm() < 1e-12);
        }
    }
}
