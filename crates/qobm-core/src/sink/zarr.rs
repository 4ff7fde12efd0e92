//! OME-Zarr output on the `zarrs` crate: an OME-NGFF 0.5 multiscale image (Zarr v3) of
//! 32-bit floats with axes z, y, x in micrometres, written block by block.
//!
//! * Level 0 holds the volume; level `l` is level `l - 1` averaged over 2 × 2 in y and x
//!   (z is kept), with `coordinateTransformations` = scale `[dz, dy·2^l, dx·2^l]` µm and the
//!   translation of the averaged pixel centres.
//! * Chunks are `[cz, chunk_y / 2^l, chunk_x / 2^l]`: a block of the sink's pitch maps onto
//!   its own chunks at every level, so no two blocks — threads or processes — ever write
//!   the same chunk. Levels stop when the pitch is no longer even, a chunk side would drop
//!   below 8 or the level's field below 16 pixels.
//! * Chunks are zstd-compressed (level 3), fill value 0, every chunk stored (also all-zero
//!   ones, so each block's chunk files exist and can be checksummed).
//! * Resume: the block journal `qobm-journal.jsonl` lives inside the store; each block's
//!   entry holds the SHA-256 of every chunk file it wrote, at every level, as re-read from
//!   disk after each chunk was decoded again and compared with what was meant.
//!
//! The store is written under [`super::partial_path`] and renamed into place at finish.
//!
//! NGFF 0.5 rather than 0.4: 0.4 is defined on Zarr v2 only, and `zarrs` writes Zarr v3
//! natively; the readers of 0.5 include zarr-python ≥ 3 (and napari through
//! ome-zarr-py), which the tests use as the independent reader.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::{s, Array3, ArrayView3, ArrayViewMut3};
use serde_json::{json, Map, Value};
use sha2::{Digest, Sha256};
use zarrs::array::codec::ZstdCodec;
use zarrs::array::{data_type, Array, ArrayBuilder, CodecOptions};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::GroupBuilder;

use super::journal::{hex, Entry};
use super::{finite_range, io, partial_path, Ledger};
use crate::blocks::{not_written, BlockSink, SinkSpec};
use crate::{CoreError, Grid, Result};

/// Most pyramid levels written.
const MAX_LEVELS: usize = 8;
/// Smallest chunk side (pixels) of a downsampled level.
const MIN_CHUNK: usize = 8;
/// Smallest lateral field (pixels) of a downsampled level.
const MIN_FIELD: usize = 16;
/// Target elements per level-0 chunk (4 MiB of float32) when choosing its depth in z.
const CHUNK_ELEMENTS: usize = 1 << 20;
/// The journal's name inside the store.
pub const JOURNAL: &str = "qobm-journal.jsonl";
/// zstd level of the chunks.
const ZSTD_LEVEL: i32 = 3;

/// One resolution level.
struct Level {
    array: Array<FilesystemStore>,
    shape: [usize; 3],
    chunk: [usize; 3],
}

/// The OME-Zarr sink.
pub(crate) struct OmeZarrSink {
    spec: SinkSpec,
    tmp: PathBuf,
    levels: Vec<Level>,
    ledger: Ledger,
    options: CodecOptions,
}

fn zerr(path: &Path, e: impl std::fmt::Display) -> CoreError {
    CoreError::BadFile {
        path: path.to_path_buf(),
        reason: format!("zarr: {e}"),
    }
}

/// How many levels a pitch of `chunk_yx` on a field of `ny × nx` gives (at least 1).
pub(crate) fn level_count(chunk_yx: [usize; 2], ny: usize, nx: usize) -> usize {
    let mut n = 1;
    while n < MAX_LEVELS {
        let f = 1usize << n;
        let ok = chunk_yx
            .iter()
            .all(|&c| c.is_multiple_of(f) && c / f >= MIN_CHUNK)
            && ny.div_ceil(f) >= MIN_FIELD
            && nx.div_ceil(f) >= MIN_FIELD;
        if !ok {
            break;
        }
        n += 1;
    }
    n
}

/// The mean over each 2 × 2 group in y and x (partial groups at the far edges average the
/// voxels they have). Allocates the result.
pub(crate) fn downsample2(a: &ArrayView3<'_, f32>) -> Array3<f32> {
    let (nz, ny, nx) = a.dim();
    Array3::from_shape_fn((nz, ny.div_ceil(2), nx.div_ceil(2)), |(z, y, x)| {
        let (y0, x0) = (2 * y, 2 * x);
        let mut sum = 0.0f64;
        let mut n = 0u32;
        for yy in y0..(y0 + 2).min(ny) {
            for xx in x0..(x0 + 2).min(nx) {
                sum += a[[z, yy, xx]] as f64;
                n += 1;
            }
        }
        (sum / n as f64) as f32
    })
}

impl OmeZarrSink {
    /// Opens the sink; `chunk_z` overrides the chunk depth (default: about 4 MiB chunks).
    pub fn create(spec: &SinkSpec, chunk_z: Option<usize>) -> Result<OmeZarrSink> {
        let [nz, ny, nx] = spec.grid.shape();
        let [cy, cx] = spec.chunk_yx;
        let cz = chunk_z.unwrap_or(CHUNK_ELEMENTS / (cy * cx)).clamp(1, nz);
        let nlev = level_count(spec.chunk_yx, ny, nx);
        let tmp = partial_path(&spec.path);
        let identity = format!(
            "ome-zarr float32 shape={:?} voxel_um={:?} chunk=[{cz}, {cy}, {cx}] levels={nlev} zstd={ZSTD_LEVEL} meta={:?}",
            spec.grid.shape(),
            spec.grid.voxel_um(),
            spec.meta
        );
        let journal = tmp.join(JOURNAL);
        let resume = spec.resume && journal.exists();
        if !resume && tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let what = spec.path.display().to_string();
        let (ledger, resumed) = Ledger::open(spec.grid, &what, &journal, &identity, resume)?;

        let store = Arc::new(FilesystemStore::new(&tmp).map_err(|e| zerr(&tmp, e))?);
        let [dz, dy, dx] = spec.grid.voxel_um();
        let mut levels = Vec::with_capacity(nlev);
        let mut datasets = Vec::with_capacity(nlev);
        let mut shape = [nz, ny, nx];
        for l in 0..nlev {
            let f = (1usize << l) as f64;
            let chunk = [cz, cy >> l, cx >> l];
            let array = ArrayBuilder::new(
                shape.map(|d| d as u64).to_vec(),
                chunk.map(|d| d as u64).to_vec(),
                data_type::float32(),
                0.0f32,
            )
            .bytes_to_bytes_codecs(vec![Arc::new(ZstdCodec::new(ZSTD_LEVEL, false))])
            .dimension_names(Some(["z", "y", "x"]))
            .build(store.clone(), &format!("/{l}"))
            .map_err(|e| zerr(&tmp, e))?;
            array.store_metadata().map_err(|e| zerr(&tmp, e))?;
            levels.push(Level {
                array,
                shape,
                chunk,
            });
            // Level l's pixel j averages level-0 pixels j·2^l .. (j+1)·2^l - 1.
            datasets.push(json!({
                "path": l.to_string(),
                "coordinateTransformations": [
                    {"type": "scale", "scale": [dz, dy * f, dx * f]},
                    {"type": "translation", "translation": [0.0, (f - 1.0) / 2.0 * dy, (f - 1.0) / 2.0 * dx]},
                ],
            }));
            shape = [nz, shape[1].div_ceil(2), shape[2].div_ceil(2)];
        }
        let name = spec
            .path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let axes: Vec<Value> = ["z", "y", "x"]
            .iter()
            .map(|a| json!({"name": a, "type": "space", "unit": "micrometer"}))
            .collect();
        let mut attrs = Map::new();
        attrs.insert(
            "ome".into(),
            json!({
                "version": "0.5",
                "multiscales": [{
                    "name": name,
                    "axes": axes,
                    "datasets": datasets,
                    "type": "mean of 2x2 in y, x",
                }],
            }),
        );
        if !spec.meta.is_empty() {
            attrs.insert("qobm".into(), json!(spec.meta));
        }
        GroupBuilder::new()
            .attributes(attrs)
            .build(store.clone(), "/")
            .map_err(|e| zerr(&tmp, e))?
            .store_metadata()
            .map_err(|e| zerr(&tmp, e))?;
        tracing::debug!(path = %spec.path.display(), levels = nlev, chunk = ?[cz, cy, cx], resumed, "OME-Zarr sink open");
        Ok(OmeZarrSink {
            spec: spec.clone(),
            tmp,
            levels,
            ledger,
            options: CodecOptions::default().with_store_empty_chunks(true),
        })
    }

    /// The chunk files (path in the store, chunk indices, level) a block at `origin` with
    /// `shape` writes; checks that the block sits on the pitch and spans all z.
    fn chunks_of(&self, origin: [usize; 3], shape: [usize; 3]) -> Result<Vec<(usize, [u64; 3])>> {
        let [nz, ny, nx] = self.spec.grid.shape();
        let [cy, cx] = self.spec.chunk_yx;
        let on_pitch = origin[0] == 0
            && shape[0] == nz
            && origin[1].is_multiple_of(cy)
            && origin[2].is_multiple_of(cx)
            && shape[1] == cy.min(ny - origin[1].min(ny))
            && shape[2] == cx.min(nx - origin[2].min(nx));
        if !on_pitch {
            return Err(CoreError::invalid(
                "block",
                format!("{origin:?} + {shape:?}"),
                format!(
                    "{}: an OME-Zarr block spans all {nz} planes and one {cy} x {cx} pitch cell \
                     (origin a multiple of it, size it or the rest at the far edge)",
                    self.spec.path.display()
                ),
            ));
        }
        let (by, bx) = ((origin[1] / cy) as u64, (origin[2] / cx) as u64);
        let mut out = Vec::new();
        for (l, lev) in self.levels.iter().enumerate() {
            for iz in 0..nz.div_ceil(lev.chunk[0]) {
                out.push((l, [iz as u64, by, bx]));
            }
        }
        Ok(out)
    }

    /// SHA-256 over the block's chunk files as on disk (key, then bytes, in order).
    fn hash_on_disk(&self, chunks: &[(usize, [u64; 3])]) -> Result<String> {
        let mut h = Sha256::new();
        for (l, idx) in chunks {
            let key = self.levels[*l].array.chunk_key(idx);
            let path = self.tmp.join(key.as_str());
            let bytes = std::fs::read(&path).map_err(io(&path))?;
            h.update(key.as_str().as_bytes());
            h.update((bytes.len() as u64).to_le_bytes());
            h.update(&bytes);
        }
        Ok(hex(h))
    }
}

impl BlockSink for OmeZarrSink {
    fn grid(&self) -> &Grid {
        &self.spec.grid
    }

    fn write_block(&mut self, origin: [usize; 3], data: ArrayView3<'_, f32>) -> Result<()> {
        let shape: [usize; 3] = data.dim().into();
        self.ledger.check_new(origin, shape)?;
        let chunks = self.chunks_of(origin, shape)?;
        let range = finite_range(&data, origin, &self.spec.path.display().to_string())?;
        let mut cur = data.to_owned();
        let mut buf: Vec<f32> = Vec::new();
        for (l, lev) in self.levels.iter().enumerate() {
            if l > 0 {
                cur = downsample2(&cur.view());
            }
            let [cz, ch, cw] = lev.chunk;
            let (h, w) = (cur.dim().1, cur.dim().2);
            for &(_, idx) in chunks.iter().filter(|(cl, _)| *cl == l) {
                let z0 = idx[0] as usize * cz;
                let z1 = (z0 + cz).min(lev.shape[0]);
                // A full chunk, the part outside the level's shape at the fill value.
                buf.clear();
                buf.resize(cz * ch * cw, 0.0);
                for z in z0..z1 {
                    for y in 0..h {
                        let row = cur.slice(s![z, y, ..]);
                        let at = ((z - z0) * ch + y) * cw;
                        for (d, &v) in buf[at..at + w].iter_mut().zip(row.iter()) {
                            *d = v;
                        }
                    }
                }
                let arr = &lev.array;
                arr.store_chunk_opt(&idx, &buf[..], &self.options)
                    .map_err(|e| zerr(&self.tmp, e))?;
                let back: Vec<f32> = arr
                    .retrieve_chunk_opt(&idx, &self.options)
                    .map_err(|e| zerr(&self.tmp, e))?;
                let key = arr.chunk_key(&idx);
                let path = self.tmp.join(key.as_str());
                if back != buf {
                    return Err(CoreError::BadFile {
                        path,
                        reason: "chunk reads back different values than were written".into(),
                    });
                }
                std::fs::File::open(&path)
                    .and_then(|f| f.sync_all())
                    .map_err(io(&path))?;
            }
        }
        let sha256 = self.hash_on_disk(&chunks)?;
        self.ledger.record(Entry {
            origin,
            shape,
            sha256,
            range,
        })
    }

    fn has_block(&self, origin: [usize; 3], shape: [usize; 3]) -> Result<bool> {
        let Some(e) = self.ledger.journaled(origin, shape) else {
            return Ok(false);
        };
        let chunks = self.chunks_of(origin, shape)?;
        match self.hash_on_disk(&chunks) {
            Ok(h) if h == e.sha256 => {
                self.ledger.mark_verified(origin);
                Ok(true)
            }
            _ => {
                tracing::warn!(store = %self.tmp.display(), ?origin, "journaled block no longer matches its chunks: rewriting it");
                Ok(false)
            }
        }
    }

    /// Reads level 0 (the volume itself) after checking the block's chunk files, every
    /// level, against the journal's checksum.
    fn read_block(&self, origin: [usize; 3], mut out: ArrayViewMut3<'_, f32>) -> Result<()> {
        let shape: [usize; 3] = out.dim().into();
        let what = self.spec.path.display().to_string();
        let Some(e) = self.ledger.journaled(origin, shape) else {
            return Err(not_written(&what, origin, shape));
        };
        let chunks = self.chunks_of(origin, shape)?;
        if self.hash_on_disk(&chunks)? != e.sha256 {
            return Err(CoreError::BadFile {
                path: self.tmp.clone(),
                reason: format!(
                    "{what}: the chunks of block {origin:?} no longer match the checksum they were written with"
                ),
            });
        }
        let lev = &self.levels[0];
        let [cz, ch, cw] = lev.chunk;
        for &(_, idx) in chunks.iter().filter(|(l, _)| *l == 0) {
            let chunk: Vec<f32> = lev
                .array
                .retrieve_chunk_opt(&idx, &self.options)
                .map_err(|e| zerr(&self.tmp, e))?;
            let z0 = idx[0] as usize * cz;
            let z1 = (z0 + cz).min(shape[0]);
            let a = ndarray::ArrayView3::from_shape((cz, ch, cw), &chunk[..])
                .map_err(|e| zerr(&self.tmp, e))?;
            out.slice_mut(s![z0..z1, .., ..]).assign(&a.slice(s![
                ..z1 - z0,
                ..shape[1],
                ..shape[2]
            ]));
        }
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<Vec<PathBuf>> {
        self.ledger.complete()?;
        let journal = self.ledger.journal_path().to_path_buf();
        std::fs::remove_file(&journal).map_err(io(&journal))?;
        let dest = &self.spec.path;
        if dest.exists() {
            // Move the old store aside first, so the final name never holds a mix.
            let old = crate::atomic::temp_path(dest);
            crate::atomic::rename_synced(dest, &old)?;
            crate::atomic::rename_synced(&self.tmp, dest)?;
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        } else {
            crate::atomic::rename_synced(&self.tmp, dest)?;
        }
        tracing::debug!(path = %dest.display(), levels = self.levels.len(), "OME-Zarr sink finished");
        Ok(vec![dest.clone()])
    }
}

/// What [`read_info`] reads from an OME-Zarr store's metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct OmeZarrInfo {
    /// The `ome.version` of the multiscales (`"0.5"`).
    pub version: String,
    /// Axis names, e.g. `["z", "y", "x"]`.
    pub axes: Vec<String>,
    /// Axis units, e.g. `"micrometer"` (empty where none is given).
    pub units: Vec<String>,
    /// One entry per level, finest first.
    pub levels: Vec<LevelInfo>,
}

/// One level of an OME-Zarr multiscale image.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelInfo {
    /// The array's path in the store (`"0"`, `"1"`, ...).
    pub path: String,
    /// Shape in voxels, one per axis.
    pub shape: Vec<u64>,
    /// Chunk shape in voxels.
    pub chunks: Vec<u64>,
    /// The Zarr data type (`"float32"`).
    pub data_type: String,
    /// Voxel size per axis in the axes' units (the level's scale transformation).
    pub scale: Vec<f64>,
}

/// Reads the shape, voxel size and levels of the OME-Zarr (NGFF 0.5, Zarr v3) image at
/// `path` from its metadata files only — no chunk is read.
///
/// ```no_run
/// let info = qobm_core::sink::zarr::read_info(std::path::Path::new("dn.zarr")).unwrap();
/// println!("{} levels, level 0 {:?} voxels of {:?} µm", info.levels.len(), info.levels[0].shape, info.levels[0].scale);
/// ```
pub fn read_info(path: &Path) -> Result<OmeZarrInfo> {
    let read = |p: &Path| -> Result<Value> {
        let text = std::fs::read_to_string(p).map_err(io(p))?;
        serde_json::from_str(&text).map_err(|e| zerr(p, format!("not JSON: {e}")))
    };
    let root = path.join("zarr.json");
    let meta = read(&root)?;
    let missing = |what: &str| {
        zerr(
            &root,
            format!("no {what}: not an OME-Zarr (NGFF 0.5) image"),
        )
    };
    let ome = meta
        .pointer("/attributes/ome")
        .ok_or_else(|| missing("attributes.ome"))?;
    let ms = ome
        .pointer("/multiscales/0")
        .ok_or_else(|| missing("ome.multiscales"))?;
    let version = ome
        .get("version")
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_string();
    let axes_v = ms
        .get("axes")
        .and_then(Value::as_array)
        .ok_or_else(|| missing("multiscales axes"))?;
    let field = |v: &Value, k: &str| v.get(k).and_then(Value::as_str).unwrap_or("").to_string();
    let axes = axes_v.iter().map(|a| field(a, "name")).collect();
    let units = axes_v.iter().map(|a| field(a, "unit")).collect();
    let nums = |v: Option<&Value>| -> Option<Vec<f64>> {
        v?.as_array()?.iter().map(Value::as_f64).collect()
    };
    let mut levels = Vec::new();
    for ds in ms
        .get("datasets")
        .and_then(Value::as_array)
        .ok_or_else(|| missing("multiscales datasets"))?
    {
        let p = field(ds, "path");
        let scale = ds
            .get("coordinateTransformations")
            .and_then(Value::as_array)
            .and_then(|t| t.iter().find(|t| t.get("type") == Some(&json!("scale"))))
            .and_then(|t| nums(t.get("scale")))
            .ok_or_else(|| missing(&format!("scale of dataset {p:?}")))?;
        let apath = path.join(&p).join("zarr.json");
        let am = read(&apath)?;
        let ints = |ptr: &str| -> Result<Vec<u64>> {
            am.pointer(ptr)
                .and_then(Value::as_array)
                .and_then(|a| a.iter().map(Value::as_u64).collect())
                .ok_or_else(|| zerr(&apath, format!("no {ptr}")))
        };
        levels.push(LevelInfo {
            shape: ints("/shape")?,
            chunks: ints("/chunk_grid/configuration/chunk_shape")?,
            data_type: field(&am, "data_type"),
            scale,
            path: p,
        });
    }
    Ok(OmeZarrInfo {
        version,
        axes,
        units,
        levels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downsampling_averages_and_keeps_partial_edges() {
        let a = Array3::from_shape_fn((1, 3, 3), |(_, y, x)| (y * 3 + x) as f32);
        let d = downsample2(&a.view());
        assert_eq!(d.dim(), (1, 2, 2));
        assert_eq!(d[[0, 0, 0]], 2.0); // (0 + 1 + 3 + 4) / 4
        assert_eq!(d[[0, 0, 1]], 3.5); // (2 + 5) / 2
        assert_eq!(d[[0, 1, 1]], 8.0);
    }

    #[test]
    fn levels_stop_at_odd_pitch_small_chunks_and_small_fields() {
        assert_eq!(level_count([256, 256], 2048, 2048), 6); // chunk 8 at level 5
        assert_eq!(level_count([12, 16], 100, 100), 1); // 12 / 2 = 6 < 8
        assert_eq!(level_count([17, 16], 100, 100), 1);
        assert_eq!(level_count([64, 64], 40, 1000), 2); // 40 / 4 = 10 < 16
    }

    #[test]
    fn chunks_split_in_z_and_off_pitch_blocks_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let spec = SinkSpec {
            path: dir.path().join("v.zarr"),
            grid: Grid::new([5, 32, 40], [1.0, 0.5, 0.5]).unwrap(),
            format: crate::blocks::OutputFormat::OmeZarr,
            chunk_yx: [16, 16],
            resume: false,
            meta: Default::default(),
        };
        let mut sink = OmeZarrSink::create(&spec, Some(2)).unwrap();
        assert_eq!(sink.levels.len(), 2);
        let b = Array3::from_shape_fn((5, 16, 8), |(z, y, x)| (z * 1000 + y * 10 + x) as f32);
        // 3 z chunks at each of 2 levels.
        assert_eq!(sink.chunks_of([0, 16, 32], [5, 16, 8]).unwrap().len(), 6);
        sink.write_block([0, 16, 32], b.view()).unwrap();
        let back: Vec<f32> = sink.levels[0].array.retrieve_chunk(&[2, 1, 2]).unwrap();
        assert_eq!(back[0], 4000.0); // z = 4, first row and column of the block
        let err = sink
            .write_block([0, 8, 0], b.view())
            .unwrap_err()
            .to_string();
        assert!(err.contains("pitch"), "{err}");
        let err = sink
            .write_block([0, 0, 0], b.slice(s![..4, .., ..]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("all 5 planes"), "{err}");
    }
}
