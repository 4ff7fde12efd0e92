//! ImageJ hyperstack writer on the `tiff` crate's encoder: native byte order, one strip
//! per page, the pixel data of all pages back to back in ImageJ order (channel fastest,
//! then z) followed by the IFDs, the ImageJ description on the first page, handed over
//! through [`crate::atomic::write_with`].

use std::io::{Seek, Write};
use std::path::Path;

use ::tiff::encoder::{DirectoryEncoder, Rational, TiffEncoder, TiffKind};
use ::tiff::tags::Tag;

use super::imagej::{self, RESERVED};
use super::{PixelFormat, WriteOptions};
use crate::{CoreError, Result, Volume};

/// Classic TIFF limit: every offset must fit in 32 bits.
const CLASSIC_MAX: u64 = u32::MAX as u64;

/// Bytes the encoder writes per page besides pixels (IFD of ~15 entries, out-of-line
/// strip arrays and rationals), rounded up.
const PAGE_OVERHEAD: u64 = 512;

/// Pixels-per-µm as a TIFF RATIONAL, with as many digits as 32 bits allow.
pub(crate) fn rational(ppu: f64) -> (u32, u32) {
    if !(ppu.is_finite() && ppu > 0.0) {
        return (1, 1);
    }
    let mut den: u64 = 1_000_000;
    while den > 1 && ppu * den as f64 > u32::MAX as f64 {
        den /= 10;
    }
    let num = (ppu * den as f64).round().clamp(1.0, u32::MAX as f64) as u32;
    (num, den as u32)
}

pub(crate) fn write(path: &Path, channels: &[&Volume<f32>], opts: &WriteOptions) -> Result<()> {
    let first = channels
        .first()
        .ok_or_else(|| CoreError::invalid("channels", 0, "at least one volume is needed"))?;
    let shape = first.shape();
    for c in channels {
        if c.shape() != shape {
            return Err(CoreError::ShapeMismatch {
                context: "tiff::write channels".into(),
                expected: shape.to_vec(),
                got: c.shape().to_vec(),
            });
        }
    }
    check_extra(&opts.extra)?;
    let [nz, ny, nx] = shape;
    if nx as u64 > u32::MAX as u64 || ny as u64 > u32::MAX as u64 {
        return Err(CoreError::invalid(
            "shape",
            format!("{shape:?}"),
            "TIFF width/height must fit 32 bits",
        ));
    }
    let [dz, dy, dx] = first.grid().voxel_um();
    let nc = channels.len();
    let bps = match opts.format {
        PixelFormat::F32 => 4u64,
        PixelFormat::U16 => 2u64,
    };

    // Display range written like ImageJ's min/max (of the values as stored).
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut clamped = 0u64;
    for c in channels {
        for &v in c.view().iter() {
            let s = match opts.format {
                PixelFormat::F32 => v as f64,
                PixelFormat::U16 => {
                    let q = to_u16(v);
                    if v.is_nan() || (q as f32 - v).abs() > 0.5 {
                        clamped += 1;
                    }
                    q as f64
                }
            };
            if s.is_finite() {
                lo = lo.min(s);
                hi = hi.max(s);
            }
        }
    }
    if !lo.is_finite() {
        (lo, hi) = (0.0, 0.0);
    }
    if clamped > 0 {
        tracing::warn!(path = %path.display(), clamped, "values outside 0..=65535 (or NaN) clamped when writing uint16");
    }
    let desc = imagej::description(nc, nz, dz, lo, hi, &opts.extra);

    let pages = (nc * nz) as u64;
    let page_bytes = nx as u64 * ny as u64 * bps;
    let classic_end = file_end(desc.len() as u64, pages, page_bytes).ok_or_else(|| {
        CoreError::invalid("shape", format!("{shape:?}"), "file size overflows 64 bits")
    })?;
    let big = match opts.bigtiff {
        Some(b) => b,
        None => classic_end > CLASSIC_MAX,
    };
    if !big && classic_end > CLASSIC_MAX {
        return Err(CoreError::invalid(
            "bigtiff",
            "false",
            format!("the file needs {classic_end} bytes, past the 4 GiB classic TIFF limit"),
        ));
    }
    let page = Pages {
        channels,
        format: opts.format,
        desc: &desc,
        xres: rational(1.0 / dx),
        yres: rational(1.0 / dy),
    };
    crate::atomic::write_with(path, |w| {
        if big {
            page.write(TiffEncoder::new_big(w).map_err(to_io)?)
        } else {
            page.write(TiffEncoder::new(w).map_err(to_io)?)
        }
    })?;
    tracing::debug!(path = %path.display(), pages, bigtiff = big, "wrote TIFF");
    Ok(())
}

/// Checks the extra ImageJ `key=value` pairs a caller adds to the description.
pub(crate) fn check_extra(extra: &std::collections::BTreeMap<String, String>) -> Result<()> {
    for (k, v) in extra {
        if k.is_empty()
            || k.contains(['=', '\n', '\r'])
            || v.contains(['\n', '\r'])
            || RESERVED.contains(&k.as_str())
        {
            return Err(CoreError::invalid(
                "extra",
                format!("{k}={v}"),
                "keys must be non-empty, without '=' or line breaks, and not one of the ImageJ keys qobm writes",
            ));
        }
    }
    Ok(())
}

/// What every page needs: the volumes, the stored type, the description, X/YResolution.
struct Pages<'a> {
    channels: &'a [&'a Volume<f32>],
    format: PixelFormat,
    desc: &'a str,
    xres: (u32, u32),
    yres: (u32, u32),
}

impl Pages<'_> {
    /// Writes all pixel data first, back to back in ImageJ order (for z, for c; one plane
    /// in memory at a time), then one IFD per page — ImageJ's own layout, which ImageJ
    /// readers such as tifffile expect of a hyperstack.
    fn write<W: Write + Seek, K: TiffKind>(
        &self,
        mut enc: TiffEncoder<W, K>,
    ) -> std::io::Result<()> {
        let [nz, ..] = self.channels[0].shape();
        let mut offsets = Vec::with_capacity(nz * self.channels.len());
        let mut dir = enc.image_directory().map_err(to_io)?;
        let mut f32s: Vec<f32> = Vec::new();
        let mut u16s: Vec<u16> = Vec::new();
        for z in 0..nz {
            for vol in self.channels {
                let v = vol.view();
                let plane = v.index_axis(ndarray::Axis(0), z);
                let off = match self.format {
                    PixelFormat::F32 => {
                        f32s.clear();
                        f32s.extend(plane.iter().copied());
                        dir.write_data(&f32s[..])
                    }
                    PixelFormat::U16 => {
                        u16s.clear();
                        u16s.extend(plane.iter().map(|&x| to_u16(x)));
                        dir.write_data(&u16s[..])
                    }
                };
                offsets.push(off.map_err(to_io)?);
            }
        }
        self.tags(&mut dir, offsets[0], true).map_err(to_io)?;
        dir.finish().map_err(to_io)?;
        for &off in &offsets[1..] {
            let mut dir = enc.image_directory().map_err(to_io)?;
            self.tags(&mut dir, off, false).map_err(to_io)?;
            dir.finish().map_err(to_io)?;
        }
        Ok(())
    }

    fn tags<W: Write + Seek, K: TiffKind>(
        &self,
        dir: &mut DirectoryEncoder<'_, W, K>,
        strip: u64,
        first: bool,
    ) -> ::tiff::TiffResult<()> {
        let [_, ny, nx] = self.channels[0].shape();
        let page = PageTags {
            shape: [ny, nx],
            format: self.format,
            xres: self.xres,
            yres: self.yres,
        };
        page.write(dir, strip, first.then_some(self.desc))
    }
}

/// The tags of one uncompressed single-strip page.
pub(crate) struct PageTags {
    /// `[height, width]` in pixels.
    pub shape: [usize; 2],
    /// Stored pixel type.
    pub format: PixelFormat,
    /// XResolution in pixels per µm (see [`rational`]).
    pub xres: (u32, u32),
    /// YResolution in pixels per µm.
    pub yres: (u32, u32),
}

impl PageTags {
    /// Bytes of one page's pixel data.
    pub fn page_bytes(&self) -> u64 {
        let bps = match self.format {
            PixelFormat::F32 => 4,
            PixelFormat::U16 => 2,
        };
        self.shape[0] as u64 * self.shape[1] as u64 * bps
    }

    /// Writes the tags of one page whose strip starts at byte `strip`: resolution in pixels
    /// per µm with ResolutionUnit 1 (none: the unit is ImageJ's `unit=micron`, as ImageJ
    /// writes), the description when given (the first page).
    pub fn write<W: Write + Seek, K: TiffKind>(
        &self,
        dir: &mut DirectoryEncoder<'_, W, K>,
        strip: u64,
        desc: Option<&str>,
    ) -> ::tiff::TiffResult<()> {
        let [ny, nx] = self.shape;
        let (bits, format) = match self.format {
            PixelFormat::F32 => (32u16, 3u16),
            PixelFormat::U16 => (16, 1),
        };
        dir.write_tag(Tag::ImageWidth, nx as u32)?;
        dir.write_tag(Tag::ImageLength, ny as u32)?;
        dir.write_tag(Tag::BitsPerSample, bits)?;
        dir.write_tag(Tag::Compression, 1u16)?;
        dir.write_tag(Tag::PhotometricInterpretation, 1u16)?;
        if let Some(desc) = desc {
            dir.write_tag(Tag::ImageDescription, desc)?;
        }
        dir.write_tag(Tag::StripOffsets, K::convert_offset(strip)?)?;
        dir.write_tag(Tag::SamplesPerPixel, 1u16)?;
        dir.write_tag(Tag::RowsPerStrip, ny as u32)?;
        dir.write_tag(Tag::StripByteCounts, K::convert_offset(self.page_bytes())?)?;
        let rational = |(n, d): (u32, u32)| Rational { n, d };
        dir.write_tag(Tag::XResolution, rational(self.xres))?;
        dir.write_tag(Tag::YResolution, rational(self.yres))?;
        dir.write_tag(Tag::ResolutionUnit, 1u16)?;
        dir.write_tag(Tag::SampleFormat, format)
    }
}

/// The encoder's errors as I/O errors (the atomic writer's currency).
pub(crate) fn to_io(e: ::tiff::TiffError) -> std::io::Error {
    match e {
        ::tiff::TiffError::IoError(e) => e,
        other => std::io::Error::other(other.to_string()),
    }
}

/// Upper bound of the classic-TIFF file size for `pages` pages of `page_bytes` each and
/// a description of `desc_len` bytes.
fn file_end(desc_len: u64, pages: u64, page_bytes: u64) -> Option<u64> {
    pages
        .checked_mul(page_bytes.checked_add(PAGE_OVERHEAD)?)?
        .checked_add(16 + desc_len + 1)
}

/// Rounds and clamps to 0..=65535; NaN becomes 0.
fn to_u16(v: f32) -> u16 {
    if v.is_nan() {
        0
    } else {
        v.round().clamp(0.0, 65535.0) as u16
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bigtiff_threshold_is_the_4_gib_offset_limit() {
        // 1000 float32 pages of 1024 x 1024 (4.19e9 bytes) still fit a classic TIFF ...
        let end = file_end(200, 1000, 4 << 20).unwrap();
        assert!(end <= CLASSIC_MAX && end > 1000 * (4 << 20));
        // ... 1024 such pages (4 GiB of pixels) do not.
        assert!(file_end(200, 1024, 4 << 20).unwrap() > CLASSIC_MAX);
        assert_eq!(file_end(1, u64::MAX / 2, 4), None);
    }

    #[test]
    fn rationals_keep_precision() {
        let (n, d) = rational(1.0 / 0.108);
        assert!((d as f64 / n as f64 - 0.108).abs() < 1e-7);
        let (n, d) = rational(1e7); // 0.1 nm pixels: denominator shrinks to fit 32 bits
        assert!(((n as f64 / d as f64) - 1e7).abs() < 1.0);
    }
}
