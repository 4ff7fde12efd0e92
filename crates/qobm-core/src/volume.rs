use std::collections::BTreeMap;
use std::sync::Arc;

use ndarray::{ArcArray, Array3, ArrayView3, Ix3};

use crate::{CoreError, Grid, Result};

/// Complex single precision, the element type of Fourier-space volumes.
pub type C32 = num_complex::Complex<f32>;

/// A 3D array `[z, y, x]` with its [`Grid`] and free-form metadata.
///
/// The data is an [`ArcArray`]: cloning a `Volume` shares the buffer (no copy), and a
/// write through [`Volume::data_mut`] copies only when the buffer is shared.
///
/// ```
/// use qobm_core::{Grid, Volume};
/// let g = Grid::new([2, 3, 4], [1.0, 1.0, 1.0]).unwrap();
/// let a = Volume::<f32>::zeros(g);
/// let b = a.clone();
/// assert!(a.shares_buffer_with(&b));
/// ```
#[derive(Debug, Clone)]
pub struct Volume<T> {
    grid: Grid,
    data: ArcArray<T, Ix3>,
    meta: Arc<BTreeMap<String, String>>,
}

impl<T: Clone + num_traits::Zero> Volume<T> {
    /// A volume of zeros on `grid` (allocates `grid.len()` elements).
    pub fn zeros(grid: Grid) -> Self {
        let s = grid.shape();
        Volume {
            grid,
            data: ArcArray::zeros((s[0], s[1], s[2])),
            meta: Arc::default(),
        }
    }
}

impl<T: Clone> Volume<T> {
    /// Wraps an array; its shape must equal the grid's.
    pub fn new(grid: Grid, data: Array3<T>) -> Result<Self> {
        Self::from_shared(grid, data.into_shared())
    }

    /// Wraps a shared array without copying; its shape must equal the grid's.
    pub fn from_shared(grid: Grid, data: ArcArray<T, Ix3>) -> Result<Self> {
        if data.shape() != grid.shape() {
            return Err(CoreError::ShapeMismatch {
                context: "Volume::new".into(),
                expected: grid.shape().to_vec(),
                got: data.shape().to_vec(),
            });
        }
        Ok(Volume {
            grid,
            data,
            meta: Arc::default(),
        })
    }

    /// Builds a volume from a flat `[z, y, x]` C-order vector.
    pub fn from_vec(grid: Grid, v: Vec<T>) -> Result<Self> {
        let s = grid.shape();
        let n = v.len();
        let a = Array3::from_shape_vec((s[0], s[1], s[2]), v).map_err(|_| {
            CoreError::ShapeMismatch {
                context: "Volume::from_vec".into(),
                expected: vec![grid.len()],
                got: vec![n],
            }
        })?;
        Self::new(grid, a)
    }

    /// The sampling grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }
    /// Shape `[nz, ny, nx]`.
    pub fn shape(&self) -> [usize; 3] {
        self.grid.shape()
    }
    /// Read-only view of the data.
    pub fn view(&self) -> ArrayView3<'_, T> {
        self.data.view()
    }
    /// The shared array (cheap clone of the handle).
    pub fn shared(&self) -> ArcArray<T, Ix3> {
        self.data.clone()
    }
    /// Mutable access; copies the buffer first if another handle shares it.
    pub fn data_mut(&mut self) -> &mut ArcArray<T, Ix3> {
        &mut self.data
    }
    /// Unwraps into an owned array (copies only if shared).
    pub fn into_array(self) -> Array3<T> {
        self.data.into_owned()
    }
    /// Whether two volumes share one buffer.
    pub fn shares_buffer_with(&self, other: &Volume<T>) -> bool {
        std::ptr::eq(self.data.as_ptr(), other.data.as_ptr())
    }
    /// Replaces the grid keeping the data (e.g. to set a new voxel size); shapes must agree.
    pub fn with_grid(mut self, grid: Grid) -> Result<Self> {
        if grid.shape() != self.grid.shape() {
            return Err(CoreError::ShapeMismatch {
                context: "Volume::with_grid".into(),
                expected: self.grid.shape().to_vec(),
                got: grid.shape().to_vec(),
            });
        }
        self.grid = grid;
        Ok(self)
    }
    /// Metadata (free-form key/value pairs carried to files and provenance).
    pub fn meta(&self) -> &BTreeMap<String, String> {
        &self.meta
    }
    /// Sets one metadata entry.
    pub fn set_meta(&mut self, key: impl Into<String>, value: impl Into<String>) {
        Arc::make_mut(&mut self.meta).insert(key.into(), value.into());
    }
    /// A new volume with the same grid and metadata and data mapped element-wise.
    pub fn map<U: Clone, F: Fn(&T) -> U>(&self, f: F) -> Volume<U> {
        Volume {
            grid: self.grid,
            data: self.data.map(f).into_shared(),
            meta: self.meta.clone(),
        }
    }
}
