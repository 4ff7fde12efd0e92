//! A streaming stack writer: one page per [`StackWriter::push_u16`] / [`StackWriter::push_f32`],
//! written with the `tiff` crate's encoder, so an acquisition never holds a stack in memory.
//!
//! **Valid after every push.** After each push the file on disk is a complete TIFF holding
//! every page pushed so far (the encoder links each new IFD only after its pixels, and the
//! buffer is flushed), and page 0's ImageJ description is rewritten in place to say
//! `images = slices = <pages so far>` (it is reserved at its largest length, padded with
//! line breaks, which ImageJ and qobm's reader skip). So [`crate::tiff::read`] and Fiji read
//! an aborted acquisition's frames as a shorter stack. Before the first push the file is a
//! bare 8- or 16-byte header with no image; readers reject it ("holds no image").
//!
//! **Final name, not a temporary one.** Unlike [`crate::tiff::write`], a stack being
//! acquired is written under its final name: the frames of an aborted acquisition must
//! stay where the manifest (with `complete = false`) says they are, and the manifest —
//! written atomically — is what tells a reader whether the stack is finished.
//!
//! ImageJ metadata as [`crate::tiff::write`] writes it: hyperstack description with
//! `unit=micron` and `spacing` = dz, X/YResolution = pixels per µm, display range = the
//! pixel range seen so far. BigTIFF when the planned size passes 4 GiB.
//!
//! ```
//! use qobm_core::tiff::{StackWriter, StreamKind};
//! let dir = std::env::temp_dir().join(format!("qobm-stream-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("s.tif");
//! let mut w = StackWriter::create(&path, [2, 3], StreamKind::U16, [0.5, 0.1, 0.1], 4).unwrap();
//! w.push_u16(&[1, 2, 3, 4, 5, 6]).unwrap();
//! w.push_u16(&[7, 8, 9, 10, 11, 12]).unwrap();
//! let v = qobm_core::tiff::read_volume(&path).unwrap(); // readable mid-stream
//! assert_eq!(v.shape(), [2, 2, 3]);
//! assert!((v.grid().voxel_um()[0] - 0.5).abs() < 1e-9);
//! assert_eq!(w.finish().unwrap(), 2);
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use tiff::encoder::colortype::{ColorType, Gray16, Gray32Float};
use tiff::encoder::{Rational, TiffEncoder, TiffKind, TiffKindBig, TiffKindStandard};
use tiff::tags::{ResolutionUnit, Tag};

use crate::{CoreError, Result};

/// Pixel type of a streamed stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamKind {
    /// Unsigned 16-bit (camera ADU).
    U16,
    /// IEEE 32-bit float (e.g. an average of several frames).
    F32,
}

impl StreamKind {
    fn bytes(self) -> u64 {
        match self {
            StreamKind::U16 => 2,
            StreamKind::F32 => 4,
        }
    }
}

/// A file shared between the encoder and the description patcher (same cursor, one buffer).
#[derive(Clone)]
struct Shared(Arc<Mutex<BufWriter<File>>>);

impl Shared {
    fn with<T>(
        &self,
        f: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<T>,
    ) -> std::io::Result<T> {
        match self.0.lock() {
            Ok(mut g) => f(&mut g),
            Err(_) => Err(std::io::Error::other("stack writer poisoned by a panic")),
        }
    }
}

impl Write for Shared {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.with(|w| w.write(buf))
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.with(|w| w.flush())
    }
}

impl Seek for Shared {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.with(|w| w.seek(pos))
    }
}

enum Enc {
    Std(TiffEncoder<Shared, TiffKindStandard>),
    Big(TiffEncoder<Shared, TiffKindBig>),
}

/// Writes a `[z, y, x]` stack page by page (see the [module docs](self)).
pub struct StackWriter {
    path: PathBuf,
    shape: [usize; 2],
    kind: StreamKind,
    dz_um: f64,
    dxy_um: [f64; 2],
    file: Shared,
    enc: Enc,
    bigtiff: bool,
    pages: usize,
    /// Offset and reserved length (bytes, without the NUL) of page 0's description.
    desc_at: Option<(u64, usize)>,
    reserved: usize,
    min: f64,
    max: f64,
}

impl std::fmt::Debug for StackWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StackWriter")
            .field("path", &self.path)
            .field("shape", &self.shape)
            .field("kind", &self.kind)
            .field("pages", &self.pages)
            .field("bigtiff", &self.bigtiff)
            .finish()
    }
}

fn tiff_err(path: &Path, e: impl std::fmt::Display) -> CoreError {
    CoreError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(format!("TIFF encoder: {e}")),
    }
}

/// Pixels per µm as a TIFF rational.
fn per_um(d_um: f64) -> Rational {
    let d = (d_um * 1e6).round().clamp(1.0, u32::MAX as f64) as u32;
    Rational { n: 1_000_000, d }
}

impl StackWriter {
    /// Creates (truncates) `path` for a stack of `[height, width]` pages of `kind`, voxel
    /// size `voxel_um = [dz, dy, dx]` µm. `planned_planes` only chooses BigTIFF (when the
    /// planned pixel data passes 4 GiB); more or fewer pages may be pushed.
    pub fn create(
        path: &Path,
        shape: [usize; 2],
        kind: StreamKind,
        voxel_um: [f64; 3],
        planned_planes: usize,
    ) -> Result<StackWriter> {
        let [h, w] = shape;
        if h == 0 || w == 0 || u32::try_from(h).is_err() || u32::try_from(w).is_err() {
            return Err(CoreError::invalid(
                "stack shape",
                format!("{shape:?}"),
                "height and width must be in 1..=4294967295",
            ));
        }
        for v in voxel_um {
            if !(v.is_finite() && v > 0.0) {
                return Err(CoreError::invalid(
                    "voxel_um",
                    format!("{voxel_um:?}"),
                    "every voxel size must be finite and > 0 µm",
                ));
            }
        }
        let planned = (h as u64) * (w as u64) * kind.bytes() * planned_planes.max(1) as u64;
        // Headroom for IFDs and descriptions (a few hundred bytes per page).
        let bigtiff = planned + 1024 * planned_planes.max(1) as u64 > u32::MAX as u64;
        let f = File::create(path).map_err(|source| CoreError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let file = Shared(Arc::new(Mutex::new(BufWriter::new(f))));
        let enc = if bigtiff {
            Enc::Big(TiffEncoder::new_big(file.clone()).map_err(|e| tiff_err(path, e))?)
        } else {
            Enc::Std(TiffEncoder::new(file.clone()).map_err(|e| tiff_err(path, e))?)
        };
        // The longest description any page count and display range can need.
        let reserved = crate::tiff::imagej_description(
            1,
            usize::MAX,
            voxel_um[0],
            -f64::MAX,
            -f64::MAX,
            &BTreeMap::new(),
        )
        .len();
        let mut s = StackWriter {
            path: path.to_path_buf(),
            shape,
            kind,
            dz_um: voxel_um[0],
            dxy_um: [voxel_um[1], voxel_um[2]],
            file,
            enc,
            bigtiff,
            pages: 0,
            desc_at: None,
            reserved,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        };
        s.flush()?;
        Ok(s)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Pages written so far.
    pub fn pages(&self) -> usize {
        self.pages
    }

    /// Whether the file is a BigTIFF.
    pub fn is_bigtiff(&self) -> bool {
        self.bigtiff
    }

    fn check_len(&self, n: usize, kind: StreamKind) -> Result<()> {
        if kind != self.kind {
            return Err(CoreError::invalid(
                "stack page",
                format!("{kind:?}"),
                format!("{} holds {:?} pages", self.path.display(), self.kind),
            ));
        }
        if n != self.shape[0] * self.shape[1] {
            return Err(CoreError::ShapeMismatch {
                context: format!("page {} of {}", self.pages, self.path.display()),
                expected: self.shape.to_vec(),
                got: vec![n],
            });
        }
        Ok(())
    }

    /// Appends one `[height, width]` row-major 16-bit page.
    pub fn push_u16(&mut self, page: &[u16]) -> Result<()> {
        self.check_len(page.len(), StreamKind::U16)?;
        for &v in page {
            self.min = self.min.min(v as f64);
            self.max = self.max.max(v as f64);
        }
        self.push_page::<Gray16>(page)
    }

    /// Appends one `[height, width]` row-major 32-bit float page (NaN is refused).
    pub fn push_f32(&mut self, page: &[f32]) -> Result<()> {
        self.check_len(page.len(), StreamKind::F32)?;
        if let Some(i) = page.iter().position(|v| !v.is_finite()) {
            return Err(CoreError::invalid(
                "stack page",
                page[i],
                format!(
                    "pixel {i} of page {} of {} is not finite",
                    self.pages,
                    self.path.display()
                ),
            ));
        }
        for &v in page {
            self.min = self.min.min(v as f64);
            self.max = self.max.max(v as f64);
        }
        self.push_page::<Gray32Float>(page)
    }

    fn push_page<C: ColorType>(&mut self, page: &[C::Inner]) -> Result<()>
    where
        [C::Inner]: tiff::encoder::TiffValue,
    {
        let (w, h) = (self.shape[1] as u32, self.shape[0] as u32);
        let first = self.pages == 0;
        let desc = first.then(|| self.description(1));
        let res = [per_um(self.dxy_um[1]), per_um(self.dxy_um[0])];
        let path = self.path.clone();
        match &mut self.enc {
            Enc::Std(e) => write_page::<C, TiffKindStandard>(e, w, h, page, desc, &res),
            Enc::Big(e) => write_page::<C, TiffKindBig>(e, w, h, page, desc, &res),
        }
        .map_err(|e| tiff_err(&path, e))?;
        self.pages += 1;
        self.flush()?;
        if first {
            self.desc_at = Some(self.find_description()?);
        }
        self.patch_description()
    }

    /// Page 0's description for `pages` pages, padded with line breaks to the reserved length.
    fn description(&self, pages: usize) -> String {
        let (min, max) = if self.min <= self.max {
            (self.min, self.max)
        } else {
            (0.0, 1.0)
        };
        let mut d =
            crate::tiff::imagej_description(1, pages, self.dz_um, min, max, &BTreeMap::new());
        while d.len() < self.reserved {
            d.push('\n');
        }
        d
    }

    fn flush(&mut self) -> Result<()> {
        self.file
            .with(|w| w.flush())
            .map_err(|source| CoreError::Io {
                path: self.path.clone(),
                source,
            })
    }

    /// Finds page 0's ImageDescription (offset, length without the NUL) in the file.
    fn find_description(&self) -> Result<(u64, usize)> {
        let io = |source| CoreError::Io {
            path: self.path.clone(),
            source,
        };
        let bad = |what: &str| CoreError::BadFile {
            path: self.path.clone(),
            reason: format!("stack writer: {what} in the page just written"),
        };
        let mut f = File::open(&self.path).map_err(io)?;
        let mut head = [0u8; 16];
        f.read_exact(&mut head).map_err(io)?;
        let u16le = |b: &[u8]| u16::from_le_bytes([b[0], b[1]]);
        let u32le = |b: &[u8]| u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        let u64le = |b: &[u8]| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[..8]);
            u64::from_le_bytes(a)
        };
        if &head[..2] != b"II" {
            return Err(bad("not a little-endian TIFF header"));
        }
        let (ifd, count_len, entry_len) = if self.bigtiff {
            (u64le(&head[8..16]), 8usize, 20usize)
        } else {
            (u32le(&head[4..8]) as u64, 2usize, 12usize)
        };
        f.seek(SeekFrom::Start(ifd)).map_err(io)?;
        let mut c = [0u8; 8];
        f.read_exact(&mut c[..count_len]).map_err(io)?;
        let n = if self.bigtiff {
            u64le(&c)
        } else {
            u16le(&c) as u64
        };
        if n > 4096 {
            return Err(bad("implausible IFD entry count"));
        }
        let mut entries = vec![0u8; n as usize * entry_len];
        f.read_exact(&mut entries).map_err(io)?;
        for e in entries.chunks_exact(entry_len) {
            if u16le(&e[0..2]) != 270 {
                continue;
            }
            let (count, off) = if self.bigtiff {
                (u64le(&e[4..12]), u64le(&e[12..20]))
            } else {
                (u32le(&e[4..8]) as u64, u32le(&e[8..12]) as u64)
            };
            let len = count.saturating_sub(1) as usize; // without the NUL
            if len != self.reserved {
                return Err(bad("ImageDescription of unexpected length"));
            }
            return Ok((off, len));
        }
        Err(bad("no ImageDescription"))
    }

    /// Rewrites page 0's description for the pages written so far (same length).
    fn patch_description(&mut self) -> Result<()> {
        let Some((off, len)) = self.desc_at else {
            return Ok(());
        };
        let d = self.description(self.pages);
        if d.len() != len {
            return Err(CoreError::BadFile {
                path: self.path.clone(),
                reason: format!(
                    "stack writer: description grew to {} of {len} bytes",
                    d.len()
                ),
            });
        }
        self.file
            .with(|w| {
                let end = w.stream_position()?;
                w.seek(SeekFrom::Start(off))?;
                w.write_all(d.as_bytes())?;
                w.seek(SeekFrom::Start(end))?;
                w.flush()
            })
            .map_err(|source| CoreError::Io {
                path: self.path.clone(),
                source,
            })
    }

    /// Flushes and syncs the file; returns the number of pages. The file stays valid
    /// whether or not this is called (dropping the writer loses nothing already pushed).
    pub fn finish(mut self) -> Result<usize> {
        self.flush()?;
        self.file
            .with(|w| w.get_ref().sync_all())
            .map_err(|source| CoreError::Io {
                path: self.path.clone(),
                source,
            })?;
        Ok(self.pages)
    }
}

fn write_page<C: ColorType, K: TiffKind>(
    e: &mut TiffEncoder<Shared, K>,
    w: u32,
    h: u32,
    page: &[C::Inner],
    desc: Option<String>,
    res: &[Rational; 2],
) -> tiff::TiffResult<()>
where
    [C::Inner]: tiff::encoder::TiffValue,
{
    let mut img = e.new_image::<C>(w, h)?;
    if let Some(d) = desc {
        img.encoder().write_tag(Tag::ImageDescription, d.as_str())?;
    }
    img.encoder()
        .write_tag(Tag::ResolutionUnit, ResolutionUnit::None.to_u16())?;
    img.encoder().write_tag(Tag::XResolution, res[0].clone())?;
    img.encoder().write_tag(Tag::YResolution, res[1].clone())?;
    img.write_data(page)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_pages(path: &Path) -> std::result::Result<usize, String> {
        let f = File::open(path).map_err(|e| e.to_string())?;
        let mut d =
            tiff::decoder::Decoder::new(std::io::BufReader::new(f)).map_err(|e| e.to_string())?;
        let mut n = 0;
        loop {
            d.read_image().map_err(|e| e.to_string())?;
            n += 1;
            if !d.more_images() {
                return Ok(n);
            }
            d.next_image().map_err(|e| e.to_string())?;
        }
    }

    #[test]
    fn readable_after_zero_one_and_n_pushes_and_after_an_abort() {
        let dir = tempfile_dir("qobm-stream-test");
        for kind in [StreamKind::U16, StreamKind::F32] {
            let path = dir.join(format!("{kind:?}.tif"));
            let mut w = StackWriter::create(&path, [5, 7], kind, [0.25, 0.1, 0.2], 6).unwrap();
            // 0 pushes: a bare header, rejected with a clear error by both readers.
            let e = crate::tiff::read(&path).unwrap_err().to_string();
            assert!(e.contains("no image") || e.contains("truncated"), "{e}");
            assert!(decode_pages(&path).is_err());
            for k in 0..4usize {
                let vals: Vec<f32> = (0..35).map(|i| (k * 100 + i) as f32).collect();
                match kind {
                    StreamKind::U16 => w
                        .push_u16(&vals.iter().map(|&v| v as u16).collect::<Vec<_>>())
                        .unwrap(),
                    StreamKind::F32 => w.push_f32(&vals).unwrap(),
                }
                let s = crate::tiff::read(&path).unwrap();
                let v = &s.channels[0];
                assert_eq!(v.shape(), [k + 1, 5, 7]);
                let vu = v.grid().voxel_um();
                // One page has no z spacing (ImageJ writes none); from two pages on it is dz.
                let dz = if k == 0 { 1.0 } else { 0.25 };
                assert!(
                    (vu[0] - dz).abs() < 1e-9
                        && (vu[1] - 0.1).abs() < 1e-6
                        && (vu[2] - 0.2).abs() < 1e-6,
                    "{vu:?}"
                );
                assert_eq!(v.view()[[k, 4, 6]], (k * 100 + 34) as f32);
                assert_eq!(v.view()[[0, 0, 1]], 1.0);
                assert_eq!(decode_pages(&path).unwrap(), k + 1);
            }
            // Abort: the writer is dropped without finish; all 4 pages stay readable.
            drop(w);
            assert_eq!(crate::tiff::read_volume(&path).unwrap().shape(), [4, 5, 7]);
            assert_eq!(decode_pages(&path).unwrap(), 4);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn wrong_page_size_kind_or_nan_is_refused() {
        let dir = tempfile_dir("qobm-stream-bad");
        let path = dir.join("s.tif");
        let mut w =
            StackWriter::create(&path, [2, 2], StreamKind::F32, [1.0, 1.0, 1.0], 1).unwrap();
        assert!(w.push_f32(&[1.0; 3]).is_err());
        assert!(w.push_u16(&[1; 4]).is_err());
        assert!(w.push_f32(&[1.0, f32::NAN, 0.0, 0.0]).is_err());
        w.push_f32(&[1.0; 4]).unwrap();
        assert_eq!(w.finish().unwrap(), 1);
        assert!(StackWriter::create(&path, [0, 2], StreamKind::U16, [1.0; 3], 1).is_err());
        assert!(StackWriter::create(&path, [2, 2], StreamKind::U16, [0.0, 1.0, 1.0], 1).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn planned_size_past_4_gib_chooses_bigtiff() {
        let dir = tempfile_dir("qobm-stream-big");
        let path = dir.join("b.tif");
        let mut w =
            StackWriter::create(&path, [2048, 2048], StreamKind::U16, [1.0; 3], 600).unwrap();
        assert!(w.is_bigtiff());
        w.push_u16(&vec![3u16; 2048 * 2048]).unwrap();
        let s = crate::tiff::read(&path).unwrap();
        assert!(s.bigtiff);
        assert_eq!(s.channels[0].shape(), [1, 2048, 2048]);
        assert_eq!(decode_pages(&path).unwrap(), 1);
        drop(w);
        std::fs::remove_dir_all(&dir).unwrap();
        let small = StackWriter::create(
            &dir_file("qobm-stream-small"),
            [4, 4],
            StreamKind::U16,
            [1.0; 3],
            10,
        )
        .unwrap();
        assert!(!small.is_bigtiff());
        let p = small.path().to_path_buf();
        drop(small);
        std::fs::remove_dir_all(p.parent().unwrap()).unwrap();
    }

    fn tempfile_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn dir_file(name: &str) -> PathBuf {
        tempfile_dir(name).join("s.tif")
    }
}
