//! Refractive index from Δn or from the scattering potential V (seed Eq. 11).

use ndarray::Array3;

use crate::{ReconError, Result};
use qobm_core::{Optics, Volume};

/// What a reconstructed volume holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum Quantity {
    /// Δn = n − n0 (dimensionless).
    #[default]
    Dn,
    /// Scattering potential V = k0²(n0² − n²) in rad²/µm² (seed Eq. 11, k0 = 2π/λ0).
    V,
}

/// Absolute index n from Δn (n = n0 + Δn) or from V, inverting V = k0²(n0² − n²) exactly
/// (seed Eq. 11): n = sqrt(n0² − V/k0²). An element with n0² − V/k0² < 0 (no real index)
/// is an error naming the voxel. Allocates the result; metadata is kept, `quantity=n` set.
///
/// ```
/// use qobm_core::{Grid, Optics, Volume};
/// use qobm_recon::{to_ri, v_from_n, Quantity};
/// let o = Optics::new(0.72, 1.533, 0.7).unwrap();
/// let g = Grid::new([1, 1, 1], [1.0; 3]).unwrap();
/// let v = Volume::from_vec(g, vec![v_from_n(1.581, &o) as f32]).unwrap();
/// let n = to_ri(&v, Quantity::V, &o).unwrap();
/// assert!((n.view()[[0, 0, 0]] - 1.581).abs() < 1e-5);
/// ```
pub fn to_ri(vol: &Volume<f32>, quantity: Quantity, optics: &Optics) -> Result<Volume<f32>> {
    let n0 = optics.n0();
    let k0 = optics.k0();
    let data = vol.view();
    let out: Array3<f32> = match quantity {
        Quantity::Dn => data.mapv(|d| (n0 + d as f64) as f32),
        Quantity::V => {
            if let Some(((z, y, x), &value)) = data
                .indexed_iter()
                .find(|(_, &v)| n0 * n0 - v as f64 / (k0 * k0) < 0.0)
            {
                return Err(ReconError::NoRealIndex {
                    index: [z, y, x],
                    value,
                    n2: n0 * n0 - value as f64 / (k0 * k0),
                });
            }
            // seed Eq. 11 inverted: n = sqrt(n0² − V/k0²)
            data.mapv(|v| (n0 * n0 - v as f64 / (k0 * k0)).sqrt() as f32)
        }
    };
    let mut r = Volume::new(*vol.grid(), out)?;
    for (k, v) in vol.meta() {
        r.set_meta(k.clone(), v.clone());
    }
    r.set_meta("quantity", "n");
    r.set_meta("n0", n0.to_string());
    Ok(r)
}

/// The scattering potential of index `n`: V = k0²(n0² − n²) in rad²/µm² (seed Eq. 11).
pub fn v_from_n(n: f64, optics: &Optics) -> f64 {
    let k0 = optics.k0();
    k0 * k0 * (optics.n0() * optics.n0() - n * n)
}

/// Δn from V, exactly: n(V) − n0.
pub fn dn_from_v(v: f64, optics: &Optics) -> Option<f64> {
    let k0 = optics.k0();
    let n2 = optics.n0() * optics.n0() - v / (k0 * k0);
    (n2 >= 0.0).then(|| n2.sqrt() - optics.n0())
}
