//! Lateral blocks of a volume: the unit a tiled reconstruction writes.
//!
//! A tiled solver cuts the field into lateral tiles (every z plane, a range of rows and
//! columns), solves each and hands the valid part of each tile to a [`BlockSink`]. Blocks
//! given to one sink never overlap and together cover the volume exactly once; a sink's
//! output looks complete only after [`BlockSink::finish`] returns.
//!
//! [`MemSink`] keeps the volume in memory (small volumes, tests, the untiled path);
//! [`create_sink`] opens a file output described by a [`SinkSpec`]: a float32 ImageJ TIFF
//! (BigTIFF past 4 GiB) or an OME-Zarr store with a pyramid, both streamed block by block
//! (see [`crate::sink`]), under a temporary name until [`BlockSink::finish`], resumable.
//!
//! ```
//! use qobm_core::blocks::{create_sink, OutputFormat, SinkSpec};
//! use qobm_core::Grid;
//! let dir = std::env::temp_dir().join(format!("qobm-blocks-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let grid = Grid::new([2, 4, 6], [0.5, 0.1, 0.1]).unwrap();
//! let spec = SinkSpec {
//!     path: dir.join("dn.tif"),
//!     grid,
//!     format: OutputFormat::Tiff,
//!     chunk_yx: [4, 4],
//!     resume: false,
//!     meta: Default::default(),
//! };
//! let mut sink = create_sink(&spec).unwrap();
//! for x in [0, 4] {
//!     let w = if x == 0 { 4 } else { 2 };
//!     let block = ndarray::Array3::from_elem((2, 4, w), x as f32);
//!     assert!(!sink.has_block([0, 0, x], [2, 4, w]).unwrap());
//!     sink.write_block([0, 0, x], block.view()).unwrap();
//! }
//! assert_eq!(sink.finish().unwrap(), vec![spec.path.clone()]);
//! let v = qobm_core::tiff::read_volume(&spec.path).unwrap();
//! assert_eq!(v.view()[[1, 3, 5]], 4.0);
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;

use ndarray::{s, ArrayView3, ArrayViewMut3};

use crate::{CoreError, Grid, Result, Volume};

/// Where a tiled reconstruction writes one output volume (`dn` or `ri`).
pub trait BlockSink: Send {
    /// The whole volume's grid (shape `[z, y, x]`, voxel size in µm).
    fn grid(&self) -> &Grid;

    /// Writes `data` with its first voxel at `origin` (`[z, y, x]`, voxels). The block must
    /// lie inside the grid and must not overlap a block written before.
    fn write_block(&mut self, origin: [usize; 3], data: ArrayView3<'_, f32>) -> Result<()>;

    /// Whether the block at `origin` with `shape` was already written and verified by an
    /// earlier, interrupted run of the same output (`--resume`). Sinks that cannot resume
    /// answer `false`.
    fn has_block(&self, origin: [usize; 3], shape: [usize; 3]) -> Result<bool> {
        let _ = (origin, shape);
        Ok(false)
    }

    /// Reads back into `out` the block at `origin` whose shape is `out`'s: a block written
    /// by this run or journaled by an interrupted one (`--resume`), origin and shape exactly
    /// as written. File sinks re-check its checksum while reading. A block never written
    /// (or a sink that cannot read back) is an error naming the output and the block.
    fn read_block(&self, origin: [usize; 3], out: ArrayViewMut3<'_, f32>) -> Result<()> {
        let shape: [usize; 3] = out.dim().into();
        Err(not_written(
            "this sink cannot read blocks back",
            origin,
            shape,
        ))
    }

    /// Completes the output and returns the paths it wrote (none for memory sinks).
    fn finish(self: Box<Self>) -> Result<Vec<PathBuf>>;
}

/// Checks that a block of `shape` at `origin` lies inside `grid`; the error names `what`.
pub fn check_block(grid: &Grid, origin: [usize; 3], shape: [usize; 3], what: &str) -> Result<()> {
    let full = grid.shape();
    for a in 0..3 {
        if origin[a]
            .checked_add(shape[a])
            .is_none_or(|end| end > full[a])
        {
            return Err(CoreError::ShapeMismatch {
                context: format!("{what}: block at {origin:?} does not fit the volume"),
                expected: full.to_vec(),
                got: (0..3).map(|i| origin[i] + shape[i]).collect(),
            });
        }
    }
    Ok(())
}

/// The error of [`BlockSink::read_block`] for a block `what` (the output) does not hold.
pub fn not_written(what: &str, origin: [usize; 3], shape: [usize; 3]) -> CoreError {
    CoreError::invalid(
        "block",
        format!("{origin:?} + {shape:?}"),
        format!(
            "{what}: no block with this origin and shape was written, so none can be read back"
        ),
    )
}

/// A sink that assembles the volume in memory.
#[derive(Debug)]
pub struct MemSink {
    vol: Volume<f32>,
    written: u64,
    /// Shape of each block written, by origin.
    blocks: BTreeMap<[usize; 3], [usize; 3]>,
}

impl MemSink {
    /// An all-zero volume on `grid` to be filled block by block.
    pub fn new(grid: Grid) -> MemSink {
        MemSink {
            vol: Volume::zeros(grid),
            written: 0,
            blocks: BTreeMap::new(),
        }
    }

    /// The volume assembled so far; every voxel is written once the blocks cover it.
    pub fn volume(&self) -> &Volume<f32> {
        &self.vol
    }

    /// The assembled volume, or an error when the blocks did not cover every voxel.
    pub fn into_volume(self) -> Result<Volume<f32>> {
        let n = self.vol.grid().len() as u64;
        if self.written != n {
            return Err(CoreError::invalid(
                "blocks",
                format!("{} of {n} voxels", self.written),
                "the blocks written do not cover the volume",
            ));
        }
        Ok(self.vol)
    }
}

impl BlockSink for MemSink {
    fn grid(&self) -> &Grid {
        self.vol.grid()
    }

    fn write_block(&mut self, origin: [usize; 3], data: ArrayView3<'_, f32>) -> Result<()> {
        let shape: [usize; 3] = data.dim().into();
        check_block(self.vol.grid(), origin, shape, "MemSink")?;
        let [z, y, x] = origin;
        self.vol
            .data_mut()
            .slice_mut(s![z..z + shape[0], y..y + shape[1], x..x + shape[2]])
            .assign(&data);
        self.written += data.len() as u64;
        self.blocks.insert(origin, shape);
        Ok(())
    }

    fn read_block(&self, origin: [usize; 3], mut out: ArrayViewMut3<'_, f32>) -> Result<()> {
        let shape: [usize; 3] = out.dim().into();
        if self.blocks.get(&origin) != Some(&shape) {
            return Err(not_written("MemSink", origin, shape));
        }
        let [z, y, x] = origin;
        out.assign(
            &self
                .vol
                .view()
                .slice(s![z..z + shape[0], y..y + shape[1], x..x + shape[2]]),
        );
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<Vec<PathBuf>> {
        Ok(Vec::new())
    }
}

/// The on-disk format of an output volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputFormat {
    /// A 32-bit float ImageJ TIFF stack (BigTIFF when it needs to be).
    Tiff,
    /// An OME-Zarr store (OME-NGFF multiscales).
    OmeZarr,
}

/// What [`create_sink`] opens.
#[derive(Debug, Clone)]
pub struct SinkSpec {
    /// The output file (`dn.tif`) or store folder (`dn.zarr`).
    pub path: PathBuf,
    /// The whole volume's grid.
    pub grid: Grid,
    /// The format written.
    pub format: OutputFormat,
    /// The lateral pitch `[y, x]` (voxels) of the blocks that will be written: every block
    /// starts at a multiple of it and is that size except at the far edges.
    pub chunk_yx: [usize; 2],
    /// Continue an interrupted output: blocks already written and verified are kept.
    pub resume: bool,
    /// Extra metadata written with the volume (ImageJ `key=value`, OME attributes).
    pub meta: BTreeMap<String, String>,
}

/// Opens the output `spec` describes: a streaming TIFF (a float32 ImageJ stack, BigTIFF
/// past 4 GiB) or an OME-Zarr store with a pyramid. Either is written under a temporary
/// name beside `spec.path` and renamed into place by [`BlockSink::finish`]; with
/// `spec.resume`, the blocks an interrupted run journaled and that still match their
/// checksums are kept ([`BlockSink::has_block`]).
pub fn create_sink(spec: &SinkSpec) -> Result<Box<dyn BlockSink>> {
    check_pitch(spec)?;
    match spec.format {
        OutputFormat::Tiff => Ok(Box::new(crate::sink::tiff::TiffSink::create(spec, None)?)),
        OutputFormat::OmeZarr => Ok(Box::new(crate::sink::zarr::OmeZarrSink::create(
            spec, None,
        )?)),
    }
}

fn check_pitch(spec: &SinkSpec) -> Result<()> {
    for (a, &c) in spec.chunk_yx.iter().enumerate() {
        if c == 0 || c > spec.grid.shape()[a + 1] {
            return Err(CoreError::invalid(
                "chunk_yx",
                format!("{:?}", spec.chunk_yx),
                format!(
                    "each block pitch must be in 1..=the volume's size {:?}",
                    &spec.grid.shape()[1..]
                ),
            ));
        }
    }
    Ok(())
}

/// Opens a streaming TIFF sink like [`create_sink`] with [`OutputFormat::Tiff`], choosing
/// the container: `Some(true)` BigTIFF, `Some(false)` classic TIFF (an error past 4 GiB),
/// `None` BigTIFF only when the file would pass 4 GiB.
pub fn create_tiff_sink(spec: &SinkSpec, bigtiff: Option<bool>) -> Result<Box<dyn BlockSink>> {
    check_pitch(spec)?;
    Ok(Box::new(crate::sink::tiff::TiffSink::create(
        spec, bigtiff,
    )?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    #[test]
    fn blocks_assemble_and_out_of_range_is_refused() {
        let g = Grid::new([2, 4, 6], [1.0, 0.5, 0.5]).unwrap();
        let mut sink = MemSink::new(g);
        let a = Array3::from_elem((2, 4, 4), 1.0f32);
        let b = Array3::from_elem((2, 4, 2), 2.0f32);
        sink.write_block([0, 0, 0], a.view()).unwrap();
        let err = sink.write_block([0, 0, 5], b.view()).unwrap_err();
        assert!(err.to_string().contains("does not fit"), "{err}");
        sink.write_block([0, 0, 4], b.view()).unwrap();
        let v = sink.into_volume().unwrap();
        assert_eq!(v.view()[[1, 3, 3]], 1.0);
        assert_eq!(v.view()[[1, 3, 4]], 2.0);
    }

    #[test]
    fn incomplete_cover_is_an_error() {
        let g = Grid::new([1, 2, 2], [1.0, 1.0, 1.0]).unwrap();
        let mut sink = MemSink::new(g);
        sink.write_block([0, 0, 0], Array3::zeros((1, 1, 2)).view())
            .unwrap();
        assert!(sink.into_volume().is_err());
    }

    #[test]
    fn tiff_sink_writes_a_readable_stack_and_refuses_bad_pitch() {
        let dir = tempfile::tempdir().unwrap();
        let g = Grid::new([2, 3, 4], [0.5, 0.25, 0.25]).unwrap();
        let mut spec = SinkSpec {
            path: dir.path().join("dn.tif"),
            grid: g,
            format: OutputFormat::Tiff,
            chunk_yx: [3, 2],
            resume: false,
            meta: BTreeMap::new(),
        };
        let mut sink = create_sink(&spec).unwrap();
        let a = Array3::from_shape_fn((2, 3, 2), |(z, y, x)| (z * 100 + y * 10 + x) as f32);
        sink.write_block([0, 0, 0], a.view()).unwrap();
        sink.write_block([0, 0, 2], (&a + 2.0).view()).unwrap();
        assert_eq!(sink.finish().unwrap(), vec![spec.path.clone()]);
        let v = crate::tiff::read_volume(&spec.path).unwrap();
        assert_eq!(v.view()[[1, 2, 3]], 123.0);
        assert_eq!(v.grid().voxel_um(), [0.5, 0.25, 0.25]);
        spec.chunk_yx = [0, 2];
        assert!(create_sink(&spec).is_err());
    }
}
