use crate::{CoreError, Result};

/// Sampling of a volume: shape `[nz, ny, nx]` and voxel size `[dz, dy, dx]` in µm.
///
/// ```
/// let g = qobm_core::Grid::new([4, 8, 8], [0.5, 0.1, 0.1]).unwrap();
/// assert_eq!(g.freq_x()[1], 1.0 / (8.0 * 0.1));
/// assert!(qobm_core::Grid::new([0, 8, 8], [0.5, 0.1, 0.1]).is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    shape: [usize; 3],
    voxel_um: [f64; 3],
}

impl Grid {
    /// A grid with every dimension ≥ 1 and every voxel size finite and > 0 (µm).
    pub fn new(shape: [usize; 3], voxel_um: [f64; 3]) -> Result<Grid> {
        const AXES: [&str; 3] = ["nz", "ny", "nx"];
        const VOX: [&str; 3] = ["dz_um", "dy_um", "dx_um"];
        for i in 0..3 {
            if shape[i] == 0 {
                return Err(CoreError::invalid(AXES[i], shape[i], "must be at least 1"));
            }
            if !(voxel_um[i].is_finite() && voxel_um[i] > 0.0) {
                return Err(CoreError::invalid(
                    VOX[i],
                    voxel_um[i],
                    "must be finite and > 0 µm",
                ));
            }
        }
        shape
            .iter()
            .try_fold(1usize, |a, &b| a.checked_mul(b))
            .ok_or_else(|| {
                CoreError::invalid("shape", format!("{shape:?}"), "voxel count overflows")
            })?;
        Ok(Grid { shape, voxel_um })
    }

    /// Shape `[nz, ny, nx]`.
    pub fn shape(&self) -> [usize; 3] {
        self.shape
    }
    /// Voxel size `[dz, dy, dx]` in µm.
    pub fn voxel_um(&self) -> [f64; 3] {
        self.voxel_um
    }
    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// Always false: a grid has at least one voxel.
    pub fn is_empty(&self) -> bool {
        false
    }
    /// Same voxel size, another shape.
    pub fn with_shape(&self, shape: [usize; 3]) -> Result<Grid> {
        Grid::new(shape, self.voxel_um)
    }
    /// FFT frequencies along z (cycles/µm), FFT order.
    pub fn freq_z(&self) -> Vec<f64> {
        fftfreq(self.shape[0], self.voxel_um[0])
    }
    /// FFT frequencies along y (cycles/µm), FFT order.
    pub fn freq_y(&self) -> Vec<f64> {
        fftfreq(self.shape[1], self.voxel_um[1])
    }
    /// FFT frequencies along x (cycles/µm), FFT order.
    pub fn freq_x(&self) -> Vec<f64> {
        fftfreq(self.shape[2], self.voxel_um[2])
    }
    /// Physical extent `[Lz, Ly, Lx]` in µm.
    pub fn extent_um(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.shape[i] as f64 * self.voxel_um[i])
    }

    /// Position in µm of voxel `index` along `axis` (0 = z, 1 = y, 2 = x), measured from
    /// voxel 0's centre: `index · d` (DESIGN.md, "Voxel coordinates"). Panics if `axis > 2`.
    pub fn coord_um(&self, axis: usize, index: usize) -> f64 {
        index as f64 * self.voxel_um[axis]
    }

    /// Position `[z, y, x]` in µm of voxel `[k, j, i]`: `(k·dz, j·dy, i·dx)`, its centre.
    ///
    /// ```
    /// let g = qobm_core::Grid::new([4, 8, 8], [0.5, 0.1, 0.1]).unwrap();
    /// assert_eq!(g.voxel_um_at([2, 4, 1]), [1.0, 0.4, 0.1]);
    /// ```
    pub fn voxel_um_at(&self, index: [usize; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| self.coord_um(a, index[a]))
    }

    /// The positions of every voxel along `axis`, in µm (`0, d, 2d, …`). Allocates.
    pub fn coords_um(&self, axis: usize) -> Vec<f64> {
        (0..self.shape[axis])
            .map(|i| self.coord_um(axis, i))
            .collect()
    }

    /// The grid centre `[z, y, x]` in µm: voxel `n/2` (integer division) on each axis, where
    /// fftshift puts zero.
    ///
    /// ```
    /// let g = qobm_core::Grid::new([5, 8, 8], [0.5, 0.1, 0.1]).unwrap();
    /// assert_eq!(g.centre_um(), [1.0, 0.4, 0.4]);
    /// ```
    pub fn centre_um(&self) -> [f64; 3] {
        [0, 1, 2].map(|a| self.coord_um(a, self.shape[a] / 2))
    }

    /// The voxel whose centre is nearest `p_um` (`[z, y, x]` µm), clamped into the grid
    /// (a non-finite coordinate maps to voxel 0).
    pub fn nearest_voxel(&self, p_um: [f64; 3]) -> [usize; 3] {
        [0, 1, 2].map(|a| {
            let i = (p_um[a] / self.voxel_um[a]).round();
            if i.is_finite() {
                (i.max(0.0) as usize).min(self.shape[a] - 1)
            } else {
                0
            }
        })
    }
}

/// FFT sample frequencies (like numpy's `fftfreq`): `k / (n d)` for k in FFT order.
pub fn fftfreq(n: usize, d: f64) -> Vec<f64> {
    let nf = n as f64;
    (0..n)
        .map(|k| {
            let k = if k < n.div_ceil(2) {
                k as f64
            } else {
                k as f64 - nf
            };
            k / (nf * d)
        })
        .collect()
}
