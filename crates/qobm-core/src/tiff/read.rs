//! TIFF 6.0 / BigTIFF reader. Every count and offset is checked against the file length
//! before it is used to size an allocation or a read.

use std::collections::{BTreeMap, HashSet};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::imagej::ImageJMeta;
use super::{SampleType, Stack, TiffError};
use crate::{CoreError, Grid, Result, Volume};

// Tags (TIFF 6.0 section 8 and appendix A; SampleFormat from section 19).
const NEW_SUBFILE_TYPE: u16 = 254;
const IMAGE_WIDTH: u16 = 256;
const IMAGE_LENGTH: u16 = 257;
const BITS_PER_SAMPLE: u16 = 258;
const COMPRESSION: u16 = 259;
const PHOTOMETRIC: u16 = 262;
const IMAGE_DESCRIPTION: u16 = 270;
const STRIP_OFFSETS: u16 = 273;
const SAMPLES_PER_PIXEL: u16 = 277;
const ROWS_PER_STRIP: u16 = 278;
const STRIP_BYTE_COUNTS: u16 = 279;
const X_RESOLUTION: u16 = 282;
const Y_RESOLUTION: u16 = 283;
const PLANAR_CONFIG: u16 = 284;
const RESOLUTION_UNIT: u16 = 296;
const PREDICTOR: u16 = 317;
const TILE_WIDTH: u16 = 322;
const TILE_LENGTH: u16 = 323;
const TILE_OFFSETS: u16 = 324;
const TILE_BYTE_COUNTS: u16 = 325;
const SAMPLE_FORMAT: u16 = 339;

/// At most this many entries in one IFD (real files have < 100).
const MAX_IFD_ENTRIES: u64 = 4096;

/// The file, its length, byte order and flavour.
struct Src {
    f: File,
    len: u64,
    path: PathBuf,
    le: bool,
    big: bool,
}

/// One IFD entry: the value bytes are inline (`inline`) or at `offset`.
#[derive(Clone, Copy)]
struct Entry {
    typ: u16,
    count: u64,
    field: [u8; 8],
}

/// Byte size of a TIFF field type, `None` for unknown types (ignored per TIFF 6.0).
fn type_size(typ: u16) -> Option<u64> {
    match typ {
        1 | 2 | 6 | 7 => Some(1),
        3 | 8 => Some(2),
        4 | 9 | 11 | 13 => Some(4),
        5 | 10 | 12 | 16 | 17 | 18 => Some(8),
        _ => None,
    }
}

/// How a page's pixels are laid out in the file.
#[derive(Debug, Clone)]
enum Layout {
    Strips {
        rows_per_strip: u64,
        offsets: Vec<u64>,
    },
    Tiles {
        tw: u64,
        th: u64,
        offsets: Vec<u64>,
    },
}

#[derive(Debug, Clone)]
struct Page {
    width: u64,
    height: u64,
    sample: SampleType,
    layout: Layout,
    xres: Option<f64>,
    yres: Option<f64>,
    res_unit: u64,
}

impl Page {
    fn bytes(&self) -> u128 {
        self.width as u128 * self.height as u128 * self.sample.bytes() as u128
    }
    fn signature(&self) -> String {
        format!("{} x {} {}", self.width, self.height, self.sample)
    }
}

impl Src {
    fn err(&self, kind: TiffError) -> CoreError {
        CoreError::Tiff {
            path: self.path.clone(),
            kind,
        }
    }

    fn io(&self, e: std::io::Error) -> CoreError {
        CoreError::Io {
            path: self.path.clone(),
            source: e,
        }
    }

    /// Reads `buf.len()` bytes at `off`, after checking they lie inside the file.
    fn read_into(&mut self, off: u64, buf: &mut [u8], what: &str) -> Result<()> {
        let end = off.checked_add(buf.len() as u64);
        match end {
            Some(end) if end <= self.len => {}
            _ => {
                return Err(self.err(TiffError::Truncated {
                    what: what.to_string(),
                    offset: off,
                    end: end.unwrap_or(u64::MAX),
                    file_len: self.len,
                }))
            }
        }
        self.f.seek(SeekFrom::Start(off)).map_err(|e| self.io(e))?;
        self.f.read_exact(buf).map_err(|e| self.io(e))
    }

    /// Reads `n` bytes at `off` into a new buffer; `n` is checked against the file first.
    fn read_vec(&mut self, off: u64, n: u64, what: &str) -> Result<Vec<u8>> {
        if !matches!(off.checked_add(n), Some(end) if end <= self.len) {
            return Err(self.err(TiffError::Truncated {
                what: what.to_string(),
                offset: off,
                end: off.saturating_add(n),
                file_len: self.len,
            }));
        }
        let mut v = vec![0u8; n as usize];
        self.read_into(off, &mut v, what)?;
        Ok(v)
    }

    fn u16(&self, b: &[u8]) -> u16 {
        let a = [b[0], b[1]];
        if self.le {
            u16::from_le_bytes(a)
        } else {
            u16::from_be_bytes(a)
        }
    }
    fn u32(&self, b: &[u8]) -> u32 {
        let a = [b[0], b[1], b[2], b[3]];
        if self.le {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        }
    }
    fn u64(&self, b: &[u8]) -> u64 {
        let mut a = [0u8; 8];
        a.copy_from_slice(&b[..8]);
        if self.le {
            u64::from_le_bytes(a)
        } else {
            u64::from_be_bytes(a)
        }
    }
    /// Offset word (4 bytes classic, 8 BigTIFF).
    fn off(&self, b: &[u8]) -> u64 {
        if self.big {
            self.u64(b)
        } else {
            self.u32(b) as u64
        }
    }

    /// Raw value bytes of an entry, at most `max_count` values (checked before reading).
    fn entry_bytes(
        &mut self,
        page: usize,
        tag: &'static str,
        e: &Entry,
        max_count: u64,
    ) -> Result<Vec<u8>> {
        let size = type_size(e.typ).unwrap_or(1);
        if e.count > max_count {
            return Err(self.err(TiffError::BadTag {
                page,
                tag,
                reason: format!("{} values, at most {max_count} expected", e.count),
            }));
        }
        let n = e.count * size; // no overflow: count <= max_count <= file length
        let inline = if self.big { 8 } else { 4 };
        if n <= inline {
            Ok(e.field[..n as usize].to_vec())
        } else {
            let off = self.off(&e.field);
            if off >= self.len {
                return Err(self.err(TiffError::OffsetPastEnd {
                    page,
                    what: format!("{tag} values"),
                    offset: off,
                    file_len: self.len,
                }));
            }
            self.read_vec(off, n, tag)
        }
    }

    /// Unsigned integer values of an entry (BYTE, SHORT, LONG, LONG8, IFD types).
    fn uints(
        &mut self,
        page: usize,
        tag: &'static str,
        e: &Entry,
        max_count: u64,
    ) -> Result<Vec<u64>> {
        let b = self.entry_bytes(page, tag, e, max_count)?;
        let v: Vec<u64> = match e.typ {
            1 => b.iter().map(|&x| x as u64).collect(),
            3 => b.chunks_exact(2).map(|c| self.u16(c) as u64).collect(),
            4 | 13 => b.chunks_exact(4).map(|c| self.u32(c) as u64).collect(),
            16 | 18 => b.chunks_exact(8).map(|c| self.u64(c)).collect(),
            t => {
                return Err(self.err(TiffError::BadTag {
                    page,
                    tag,
                    reason: format!("field type {t} where an unsigned integer is required"),
                }))
            }
        };
        Ok(v)
    }

    fn uint1(&mut self, page: usize, tag: &'static str, e: &Entry) -> Result<u64> {
        let v = self.uints(page, tag, e, self.len.max(1))?;
        v.first().copied().ok_or_else(|| {
            self.err(TiffError::BadTag {
                page,
                tag,
                reason: "no value (count 0)".into(),
            })
        })
    }

    fn rational(&mut self, page: usize, tag: &'static str, e: &Entry) -> Result<Option<f64>> {
        if e.typ != 5 && e.typ != 10 && e.typ != 11 && e.typ != 12 {
            return Ok(None);
        }
        let b = self.entry_bytes(page, tag, e, 1)?;
        Ok(match e.typ {
            5 if b.len() == 8 => {
                let (n, d) = (self.u32(&b[..4]) as f64, self.u32(&b[4..]) as f64);
                (d != 0.0).then_some(n / d)
            }
            10 if b.len() == 8 => {
                let (n, d) = (
                    self.u32(&b[..4]) as i32 as f64,
                    self.u32(&b[4..]) as i32 as f64,
                );
                (d != 0.0).then_some(n / d)
            }
            11 if b.len() == 4 => Some(f32::from_bits(self.u32(&b)) as f64),
            12 if b.len() == 8 => Some(f64::from_bits(self.u64(&b))),
            _ => None,
        })
    }
}

/// Reads the IFD at `off`: its entries (by tag) and the next-IFD offset.
fn read_ifd(src: &mut Src, page: usize, off: u64) -> Result<(BTreeMap<u16, Entry>, u64)> {
    let (cnt_size, ent_size, next_size) = if src.big {
        (8u64, 20u64, 8u64)
    } else {
        (2, 12, 4)
    };
    let what = format!("IFD {page}");
    let head = src.read_vec(off, cnt_size, &what)?;
    let n = if src.big {
        src.u64(&head)
    } else {
        src.u16(&head) as u64
    };
    if n == 0 || n > MAX_IFD_ENTRIES {
        return Err(src.err(TiffError::BadTag {
            page,
            tag: "IFD entry count",
            reason: format!("{n} entries at offset {off} (1..={MAX_IFD_ENTRIES} accepted)"),
        }));
    }
    let body = src.read_vec(off + cnt_size, n * ent_size + next_size, &what)?;
    let mut map = BTreeMap::new();
    for i in 0..n as usize {
        let b = &body[i * ent_size as usize..(i + 1) * ent_size as usize];
        let tag = src.u16(&b[0..2]);
        let typ = src.u16(&b[2..4]);
        let (count, field) = if src.big {
            let mut f = [0u8; 8];
            f.copy_from_slice(&b[12..20]);
            (src.u64(&b[4..12]), f)
        } else {
            let mut f = [0u8; 8];
            f[..4].copy_from_slice(&b[8..12]);
            (src.u32(&b[4..8]) as u64, f)
        };
        let Some(size) = type_size(typ) else {
            continue; // unknown field type: ignored (TIFF 6.0, section 2)
        };
        if !matches!(count.checked_mul(size), Some(n) if n <= src.len) {
            // Cannot be stored in this file; fatal only if the tag is one we use.
            if matches!(
                tag,
                IMAGE_WIDTH
                    | IMAGE_LENGTH
                    | STRIP_OFFSETS
                    | STRIP_BYTE_COUNTS
                    | TILE_OFFSETS
                    | TILE_BYTE_COUNTS
            ) {
                return Err(src.err(TiffError::TooLarge {
                    what: format!("page {page} tag {tag}"),
                    pixels: count as u128,
                    bytes: count as u128 * size as u128,
                    file_len: src.len,
                }));
            }
            continue;
        }
        map.entry(tag).or_insert(Entry { typ, count, field });
    }
    let next = src.off(&body[(n * ent_size) as usize..]);
    Ok((map, next))
}

fn get(m: &BTreeMap<u16, Entry>, tag: u16) -> Option<&Entry> {
    m.get(&tag)
}

/// Validates one IFD and turns it into a [`Page`] (reads only small tag arrays).
fn parse_page(src: &mut Src, page: usize, m: &BTreeMap<u16, Entry>) -> Result<Page> {
    let req = |src: &Src, tag: u16, name: &'static str| {
        get(m, tag)
            .copied()
            .ok_or_else(|| src.err(TiffError::MissingTag { page, tag: name }))
    };
    let we = req(src, IMAGE_WIDTH, "ImageWidth")?;
    let he = req(src, IMAGE_LENGTH, "ImageLength")?;
    let width = src.uint1(page, "ImageWidth", &we)?;
    let height = src.uint1(page, "ImageLength", &he)?;
    if width == 0 || height == 0 {
        return Err(src.err(TiffError::ZeroDimension {
            page,
            width,
            height,
        }));
    }
    let opt = |src: &mut Src, tag: u16, name: &'static str, default: u64| -> Result<u64> {
        match get(m, tag) {
            Some(e) => src.uint1(page, name, e),
            None => Ok(default),
        }
    };
    let spp = opt(src, SAMPLES_PER_PIXEL, "SamplesPerPixel", 1)?;
    if spp != 1 {
        return Err(src.err(TiffError::UnsupportedSamplesPerPixel { page, spp }));
    }
    let bits = opt(src, BITS_PER_SAMPLE, "BitsPerSample", 1)?;
    let format = opt(src, SAMPLE_FORMAT, "SampleFormat", 1)?;
    let sample = match (format, bits) {
        (1, 8) => SampleType::U8,
        (2, 8) => SampleType::I8,
        (1, 16) => SampleType::U16,
        (2, 16) => SampleType::I16,
        (1, 32) => SampleType::U32,
        (2, 32) => SampleType::I32,
        (3, 32) => SampleType::F32,
        (3, 64) => SampleType::F64,
        _ => return Err(src.err(TiffError::UnsupportedSampleFormat { page, format, bits })),
    };
    let compression = opt(src, COMPRESSION, "Compression", 1)?;
    if compression != 1 {
        return Err(src.err(TiffError::UnsupportedCompression { page, compression }));
    }
    let predictor = opt(src, PREDICTOR, "Predictor", 1)?;
    if predictor != 1 {
        return Err(src.err(TiffError::BadTag {
            page,
            tag: "Predictor",
            reason: format!("{predictor} on uncompressed data (only 1 is read)"),
        }));
    }
    // 0 WhiteIsZero, 1 BlackIsZero, 3 palette: one raw value per pixel, read as is.
    let photometric = opt(src, PHOTOMETRIC, "PhotometricInterpretation", 1)?;
    if !matches!(photometric, 0 | 1 | 3) {
        return Err(src.err(TiffError::UnsupportedPhotometric { page, photometric }));
    }
    let _planar = opt(src, PLANAR_CONFIG, "PlanarConfiguration", 1)?; // irrelevant for 1 sample

    // Claimed pixel bytes versus the file, before any array is read or allocated.
    let bps = sample.bytes() as u64;
    let pixels = width as u128 * height as u128;
    let bytes = pixels * bps as u128;
    if bytes > src.len as u128 {
        return Err(src.err(TiffError::TooLarge {
            what: format!("page {page} ({width} x {height} {sample})"),
            pixels,
            bytes,
            file_len: src.len,
        }));
    }

    let layout = if let Some(twe) = get(m, TILE_WIDTH).copied() {
        let tw = src.uint1(page, "TileWidth", &twe)?;
        let the = req(src, TILE_LENGTH, "TileLength")?;
        let th = src.uint1(page, "TileLength", &the)?;
        if tw == 0 || th == 0 {
            return Err(src.err(TiffError::BadTag {
                page,
                tag: "TileWidth/TileLength",
                reason: format!("zero tile size {tw} x {th}"),
            }));
        }
        let tile_bytes = tw as u128 * th as u128 * bps as u128;
        if tile_bytes > src.len as u128 {
            return Err(src.err(TiffError::TooLarge {
                what: format!("page {page} tile {tw} x {th}"),
                pixels: tw as u128 * th as u128,
                bytes: tile_bytes,
                file_len: src.len,
            }));
        }
        let ntiles = width.div_ceil(tw) * height.div_ceil(th); // <= pixels <= file length
        let oe = req(src, TILE_OFFSETS, "TileOffsets")?;
        let offsets = src.uints(page, "TileOffsets", &oe, ntiles)?;
        let counts = match get(m, TILE_BYTE_COUNTS).copied() {
            Some(ce) => Some(src.uints(page, "TileByteCounts", &ce, ntiles)?),
            None => None,
        };
        check_chunks(
            src,
            page,
            "tile",
            &offsets,
            counts.as_deref(),
            ntiles,
            |_| tile_bytes as u64,
        )?;
        Layout::Tiles { tw, th, offsets }
    } else {
        let rps = opt(src, ROWS_PER_STRIP, "RowsPerStrip", height)?.clamp(1, height);
        let nstrips = height.div_ceil(rps);
        let oe = req(src, STRIP_OFFSETS, "StripOffsets")?;
        let offsets = src.uints(page, "StripOffsets", &oe, nstrips)?;
        let counts = match get(m, STRIP_BYTE_COUNTS).copied() {
            Some(ce) => Some(src.uints(page, "StripByteCounts", &ce, nstrips)?),
            None => None,
        };
        let row_bytes = width * bps;
        check_chunks(
            src,
            page,
            "strip",
            &offsets,
            counts.as_deref(),
            nstrips,
            |i| {
                let rows = rps.min(height - i as u64 * rps);
                rows * row_bytes
            },
        )?;
        Layout::Strips {
            rows_per_strip: rps,
            offsets,
        }
    };
    let xres = match get(m, X_RESOLUTION).copied() {
        Some(e) => src.rational(page, "XResolution", &e)?,
        None => None,
    };
    let yres = match get(m, Y_RESOLUTION).copied() {
        Some(e) => src.rational(page, "YResolution", &e)?,
        None => None,
    };
    let res_unit = opt(src, RESOLUTION_UNIT, "ResolutionUnit", 2)?;
    Ok(Page {
        width,
        height,
        sample,
        layout,
        xres,
        yres,
        res_unit,
    })
}

/// Checks strip/tile offsets and byte counts: right number, each chunk inside the file
/// and at least as long as the pixels it must hold.
fn check_chunks(
    src: &Src,
    page: usize,
    kind: &str,
    offsets: &[u64],
    counts: Option<&[u64]>,
    expected: u64,
    needed: impl Fn(usize) -> u64,
) -> Result<()> {
    let tag: &'static str = if kind == "tile" {
        "TileOffsets"
    } else {
        "StripOffsets"
    };
    if offsets.len() as u64 != expected {
        return Err(src.err(TiffError::BadTag {
            page,
            tag,
            reason: format!("{} values, {expected} {kind}s expected", offsets.len()),
        }));
    }
    if let Some(c) = counts {
        if c.len() != offsets.len() {
            return Err(src.err(TiffError::BadTag {
                page,
                tag: if kind == "tile" {
                    "TileByteCounts"
                } else {
                    "StripByteCounts"
                },
                reason: format!("{} values, {expected} expected", c.len()),
            }));
        }
    }
    for (i, &off) in offsets.iter().enumerate() {
        let need = needed(i);
        if let Some(c) = counts {
            if c[i] < need {
                return Err(src.err(TiffError::BadTag {
                    page,
                    tag: if kind == "tile" {
                        "TileByteCounts"
                    } else {
                        "StripByteCounts"
                    },
                    reason: format!("{kind} {i} holds {} bytes, its pixels need {need}", c[i]),
                }));
            }
        }
        if !matches!(off.checked_add(need), Some(end) if end <= src.len) {
            return Err(src.err(TiffError::OffsetPastEnd {
                page,
                what: format!("{kind} {i} ({need} bytes)"),
                offset: off,
                file_len: src.len,
            }));
        }
    }
    Ok(())
}

/// Converts raw samples to `f32` (`dst.len()` samples from `raw`).
fn convert(raw: &[u8], dst: &mut [f32], sample: SampleType, le: bool) {
    macro_rules! conv {
        ($t:ty, $n:expr) => {
            for (d, c) in dst.iter_mut().zip(raw.chunks_exact($n)) {
                let mut a = [0u8; $n];
                a.copy_from_slice(c);
                *d = if le {
                    <$t>::from_le_bytes(a)
                } else {
                    <$t>::from_be_bytes(a)
                } as f32;
            }
        };
    }
    match sample {
        SampleType::U8 => dst.iter_mut().zip(raw).for_each(|(d, &b)| *d = b as f32),
        SampleType::I8 => dst
            .iter_mut()
            .zip(raw)
            .for_each(|(d, &b)| *d = b as i8 as f32),
        SampleType::U16 => conv!(u16, 2),
        SampleType::I16 => conv!(i16, 2),
        SampleType::U32 => conv!(u32, 4),
        SampleType::I32 => conv!(i32, 4),
        SampleType::F32 => conv!(f32, 4),
        SampleType::F64 => conv!(f64, 8),
    }
}

/// Decodes one page into `dst` (`width * height` samples), reusing `buf` as scratch.
fn decode_page(src: &mut Src, p: &Page, dst: &mut [f32], buf: &mut Vec<u8>) -> Result<()> {
    let bps = p.sample.bytes();
    let (w, h) = (p.width as usize, p.height as usize);
    match &p.layout {
        Layout::Strips {
            rows_per_strip,
            offsets,
        } => {
            let rps = *rows_per_strip as usize;
            for (i, &off) in offsets.iter().enumerate() {
                let y0 = i * rps;
                let rows = rps.min(h - y0);
                buf.resize(rows * w * bps, 0);
                src.read_into(off, buf, "strip")?;
                convert(buf, &mut dst[y0 * w..(y0 + rows) * w], p.sample, src.le);
            }
        }
        Layout::Tiles { tw, th, offsets } => {
            let (tw, th) = (*tw as usize, *th as usize);
            let across = w.div_ceil(tw);
            let mut row = vec![0f32; tw];
            for (i, &off) in offsets.iter().enumerate() {
                let (ty, tx) = (i / across, i % across);
                buf.resize(tw * th * bps, 0);
                src.read_into(off, buf, "tile")?;
                let (x0, y0) = (tx * tw, ty * th);
                let cols = tw.min(w - x0);
                for r in 0..th.min(h - y0) {
                    convert(
                        &buf[r * tw * bps..(r + 1) * tw * bps],
                        &mut row,
                        p.sample,
                        src.le,
                    );
                    let d = (y0 + r) * w + x0;
                    dst[d..d + cols].copy_from_slice(&row[..cols]);
                }
            }
        }
    }
    Ok(())
}

/// Whether the page's pixels form one contiguous run starting at its first offset.
fn contiguous_start(p: &Page) -> Option<u64> {
    let Layout::Strips {
        rows_per_strip,
        offsets,
    } = &p.layout
    else {
        return None;
    };
    let strip_bytes = rows_per_strip * p.width * p.sample.bytes() as u64;
    let first = *offsets.first()?;
    let ok = offsets
        .iter()
        .enumerate()
        .all(|(i, &o)| o == first + i as u64 * strip_bytes);
    ok.then_some(first)
}

pub(crate) fn read(path: &Path) -> Result<Stack> {
    let f = File::open(path).map_err(|e| CoreError::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let len = f
        .metadata()
        .map_err(|e| CoreError::Io {
            path: path.to_path_buf(),
            source: e,
        })?
        .len();
    let mut src = Src {
        f,
        len,
        path: path.to_path_buf(),
        le: true,
        big: false,
    };
    let mut hdr = [0u8; 16];
    let n = len.min(16) as usize;
    src.read_into(0, &mut hdr[..n], "header")?;
    src.le = match &hdr[..2.min(n)] {
        b"II" => true,
        b"MM" => false,
        _ => return Err(src.err(TiffError::NotTiff(hdr[..n.min(4)].to_vec()))),
    };
    if n < 8 {
        return Err(src.err(TiffError::Truncated {
            what: "header".into(),
            offset: 0,
            end: 8,
            file_len: len,
        }));
    }
    let magic = src.u16(&hdr[2..4]);
    let first = match magic {
        42 => src.u32(&hdr[4..8]) as u64,
        43 => {
            if n < 16 {
                return Err(src.err(TiffError::Truncated {
                    what: "BigTIFF header".into(),
                    offset: 0,
                    end: 16,
                    file_len: len,
                }));
            }
            let (osize, zero) = (src.u16(&hdr[4..6]), src.u16(&hdr[6..8]));
            if osize != 8 || zero != 0 {
                return Err(src.err(TiffError::NotTiff(hdr[..8].to_vec())));
            }
            src.big = true;
            src.u64(&hdr[8..16])
        }
        _ => return Err(src.err(TiffError::NotTiff(hdr[..4].to_vec()))),
    };

    // Walk the IFD chain, validating each page.
    let mut pages: Vec<Page> = Vec::new();
    let mut description = None;
    let mut seen = HashSet::new();
    let mut off = first;
    let mut index = 0usize;
    while off != 0 {
        if off >= len {
            return Err(src.err(TiffError::OffsetPastEnd {
                page: index,
                what: "IFD".into(),
                offset: off,
                file_len: len,
            }));
        }
        if !seen.insert(off) {
            return Err(src.err(TiffError::IfdLoop {
                page: index.saturating_sub(1),
                offset: off,
            }));
        }
        let (m, next) = read_ifd(&mut src, index, off)?;
        let subfile = match get(&m, NEW_SUBFILE_TYPE).copied() {
            Some(e) => src.uint1(index, "NewSubfileType", &e)?,
            None => 0,
        };
        if index == 0 {
            if let Some(e) = get(&m, IMAGE_DESCRIPTION).copied() {
                let b = src.entry_bytes(0, "ImageDescription", &e, len)?;
                let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
                description = Some(String::from_utf8_lossy(&b[..end]).into_owned());
            }
        }
        // Reduced-resolution images (thumbnails, pyramids) are not part of the stack.
        if index == 0 || subfile & 1 == 0 {
            let p = parse_page(&mut src, index, &m)?;
            if let Some(p0) = pages.first() {
                if (p.width, p.height, p.sample) != (p0.width, p0.height, p0.sample) {
                    return Err(src.err(TiffError::PageMismatch {
                        page: index,
                        expected: p0.signature(),
                        got: p.signature(),
                    }));
                }
            }
            pages.push(p);
        }
        index += 1;
        off = next;
    }
    let Some(p0) = pages.first().cloned() else {
        return Err(src.err(TiffError::BadTag {
            page: 0,
            tag: "first IFD offset",
            reason: "0: the file holds no image".into(),
        }));
    };

    let ij = description.as_deref().and_then(ImageJMeta::parse);

    // ImageJ files past 4 GiB hold one IFD and `images` planes back to back after it.
    let mut contiguous: Option<u64> = None;
    let mut n_planes = pages.len() as u64;
    if let Some(images) = ij.as_ref().and_then(|m| m.images) {
        if images > n_planes {
            let start = contiguous_start(&p0).ok_or_else(|| {
                src.err(TiffError::ImageJ(format!(
                    "images={images} but only {n_planes} IFDs, and the first page's data is not contiguous"
                )))
            })?;
            let total = images as u128 * p0.bytes();
            if start as u128 + total > len as u128 {
                return Err(src.err(TiffError::TooLarge {
                    what: format!("ImageJ images={images} stored contiguously from offset {start}"),
                    pixels: images as u128 * p0.width as u128 * p0.height as u128,
                    bytes: total,
                    file_len: len,
                }));
            }
            contiguous = Some(start);
            n_planes = images;
        }
    }
    let total_bytes = n_planes as u128 * p0.bytes();
    if total_bytes > len as u128 {
        return Err(src.err(TiffError::TooLarge {
            what: format!("{n_planes} pages of {}", p0.signature()),
            pixels: n_planes as u128 * p0.width as u128 * p0.height as u128,
            bytes: total_bytes,
            file_len: len,
        }));
    }

    // Channels / slices / frames (ImageJ order: C fastest, then Z, then T).
    let (nc, nz, nt) = match &ij {
        Some(m) => {
            let c = m.channels.unwrap_or(1);
            let z = m.slices.unwrap_or(0);
            let t = m.frames.unwrap_or(0);
            if n_planes.checked_rem(c) != Some(0) {
                return Err(src.err(TiffError::ImageJ(format!(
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
            if z.checked_mul(t) != Some(per) {
                return Err(src.err(TiffError::ImageJ(format!(
                    "channels={c} x slices={z} x frames={t} != {n_planes} pages"
                ))));
            }
            (c, z, t)
        }
        None => (1, n_planes, 1),
    };

    // Voxel size in µm.
    let unit_scale = match &ij {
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
    let dz = match (ij.as_ref().and_then(|m| m.spacing), unit_scale) {
        (Some(sp), Some(s))
            if sp.is_finite() && sp > 0.0 && sp * s > 0.0 && (sp * s).is_finite() =>
        {
            sp * s
        }
        _ => 1.0,
    };

    // All validated: allocate and decode.
    let (w, h) = (p0.width as usize, p0.height as usize);
    let plane = w * h;
    let per_channel = (nz * nt) as usize;
    let mut data: Vec<Vec<f32>> = (0..nc).map(|_| vec![0f32; per_channel * plane]).collect();
    let mut buf = Vec::new();
    for i in 0..n_planes as usize {
        let (c, k) = (i % nc as usize, i / nc as usize);
        let dst = &mut data[c][k * plane..(k + 1) * plane];
        match contiguous {
            Some(start) => {
                let bytes = plane * p0.sample.bytes();
                buf.resize(bytes, 0);
                src.read_into(
                    start + (i * bytes) as u64,
                    &mut buf,
                    "ImageJ contiguous plane",
                )?;
                convert(&buf, dst, p0.sample, src.le);
            }
            None => match pages.get(i) {
                Some(p) => decode_page(&mut src, p, dst, &mut buf)?,
                None => unreachable_planes(&src, i)?,
            },
        }
    }

    let grid = Grid::new([per_channel, h, w], [dz, dy, dx])?;
    let mut channels = Vec::with_capacity(nc as usize);
    for (c, d) in data.into_iter().enumerate() {
        let mut v = Volume::from_vec(grid, d)?;
        v.set_meta("tiff.sample", p0.sample.name());
        if nc > 1 {
            v.set_meta("channel", c.to_string());
        }
        if nt > 1 {
            v.set_meta("frames", nt.to_string());
            v.set_meta("slices", nz.to_string());
        }
        if let Some(m) = &ij {
            if let Some(u) = &m.unit {
                v.set_meta("unit", u.clone());
            }
            for (k, val) in &m.extra {
                v.set_meta(k.clone(), val.clone());
            }
        }
        channels.push(v);
    }
    tracing::debug!(path = %path.display(), pages = n_planes, channels = nc, "read TIFF");
    Ok(Stack {
        channels,
        sample: p0.sample,
        description,
        bigtiff: src.big,
    })
}

/// Without the contiguous layout there is one page per plane; kept as an error, not a panic.
fn unreachable_planes(src: &Src, i: usize) -> Result<()> {
    Err(src.err(TiffError::ImageJ(format!("plane {i} has no IFD"))))
}
