//! The 2D-stack baseline: every focus plane deconvolved with the 2D OTF (seed Eq. 9), then
//! phase → Δn with the slice thickness (seed Eq. 3).

use ndarray::{Array3, ArrayView2, ArrayView3};

use crate::tikhonov::{Alpha, AlphaChoice, TikhonovPlan};
use crate::util::shape3;
use crate::{ReconError, Result};
use qobm_core::fft::PadMode;
use qobm_core::progress::Job;
use qobm_core::C32;

/// Per-plane Tikhonov deconvolution of K difference stacks with their 2D phase OTFs
/// (`[py, px]`, FFT order, each ≥ the stacks' lateral shape; zero-padded laterally, no
/// padding or coupling along z), φ = F₂⁻¹{Σ_k T_k* D_k / (Σ|T_k|² + α)}, then
/// Δn = φ / (k0 · dz_slice) (seed Eq. 3, k0 = 2π/λ0 in rad/µm, `dz_slice_um` in µm).
///
/// This equals a 3D Tikhonov solve whose OTF does not depend on q_z, which is how it is
/// computed (the same α rules apply, α in units of |T_2D|²). Returns Δn and the α used.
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
