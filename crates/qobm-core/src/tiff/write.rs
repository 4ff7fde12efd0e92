//! TIFF / BigTIFF writer for ImageJ hyperstacks (little-endian, one strip per page).
//!
//! Layout: header, ImageJ description, resolution rationals, all pixel data back to back
//! (pages in ImageJ order: channel fastest, then z), then one IFD per page.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::imagej::{self, RESERVED};
use super::{PixelFormat, WriteOptions};
use crate::{CoreError, Result, Volume};

/// Classic TIFF limit: every offset must fit in 32 bits.
const CLASSIC_MAX: u64 = u32::MAX as u64;

struct Tag {
    tag: u16,
    typ: u16,
    count: u64,
    /// Inline value (left-justified) or offset.
    value: u64,
}

fn short(tag: u16, v: u16) -> Tag {
    Tag {
        tag,
        typ: 3,
        count: 1,
        value: v as u64,
    }
}
fn long(tag: u16, v: u64) -> Tag {
    Tag {
        tag,
        typ: 4,
        count: 1,
        value: v,
    }
}

/// Pixels-per-µm as a TIFF RATIONAL, with as many digits as 32 bits allow.
fn rational(ppu: f64) -> (u32, u32) {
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
    for (k, v) in &opts.extra {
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
    let (bps, fmt) = match opts.format {
        PixelFormat::F32 => (4u64, 3u16),
        PixelFormat::U16 => (2u64, 1u16),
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
    let mut desc = imagej::description(nc, nz, dz, lo, hi, &opts.extra).into_bytes();
    desc.push(0);

    let pages = (nc * nz) as u64;
    let page_bytes = nx as u64 * ny as u64 * bps;
    let classic_end = file_end(false, desc.len() as u64, pages, page_bytes).ok_or_else(|| {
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
    let (desc_off, rat_off, data_off, ifd_off) = layout(big, desc.len() as u64, pages, page_bytes)
        .ok_or_else(|| CoreError::invalid("shape", format!("{shape:?}"), "file size overflows"))?;

    // Temporary file beside the target, renamed into place at the end.
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out.tif".into());
    let tmp = dir.join(temp_name(&name));
    let io = |e: std::io::Error| CoreError::Io {
        path: tmp.clone(),
        source: e,
    };
    let result = (|| -> Result<()> {
        let f = File::create(&tmp).map_err(io)?;
        let mut w = BufWriter::with_capacity(1 << 22, f);
        let mut pos = 0u64;
        let put = |w: &mut BufWriter<File>, b: &[u8], pos: &mut u64| -> Result<()> {
            w.write_all(b).map_err(io)?;
            *pos += b.len() as u64;
            Ok(())
        };
        // Header (TIFF 6.0 section 2; BigTIFF: magic 43, offset size 8).
        if big {
            put(&mut w, b"II\x2b\x00\x08\x00\x00\x00", &mut pos)?;
            put(&mut w, &ifd_off.to_le_bytes(), &mut pos)?;
        } else {
            put(&mut w, b"II\x2a\x00", &mut pos)?;
            put(&mut w, &(ifd_off as u32).to_le_bytes(), &mut pos)?;
        }
        debug_assert_eq!(pos, desc_off);
        put(&mut w, &desc, &mut pos)?;
        let pad = [0u8; 16];
        put(&mut w, &pad[..(rat_off - pos) as usize], &mut pos)?;
        let (xn, xd) = rational(1.0 / dx);
        let (yn, yd) = rational(1.0 / dy);
        let xr = (xn as u64) | ((xd as u64) << 32);
        let yr = (yn as u64) | ((yd as u64) << 32);
        if !big {
            put(&mut w, &xr.to_le_bytes(), &mut pos)?;
            put(&mut w, &yr.to_le_bytes(), &mut pos)?;
        }
        put(&mut w, &pad[..(data_off - pos) as usize], &mut pos)?;

        // Pixel data, ImageJ order: for z, for c.
        let mut bytes = Vec::with_capacity(page_bytes as usize);
        for z in 0..nz {
            for c in channels {
                let v = c.view();
                let plane = v.index_axis(ndarray::Axis(0), z);
                bytes.resize(page_bytes as usize, 0);
                match opts.format {
                    PixelFormat::F32 => {
                        for (b, x) in bytes.chunks_exact_mut(4).zip(plane.iter()) {
                            b.copy_from_slice(&x.to_le_bytes());
                        }
                    }
                    PixelFormat::U16 => {
                        for (b, &x) in bytes.chunks_exact_mut(2).zip(plane.iter()) {
                            b.copy_from_slice(&to_u16(x).to_le_bytes());
                        }
                    }
                }
                put(&mut w, &bytes, &mut pos)?;
            }
        }
        put(&mut w, &pad[..(ifd_off - pos) as usize], &mut pos)?;

        // IFDs (entries in ascending tag order, TIFF 6.0 section 2).
        let mut next = ifd_off;
        for p in 0..pages {
            let here = next;
            next = here + ifd_size(big, p == 0);
            let strip = data_off + p * page_bytes;
            let mut tags = vec![
                long(254, 0),
                long(256, nx as u64),
                long(257, ny as u64),
                short(258, (bps * 8) as u16),
                short(259, 1),
                short(262, 1),
            ];
            if p == 0 {
                let inline = if big { 8 } else { 4 };
                let value = if desc.len() as u64 <= inline {
                    le_inline(&desc)
                } else {
                    desc_off
                };
                tags.push(Tag {
                    tag: 270,
                    typ: 2,
                    count: desc.len() as u64,
                    value,
                });
            }
            let off_typ = if big { 16 } else { 4 };
            tags.push(Tag {
                tag: 273,
                typ: off_typ,
                count: 1,
                value: strip,
            });
            tags.push(short(277, 1));
            tags.push(long(278, ny as u64));
            tags.push(Tag {
                tag: 279,
                typ: off_typ,
                count: 1,
                value: page_bytes,
            });
            let (xv, yv) = if big {
                (xr, yr)
            } else {
                (rat_off, rat_off + 8)
            };
            tags.push(Tag {
                tag: 282,
                typ: 5,
                count: 1,
                value: xv,
            });
            tags.push(Tag {
                tag: 283,
                typ: 5,
                count: 1,
                value: yv,
            });
            // ResolutionUnit 1 (none): the unit is ImageJ's `unit=micron`, as ImageJ writes.
            tags.push(short(296, 1));
            tags.push(short(339, fmt));
            debug_assert_eq!(tags.len() as u64, n_entries(p == 0));
            let last = p + 1 == pages;
            let mut ifd = Vec::with_capacity(ifd_size(big, p == 0) as usize);
            if big {
                ifd.extend_from_slice(&(tags.len() as u64).to_le_bytes());
            } else {
                ifd.extend_from_slice(&(tags.len() as u16).to_le_bytes());
            }
            for t in &tags {
                ifd.extend_from_slice(&t.tag.to_le_bytes());
                ifd.extend_from_slice(&t.typ.to_le_bytes());
                if big {
                    ifd.extend_from_slice(&t.count.to_le_bytes());
                    ifd.extend_from_slice(&t.value.to_le_bytes());
                } else {
                    ifd.extend_from_slice(&(t.count as u32).to_le_bytes());
                    // SHORT values are left-justified in the 4-byte field (little-endian: low bytes).
                    ifd.extend_from_slice(&(t.value as u32).to_le_bytes());
                }
            }
            let nxt = if last { 0 } else { next };
            if big {
                ifd.extend_from_slice(&nxt.to_le_bytes());
            } else {
                ifd.extend_from_slice(&(nxt as u32).to_le_bytes());
            }
            debug_assert_eq!(pos, here);
            put(&mut w, &ifd, &mut pos)?;
        }
        w.flush().map_err(io)?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        CoreError::Io {
            path: path.to_path_buf(),
            source: e,
        }
    })?;
    tracing::debug!(path = %path.display(), pages, bigtiff = big, "wrote TIFF");
    Ok(())
}

/// IFD entries per page: 14, plus ImageDescription on the first page.
fn n_entries(first_page: bool) -> u64 {
    if first_page {
        15
    } else {
        14
    }
}

/// Bytes of one IFD.
fn ifd_size(big: bool, first_page: bool) -> u64 {
    let (c, e, n) = if big { (8, 20, 8) } else { (2, 12, 4) };
    c + e * n_entries(first_page) + n
}

/// Offsets (description, rationals, pixel data, first IFD) for `pages` pages of
/// `page_bytes` each and a description of `desc_len` bytes (with its NUL).
fn layout(big: bool, desc_len: u64, pages: u64, page_bytes: u64) -> Option<(u64, u64, u64, u64)> {
    let desc_off = if big { 16 } else { 8 };
    let rat_off = desc_off + desc_len.next_multiple_of(2);
    let rat_len = if big { 0 } else { 16 }; // BigTIFF keeps RATIONALs inline
    let data_off = (rat_off + rat_len).next_multiple_of(16);
    let ifd_off = data_off
        .checked_add(pages.checked_mul(page_bytes)?)?
        .next_multiple_of(2);
    Some((desc_off, rat_off, data_off, ifd_off))
}

/// Total file size.
fn file_end(big: bool, desc_len: u64, pages: u64, page_bytes: u64) -> Option<u64> {
    let (.., ifd_off) = layout(big, desc_len, pages, page_bytes)?;
    ifd_off.checked_add(ifd_size(big, true).checked_mul(pages)?)
}

/// A temporary file name unique to this process and call (`.NAME.tmpPID-N`), so two
/// threads writing the same target never share a temporary file.
pub(crate) fn temp_name(name: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!(".{name}.tmp{}-{n}", std::process::id())
}

/// Up to 8 bytes as a little-endian inline value.
fn le_inline(b: &[u8]) -> u64 {
    let mut a = [0u8; 8];
    a[..b.len()].copy_from_slice(b);
    u64::from_le_bytes(a)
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
        let end = file_end(false, 200, 1000, 4 << 20).unwrap();
        assert!(end <= CLASSIC_MAX && end > 1000 * (4 << 20));
        // ... 1024 such pages (4 GiB of pixels) do not.
        assert!(file_end(false, 200, 1024, 4 << 20).unwrap() > CLASSIC_MAX);
        // The small-file layout: header 8, description, 16 bytes of rationals, data aligned.
        assert_eq!(layout(false, 101, 2, 10), Some((8, 8 + 102, 128, 148)));
        assert_eq!(
            file_end(false, 101, 2, 10),
            Some(148 + 2 * ifd_size(false, true))
        );
        assert_eq!(ifd_size(false, false), 2 + 14 * 12 + 4);
        assert_eq!(ifd_size(true, true), 8 + 15 * 20 + 8);
        assert_eq!(file_end(false, 1, u64::MAX / 2, 4), None);
    }

    #[test]
    fn rationals_keep_precision() {
        let (n, d) = rational(1.0 / 0.108);
        assert!((d as f64 / n as f64 - 0.108).abs() < 1e-7);
        let (n, d) = rational(1e7); // 0.1 nm pixels: denominator shrinks to fit 32 bits
        assert!(((n as f64 / d as f64) - 1e7).abs() < 1.0);
    }
}
