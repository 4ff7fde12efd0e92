//! The 2D-stack baseline: every focus plane deconvolved with the 2D OTF (seed Eq. 9), then
//! phase → Δn with the slice thickness (seed Eq. 3).

use ndarray::{Array3, ArrayView2, ArrayView3};

use crate::tikhonov::{Alpha, AlphaChoice, TikhonovPlan};
use crate::util::shape3;
use crate::{ReconError, Result};
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::C32;

/// The slice thickness Δz (µm) of seed Eq. 3 that calibrates [`stack2d`] for objects much
/// thicker than the plane step: every focus plane of such an object carries the phase of a
/// slab of thickness L(q⊥) = dz · T(q⊥, q_z = 0) / mean_{q_z} T(q⊥, q_z) (the in-focus 2D OTF
/// is the q_z-mean of the 3D OTF, DESIGN's thin limit; a z-invariant object only excites
/// q_z = 0). Returns the least-squares L over the lateral frequencies of every OTF,
/// dz · Re Σ conj(T̄) T₀ / Σ |T̄|², from 3D OTFs (`[qz, qy, qx]`, FFT order, unpadded in z)
/// on a z grid of step `dz_um`. With the plane step itself as Δz, stack2d overestimates
/// Δn by about L/dz (≈ 5× on the bench scenes).
pub fn effective_slice_um(otf3d: &[ArrayView3<C32>], dz_um: f64) -> Result<f64> {
    if !(dz_um.is_finite() && dz_um > 0.0) {
        return Err(ReconError::invalid(
            "dz_um",
            dz_um,
            "must be finite and > 0 µm",
        ));
    }
    let (mut num, mut den) = (0f64, 0f64);
    for t in otf3d {
        let nz = t.shape()[0];
        if nz == 0 {
            return Err(ReconError::invalid(
                "otf3d",
                "0 planes",
                "needs at least one q_z plane",
            ));
        }
        let mean = t
            .mean_axis(ndarray::Axis(0))
            .ok_or_else(|| ReconError::invalid("otf3d", "empty", "needs at least one q_z plane"))?;
        let t0 = t.index_axis(ndarray::Axis(0), 0);
        for (m, z) in mean.iter().zip(t0.iter()) {
            let (mr, mi, zr, zi) = (m.re as f64, m.im as f64, z.re as f64, z.im as f64);
            num += mr * zr + mi * zi;
            den += mr * mr + mi * mi;
        }
    }
    if !(den > 0.0 && num > 0.0) {
        return Err(ReconError::invalid(
            "otf3d",
            "zero in-focus response",
            "cannot calibrate the slice thickness",
        ));
    }
    Ok(dz_um * num / den)
}

/// Per-plane Tikhonov deconvolution of K difference stacks with their 2D phase OTFs
/// (`[py, px]`, FFT order, each ≥ the stacks' lateral shape; zero-padded laterally, no
/// padding or coupling along z), φ = F₂⁻¹{Σ_k T_k* D_k / (Σ|T_k|² + α)}, then
/// Δn = φ / (k0 · dz_slice) (seed Eq. 3, k0 = 2π/λ0 in rad/µm, `dz_slice_um` in µm).
///
/// This equals a 3D Tikhonov solve whose OTF does not depend on q_z, which is how it is
/// computed (the same α rules apply, α in units of |T_2D|²). Returns Δn and the α used.
///
/// α's normalisation: with `otf2d` from `qobm_optics::otf2d` of an opposed pair, T_2D is the
/// background-normalised 2D phase TF — (I1 − I2)/(I1 + I2) per radian of φ — and α adds to
/// Σ_k |T_k|² over the K pairs, as in the seed authors' own 2D processing, so
/// `Alpha::Fixed(5e-3)` is their α (2e-2 for their paper phantoms). The choice is
/// independent of `dz_slice_um`, which only scales the result.
pub fn stack2d(
    data: &[ArrayView3<f32>],
    otf2d: &[ArrayView2<C32>],
    alpha: Alpha,
    k0: f64,
    dz_slice_um: f64,
    job: &Job,
) -> Result<(Array3<f32>, AlphaChoice)> {
    if !(dz_slice_um.is_finite() && dz_slice_um > 0.0) {
        return Err(ReconError::invalid(
            "dz_slice_um",
            dz_slice_um,
            "must be finite and > 0 µm",
        ));
    }
    if !(k0.is_finite() && k0 > 0.0) {
        return Err(ReconError::invalid(
            "k0",
            k0,
            "must be finite and > 0 rad/µm",
        ));
    }
    let Some(d0) = data.first() else {
        return Err(ReconError::invalid(
            "stacks",
            0,
            "at least one stack is needed",
        ));
    };
    let [nz, _, _] = shape3(d0);
    let views: Vec<ArrayView3<C32>> = otf2d
        .iter()
        .map(|t| {
            let (py, px) = t.dim();
            t.broadcast((nz, py, px)).ok_or_else(|| {
                ReconError::invalid("otf2d", format!("{:?}", t.shape()), "cannot broadcast")
            })
        })
        .collect::<Result<_>>()?;
    let plan = TikhonovPlan::new(&views, shape3(d0), PadMode::Zero)?;
    let (mut phi, choice) = plan.solve(data, alpha, job)?;
    // seed Eq. 3: φ = k0 · Δz · Δn
    let s = (1.0 / (k0 * dz_slice_um)) as f32;
    phi.mapv_inplace(|v| v * s);
    Ok((phi, choice))
}
