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
        Quantity::Dn => data.mapv(|d| n_from_dn(d, n0)),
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

/// n = n0 + Δn, rounded once to f32 (what [`to_ri`] computes per voxel for Δn).
#[inline]
fn n_from_dn(dn: f32, n0: f64) -> f32 {
    (n0 + dn as f64) as f32
}

/// [`to_ri`] of a Δn array in place: each voxel becomes n = n0 + Δn, the same bits as
/// `to_ri(.., Quantity::Dn, ..)` without allocating a second array.
pub(crate) fn dn_to_n_in_place(a: &mut Array3<f32>, optics: &Optics) {
    let n0 = optics.n0();
    a.mapv_inplace(|d| n_from_dn(d, n0));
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

/// Largest phase delay k0·|∫Δn dz| (rad) through a column above which [`born_warnings`]
/// flags a reconstruction as beyond the first-Born regime the OTF assumes.
pub const BORN_PHASE_LIMIT_RAD: f64 = std::f64::consts::FRAC_PI_4;

/// Warnings (also logged) when a Δn reconstruction looks beyond first Born: the largest
/// column phase delay k0·|∫Δn dz| exceeds [`BORN_PHASE_LIMIT_RAD`]. Empty when fine.
pub fn born_warnings(
    dn: ndarray::ArrayView3<f32>,
    grid: &qobm_core::Grid,
    optics: &Optics,
) -> Vec<String> {
    let dz = grid.voxel_um()[0];
    let k0 = optics.k0();
    let (_, ny, nx) = dn.dim();
    // Column sums ∫Δn dz accumulated plane by plane (memory order), each column's terms
    // added in z order as a per-column sum would.
    let mut col = ndarray::Array2::<f64>::zeros((ny, nx));
    for plane in dn.outer_iter() {
        ndarray::Zip::from(&mut col)
            .and(&plane)
            .for_each(|c, &v| *c += v as f64);
    }
    let mut worst = (0f64, 0usize, 0usize);
    for ((y, x), &c) in col.indexed_iter() {
        let p = (k0 * dz * c).abs();
        if p > worst.0 {
            worst = (p, y, x);
        }
    }
    let mut w = Vec::new();
    if worst.0 > BORN_PHASE_LIMIT_RAD {
        let msg = format!(
            "beyond first Born: phase delay k0·∫Δn dz = {:.2} rad at (y, x) = ({}, {}) exceeds {:.2} rad; \
             linear inversion underestimates strong objects (multiple scattering, lensing)",
            worst.0, worst.1, worst.2, BORN_PHASE_LIMIT_RAD
        );
        tracing::warn!("{msg}");
        w.push(msg);
    }
    w
}
