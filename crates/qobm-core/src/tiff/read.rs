//! The reader: the `tiff` crate walks the IFDs, reads the tags and decodes compressed
//! chunks; qobm checks every page against the file length before anything is sized from
//! it, reads uncompressed data (and ImageJ's contiguous > 4 GiB layout) by byte range, and
//! turns the ImageJ description into channels, slices and a voxel size.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::ops::Range;
use std::path::{Path, PathBuf};

use ::tiff::decoder::{ChunkType, Decoder, Limits};
use ::tiff::tags::Tag;
use ::tiff::{TiffError as CrateError, TiffFormatError, TiffUnsupportedError};

use super::imagej::ImageJMeta;
use super::{SampleType, Stack, TiffError};
use crate::{CoreError, Grid, Result, Volume};

/// Largest tag array the decoder may allocate (StripOffsets of a 100 000-row page with
/// one row per strip in BigTIFF is 800 kB).
const MAX_TAG_BYTES: usize = 16 << 20;

/// How the pixel data of a file is compressed (the TIFF `Compression` tag).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Compression {
    /// 1: uncompressed; plane and region reads touch only the bytes they need.
    None,
    /// 5: LZW.
    Lzw,
    /// 8 (Adobe) or 32946 (old-style): Deflate / zlib.
    Deflate,
    /// 32773: PackBits.
    PackBits,
}

impl Compression {
    fn from_tag(v: u64) -> Option<Compression> {
        match v {
            1 => Some(Compression::None),
            5 => Some(Compression::Lzw),
            8 | 32946 => Some(Compression::Deflate),
            32773 => Some(Compression::PackBits),
            _ => None,
        }
    }

    /// Upper bound of decoded / stored bytes: Deflate expands at most 1032:1 (a 258-byte
    /// match in 2 bits), LZW at most 4096 bytes per 9-bit code, PackBits 128 bytes per 2.
    fn max_ratio(self) -> u128 {
        match self {
            Compression::None => 1,
            Compression::Deflate => 1040,
            Compression::Lzw => 3641,
            Compression::PackBits => 64,
        }
    }

    /// Lower-case name (`"none"`, `"lzw"`, `"deflate"`, `"packbits"`).
    pub fn name(self) -> &'static str {
        match self {
            Compression::None => "none",
            Compression::Lzw => "lzw",
            Compression::Deflate => "deflate",
            Compression::PackBits => "packbits",
        }
    }
}

impl std::fmt::Display for Compression {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What [`StackReader::open`] learns without decoding a pixel.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct StackHeader {
    /// `[z, y, x]` of each channel, in voxels; z holds `frames × slices` planes.
    pub shape: [usize; 3],
    /// Number of ImageJ channels (1 for plain stacks).
    pub channels: usize,
    /// ImageJ slices per frame (= `shape[0]` without frames).
    pub slices: usize,
    /// ImageJ frames (1 without).
    pub frames: usize,
    /// Sample type stored in the file.
    pub sample: SampleType,
    /// `[dz, dy, dx]` in µm (1.0 where the file says nothing).
    pub voxel_um: [f64; 3],
    /// Compression of the first page.
    pub compression: Compression,
    /// Whether the file is a BigTIFF.
    pub bigtiff: bool,
    /// Whether the planes follow ImageJ's contiguous layout after one IFD.
    pub imagej_contiguous: bool,
    /// The first page's ImageDescription, if any.
    pub description: Option<String>,
    /// The parsed ImageJ description, if the file has one.
    pub imagej: Option<ImageJMeta>,
    /// File length in bytes.
    pub file_bytes: u64,
}

impl StackHeader {
    /// Pixels per plane (`ny × nx`).
    pub fn plane_len(&self) -> usize {
        self.shape[1] * self.shape[2]
    }
}

/// A sample type planes can be read into: `f32` (any file) or `u16` (8- and 16-bit
/// unsigned files, values kept exactly).
pub trait PlaneSample: Copy + Default + Send + Sync + 'static + private::Sealed {
    /// numpy's name of the type (`"float32"`, `"uint16"`).
    const NAME: &'static str;
    /// Whether every value of `s` is exactly representable.
    fn accepts(s: SampleType) -> bool;
    /// Converts `dst.len()` samples of type `s` from `raw` (byte order `le`).
    #[doc(hidden)]
    fn convert(raw: &[u8], dst: &mut [Self], s: SampleType, le: bool);
}

mod private {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for u16 {}
}

macro_rules! conv {
    ($raw:expr, $dst:expr, $le:expr, $t:ty, $n:expr, $out:ty) => {
        for (d, c) in $dst.iter_mut().zip($raw.chunks_exact($n)) {
            let mut a = [0u8; $n];
            a.copy_from_slice(c);
            *d = if $le {
                <$t>::from_le_bytes(a)
            } else {
                <$t>::from_be_bytes(a)
            } as $out;
        }
    };
}

impl PlaneSample for f32 {
    const NAME: &'static str = "float32";
    fn accepts(_: SampleType) -> bool {
        true
    }
    fn convert(raw: &[u8], dst: &mut [f32], s: SampleType, le: bool) {
        match s {
            SampleType::U8 => dst.iter_mut().zip(raw).for_each(|(d, &b)| *d = b as f32),
            SampleType::I8 => dst
                .iter_mut()
                .zip(raw)
                .for_each(|(d, &b)| *d = b as i8 as f32),
            SampleType::U16 => conv!(raw, dst, le, u16, 2, f32),
            SampleType::I16 => conv!(raw, dst, le, i16, 2, f32),
            SampleType::U32 => conv!(raw, dst, le, u32, 4, f32),
            SampleType::I32 => conv!(raw, dst, le, i32, 4, f32),
            SampleType::F32 => conv!(raw, dst, le, f32, 4, f32),
            SampleType::F64 => conv!(raw, dst, le, f64, 8, f32),
        }
    }
}

impl PlaneSample for u16 {
    const NAME: &'static str = "uint16";
    fn accepts(s: SampleType) -> bool {
        matches!(s, SampleType::U8 | SampleType::U16)
    }
    fn convert(raw: &[u8], dst: &mut [u16], s: SampleType, le: bool) {
        match s {
            SampleType::U8 => dst.iter_mut().zip(raw).for_each(|(d, &b)| *d = b as u16),
            _ => conv!(raw, dst, le, u16, 2, u16),
        }
    }
}

/// Strips (rows per strip) or tiles (width, length) of one page.
#[derive(Debug, Clone, Copy)]
enum Chunks {
    Strips { rows: usize },
    Tiles { tw: usize, th: usize },
}

/// One stack page: where its chunks are and how they are coded.
#[derive(Debug, Clone)]
struct Page {
    /// Index of the IFD in the file (for the decoder's `seek_to_image`).
    ifd: usize,
    chunks: Chunks,
    offsets: Vec<u64>,
    compression: Compression,
}

/// Where plane `i` of the file (ImageJ order: channel fastest, then z) lives.
#[derive(Debug, Clone, Copy)]
enum PlaneLoc {
    Page(usize),
    /// Byte offset of an uncompressed plane in ImageJ's contiguous layout.
    Contiguous(u64),
}

/// A TIFF stack opened once for reading planes and regions.
///
/// [`open`](Self::open) walks and checks every IFD (a few small reads per page; no pixel
/// is decoded). Reads then decode only what they return: a region read of an
/// uncompressed page reads just the byte ranges of its rows; of a compressed page, just
/// the strips or tiles it overlaps. Each read allocates its output (the `_into` form
/// none) plus one reused chunk buffer.
///
/// Coordinates are voxel indices: `z` counts planes of one channel (`0..shape[0]`),
/// `rows` index y and `cols` index x of the plane.
///
/// ```
/// use qobm_core::{tiff, Grid, Volume};
/// let dir = std::env::temp_dir().join(format!("qobm-reader-doc-{}", std::process::id()));
/// std::fs::create_dir_all(&dir).unwrap();
/// let p = dir.join("s.tif");
/// let g = Grid::new([2, 3, 4], [0.5, 0.11, 0.11]).unwrap();
/// let v = Volume::from_vec(g, (0..24).map(|i| i as f32).collect()).unwrap();
/// let opts = tiff::WriteOptions { format: tiff::PixelFormat::U16, ..Default::default() };
/// tiff::write(&p, &[&v], &opts).unwrap();
/// let mut r = tiff::StackReader::open(&p).unwrap();
/// let h = r.header();
/// assert_eq!((h.shape, h.sample), ([2, 3, 4], tiff::SampleType::U16));
/// assert!((h.voxel_um[2] - 0.11).abs() < 1e-7); // X/YResolution are 32-bit rationals
/// let plane: Vec<u16> = r.read_plane_u16(1).unwrap();
/// assert_eq!(plane[..3], [12, 13, 14]);
/// let mut out = [0f32; 2];
/// r.read_region_into(0, 1, 2..3, 1..3, &mut out).unwrap();
/// assert_eq!(out, [21.0, 22.0]);
/// std::fs::remove_dir_all(&dir).unwrap();
/// ```
pub struct StackReader {
    path: PathBuf,
    dec: Decoder<BufReader<File>>,
    /// File byte order (for raw reads).
    le: bool,
    header: StackHeader,
    pages: Vec<Page>,
    planes: Vec<PlaneLoc>,
    /// The IFD the decoder has loaded.
    loaded_ifd: usize,
    /// Reused buffer for raw bytes and decoded chunks.
    buf: Vec<u8>,
}

impl std::fmt::Debug for StackReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StackReader")
            .field("path", &self.path)
            .field("header", &self.header)
            .finish_non_exhaustive()
    }
}

/// Context for errors while the IFD chain is walked.
struct Ctx<'a> {
    path: &'a Path,
    len: u64,
}

impl Ctx<'_> {
    fn err(&self, kind: TiffError) -> CoreError {
        CoreError::Tiff {
            path: self.path.to_path_buf(),
            kind,
        }
    }

    fn io(&self, e: std::io::Error) -> CoreError {
        CoreError::Io {
            path: self.path.to_path_buf(),
            source: e,
        }
    }

    /// Maps an error of the `tiff` crate on page `page` to qobm's typed errors.
    fn map(&self, page: usize, e: CrateError) -> CoreError {
        let kind = match e {
            CrateError::FormatError(TiffFormatError::InvalidDimensions(w, h)) => {
                TiffError::ZeroDimension {
                    page,
                    width: w as u64,
                    height: h as u64,
                }
            }
            CrateError::FormatError(TiffFormatError::RequiredTagNotFound(tag)) => {
                TiffError::MissingTag {
                    page,
                    tag: tag_name(tag),
                }
            }
            CrateError::IoError(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                TiffError::Truncated {
                    what: format!("page {page} tag values or pixel data"),
                    offset: 0,
                    end: self.len.saturating_add(1),
                    file_len: self.len,
                }
            }
            // Decompressors report corrupt streams as InvalidData or InvalidInput.
            CrateError::IoError(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::InvalidData | std::io::ErrorKind::InvalidInput
                ) =>
            {
                TiffError::Decode {
                    page,
                    reason: e.to_string(),
                }
            }
            CrateError::IoError(e) => return self.io(e),
            CrateError::UnsupportedError(TiffUnsupportedError::UnknownInterpretation) => {
                TiffError::UnsupportedPhotometric {
                    page,
                    photometric: u64::MAX,
                }
            }
            other => TiffError::Decode {
                page,
                reason: other.to_string(),
            },
        };
        self.err(kind)
    }
}

/// Names of the tags the crate may report missing.
fn tag_name(tag: Tag) -> &'static str {
    match tag {
        Tag::ImageWidth => "ImageWidth",
        Tag::ImageLength => "ImageLength",
        Tag::StripOffsets => "StripOffsets",
        Tag::StripByteCounts => "StripByteCounts",
        Tag::TileWidth => "TileWidth",
        Tag::TileLength => "TileLength",
        Tag::TileOffsets => "TileOffsets",
        Tag::TileByteCounts => "TileByteCounts",
        Tag::BitsPerSample => "BitsPerSample",
        Tag::PhotometricInterpretation => "PhotometricInterpretation",
        _ => "a required tag",
    }
}

/// Reads exactly `buf.len()` bytes at `off`, or a typed truncation error naming `what`.
fn read_at(
    f: &mut (impl Read + Seek),
    ctx: &Ctx,
    off: u64,
    buf: &mut [u8],
    what: &str,
) -> Result<()> {
    check_span(ctx, off, buf.len(), what)?;
    f.seek(SeekFrom::Start(off)).map_err(|e| ctx.io(e))?;
    f.read_exact(buf).map_err(|e| ctx.io(e))
}

/// A [`TiffError::Truncated`] naming `what` unless `len` bytes from `off` lie in the file.
fn check_span(ctx: &Ctx, off: u64, len: usize, what: &str) -> Result<()> {
    let end = off.checked_add(len as u64);
    if !matches!(end, Some(e) if e <= ctx.len) {
        return Err(ctx.err(TiffError::Truncated {
            what: what.to_string(),
            offset: off,
            end: end.unwrap_or(u64::MAX),
            file_len: ctx.len,
        }));
    }
    Ok(())
}

/// Largest span (bytes) [`StackReader::raw_rows`] reads at once.
const SPAN_BYTES: usize = 1 << 20;

/// [`read_at`] as a positioned read of `f` (its cursor untouched).
fn pread_at(f: &File, ctx: &Ctx, off: u64, buf: &mut [u8], what: &str) -> Result<()> {
    use std::os::unix::fs::FileExt;
    check_span(ctx, off, buf.len(), what)?;
    f.read_exact_at(buf, off).map_err(|e| ctx.io(e))
}

/// The file's header: byte order, BigTIFF, first IFD offset.
struct Head {
    le: bool,
    big: bool,
    first_ifd: u64,
}

fn uint(b: &[u8], le: bool) -> u64 {
    let mut a = [0u8; 8];
    if le {
        a[..b.len()].copy_from_slice(b);
        u64::from_le_bytes(a)
    } else {
        a[8 - b.len()..].copy_from_slice(b);
        u64::from_be_bytes(a)
    }
}

fn read_head(f: &mut File, ctx: &Ctx) -> Result<Head> {
    let n = ctx.len.min(16) as usize;
    let mut hdr = [0u8; 16];
    read_at(f, ctx, 0, &mut hdr[..n], "header")?;
    let le = match &hdr[..2.min(n)] {
        b"II" => true,
        b"MM" => false,
        _ => return Err(ctx.err(TiffError::NotTiff(hdr[..n.min(4)].to_vec()))),
    };
    let trunc = |end: u64, what: &str| {
        ctx.err(TiffError::Truncated {
            what: what.into(),
            offset: 0,
            end,
            file_len: ctx.len,
        })
    };
    if n < 8 {
        return Err(trunc(8, "header"));
    }
    match uint(&hdr[2..4], le) {
        42 => Ok(Head {
            le,
            big: false,
            first_ifd: uint(&hdr[4..8], le),
        }),
        43 => {
            if n < 16 {
                return Err(trunc(16, "BigTIFF header"));
            }
            if uint(&hdr[4..6], le) != 8 || uint(&hdr[6..8], le) != 0 {
                return Err(ctx.err(TiffError::NotTiff(hdr[..8].to_vec())));
            }
            Ok(Head {
                le,
                big: true,
                first_ifd: uint(&hdr[8..16], le),
            })
        }
        _ => Err(ctx.err(TiffError::NotTiff(hdr[..4].to_vec()))),
    }
}

/// Checks that the IFD at `off` lies inside the file and returns its next-IFD pointer.
fn check_ifd(
    f: &mut (impl Read + Seek),
    ctx: &Ctx,
    head: &Head,
    page: usize,
    off: u64,
) -> Result<u64> {
    if off >= ctx.len {
        return Err(ctx.err(TiffError::OffsetPastEnd {
            page,
            what: "IFD".into(),
            offset: off,
            file_len: ctx.len,
        }));
    }
    let (cnt, ent, nxt) = if head.big { (8, 20, 8) } else { (2, 12, 4) };
    let what = format!("IFD {page}");
    let mut b = [0u8; 8];
    read_at(f, ctx, off, &mut b[..cnt], &what)?;
    let n = uint(&b[..cnt], head.le);
    if n == 0 || n > 4096 {
        return Err(ctx.err(TiffError::BadTag {
            page,
            tag: "IFD entry count",
            reason: format!("{n} entries at offset {off} (1..=4096 accepted)"),
        }));
    }
    let next_at = off + cnt as u64 + n * ent;
    read_at(f, ctx, next_at, &mut b[..nxt], &what)?;
    Ok(uint(&b[..nxt], head.le))
}

/// The tags qobm needs from the decoder's current IFD.
fn tag_u64(
    dec: &mut Decoder<BufReader<File>>,
    tag: Tag,
) -> std::result::Result<Option<u64>, CrateError> {
    dec.find_tag_unsigned::<u64>(tag)
}

fn tag_vec(
    dec: &mut Decoder<BufReader<File>>,
    tag: Tag,
) -> std::result::Result<Option<Vec<u64>>, CrateError> {
    dec.find_tag_unsigned_vec::<u64>(tag)
}

/// A RATIONAL (or float) tag as f64; `None` if absent, zero-denominator or not a number.
fn tag_rational(
    dec: &mut Decoder<BufReader<File>>,
    tag: Tag,
) -> std::result::Result<Option<f64>, CrateError> {
    use ::tiff::decoder::ifd::Value;
    #[allow(deprecated)]
    Ok(match dec.find_tag(tag)? {
        Some(Value::Rational(n, d)) if d != 0 => Some(n as f64 / d as f64),
        Some(Value::SRational(n, d)) if d != 0 => Some(n as f64 / d as f64),
        Some(Value::RationalBig(n, d)) if d != 0 => Some(n as f64 / d as f64),
        Some(Value::Float(v)) => Some(v as f64),
        Some(Value::Double(v)) => Some(v),
        _ => None,
    })
}

/// First page facts kept for the header and the page comparison.
struct PageFacts {
    page: Page,
    width: usize,
    height: usize,
    sample: SampleType,
    xres: Option<f64>,
    yres: Option<f64>,
    res_unit: u64,
    /// Decoded bytes this page claims.
    bytes: u128,
    /// Whether the page's strips are uncompressed and back to back from `offsets[0]`.
    contiguous: bool,
}

/// Validates the decoder's current IFD (page `page`, IFD `ifd`) before anything is sized
/// from it.
fn check_page(
    dec: &mut Decoder<BufReader<File>>,
    ctx: &Ctx,
    page: usize,
    ifd: usize,
) -> Result<PageFacts> {
    let m = |e| ctx.map(page, e);
    let (w, h) = dec.dimensions().map_err(m)?;
    let (width, height) = (w as u64, h as u64);
    let spp = tag_u64(dec, Tag::SamplesPerPixel).map_err(m)?.unwrap_or(1);
    if spp != 1 {
        return Err(ctx.err(TiffError::UnsupportedSamplesPerPixel { page, spp }));
    }
    let first = |v: Option<Vec<u64>>| v.and_then(|v| v.first().copied());
    let bits = first(tag_vec(dec, Tag::BitsPerSample).map_err(m)?).unwrap_or(1);
    let format = first(tag_vec(dec, Tag::SampleFormat).map_err(m)?).unwrap_or(1);
    let sample = match (format, bits) {
        (1, 8) => SampleType::U8,
        (2, 8) => SampleType::I8,
        (1, 16) => SampleType::U16,
        (2, 16) => SampleType::I16,
        (1, 32) => SampleType::U32,
        (2, 32) => SampleType::I32,
        (3, 32) => SampleType::F32,
        (3, 64) => SampleType::F64,
        _ => return Err(ctx.err(TiffError::UnsupportedSampleFormat { page, format, bits })),
    };
    let ctag = tag_u64(dec, Tag::Compression).map_err(m)?.unwrap_or(1);
    let compression = Compression::from_tag(ctag).ok_or_else(|| {
        ctx.err(TiffError::UnsupportedCompression {
            page,
            compression: ctag,
        })
    })?;
    let predictor = tag_u64(dec, Tag::Predictor).map_err(m)?.unwrap_or(1);
    if compression == Compression::None && predictor != 1 {
        return Err(ctx.err(TiffError::BadTag {
            page,
            tag: "Predictor",
            reason: format!("{predictor} on uncompressed data (only 1 is read)"),
        }));
    }
    // 0 WhiteIsZero, 1 BlackIsZero, 3 palette: one raw value per pixel, read as is.
    let photometric = tag_u64(dec, Tag::PhotometricInterpretation)
        .map_err(m)?
        .unwrap_or(1);
    if !matches!(photometric, 0 | 1 | 3) {
        return Err(ctx.err(TiffError::UnsupportedPhotometric { page, photometric }));
    }

    // Claimed pixel bytes versus what the file can hold, before any array is sized.
    let bps = sample.bytes() as u64;
    let pixels = width as u128 * height as u128;
    let bytes = pixels * bps as u128;
    let stored_max = ctx.len as u128 * compression.max_ratio();
    if bytes > stored_max {
        return Err(ctx.err(TiffError::TooLarge {
            what: format!("page {page} ({width} x {height} {sample}, compression {compression})"),
            pixels,
            bytes,
            file_len: ctx.len,
        }));
    }

    let (chunks, kind, off_tag, cnt_tag) = match dec.get_chunk_type() {
        ChunkType::Strip => {
            let rows = tag_u64(dec, Tag::RowsPerStrip)
                .map_err(m)?
                .unwrap_or(height)
                .clamp(1, height);
            (
                Chunks::Strips {
                    rows: rows as usize,
                },
                "strip",
                (Tag::StripOffsets, "StripOffsets"),
                (Tag::StripByteCounts, "StripByteCounts"),
            )
        }
        ChunkType::Tile => {
            let (tw, th) = dec.chunk_dimensions();
            let tile_bytes = tw as u128 * th as u128 * bps as u128;
            if tile_bytes > stored_max {
                return Err(ctx.err(TiffError::TooLarge {
                    what: format!("page {page} tile {tw} x {th}"),
                    pixels: tw as u128 * th as u128,
                    bytes: tile_bytes,
                    file_len: ctx.len,
                }));
            }
            (
                Chunks::Tiles {
                    tw: tw as usize,
                    th: th as usize,
                },
                "tile",
                (Tag::TileOffsets, "TileOffsets"),
                (Tag::TileByteCounts, "TileByteCounts"),
            )
        }
    };
    let (w, hgt) = (width as usize, height as usize);
    let expected = match chunks {
        Chunks::Strips { rows } => hgt.div_ceil(rows),
        Chunks::Tiles { tw, th } => w.div_ceil(tw) * hgt.div_ceil(th),
    };
    let offsets = tag_vec(dec, off_tag.0).map_err(m)?.ok_or_else(|| {
        ctx.err(TiffError::MissingTag {
            page,
            tag: off_tag.1,
        })
    })?;
    let counts = tag_vec(dec, cnt_tag.0).map_err(m)?.ok_or_else(|| {
        ctx.err(TiffError::MissingTag {
            page,
            tag: cnt_tag.1,
        })
    })?;
    for (v, tag) in [(&offsets, off_tag.1), (&counts, cnt_tag.1)] {
        if v.len() != expected {
            return Err(ctx.err(TiffError::BadTag {
                page,
                tag,
                reason: format!("{} values, {expected} {kind}s expected", v.len()),
            }));
        }
    }
    let row_bytes = width * bps;
    let mut stored: u128 = 0;
    for (i, (&off, &count)) in offsets.iter().zip(&counts).enumerate() {
        // Bytes an uncompressed chunk must hold; a compressed one holds `count`.
        let need = match chunks {
            Chunks::Strips { rows } => (rows as u64).min(height - (i * rows) as u64) * row_bytes,
            Chunks::Tiles { tw, th } => (tw * th) as u64 * bps,
        };
        let span = if compression == Compression::None {
            if count < need {
                return Err(ctx.err(TiffError::BadTag {
                    page,
                    tag: cnt_tag.1,
                    reason: format!("{kind} {i} holds {count} bytes, its pixels need {need}"),
                }));
            }
            need
        } else {
            count
        };
        if !matches!(off.checked_add(span), Some(end) if end <= ctx.len) {
            return Err(ctx.err(TiffError::OffsetPastEnd {
                page,
                what: format!("{kind} {i} ({span} bytes)"),
                offset: off,
                file_len: ctx.len,
            }));
        }
        stored += count as u128;
    }
    if compression != Compression::None && bytes > stored * compression.max_ratio() {
        return Err(ctx.err(TiffError::TooLarge {
            what: format!(
                "page {page}: {stored} bytes of {compression} data cannot expand to {width} x {height} {sample}"
            ),
            pixels,
            bytes,
            file_len: ctx.len,
        }));
    }
    let contiguous = compression == Compression::None
        && matches!(chunks, Chunks::Strips { .. })
        && offsets.windows(2).enumerate().all(|(i, o)| {
            let Chunks::Strips { rows } = chunks else {
                return false;
            };
            o[1] == o[0] + (rows as u64).min(height - (i * rows) as u64) * row_bytes
        });
    let xres = tag_rational(dec, Tag::XResolution).map_err(m)?;
    let yres = tag_rational(dec, Tag::YResolution).map_err(m)?;
    let res_unit = tag_u64(dec, Tag::ResolutionUnit).map_err(m)?.unwrap_or(2);
    Ok(PageFacts {
        page: Page {
            ifd,
            chunks,
            offsets,
            compression,
        },
        width: w,
        height: hgt,
        sample,
        xres,
        yres,
        res_unit,
        bytes,
        contiguous,
    })
}

impl StackReader {
    /// Opens `path`, walks and checks every IFD, and parses the ImageJ description.
    ///
    /// Reads only headers and tag arrays (bounded by the decoder's limits and the file
    /// length); allocates no plane.
    pub fn open(path: &Path) -> Result<StackReader> {
        let io = |e| CoreError::Io {
            path: path.to_path_buf(),
            source: e,
        };
        let mut f = File::open(path).map_err(io)?;
        let len = f.metadata().map_err(io)?.len();
        let ctx = Ctx { path, len };
        let head = read_head(&mut f, &ctx)?;
        if head.first_ifd == 0 {
            // A header whose first-IFD offset is 0: a stack being written with no page yet.
            return Err(ctx.err(TiffError::Decode {
                page: 0,
                reason: "the file holds no image (a header only: no page written yet)".into(),
            }));
        }
        let mut seen = HashSet::from([head.first_ifd]);
        let mut next = check_ifd(&mut f, &ctx, &head, 0, head.first_ifd)?;
        if seen.contains(&next) {
            return Err(ctx.err(TiffError::IfdLoop {
                page: 0,
                offset: next,
            }));
        }
        f.seek(SeekFrom::Start(0)).map_err(io)?;
        let mut dec =
            Decoder::new(BufReader::with_capacity(1 << 16, f)).map_err(|e| ctx.map(0, e))?;
        let mut limits = Limits::default();
        limits.ifd_value_size = MAX_TAG_BYTES;
        dec = dec.with_limits(limits);

        let mut description = None;
        let mut facts: Vec<PageFacts> = Vec::new();
        let mut index = 0usize;
        loop {
            let subfile = tag_u64(&mut dec, Tag::NewSubfileType)
                .map_err(|e| ctx.map(index, e))?
                .unwrap_or(0);
            if index == 0 {
                description = first_description(&mut dec, path);
            }
            // Reduced-resolution images (thumbnails, pyramids) are not part of the stack.
            if index == 0 || subfile & 1 == 0 {
                let p = check_page(&mut dec, &ctx, index, index)?;
                if let Some(p0) = facts.first() {
                    if (p.width, p.height, p.sample) != (p0.width, p0.height, p0.sample) {
                        return Err(ctx.err(TiffError::PageMismatch {
                            page: index,
                            expected: signature(p0),
                            got: signature(&p),
                        }));
                    }
                }
                facts.push(p);
            }
            if next == 0 {
                break;
            }
            index += 1;
            let here = next;
            next = check_ifd(dec.inner(), &ctx, &head, index, here)?;
            seen.insert(here);
            if seen.contains(&next) {
                return Err(ctx.err(TiffError::IfdLoop {
                    page: index,
                    offset: next,
                }));
            }
            dec.next_image().map_err(|e| ctx.map(index, e))?;
        }
        Self::assemble(path.to_path_buf(), dec, &ctx, head, facts, description)
    }

    /// Turns the checked pages and the ImageJ description into the header and plane map.
    fn assemble(
        path: PathBuf,
        dec: Decoder<BufReader<File>>,
        ctx: &Ctx,
        head: Head,
        facts: Vec<PageFacts>,
        description: Option<String>,
    ) -> Result<StackReader> {
        let p0 = &facts[0];
        let len = ctx.len;
        let ij = description.as_deref().and_then(ImageJMeta::parse);
        let plane_bytes = p0.bytes;
        let mut planes: Vec<PlaneLoc> = (0..facts.len()).map(PlaneLoc::Page).collect();
        let mut imagej_contiguous = false;

        // ImageJ files past 4 GiB hold one IFD and `images` planes back to back after it.
        if let Some(images) = ij.as_ref().and_then(|m| m.images) {
            let n_pages = facts.len() as u64;
            if images > n_pages {
                if !p0.contiguous {
                    return Err(ctx.err(TiffError::ImageJ(format!(
                        "images={images} but only {n_pages} IFDs, and the first page's data is not contiguous uncompressed strips"
                    ))));
                }
                let start = p0.page.offsets[0];
                let total = images as u128 * plane_bytes;
                if start as u128 + total > len as u128 {
                    return Err(ctx.err(TiffError::TooLarge {
                        what: format!(
                            "ImageJ images={images} stored contiguously from offset {start}"
                        ),
                        pixels: images as u128 * (p0.width * p0.height) as u128,
                        bytes: total,
                        file_len: len,
                    }));
                }
                // `total <= len` fits u64 and a Vec of `images` entries is bounded by it.
                planes = (0..images)
                    .map(|i| PlaneLoc::Contiguous(start + (i as u128 * plane_bytes) as u64))
                    .collect();
                imagej_contiguous = true;
            }
        }
        let n_planes = planes.len() as u64;
        let ratio = facts
            .iter()
            .map(|f| f.page.compression.max_ratio())
            .max()
            .unwrap_or(1);
        let total_bytes = n_planes as u128 * plane_bytes;
        if total_bytes > len as u128 * ratio {
            return Err(ctx.err(TiffError::TooLarge {
                what: format!("{n_planes} pages of {}", signature(p0)),
                pixels: n_planes as u128 * (p0.width * p0.height) as u128,
                bytes: total_bytes,
                file_len: len,
            }));
        }

        let (nc, nz, nt) = imagej_counts(ctx, ij.as_ref(), n_planes)?;
        let voxel_um = voxel_size(ij.as_ref(), p0, &path);
        let header = StackHeader {
            shape: [(nz * nt) as usize, p0.height, p0.width],
            channels: nc as usize,
            slices: nz as usize,
            frames: nt as usize,
            sample: p0.sample,
            voxel_um,
            compression: p0.page.compression,
            bigtiff: head.big,
            imagej_contiguous,
            description,
            imagej: ij,
            file_bytes: len,
        };
        Ok(StackReader {
            path,
            dec,
            le: head.le,
            header,
            pages: facts.into_iter().map(|f| f.page).collect(),
            planes,
            loaded_ifd: usize::MAX,
            buf: Vec::new(),
        })
    }

    /// The header: shape, sample type, voxel size, ImageJ metadata.
    pub fn header(&self) -> &StackHeader {
        &self.header
    }

    /// The file this reader reads.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn ctx(&self) -> Ctx<'_> {
        Ctx {
            path: &self.path,
            len: self.header.file_bytes,
        }
    }

    /// Reads plane `z` of channel 0 as `f32` (allocates `ny × nx` values).
    pub fn read_plane_f32(&mut self, z: usize) -> Result<Vec<f32>> {
        self.read_plane(0, z)
    }

    /// Reads plane `z` of channel 0 as `u16`: 8- and 16-bit unsigned files only (a
    /// [`TiffError::SampleType`] otherwise). Allocates `ny × nx` values.
    pub fn read_plane_u16(&mut self, z: usize) -> Result<Vec<u16>> {
        self.read_plane(0, z)
    }

    /// Reads rows `rows` (y) × columns `cols` (x) of plane `z` of channel 0 as `f32`,
    /// row-major; allocates `rows.len() × cols.len()` values.
    pub fn read_region_f32(
        &mut self,
        z: usize,
        rows: Range<usize>,
        cols: Range<usize>,
    ) -> Result<Vec<f32>> {
        self.read_region(0, z, rows, cols)
    }

    /// Like [`read_region_f32`](Self::read_region_f32), as `u16` (8/16-bit unsigned files).
    pub fn read_region_u16(
        &mut self,
        z: usize,
        rows: Range<usize>,
        cols: Range<usize>,
    ) -> Result<Vec<u16>> {
        self.read_region(0, z, rows, cols)
    }

    /// Reads plane `z` of `channel` in type `T` (allocates one plane).
    pub fn read_plane<T: PlaneSample>(&mut self, channel: usize, z: usize) -> Result<Vec<T>> {
        let [_, ny, nx] = self.header.shape;
        self.read_region(channel, z, 0..ny, 0..nx)
    }

    /// Reads a region of plane `z` of `channel` in type `T` (allocates the region).
    pub fn read_region<T: PlaneSample>(
        &mut self,
        channel: usize,
        z: usize,
        rows: Range<usize>,
        cols: Range<usize>,
    ) -> Result<Vec<T>> {
        self.check_region::<T>(channel, z, &rows, &cols)?;
        let mut out = vec![T::default(); rows.len() * cols.len()];
        self.read_region_into(channel, z, rows, cols, &mut out)?;
        Ok(out)
    }

    fn check_region<T: PlaneSample>(
        &self,
        channel: usize,
        z: usize,
        rows: &Range<usize>,
        cols: &Range<usize>,
    ) -> Result<()> {
        let h = &self.header;
        if !T::accepts(h.sample) {
            return Err(self.ctx().err(TiffError::SampleType {
                file: h.sample,
                requested: T::NAME,
            }));
        }
        let [nz, ny, nx] = h.shape;
        if channel >= h.channels {
            return Err(CoreError::invalid(
                "channel",
                channel,
                format!("the file has {} channel(s)", h.channels),
            ));
        }
        if z >= nz {
            return Err(CoreError::invalid(
                "z",
                z,
                format!("the stack has {nz} planes"),
            ));
        }
        for (name, r, n) in [("rows", rows, ny), ("cols", cols, nx)] {
            if r.start > r.end || r.end > n {
                return Err(CoreError::invalid(
                    name,
                    format!("{r:?}"),
                    format!("must be an increasing range inside 0..{n}"),
                ));
            }
        }
        Ok(())
    }

    /// Reads a region of plane `z` of `channel` into `out` (row-major, length
    /// `rows.len() × cols.len()`); allocates nothing but the reused chunk buffer.
    pub fn read_region_into<T: PlaneSample>(
        &mut self,
        channel: usize,
        z: usize,
        rows: Range<usize>,
        cols: Range<usize>,
        out: &mut [T],
    ) -> Result<()> {
        self.check_region::<T>(channel, z, &rows, &cols)?;
        let (nr, ncol) = (rows.len(), cols.len());
        if out.len() != nr * ncol {
            return Err(CoreError::invalid(
                "out",
                out.len(),
                format!("the region holds {nr} x {ncol} values"),
            ));
        }
        if nr == 0 || ncol == 0 {
            return Ok(());
        }
        let [_, _, nx] = self.header.shape;
        let sample = self.header.sample;
        let bps = sample.bytes();
        let le = self.le;
        let i = z * self.header.channels + channel;
        let page = match self.planes[i] {
            PlaneLoc::Contiguous(start) => {
                let what = format!("ImageJ contiguous plane {i}");
                return self.raw_rows(start, nx * bps, 0, rows, cols, out, &what);
            }
            PlaneLoc::Page(p) => p,
        };
        let Page {
            chunks,
            compression,
            ifd,
            ..
        } = self.pages[page];
        match (chunks, compression) {
            (Chunks::Strips { rows: rps }, Compression::None) => {
                let first = rows.start / rps;
                let last = (rows.end - 1) / rps;
                for s in first..=last {
                    let y0 = (s * rps).max(rows.start);
                    let y1 = ((s + 1) * rps).min(rows.end);
                    let base = self.pages[page].offsets[s];
                    let o = (y0 - rows.start) * ncol;
                    let what = format!("page {page} strip {s}");
                    self.raw_rows(
                        base,
                        nx * bps,
                        s * rps,
                        y0..y1,
                        cols.clone(),
                        &mut out[o..o + (y1 - y0) * ncol],
                        &what,
                    )?;
                }
                Ok(())
            }
            (Chunks::Tiles { tw, th }, Compression::None) => {
                let across = nx.div_ceil(tw);
                for ty in rows.start / th..=(rows.end - 1) / th {
                    for tx in cols.start / tw..=(cols.end - 1) / tw {
                        let base = self.pages[page].offsets[ty * across + tx];
                        let (y0, y1) = ((ty * th).max(rows.start), ((ty + 1) * th).min(rows.end));
                        let (x0, x1) = ((tx * tw).max(cols.start), ((tx + 1) * tw).min(cols.end));
                        for y in y0..y1 {
                            let off = base + (((y - ty * th) * tw + (x0 - tx * tw)) * bps) as u64;
                            let n = (x1 - x0) * bps;
                            self.buf.resize(n, 0);
                            let ctx = Ctx {
                                path: &self.path,
                                len: self.header.file_bytes,
                            };
                            let what = format!("page {page} tile {}", ty * across + tx);
                            read_at(self.dec.inner().get_mut(), &ctx, off, &mut self.buf, &what)?;
                            let o = (y - rows.start) * ncol + (x0 - cols.start);
                            T::convert(&self.buf, &mut out[o..o + (x1 - x0)], sample, le);
                        }
                    }
                }
                Ok(())
            }
            (chunks, _) => {
                self.load_ifd(ifd, page)?;
                let (cw, ch) = match chunks {
                    Chunks::Strips { rows } => (nx, rows),
                    Chunks::Tiles { tw, th } => (tw, th),
                };
                let across = nx.div_ceil(cw);
                let native = cfg!(target_endian = "little");
                for cy in rows.start / ch..=(rows.end - 1) / ch {
                    for cx in cols.start / cw..=(cols.end - 1) / cw {
                        let chunk = cy * across + cx;
                        let (dw, dh) = self.dec.chunk_data_dimensions(chunk as u32);
                        let (dw, dh) = (dw as usize, dh as usize);
                        self.buf.resize(dw * dh * bps, 0);
                        self.dec
                            .read_chunk_bytes(chunk as u32, &mut self.buf)
                            .map_err(|e| {
                                Ctx {
                                    path: &self.path,
                                    len: self.header.file_bytes,
                                }
                                .map(page, e)
                            })?;
                        let (y0, y1) = ((cy * ch).max(rows.start), (cy * ch + dh).min(rows.end));
                        let (x0, x1) = ((cx * cw).max(cols.start), (cx * cw + dw).min(cols.end));
                        for y in y0..y1 {
                            let s = ((y - cy * ch) * dw + (x0 - cx * cw)) * bps;
                            let o = (y - rows.start) * ncol + (x0 - cols.start);
                            T::convert(
                                &self.buf[s..s + (x1 - x0) * bps],
                                &mut out[o..o + (x1 - x0)],
                                sample,
                                native,
                            );
                        }
                    }
                }
                Ok(())
            }
        }
    }

    /// Reads rows `rows` × `cols` of uncompressed data whose row `first_row` starts at
    /// byte `base` and whose rows are `row_bytes` apart: one positioned read per span of
    /// rows (at most [`SPAN_BYTES`], from the first wanted byte of its first row to the
    /// last of its last), converted row by row into `out`.
    #[allow(clippy::too_many_arguments)]
    fn raw_rows<T: PlaneSample>(
        &mut self,
        base: u64,
        row_bytes: usize,
        first_row: usize,
        rows: Range<usize>,
        cols: Range<usize>,
        out: &mut [T],
        what: &str,
    ) -> Result<()> {
        let sample = self.header.sample;
        let bps = sample.bytes();
        let ncol = cols.len();
        let want = ncol * bps;
        let ctx = Ctx {
            path: &self.path,
            len: self.header.file_bytes,
        };
        // Raw reads go to the file itself (positioned, so the decoder's cursor and buffer
        // are untouched; it seeks before each of its own reads anyway).
        let f: &File = self.dec.inner().get_ref();
        let per_span = (SPAN_BYTES.saturating_sub(want) / row_bytes + 1).min(rows.len());
        let mut y = rows.start;
        while y < rows.end {
            let n = per_span.min(rows.end - y);
            let off = base + ((y - first_row) * row_bytes + cols.start * bps) as u64;
            self.buf.resize((n - 1) * row_bytes + want, 0);
            pread_at(f, &ctx, off, &mut self.buf, what)?;
            let o = (y - rows.start) * ncol;
            for (k, dst) in out[o..o + n * ncol].chunks_exact_mut(ncol).enumerate() {
                T::convert(
                    &self.buf[k * row_bytes..k * row_bytes + want],
                    dst,
                    sample,
                    self.le,
                );
            }
            y += n;
        }
        Ok(())
    }

    /// A second reader of the same file sharing this one's checked layout (no IFD is
    /// walked again): for reading other planes on another thread. Opens the file again.
    pub fn try_clone(&self) -> Result<StackReader> {
        let io = |e| CoreError::Io {
            path: self.path.clone(),
            source: e,
        };
        let f = File::open(&self.path).map_err(io)?;
        let len = f.metadata().map_err(io)?.len();
        if len != self.header.file_bytes {
            return Err(self.ctx().err(TiffError::Decode {
                page: 0,
                reason: format!(
                    "the file changed since it was opened ({} bytes, now {len})",
                    self.header.file_bytes
                ),
            }));
        }
        let mut limits = Limits::default();
        limits.ifd_value_size = MAX_TAG_BYTES;
        let dec = Decoder::new(BufReader::with_capacity(1 << 16, f))
            .map_err(|e| self.ctx().map(0, e))?
            .with_limits(limits);
        Ok(StackReader {
            path: self.path.clone(),
            dec,
            le: self.le,
            header: self.header.clone(),
            pages: self.pages.clone(),
            planes: self.planes.clone(),
            loaded_ifd: usize::MAX,
            buf: Vec::new(),
        })
    }

    /// Points the decoder at IFD `ifd` (for compressed chunks), if it is not there yet.
    fn load_ifd(&mut self, ifd: usize, page: usize) -> Result<()> {
        if self.loaded_ifd != ifd {
            self.loaded_ifd = usize::MAX;
            let r = self.dec.seek_to_image(ifd);
            r.map_err(|e| self.ctx().map(page, e))?;
            self.loaded_ifd = ifd;
        }
        Ok(())
    }

    /// Reads every plane of `channel` as a volume of `T` (allocates the volume).
    pub fn read_volume<T: PlaneSample>(&mut self, channel: usize) -> Result<Volume<T>> {
        let [nz, ny, nx] = self.header.shape;
        let mut data = vec![T::default(); nz * ny * nx];
        for (z, plane) in data.chunks_exact_mut(ny * nx).enumerate() {
            self.read_region_into(channel, z, 0..ny, 0..nx, plane)?;
        }
        let mut v = Volume::from_vec(self.grid()?, data)?;
        self.set_meta(&mut v, channel);
        Ok(v)
    }

    /// Reads every plane of `channel` as `u16` (8/16-bit unsigned files).
    pub fn read_volume_u16(&mut self, channel: usize) -> Result<Volume<u16>> {
        self.read_volume(channel)
    }

    fn grid(&self) -> Result<Grid> {
        Grid::new(self.header.shape, self.header.voxel_um)
    }

    fn set_meta<T: Clone>(&self, v: &mut Volume<T>, channel: usize) {
        let h = &self.header;
        v.set_meta("tiff.sample", h.sample.name());
        if h.channels > 1 {
            v.set_meta("channel", channel.to_string());
        }
        if h.frames > 1 {
            v.set_meta("frames", h.frames.to_string());
            v.set_meta("slices", h.slices.to_string());
        }
        if let Some(m) = &h.imagej {
            if let Some(u) = &m.unit {
                v.set_meta("unit", u.clone());
            }
            for (k, val) in &m.extra {
                v.set_meta(k.clone(), val.clone());
            }
        }
    }

    /// Reads the whole stack as `f32` channels, planes in file order.
    pub(crate) fn read_stack(mut self) -> Result<Stack> {
        let [nz, ny, nx] = self.header.shape;
        let nc = self.header.channels;
        let plane = ny * nx;
        let mut data: Vec<Vec<f32>> = (0..nc).map(|_| vec![0f32; nz * plane]).collect();
        for i in 0..nz * nc {
            let (c, k) = (i % nc, i / nc);
            let dst = &mut data[c][k * plane..(k + 1) * plane];
            self.read_region_into(c, k, 0..ny, 0..nx, dst)?;
        }
        let grid = self.grid()?;
        let mut channels = Vec::with_capacity(nc);
        for (c, d) in data.into_iter().enumerate() {
            let mut v = Volume::from_vec(grid, d)?;
            self.set_meta(&mut v, c);
            channels.push(v);
        }
        tracing::debug!(path = %self.path.display(), planes = nz * nc, channels = nc, "read TIFF");
        Ok(Stack {
            channels,
            sample: self.header.sample,
            description: self.header.description,
            bigtiff: self.header.bigtiff,
        })
    }
}

fn signature(p: &PageFacts) -> String {
    format!("{} x {} {}", p.width, p.height, p.sample)
}

/// The first page's ImageDescription (up to the first NUL); `None` if absent or not
/// readable as text (logged).
fn first_description(dec: &mut Decoder<BufReader<File>>, path: &Path) -> Option<String> {
    use ::tiff::decoder::ifd::Value;
    match dec.find_tag(Tag::ImageDescription) {
        Ok(Some(Value::Ascii(s))) => Some(s.split('\0').next().unwrap_or("").to_string()),
        Ok(Some(v)) => match v.into_u8_vec() {
            Ok(b) => {
                let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
                Some(String::from_utf8_lossy(&b[..end]).into_owned())
            }
            Err(_) => None,
        },
        Ok(None) => None,
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "ImageDescription unreadable: ignored");
            None
        }
    }
}

/// Channels, slices, frames from the ImageJ description (ImageJ order: C fastest, then
/// Z, then T) for `n_planes` planes.
fn imagej_counts(ctx: &Ctx, ij: Option<&ImageJMeta>, n_planes: u64) -> Result<(u64, u64, u64)> {
    let Some(m) = ij else {
        return Ok((1, n_planes, 1));
    };
    let c = m.channels.unwrap_or(1);
    let z = m.slices.unwrap_or(0);
    let t = m.frames.unwrap_or(0);
    if c == 0 || !n_planes.is_multiple_of(c) {
        return Err(ctx.err(TiffError::ImageJ(format!(
            "channels={c} does not divide the {n_planes} pages"
        ))));
    }
    let per = n_planes / c;
    let (z, t) = match (z, t) {
        (0, 0) => (per, 1),
        (z, 0) => (z, per / z.max(1)),
        (0, t) => (per / t.max(1), t),
        (z, t) => (z, t),
    };
    if z.checked_mul(t) != Some(per) || per == 0 {
        return Err(ctx.err(TiffError::ImageJ(format!(
            "channels={c} x slices={z} x frames={t} != {n_planes} pages"
        ))));
    }
    Ok((c, z, t))
}

/// `[dz, dy, dx]` in µm from the ImageJ unit and spacing and the resolution tags.
fn voxel_size(ij: Option<&ImageJMeta>, p0: &PageFacts, path: &Path) -> [f64; 3] {
    let unit_scale = match ij {
        Some(m) if m.unit.is_none() => {
            // tifffile writes no unit unless asked; qobm's convention is µm.
            tracing::warn!(path = %path.display(), "ImageJ description has no unit: assuming micron");
            Some(1.0)
        }
        // A unit that is not a length (e.g. "pixel"): no calibration at all.
        Some(m) => m.unit_um(),
        // Centimetre; inch (the TIFF default, 72 dpi from most writers) and none: no scale.
        None => (p0.res_unit == 3).then_some(1e4),
    };
    let lateral = |res: Option<f64>| -> f64 {
        match (res, unit_scale) {
            (Some(r), Some(s))
                if r.is_finite() && r > 0.0 && (s / r).is_finite() && s / r > 0.0 =>
            {
                s / r
            }
            _ => 1.0,
        }
    };
    let dx = lateral(p0.xres);
    let dy = if p0.yres.is_some() {
        lateral(p0.yres)
    } else {
        dx
    };
    let dz = match (ij.and_then(|m| m.spacing), unit_scale) {
        (Some(sp), Some(s))
            if sp.is_finite() && sp > 0.0 && sp * s > 0.0 && (sp * s).is_finite() =>
        {
            sp * s
        }
        _ => 1.0,
    };
    [dz, dy, dx]
}
