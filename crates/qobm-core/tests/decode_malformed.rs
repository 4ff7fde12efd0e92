//! Malformed TIFFs, built byte by byte here, are rejected with the expected typed error
//! and no panic; random corruption of a valid file never panics. Also ImageJ's
//! contiguous layout (one IFD, `images=N` planes after it), built by hand.

use std::path::{Path, PathBuf};

use qobm_core::tiff::{self, TiffError};
use qobm_core::{CoreError, Grid, Volume};

/// A value of one IFD entry: inline (≤ 4 bytes, classic TIFF) or stored elsewhere.
enum Val {
    Short(u16),
    Long(u32),
    Ascii(String),
}

/// One entry: (tag, value).
type Ent = (u16, Val);

/// Classic little-endian TIFF: header, `data` at offset 8, then out-of-line values and
/// the IFDs in order. `links[i]` overrides IFD i's next pointer with IFD `links[i]`'s
/// offset (for loops); by default IFD i points to IFD i+1, the last to 0.
fn build(ifds: &[Vec<Ent>], data: &[u8], links: &[(usize, usize)]) -> Vec<u8> {
    let mut out = b"II\x2a\x00\0\0\0\0".to_vec();
    out.extend_from_slice(data);
    // Out-of-line ASCII values first, remembering their offsets.
    let mut ascii_off = Vec::new();
    for ifd in ifds {
        let mut offs = Vec::new();
        for (_, v) in ifd {
            if let Val::Ascii(s) = v {
                if out.len() % 2 == 1 {
                    out.push(0);
                }
                offs.push(out.len() as u32);
                out.extend_from_slice(s.as_bytes());
                out.push(0);
            }
        }
        ascii_off.push(offs);
    }
    if out.len() % 2 == 1 {
        out.push(0);
    }
    let mut ifd_off = Vec::new();
    let mut pos = out.len();
    for ifd in ifds {
        ifd_off.push(pos as u32);
        pos += 2 + 12 * ifd.len() + 4;
    }
    out[4..8].copy_from_slice(&ifd_off.first().copied().unwrap_or(0).to_le_bytes());
    for (i, ifd) in ifds.iter().enumerate() {
        out.extend_from_slice(&(ifd.len() as u16).to_le_bytes());
        let mut a = ascii_off[i].iter();
        for (tag, v) in ifd {
            out.extend_from_slice(&tag.to_le_bytes());
            match v {
                Val::Short(s) => {
                    out.extend_from_slice(&3u16.to_le_bytes());
                    out.extend_from_slice(&1u32.to_le_bytes());
                    out.extend_from_slice(&(*s as u32).to_le_bytes());
                }
                Val::Long(l) => {
                    out.extend_from_slice(&4u16.to_le_bytes());
                    out.extend_from_slice(&1u32.to_le_bytes());
                    out.extend_from_slice(&l.to_le_bytes());
                }
                Val::Ascii(s) => {
                    out.extend_from_slice(&2u16.to_le_bytes());
                    out.extend_from_slice(&(s.len() as u32 + 1).to_le_bytes());
                    out.extend_from_slice(&a.next().copied().unwrap_or(0).to_le_bytes());
                }
            }
        }
        let next = match links.iter().find(|(from, _)| *from == i) {
            Some((_, to)) => ifd_off[*to],
            None if i + 1 < ifds.len() => ifd_off[i + 1],
            None => 0,
        };
        out.extend_from_slice(&next.to_le_bytes());
    }
    out
}

/// A grayscale page: `w x h`, `bits`, SampleFormat `fmt`, one strip at `off` of `bytes`.
fn page(w: u32, h: u32, bits: u16, fmt: u16, off: u32, bytes: u32) -> Vec<Ent> {
    vec![
        (256, Val::Long(w)),
        (257, Val::Long(h)),
        (258, Val::Short(bits)),
        (259, Val::Short(1)),
        (262, Val::Short(1)),
        (273, Val::Long(off)),
        (277, Val::Short(1)),
        (278, Val::Long(h)),
        (279, Val::Long(bytes)),
        (339, Val::Short(fmt)),
    ]
}

fn set(p: &mut [Ent], tag: u16, v: Val) {
    for e in p.iter_mut() {
        if e.0 == tag {
            e.1 = v;
            return;
        }
    }
    panic!("tag {tag} not in page");
}

struct Tmp(PathBuf);
impl Tmp {
    fn new(tag: &str) -> Tmp {
        let d = std::env::temp_dir().join(format!("qobm-malformed-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Tmp(d)
    }
    fn file(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }
}
impl Drop for Tmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn kind(p: &Path) -> TiffError {
    match tiff::read(p) {
        Err(CoreError::Tiff { kind, path }) => {
            assert_eq!(path, p);
            kind
        }
        other => panic!("{}: expected a TIFF error, got {other:?}", p.display()),
    }
}

/// Two valid 8x6 uint16 pages.
fn valid_two_pages() -> Vec<u8> {
    let data: Vec<u8> = (0..2 * 8 * 6u16).flat_map(|v| v.to_le_bytes()).collect();
    build(
        &[page(8, 6, 16, 1, 8, 96), page(8, 6, 16, 1, 8 + 96, 96)],
        &data,
        &[],
    )
}

#[test]
fn the_builder_makes_valid_files() {
    let t = Tmp::new("valid");
    let v = tiff::read_volume(&t.file("ok.tif", &valid_two_pages())).unwrap();
    assert_eq!(v.shape(), [2, 6, 8]);
    assert_eq!(v.view()[[1, 5, 7]], 95.0);
}

#[test]
fn truncated_files() {
    let t = Tmp::new("trunc");
    let good = valid_two_pages();
    // Header cut short.
    assert!(matches!(
        kind(&t.file("h.tif", &good[..6])),
        TiffError::Truncated { end: 8, .. }
    ));
    // Last IFD cut short.
    match kind(&t.file("i.tif", &good[..good.len() - 10])) {
        TiffError::Truncated { what, .. } => assert_eq!(what, "IFD 1"),
        k => panic!("got {k:?}"),
    }
    // Only the header and part of the pixel data: the first IFD lies past the end.
    match kind(&t.file("d.tif", &good[..100])) {
        TiffError::OffsetPastEnd { page: 0, what, .. } => assert_eq!(what, "IFD"),
        k => panic!("got {k:?}"),
    }
    // Empty file and a non-TIFF.
    assert!(matches!(kind(&t.file("e.tif", b"")), TiffError::NotTiff(_)));
    assert!(matches!(
        kind(&t.file("n.tif", b"\x89PNG\r\n\x1a\n....")),
        TiffError::NotTiff(_)
    ));
}

#[test]
fn strip_offset_past_end() {
    let t = Tmp::new("off");
    let data = vec![0u8; 96];
    let f = build(&[page(8, 6, 16, 1, 1_000_000, 96)], &data, &[]);
    match kind(&t.file("o.tif", &f)) {
        TiffError::OffsetPastEnd {
            page: 0,
            offset: 1_000_000,
            what,
            ..
        } => assert!(what.starts_with("strip 0")),
        k => panic!("got {k:?}"),
    }
    // A strip that starts inside the file but runs past its end.
    let len = build(&[page(8, 6, 16, 1, 0, 96)], &data, &[]).len() as u32;
    let f = build(&[page(8, 6, 16, 1, len - 10, 96)], &data, &[]);
    match kind(&t.file("o2.tif", &f)) {
        TiffError::OffsetPastEnd {
            page: 0, offset, ..
        } => assert_eq!(offset, len as u64 - 10),
        k => panic!("got {k:?}"),
    }
    // StripByteCounts too small for the pixels.
    let f = build(&[page(8, 6, 16, 1, 8, 50)], &data, &[]);
    assert!(matches!(
        kind(&t.file("c.tif", &f)),
        TiffError::BadTag {
            tag: "StripByteCounts",
            ..
        }
    ));
}

#[test]
fn zero_dimensions() {
    let t = Tmp::new("zero");
    let data = vec![0u8; 96];
    let f = build(&[page(0, 6, 16, 1, 8, 96)], &data, &[]);
    assert_eq!(
        kind(&t.file("w.tif", &f)),
        TiffError::ZeroDimension {
            page: 0,
            width: 0,
            height: 6
        }
    );
    let f = build(&[page(8, 0, 16, 1, 8, 96)], &data, &[]);
    assert_eq!(
        kind(&t.file("h.tif", &f)),
        TiffError::ZeroDimension {
            page: 0,
            width: 8,
            height: 0
        }
    );
}

#[test]
fn a_trillion_pixel_claim_is_rejected_before_allocation() {
    let t = Tmp::new("huge");
    let data = vec![0u8; 96];
    // 10^6 x 10^6 = 10^12 pixels of float32 in a file of ~250 bytes.
    let f = build(&[page(1_000_000, 1_000_000, 32, 3, 8, 96)], &data, &[]);
    match kind(&t.file("t.tif", &f)) {
        TiffError::TooLarge {
            pixels,
            bytes,
            file_len,
            ..
        } => {
            assert_eq!(pixels, 1_000_000_000_000);
            assert_eq!(bytes, 4_000_000_000_000);
            assert_eq!(file_len, f.len() as u64);
        }
        k => panic!("got {k:?}"),
    }
    // Many pages that each fit but together claim more than the file: one shared strip.
    let big = vec![0u8; 64 * 64 * 2];
    let pages: Vec<Vec<Ent>> = (0..40).map(|_| page(64, 64, 16, 1, 8, 8192)).collect();
    let f = build(&pages, &big, &[]);
    assert!(matches!(
        kind(&t.file("m.tif", &f)),
        TiffError::TooLarge { .. }
    ));
    // An ImageJ description claiming 10^9 images stored contiguously after one IFD.
    let mut p = page(8, 6, 16, 1, 8, 96);
    p.insert(
        5,
        (
            270,
            Val::Ascii("ImageJ=1.11a\nimages=1000000000\nslices=1000000000\n".into()),
        ),
    );
    let f = build(&[p], &data, &[]);
    assert!(matches!(
        kind(&t.file("ij.tif", &f)),
        TiffError::TooLarge { .. }
    ));
}

#[test]
fn unsupported_sample_formats_and_layouts() {
    let t = Tmp::new("fmt");
    let data = vec![0u8; 96 * 4];
    // 16-bit float (SampleFormat 3, 16 bits).
    let f = build(&[page(8, 6, 16, 3, 8, 96)], &data, &[]);
    assert_eq!(
        kind(&t.file("h.tif", &f)),
        TiffError::UnsupportedSampleFormat {
            page: 0,
            format: 3,
            bits: 16
        }
    );
    // Complex integer (SampleFormat 5).
    let f = build(&[page(8, 6, 32, 5, 8, 192)], &data, &[]);
    assert_eq!(
        kind(&t.file("c.tif", &f)),
        TiffError::UnsupportedSampleFormat {
            page: 0,
            format: 5,
            bits: 32
        }
    );
    // 12-bit integers.
    let f = build(&[page(8, 6, 12, 1, 8, 96)], &data, &[]);
    assert_eq!(
        kind(&t.file("b.tif", &f)),
        TiffError::UnsupportedSampleFormat {
            page: 0,
            format: 1,
            bits: 12
        }
    );
    // RGB (3 samples per pixel).
    let mut p = page(8, 6, 8, 1, 8, 144);
    set(&mut p, 277, Val::Short(3));
    let f = build(&[p], &data, &[]);
    assert_eq!(
        kind(&t.file("rgb.tif", &f)),
        TiffError::UnsupportedSamplesPerPixel { page: 0, spp: 3 }
    );
    // JPEG compression (7): not read.
    let mut p = page(8, 6, 16, 1, 8, 96);
    set(&mut p, 259, Val::Short(7));
    let f = build(&[p], &data, &[]);
    assert_eq!(
        kind(&t.file("jpeg.tif", &f)),
        TiffError::UnsupportedCompression {
            page: 0,
            compression: 7
        }
    );
    // Missing ImageWidth.
    let mut p = page(8, 6, 16, 1, 8, 96);
    p.remove(0);
    let f = build(&[p], &data, &[]);
    assert_eq!(
        kind(&t.file("m.tif", &f)),
        TiffError::MissingTag {
            page: 0,
            tag: "ImageWidth"
        }
    );
}

#[test]
fn pages_of_different_sizes_or_types() {
    let t = Tmp::new("mismatch");
    let data = vec![0u8; 400];
    let f = build(
        &[page(8, 6, 16, 1, 8, 96), page(8, 5, 16, 1, 104, 80)],
        &data,
        &[],
    );
    match kind(&t.file("s.tif", &f)) {
        TiffError::PageMismatch {
            page: 1,
            expected,
            got,
        } => {
            assert_eq!(expected, "8 x 6 uint16");
            assert_eq!(got, "8 x 5 uint16");
        }
        k => panic!("got {k:?}"),
    }
    let f = build(
        &[page(8, 6, 16, 1, 8, 96), page(8, 6, 32, 3, 104, 192)],
        &data,
        &[],
    );
    assert!(matches!(
        kind(&t.file("t.tif", &f)),
        TiffError::PageMismatch { page: 1, .. }
    ));
}

#[test]
fn ifd_loops() {
    let t = Tmp::new("loop");
    let data = vec![0u8; 192];
    // Page 1 points back to page 0.
    let f = build(
        &[page(8, 6, 16, 1, 8, 96), page(8, 6, 16, 1, 104, 96)],
        &data,
        &[(1, 0)],
    );
    assert!(matches!(
        kind(&t.file("l.tif", &f)),
        TiffError::IfdLoop { page: 1, .. }
    ));
    // A page pointing to itself.
    let f = build(&[page(8, 6, 16, 1, 8, 96)], &data, &[(0, 0)]);
    assert!(matches!(
        kind(&t.file("s.tif", &f)),
        TiffError::IfdLoop { page: 0, .. }
    ));
}

#[test]
fn imagej_contiguous_layout_after_one_ifd() {
    // ImageJ's layout past 4 GiB: a single IFD, `images=3`, planes back to back.
    let t = Tmp::new("contig");
    let data: Vec<u8> = (0..3 * 4 * 5u16)
        .flat_map(|v| (v * 3).to_le_bytes())
        .collect();
    let mut p = page(5, 4, 16, 1, 8, 40);
    p.insert(
        5,
        (
            270,
            Val::Ascii("ImageJ=1.11a\nimages=3\nslices=3\nunit=micron\nspacing=2.5\n".into()),
        ),
    );
    let f = build(&[p], &data, &[]);
    let v = tiff::read_volume(&t.file("c.tif", &f)).unwrap();
    assert_eq!(v.shape(), [3, 4, 5]);
    assert_eq!(v.grid().voxel_um()[0], 2.5);
    for ((z, y, x), &val) in v.view().indexed_iter() {
        assert_eq!(val, (3 * (z * 20 + y * 5 + x)) as f32);
    }
}

/// xorshift64*: a tiny fixed-seed generator so the corruption test is reproducible.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

#[test]
fn random_corruption_never_panics() {
    let t = Tmp::new("fuzz");
    // A valid two-channel ImageJ file from qobm's writer, and a hand-built one.
    let g = Grid::new([3, 5, 6], [0.5, 0.2, 0.2]).unwrap();
    let a = Volume::from_vec(g, (0..90).map(|i| i as f32).collect()).unwrap();
    let b = a.map(|v| -v);
    let src = t.0.join("src.tif");
    tiff::write(&src, &[&a, &b], &Default::default()).unwrap();
    let bases = [std::fs::read(&src).unwrap(), valid_two_pages()];
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let (mut ok, mut err) = (0, 0);
    for i in 0..400 {
        let base = &bases[i % 2];
        let mut f = base.clone();
        match rng.below(4) {
            0 => f.truncate(rng.below(base.len())),
            _ => {
                for _ in 0..1 + rng.below(8) {
                    let k = rng.below(f.len());
                    // Favour bytes that look like small numbers, offsets and counts.
                    f[k] = match rng.below(3) {
                        0 => rng.next() as u8,
                        1 => 0xff,
                        _ => f[k] ^ (1 << rng.below(8)),
                    };
                }
            }
        }
        let p = t.file("x.tif", &f);
        match tiff::read(&p) {
            Ok(s) => {
                ok += 1;
                assert!(!s.channels.is_empty());
            }
            Err(CoreError::Tiff { .. }) | Err(CoreError::InvalidParameter { .. }) => err += 1,
            Err(e) => panic!("variant {i}: unexpected error kind {e:?}"),
        }
    }
    // Both outcomes occur (pixel-data corruption still reads; header corruption fails).
    assert!(ok > 0 && err > 0, "ok {ok}, err {err}");
}

#[test]
fn imagej_units_convert_to_micrometres() {
    let t = Tmp::new("units");
    let data = vec![0u8; 2 * 40];
    let dz = |desc: &str| {
        let mut p0 = page(5, 4, 16, 1, 8, 40);
        p0.insert(5, (270, Val::Ascii(desc.into())));
        let f = build(&[p0, page(5, 4, 16, 1, 48, 40)], &data, &[]);
        tiff::read_volume(&t.file("u.tif", &f))
            .unwrap()
            .grid()
            .voxel_um()[0]
    };
    assert_eq!(
        dz("ImageJ=1.11a\nimages=2\nslices=2\nunit=nm\nspacing=500\n"),
        0.5
    );
    assert_eq!(
        dz("ImageJ=1.11a\nimages=2\nslices=2\nunit=\\u00B5m\nspacing=0.25\n"),
        0.25
    );
    assert_eq!(
        dz("ImageJ=1.11a\nimages=2\nslices=2\nunit=mm\nspacing=0.002\n"),
        2.0
    );
    // No unit: qobm's convention (µm). A non-length unit: uncalibrated.
    assert_eq!(dz("ImageJ=1.11a\nimages=2\nslices=2\nspacing=2.5\n"), 2.5);
    assert_eq!(
        dz("ImageJ=1.11a\nimages=2\nslices=2\nunit=pixel\nspacing=3\n"),
        1.0
    );
    // Lying ImageJ counts are typed errors.
    let mut p0 = page(5, 4, 16, 1, 8, 40);
    p0.insert(
        5,
        (
            270,
            Val::Ascii("ImageJ=1.11a\nimages=2\nchannels=3\n".into()),
        ),
    );
    let f = build(&[p0, page(5, 4, 16, 1, 48, 40)], &data, &[]);
    assert!(matches!(kind(&t.file("c.tif", &f)), TiffError::ImageJ(_)));
}
