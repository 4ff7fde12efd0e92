//! A 32-bit float ImageJ stack written block by block, never whole in memory.
//!
//! An uncompressed stack's layout is known before any pixel: the header and every IFD
//! (built by the `tiff` crate's encoder into memory, one strip per page, strip offsets
//! computed) come first, padded to a 4 KiB boundary, then the pages back to back in z
//! order (ImageJ's contiguous layout). Each block's rows are written with positioned
//! writes into that frame, so blocks may arrive in any order. The `tiff` crate's encoder
//! only appends — a strip must be written before the IFD that points to it, page after
//! page — so it cannot place a lateral block of every page; qobm writes that part itself.
//!
//! The file lives under [`super::partial_path`] until [`BlockSink::finish`] rewrites the
//! header with the final display range (the description is padded to a fixed length, so
//! the layout never moves) and renames it into place.

use std::fs::{File, OpenOptions};
use std::io::Cursor;
use std::os::unix::fs::FileExt;
use std::path::PathBuf;

use ::tiff::encoder::{TiffEncoder, TiffKind};
use ndarray::{ArrayView3, ArrayViewMut3, Axis};
use sha2::{Digest, Sha256};

use super::journal::{hex, Entry};
use super::{finite_range, io, partial_path, Ledger};
use crate::blocks::{not_written, BlockSink, SinkSpec};
use crate::tiff::{padded_description, rational, to_io, PageTags, PixelFormat};
use crate::{CoreError, Grid, Result};

/// Pixel data starts at a multiple of this (bytes).
const DATA_ALIGN: u64 = 4096;

/// The streaming TIFF sink.
pub(crate) struct TiffSink {
    spec: SinkSpec,
    tmp: PathBuf,
    file: File,
    big: bool,
    data_start: u64,
    ledger: Ledger,
}

impl TiffSink {
    /// Opens the sink. `bigtiff`: `Some` forces the choice, `None` picks BigTIFF only when
    /// the file would pass the 4 GiB classic limit.
    pub fn create(spec: &SinkSpec, bigtiff: Option<bool>) -> Result<TiffSink> {
        crate::tiff::check_extra(&spec.meta)?;
        let [nz, ny, nx] = spec.grid.shape();
        if u32::try_from(nx).is_err() || u32::try_from(ny).is_err() {
            return Err(CoreError::invalid(
                "shape",
                format!("{:?}", spec.grid.shape()),
                "TIFF width/height must fit 32 bits",
            ));
        }
        let tags = page_tags(&spec.grid);
        let data = (nz as u64)
            .checked_mul(tags.page_bytes())
            .ok_or_else(|| CoreError::invalid("shape", nz, "file size overflows 64 bits"))?;
        // Layout with the classic header; BigTIFF when it does not fit 32-bit offsets.
        let classic = layout(spec, false, [0.0, 0.0])?.1;
        let need_big = classic.saturating_add(data) > u32::MAX as u64;
        let big = bigtiff.unwrap_or(need_big);
        if !big && need_big {
            return Err(CoreError::invalid(
                "bigtiff",
                "false",
                format!(
                    "{}: the file needs {} bytes, past the 4 GiB classic TIFF limit",
                    spec.path.display(),
                    classic + data
                ),
            ));
        }
        let data_start = layout(spec, big, [0.0, 0.0])?.1;
        let tmp = partial_path(&spec.path);
        let identity = format!(
            "tiff float32 shape={:?} voxel_um={:?} bigtiff={big} data_start={data_start} meta={:?}",
            spec.grid.shape(),
            spec.grid.voxel_um(),
            spec.meta
        );
        let journal = super::journal_path(&tmp);
        let what = spec.path.display().to_string();
        let resume = spec.resume && tmp.exists();
        let (ledger, resumed) = Ledger::open(spec.grid, &what, &journal, &identity, resume)?;
        let file = if resumed {
            OpenOptions::new()
                .read(true)
                .write(true)
                .open(&tmp)
                .map_err(io(&tmp))?
        } else {
            OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(true)
                .open(&tmp)
                .map_err(io(&tmp))?
        };
        // The frame: header to be written at finish, pages as holes until written.
        file.set_len(data_start + data).map_err(io(&tmp))?;
        tracing::debug!(path = %spec.path.display(), bigtiff = big, data_start, resumed, "TIFF sink open");
        Ok(TiffSink {
            spec: spec.clone(),
            tmp,
            file,
            big,
            data_start,
            ledger,
        })
    }

    /// Byte offset of voxel `[z, y, x]` in the file.
    fn offset(&self, z: usize, y: usize, x: usize) -> u64 {
        let [_, ny, nx] = self.spec.grid.shape();
        self.data_start + (((z * ny + y) * nx + x) as u64) * 4
    }

    /// Calls `row` with the bytes of each row of the block at `origin` with `shape`, as
    /// stored (z, then y), read from the file with one positioned read per span of rows
    /// (at most [`SPAN_BYTES`]; from the block's first byte of the span's first row to its
    /// last byte of the last row).
    fn for_each_row(
        &self,
        origin: [usize; 3],
        shape: [usize; 3],
        mut row: impl FnMut(usize, usize, &[u8]),
    ) -> Result<()> {
        let nx = self.spec.grid.shape()[2];
        let (want, stride) = (shape[2] * 4, nx * 4);
        if want == 0 || shape[1] == 0 {
            return Ok(());
        }
        let per = (SPAN_BYTES.saturating_sub(want) / stride + 1).min(shape[1]);
        let mut buf = vec![0u8; (per - 1) * stride + want];
        for dz in 0..shape[0] {
            let mut dy = 0;
            while dy < shape[1] {
                let n = per.min(shape[1] - dy);
                let span = &mut buf[..(n - 1) * stride + want];
                let at = self.offset(origin[0] + dz, origin[1] + dy, origin[2]);
                self.file.read_exact_at(span, at).map_err(io(&self.tmp))?;
                for k in 0..n {
                    row(dz, dy + k, &span[k * stride..k * stride + want]);
                }
                dy += n;
            }
        }
        Ok(())
    }

    /// Hashes the block's bytes as stored (z, then rows), read back from the file.
    fn hash_on_disk(&self, origin: [usize; 3], shape: [usize; 3]) -> Result<String> {
        let mut h = Sha256::new();
        self.for_each_row(origin, shape, |_, _, r| h.update(r))?;
        Ok(hex(h))
    }
}

/// Largest span (bytes) [`TiffSink::for_each_row`] reads at once.
const SPAN_BYTES: usize = 4 << 20;

/// The page tags of a float32 stack on `grid`.
fn page_tags(grid: &Grid) -> PageTags {
    let [_, ny, nx] = grid.shape();
    let [_, dy, dx] = grid.voxel_um();
    PageTags {
        shape: [ny, nx],
        format: PixelFormat::F32,
        xres: rational(1.0 / dx),
        yres: rational(1.0 / dy),
    }
}

/// The header and IFD bytes for pages starting at `data_start`, and where the pixel data
/// starts (the header's length rounded up to [`DATA_ALIGN`]). Built twice: the IFDs'
/// length does not depend on the offsets they hold, so the first pass fixes `data_start`.
fn layout(spec: &SinkSpec, big: bool, range: [f32; 2]) -> Result<(Vec<u8>, u64)> {
    let build = |data_start: u64| -> std::io::Result<Vec<u8>> {
        let mut buf = Vec::new();
        let cur = Cursor::new(&mut buf);
        if big {
            write_ifds(
                TiffEncoder::new_big(cur).map_err(to_io)?,
                spec,
                range,
                data_start,
            )?;
        } else {
            write_ifds(
                TiffEncoder::new(cur).map_err(to_io)?,
                spec,
                range,
                data_start,
            )?;
        }
        Ok(buf)
    };
    let err = |e| CoreError::Io {
        path: spec.path.clone(),
        source: e,
    };
    let first = build(0).map_err(err)?;
    let data_start = (first.len() as u64).div_ceil(DATA_ALIGN) * DATA_ALIGN;
    let bytes = build(data_start).map_err(err)?;
    if bytes.len() != first.len() {
        return Err(CoreError::BadFile {
            path: spec.path.clone(),
            reason: format!(
                "TIFF header length changed with its offsets ({} then {} bytes)",
                first.len(),
                bytes.len()
            ),
        });
    }
    Ok((bytes, data_start))
}

fn write_ifds<W: std::io::Write + std::io::Seek, K: TiffKind>(
    mut enc: TiffEncoder<W, K>,
    spec: &SinkSpec,
    range: [f32; 2],
    data_start: u64,
) -> std::io::Result<()> {
    let [nz, ..] = spec.grid.shape();
    let [dz, ..] = spec.grid.voxel_um();
    let tags = page_tags(&spec.grid);
    let desc = padded_description(nz, dz, range[0] as f64, range[1] as f64, &spec.meta);
    for z in 0..nz {
        let mut dir = enc.image_directory().map_err(to_io)?;
        let strip = data_start + z as u64 * tags.page_bytes();
        tags.write(&mut dir, strip, (z == 0).then_some(desc.as_str()))
            .map_err(to_io)?;
        dir.finish().map_err(to_io)?;
    }
    Ok(())
}

impl BlockSink for TiffSink {
    fn grid(&self) -> &Grid {
        &self.spec.grid
    }

    fn write_block(&mut self, origin: [usize; 3], data: ArrayView3<'_, f32>) -> Result<()> {
        let shape: [usize; 3] = data.dim().into();
        let t0 = std::time::Instant::now();
        self.ledger.check_new(origin, shape)?;
        let range = finite_range(&data, origin, &self.spec.path.display().to_string())?;
        let nx = self.spec.grid.shape()[2];
        let mut h = Sha256::new();
        let mut plane = vec![0u8; shape[1] * shape[2] * 4];
        for (dz, page) in data.axis_iter(Axis(0)).enumerate() {
            for (b, v) in plane.chunks_exact_mut(4).zip(page.iter()) {
                b.copy_from_slice(&v.to_ne_bytes());
            }
            h.update(&plane);
            let z = origin[0] + dz;
            if shape[2] == nx {
                // Whole rows: the block's part of the page is one contiguous run.
                self.file
                    .write_all_at(&plane, self.offset(z, origin[1], 0))
                    .map_err(io(&self.tmp))?;
            } else {
                for (dy, row) in plane.chunks_exact(shape[2] * 4).enumerate() {
                    self.file
                        .write_all_at(row, self.offset(z, origin[1] + dy, origin[2]))
                        .map_err(io(&self.tmp))?;
                }
            }
        }
        let written = hex(h);
        // The block's data is not synced here (the file is synced once, in `finish`): a
        // resume re-hashes every journaled block on disk (`has_block`), so an entry whose
        // bytes did not reach the disk before a crash is found and rewritten.
        tracing::debug!(
            path = %self.tmp.display(),
            ?origin,
            convert_hash_write_s = t0.elapsed().as_secs_f64(),
            "TIFF block written"
        );
        self.ledger.record(Entry {
            origin,
            shape,
            sha256: written,
            range,
        })
    }

    fn has_block(&self, origin: [usize; 3], shape: [usize; 3]) -> Result<bool> {
        let Some(e) = self.ledger.journaled(origin, shape) else {
            return Ok(false);
        };
        if self.hash_on_disk(origin, shape)? != e.sha256 {
            tracing::warn!(file = %self.tmp.display(), ?origin, "journaled block no longer matches its checksum: rewriting it");
            return Ok(false);
        }
        self.ledger.mark_verified(origin);
        Ok(true)
    }

    fn read_block(&self, origin: [usize; 3], mut out: ArrayViewMut3<'_, f32>) -> Result<()> {
        let shape: [usize; 3] = out.dim().into();
        let what = self.spec.path.display().to_string();
        let Some(e) = self.ledger.journaled(origin, shape) else {
            return Err(not_written(&what, origin, shape));
        };
        let mut h = Sha256::new();
        self.for_each_row(origin, shape, |dz, dy, row| {
            h.update(row);
            let line = out.slice_mut(ndarray::s![dz, dy, ..]);
            for (d, b) in line.into_iter().zip(row.chunks_exact(4)) {
                *d = f32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
            }
        })?;
        if hex(h) != e.sha256 {
            return Err(CoreError::BadFile {
                path: self.tmp.clone(),
                reason: format!(
                    "{what}: block {origin:?} no longer matches the checksum it was written with"
                ),
            });
        }
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<Vec<PathBuf>> {
        let range = self.ledger.complete()?;
        let (header, start) = layout(&self.spec, self.big, range)?;
        debug_assert_eq!(start, self.data_start);
        self.file.write_all_at(&header, 0).map_err(io(&self.tmp))?;
        self.file.sync_all().map_err(io(&self.tmp))?;
        crate::atomic::rename_synced(&self.tmp, &self.spec.path)?;
        let journal = self.ledger.journal_path().to_path_buf();
        std::fs::remove_file(&journal).map_err(io(&journal))?;
        tracing::debug!(path = %self.spec.path.display(), bigtiff = self.big, "TIFF sink finished");
        Ok(vec![self.spec.path.clone()])
    }
}
