//! First-Born forward model: each LED's stack from its single-source 3D OTF,
//! `I = I0·(1 + ifftn(T · fftn(Δn)))` (DESIGN.md "Forward models"; exact to the linear
//! model, and it shares the OTF's assumptions — an "inverse crime" when used to test a
//! reconstruction).

use ndarray::{Array3, ArrayView3};
use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::{otf3d, Illumination, OtfOptions, Source, Target};

use crate::Result;

/// I/I0 for one LED of source `source` (Δn on `grid`); background 1.
///
/// Laterally periodic like the multi-slice model (`pad_xy = 0`: the OTF lives on the
/// volume's own lateral frequency lattice, so the source is used exactly as given, with no
/// resampling); z is padded as qobm-optics chooses so the PSF does not wrap. Allocates the
/// OTF (complex, padded shape).
pub fn born_stack(
    dn: ArrayView3<f32>,
    grid: &Grid,
    optics: &Optics,
    source: &Source,
    job: &Job,
) -> Result<Array3<f32>> {
    let opts = OtfOptions {
        target: Target::Dn,
        pad_xy: Some(0),
        ..OtfOptions::default()
    };
    let otf = otf3d(
        grid,
        optics,
        &Illumination::Single(source.clone()),
        &opts,
        job,
    )?;
    let mut m = otf.apply(dn)?;
    m.mapv_inplace(|x| 1.0 + x);
    Ok(m)
}
