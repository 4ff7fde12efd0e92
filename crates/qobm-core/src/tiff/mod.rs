//! Fiji-compatible TIFF stacks on the [`tiff`](https://docs.rs/tiff) crate, with qobm's
//! ImageJ hyperstack layer and plane / region reads.
//!
//! * [`StackReader`] opens a file once: every IFD is walked and checked, the header
//!   ([`StackHeader`]: shape, sample type, voxel size in µm, ImageJ metadata) is known
//!   without decoding any pixel. It then gives one plane, or a rectangle of rows and
//!   columns of one plane, decoding only the strips or tiles that the rectangle touches
//!   (uncompressed data: only the byte ranges it needs), as `f32` or — for 8/16-bit files —
//!   as `u16`.
//! * [`read`] / [`read_volume`] read a whole stack as `f32` volumes. Accepted: little- and
//!   big-endian, classic TIFF and BigTIFF, strips and tiles, uncompressed, LZW, Deflate
//!   (Adobe and old-style) and PackBits (with the horizontal predictor where the crate
//!   supports it), 8/16/32-bit unsigned and signed integers and 32/64-bit floats, one
//!   sample per pixel, multi-page stacks and ImageJ hyperstacks (channels split into
//!   [`Stack::channels`], slices along z). ImageJ's layout for files past 4 GiB (one IFD,
//!   `images=N` planes stored contiguously after it) is read by qobm itself, as the crate
//!   does not follow it.
//! * Every header value is checked against the file length **before** any allocation
//!   that depends on it (the crate's [`Limits`](::tiff::decoder::Limits) bound tag arrays;
//!   qobm checks strip/tile extents, and for compressed data the largest size the codec
//!   can expand the stored bytes to): a lying, truncated or corrupt file gives a
//!   [`TiffError`] (wrapped in [`CoreError::Tiff`] with the path), never a panic or a huge
//!   allocation.
//! * [`write`] writes 32-bit float or 16-bit stacks with the ImageJ hyperstack
//!   description (`images`, `channels`, `slices`, `unit=micron`, `spacing`, ...) and
//!   X/YResolution = pixels per µm, so Fiji shows the true voxel size; multi-channel
//!   stacks become ImageJ channels (page order C fastest, then Z). The file is handed
//!   over through [`crate::atomic::write_with`], so no reader sees half a file. BigTIFF
//!   is chosen automatically when the file would pass 4 GiB.
//!
//! Voxel sizes: `dx = 1 / XResolution` and `dy = 1 / YResolution` in the ImageJ `unit`
//! (converted to µm), `dz = spacing`; 1.0 µm wherever the file says nothing.
//!
//! ```
//! use qobm_core::{tiff, Grid, Volume};
//! let dir = std::env::temp_dir().join(format!("qobm-tiff-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("v.tif");
//! let g = Grid::new([3, 4, 5], [0.5, 0.1, 0.1]).unwrap();
//! let v = Volume::from_vec(g, (0..60).map(|i| i as f32).collect()).unwrap();
//! tiff::write_f32(&path, &v).unwrap();
//! let back = tiff::read_volume(&path).unwrap();
//! assert_eq!(back.shape(), [3, 4, 5]);
//! assert!((back.grid().voxel_um()[0] - 0.5).abs() < 1e-9);
//! assert_eq!(back.view()[[2, 3, 4]], 59.0);
//!
//! // One plane, or rows 1..3 x columns 2..5 of plane 2, without decoding the rest.
//! let mut r = tiff::StackReader::open(&path).unwrap();
//! assert_eq!(r.header().shape, [3, 4, 5]);
//! assert_eq!(r.read_plane_f32(1).unwrap()[0], 20.0);
//! assert_eq!(r.read_region_f32(2, 1..3, 2..5).unwrap(), [47.0, 48.0, 49.0, 52.0, 53.0, 54.0]);
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use crate::{CoreError, Result, Volume};

mod imagej;
mod read;
mod stream;
mod write;

pub(crate) use imagej::padded_description;
pub(crate) use write::{check_extra, rational, to_io, PageTags};

pub use imagej::ImageJMeta;
pub use read::{Compression, PlaneSample, StackHeader, StackReader};

pub use stream::{StackWriter, StreamKind};

/// The pixel type stored in a TIFF file (what the file held before conversion to `f32`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum SampleType {
    /// Unsigned 8-bit integer.
    U8,
    /// Signed 8-bit integer.
    I8,
    /// Unsigned 16-bit integer.
    U16,
    /// Signed 16-bit integer.
    I16,
    /// Unsigned 32-bit integer (values above 2^24 lose precision in `f32`).
    U32,
    /// Signed 32-bit integer (values beyond ±2^24 lose precision in `f32`).
    I32,
    /// IEEE 32-bit float.
    F32,
    /// IEEE 64-bit float (converted to `f32`).
    F64,
}

impl SampleType {
    /// Bytes per sample.
    pub fn bytes(self) -> usize {
        match self {
            SampleType::U8 | SampleType::I8 => 1,
            SampleType::U16 | SampleType::I16 => 2,
            SampleType::U32 | SampleType::I32 | SampleType::F32 => 4,
            SampleType::F64 => 8,
        }
    }

    /// Short lower-case name, e.g. `"uint16"`, `"float32"` (numpy's spelling).
    pub fn name(self) -> &'static str {
        match self {
            SampleType::U8 => "uint8",
            SampleType::I8 => "int8",
            SampleType::U16 => "uint16",
            SampleType::I16 => "int16",
            SampleType::U32 => "uint32",
            SampleType::I32 => "int32",
            SampleType::F32 => "float32",
            SampleType::F64 => "float64",
        }
    }
}

impl std::fmt::Display for SampleType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A TIFF stack read from disk.
///
/// Each channel is a `[z, y, x]` volume whose grid carries the voxel size in µm. For an
/// ImageJ hyperstack with frames, frames are stacked along z after the slices
/// (`z_index = frame * slices + slice`) and the volume's metadata holds `frames`.
#[derive(Debug, Clone)]
pub struct Stack {
    /// One volume per ImageJ channel (one for plain stacks).
    pub channels: Vec<Volume<f32>>,
    /// The pixel type stored in the file.
    pub sample: SampleType,
    /// The ImageDescription of the first page, if any (the ImageJ text for ImageJ files).
    pub description: Option<String>,
    /// Whether the file is a BigTIFF.
    pub bigtiff: bool,
}

/// Why a TIFF file was rejected. Offsets and lengths are in bytes; `page` counts from 0.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TiffError {
    /// The first bytes are not a TIFF or BigTIFF header.
    #[error("not a TIFF file (header bytes {0:02x?})")]
    NotTiff(Vec<u8>),
    /// The file ends before a structure that must be there.
    #[error("truncated: {what} needs bytes {offset}..{end} but the file has {file_len}")]
    Truncated {
        /// What was being read.
        what: String,
        /// Start of the read.
        offset: u64,
        /// End of the read (exclusive).
        end: u64,
        /// File length.
        file_len: u64,
    },
    /// An offset in the file points past its end.
    #[error(
        "page {page}: {what} at offset {offset} lies past the end of the file ({file_len} bytes)"
    )]
    OffsetPastEnd {
        /// Page (IFD index).
        page: usize,
        /// What the offset points to.
        what: String,
        /// The offset.
        offset: u64,
        /// File length.
        file_len: u64,
    },
    /// ImageWidth or ImageLength is zero.
    #[error("page {page}: zero image dimension (width {width}, height {height})")]
    ZeroDimension {
        /// Page.
        page: usize,
        /// ImageWidth.
        width: u64,
        /// ImageLength.
        height: u64,
    },
    /// The header claims more pixel data than the file can hold.
    #[error("{what}: claims {pixels} pixels = {bytes} bytes of pixel data, more than the whole file ({file_len} bytes)")]
    TooLarge {
        /// Which page(s) or structure.
        what: String,
        /// Claimed pixel count.
        pixels: u128,
        /// Claimed byte count.
        bytes: u128,
        /// File length.
        file_len: u64,
    },
    /// A compression scheme qobm does not read (read: 1 none, 5 LZW, 8 and 32946 Deflate,
    /// 32773 PackBits).
    #[error(
        "page {page}: unsupported compression {compression} (read: none, LZW, Deflate, PackBits)"
    )]
    UnsupportedCompression {
        /// Page.
        page: usize,
        /// The Compression tag value.
        compression: u64,
    },
    /// A SampleFormat / BitsPerSample combination that is not read.
    #[error("page {page}: unsupported sample format {format} with {bits} bits per sample")]
    UnsupportedSampleFormat {
        /// Page.
        page: usize,
        /// SampleFormat (1 uint, 2 int, 3 float, 4 void, ...).
        format: u64,
        /// BitsPerSample.
        bits: u64,
    },
    /// More than one sample per pixel (RGB, extra samples, ...).
    #[error("page {page}: unsupported SamplesPerPixel {spp} (only grayscale, 1 sample per pixel)")]
    UnsupportedSamplesPerPixel {
        /// Page.
        page: usize,
        /// SamplesPerPixel.
        spp: u64,
    },
    /// A photometric interpretation that is not grayscale.
    #[error("page {page}: unsupported PhotometricInterpretation {photometric}")]
    UnsupportedPhotometric {
        /// Page.
        page: usize,
        /// PhotometricInterpretation.
        photometric: u64,
    },
    /// A required tag is missing.
    #[error("page {page}: missing required tag {tag}")]
    MissingTag {
        /// Page.
        page: usize,
        /// Tag name.
        tag: &'static str,
    },
    /// A tag holds a value that makes no sense.
    #[error("page {page}: bad {tag}: {reason}")]
    BadTag {
        /// Page.
        page: usize,
        /// Tag name.
        tag: &'static str,
        /// What is wrong, with the values.
        reason: String,
    },
    /// The pages of a stack differ in size or pixel type.
    #[error("page {page} is {got}, page 0 is {expected}: all pages of a stack must agree")]
    PageMismatch {
        /// The first page that differs.
        page: usize,
        /// Page 0's `width x height type`.
        expected: String,
        /// This page's `width x height type`.
        got: String,
    },
    /// The IFD chain revisits an IFD.
    #[error("IFD chain loops: page {page} points back to the IFD at offset {offset}")]
    IfdLoop {
        /// The page whose next-IFD pointer loops.
        page: usize,
        /// The offset visited twice.
        offset: u64,
    },
    /// The ImageJ description disagrees with the file.
    #[error("ImageJ description: {0}")]
    ImageJ(String),
    /// The `tiff` crate rejected the page (corrupt compressed data, an inconsistent or
    /// unsupported tag combination, a tag array past the decoder's limits, ...).
    #[error("page {page}: {reason}")]
    Decode {
        /// Page (IFD index).
        page: usize,
        /// The decoder's message.
        reason: String,
    },
    /// The samples were requested in a type that cannot hold the file's values exactly
    /// (e.g. `u16` from a float32 file).
    #[error("the file holds {file} samples, which cannot be read as {requested}")]
    SampleType {
        /// The file's sample type.
        file: SampleType,
        /// The requested type (`"uint16"`, ...).
        requested: &'static str,
    },
}

/// Pixel format of a written TIFF.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum PixelFormat {
    /// IEEE 32-bit float (lossless for `f32` volumes).
    #[default]
    F32,
    /// Unsigned 16-bit: values are rounded and clamped to 0..=65535 (NaN → 0); the
    /// number of clamped values is logged.
    U16,
}

/// Options for [`write`].
#[derive(Debug, Clone, Default)]
pub struct WriteOptions {
    /// Pixel format of the file.
    pub format: PixelFormat,
    /// `Some(true)` forces BigTIFF, `Some(false)` forbids it (error past 4 GiB),
    /// `None` picks BigTIFF only when the file would pass 4 GiB.
    pub bigtiff: Option<bool>,
    /// Extra `key=value` lines appended to the ImageJ description (keys must not contain
    /// `=` or line breaks, and must not be one of the keys qobm writes itself).
    pub extra: BTreeMap<String, String>,
}

/// Reads a TIFF stack (see the [module docs](self) for what is accepted).
///
/// Allocates the decoded `f32` channels only after every header value is validated.
pub fn read(path: &Path) -> Result<Stack> {
    StackReader::open(path)?.read_stack()
}

/// Reads a single-channel stack as one volume; an error if the file has several channels.
pub fn read_volume(path: &Path) -> Result<Volume<f32>> {
    let mut s = read(path)?;
    if s.channels.len() != 1 {
        return Err(CoreError::Tiff {
            path: path.to_path_buf(),
            kind: TiffError::ImageJ(format!(
                "{} channels where one volume was expected (use tiff::read)",
                s.channels.len()
            )),
        });
    }
    Ok(s.channels.remove(0))
}

/// Writes `channels` (all the same shape `[z, y, x]`) as one ImageJ hyperstack.
///
/// Voxel size from the first channel's grid. Writes to a temporary file in the target's
/// directory and renames it into place. Streams plane by plane (allocates one plane).
pub fn write(path: &Path, channels: &[&Volume<f32>], opts: &WriteOptions) -> Result<()> {
    write::write(path, channels, opts)
}

/// Writes one volume as a 32-bit float ImageJ stack (default options).
pub fn write_f32(path: &Path, vol: &Volume<f32>) -> Result<()> {
    write(path, &[vol], &WriteOptions::default())
}

/// The ImageJ description text qobm writes for `channels` channels of `nz` slices with
/// z spacing `dz_um` and display range `min..max` (exposed for tests and tools).
pub fn imagej_description(
    channels: usize,
    nz: usize,
    dz_um: f64,
    min: f64,
    max: f64,
    extra: &BTreeMap<String, String>,
) -> String {
    imagej::description(channels, nz, dz_um, min, max, extra)
}
