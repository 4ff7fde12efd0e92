//! Test fixtures made by code: a small reference-style DPC OTF, naive f64 DFTs, beads.
#![allow(dead_code)]

use ndarray::Array3;
use num_complex::Complex64;
use qobm_core::{fftfreq, Grid, Optics, C32};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Naive 1D DFTs along every axis (f64), forward unnormalised, inverse 1/N.
pub fn dft3(a: &Array3<Complex64>, inverse: bool) -> Array3<Complex64> {
    let mut cur = a.clone();
    for axis in 0..3 {
        let n = cur.shape()[axis];
        let sign = if inverse { 1.0 } else { -1.0 };
        let tw: Vec<Complex64> = (0..n)
            .map(|k| {
                Complex64::from_polar(1.0, sign * 2.0 * std::f64::consts::PI * k as f64 / n as f64)
            })
            .collect();
        let mut out = Array3::<Complex64>::zeros(cur.raw_dim());
        for (idx, o) in out.indexed_iter_mut() {
            let (i, j, l) = idx;
            let kk = [i, j, l][axis];
            let mut s = Complex64::new(0.0, 0.0);
            for m in 0..n {
                let mut src = [i, j, l];
                src[axis] = m;
                s += cur[src] * tw[(kk * m) % n];
            }
            *o = if inverse { s / n as f64 } else { s };
        }
        cur = out;
    }
    cur
}

/// First-Born forward model in f64: real(F⁻¹{T · F{x}}).
pub fn forward_f64(x: &Array3<f64>, t: &Array3<C32>) -> Array3<f64> {
    let xc = x.mapv(|v| Complex64::new(v, 0.0));
    let mut f = dft3(&xc, false);
    f.zip_mut_with(t, |a, b| *a *= Complex64::new(b.re as f64, b.im as f64));
    dft3(&f, true).mapv(|c| c.re)
}

/// A DPC pair OTF to Δn from the DESIGN.md formula, evaluated the reference way
/// (loop over source and pupil points, δ binned into the q_z bin): half-disc sources of
/// illumination NA `na_ill` on either side of azimuth `az_deg`, epi sign (q_z → −q_z).
pub fn dpc_otf(grid: &Grid, optics: &Optics, na_ill: f64, az_deg: f64) -> Array3<C32> {
    let [nz, ny, nx] = grid.shape();
    let [dz, dy, dx] = grid.voxel_um();
    let fy = fftfreq(ny, dy);
    let fx = fftfreq(nx, dx);
    let dqz = 1.0 / (nz as f64 * dz);
    let du2 = 1.0 / (ny as f64 * dy * nx as f64 * dx);
    let cut = optics.cutoff_freq();
    let ill = na_ill / optics.wavelength_um();
    let (c, s) = (az_deg.to_radians().cos(), az_deg.to_radians().sin());
    let p = |y: f64, x: f64| (x * x + y * y).sqrt() <= cut;
    let eta = |y: f64, x: f64| optics.eta(x, y);
    // H_V[S1] − H_V[S2]; S1 = half-disc where u·(c, s) > 0, S2 the mirror: weight ±1.
    let mut h = Array3::<Complex64>::zeros((nz, ny, nx));
    let mut i0 = 0.0;
    for (iuy, &uy) in fy.iter().enumerate() {
        for (iux, &ux) in fx.iter().enumerate() {
            let r = (ux * ux + uy * uy).sqrt();
            if r > ill || !p(uy, ux) {
                continue;
            }
            let proj = ux * c + uy * s;
            if proj.abs() < 1e-12 {
                continue;
            }
            let sw = if proj > 0.0 { 1.0 } else { -1.0 };
            i0 += 2.0 * 0.5 * du2; // I0[S1] + I0[S2] share each point once (weight 1 each half)
            for (iqy, _) in fy.iter().enumerate() {
                for (iqx, _) in fx.iter().enumerate() {
                    for sgn in [1isize, -1] {
                        let jy =
                            (iuy as isize + sgn * iqy as isize).rem_euclid(ny as isize) as usize;
                        let jx =
                            (iux as isize + sgn * iqx as isize).rem_euclid(nx as isize) as usize;
                        let (vy, vx) = (fy[jy], fx[jx]);
                        if !p(vy, vx) {
                            continue;
                        }
                        let e = eta(vy, vx);
                        let qz = if sgn == 1 {
                            e - eta(uy, ux)
                        } else {
                            eta(uy, ux) - e
                        };
                        let qz = -qz; // epi: light travels toward −z
                        let bz = ((qz / dqz).round() as isize).rem_euclid(nz as isize) as usize;
                        let val = -(sgn as f64) * du2 / e / dqz / (4.0 * std::f64::consts::PI);
                        h[[bz, iqy, iqx]] += Complex64::new(0.0, sw * val);
                    }
                }
            }
        }
    }
    let k0 = optics.k0();
    let scale = -2.0 * k0 * k0 * optics.n0() / i0;
    h.mapv(|v| {
        let t = v * scale;
        C32::new(t.re as f32, t.im as f32)
    })
}

/// A solid bead of index contrast `dn`, radius `r_um`, centre `[z, y, x]` µm, with
/// 4×4×4 supersampling of the boundary voxels.
pub fn bead(grid: &Grid, c: [f64; 3], r_um: f64, dn: f64) -> Array3<f32> {
    let h = grid.voxel_um();
    let s = grid.shape();
    Array3::from_shape_fn((s[0], s[1], s[2]), |(z, y, x)| {
        let mut inside = 0;
        for a in 0..4 {
            for b in 0..4 {
                for d in 0..4 {
                    let pz = (z as f64 + (a as f64 + 0.5) / 4.0 - 0.5) * h[0] - c[0];
                    let py = (y as f64 + (b as f64 + 0.5) / 4.0 - 0.5) * h[1] - c[1];
                    let px = (x as f64 + (d as f64 + 0.5) / 4.0 - 0.5) * h[2] - c[2];
                    if pz * pz + py * py + px * px <= r_um * r_um {
                        inside += 1;
                    }
                }
            }
        }
        (dn * inside as f64 / 64.0) as f32
    })
}

/// Gaussian noise of standard deviation `sigma`, fixed seed.
pub fn add_noise(a: &mut Array3<f64>, sigma: f64, seed: u64) {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let n = Normal::new(0.0, sigma).unwrap();
    a.mapv_inplace(|v| v + n.sample(&mut rng));
}

/// First-Born data through the fast FFT path (f32), for larger test volumes.
pub fn forward_fft(x: &Array3<f32>, t: &Array3<C32>) -> Array3<f64> {
    let mut c = x.mapv(|v| C32::new(v, 0.0));
    qobm_core::fft::fft3(&mut c, qobm_core::fft::Direction::Forward);
    c.zip_mut_with(t, |a, b| *a *= *b);
    qobm_core::fft::fft3(&mut c, qobm_core::fft::Direction::Inverse);
    c.mapv(|v| v.re as f64)
}
