//! TIFF write/read throughput on a 64 x 512 x 512 volume (67 MB as f32), stored as float32
//! and as uint16. Ignored in the normal suite; run with
//! `cargo test -p qobm-core --test tiff_throughput -- --ignored --nocapture --exact tiff_throughput`.

use std::time::Instant;

use qobm_core::tiff::{self, PixelFormat, WriteOptions};
use qobm_core::{Grid, Volume};

/// A value as the file stores it.
trait RoundTo {
    fn round_to(self, f: PixelFormat) -> f32;
}
impl RoundTo for f32 {
    fn round_to(self, f: PixelFormat) -> f32 {
        match f {
            PixelFormat::U16 => self.round(),
            _ => self,
        }
    }
}

#[test]
#[ignore = "benchmark: writes 67 MB"]
fn tiff_throughput() {
    let (nz, ny, nx) = (64, 512, 512);
    let g = Grid::new([nz, ny, nx], [0.5, 0.1, 0.1]).unwrap();
    let a = ndarray::Array3::from_shape_fn((nz, ny, nx), |(z, y, x)| {
        ((z * 7 + y * 3 + x) % 1000) as f32 * 0.5
    });
    let v = Volume::new(g, a).unwrap();
    let dir = std::env::temp_dir().join(format!("qobm-tiff-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("bench.tif");
    let mb = (nz * ny * nx * 4) as f64 / 1e6;
    for format in [PixelFormat::F32, PixelFormat::U16] {
        let opts = WriteOptions {
            format,
            ..Default::default()
        };
        let (mut best_w, mut best_r) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..3 {
            let t0 = Instant::now();
            tiff::write(&p, &[&v], &opts).unwrap();
            best_w = best_w.min(t0.elapsed().as_secs_f64());
            let t0 = Instant::now();
            let r = tiff::read_volume(&p).unwrap();
            best_r = best_r.min(t0.elapsed().as_secs_f64());
            assert_eq!(r.shape(), v.shape());
        }
        let bytes = std::fs::metadata(&p).unwrap().len();
        println!(
            "{format:?}: {nz}x{ny}x{nx} ({mb:.0} MB in memory, {bytes} B file): \
             write {best_w:.3} s ({:.0} MB/s of f32), read {best_r:.3} s ({:.0} MB/s of f32), best of 3",
            mb / best_w,
            mb / best_r
        );
        // One reader: every plane, then a 64 x 64 region of every plane.
        let mut r = tiff::StackReader::open(&p).unwrap();
        let (mut plane_s, mut region_s) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..3 {
            let t0 = Instant::now();
            for z in 0..nz {
                assert_eq!(r.read_plane_f32(z).unwrap().len(), ny * nx);
            }
            plane_s = plane_s.min(t0.elapsed().as_secs_f64() / nz as f64);
            let t0 = Instant::now();
            for z in 0..nz {
                let reg = r.read_region_f32(z, 200..264, 300..364).unwrap();
                assert_eq!(reg[0], v.view()[[z, 200, 300]].round_to(format));
            }
            region_s = region_s.min(t0.elapsed().as_secs_f64() / nz as f64);
        }
        println!(
            "{format:?}: StackReader plane {:.3} ms, 64 x 64 region {:.4} ms ({:.0}x faster), best of 3",
            plane_s * 1e3,
            region_s * 1e3,
            plane_s / region_s
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The automatic switch to BigTIFF past 4 GiB, for real: 1040 float32 pages of
/// 1024 x 1024 (4.36 GB). Peak memory ~4.4 GB (the volume is dropped before reading).
/// `cargo test -p qobm-core --release --test tiff_throughput bigtiff -- --ignored --nocapture`
#[test]
#[ignore = "writes and reads a 4.4 GB file"]
fn bigtiff_past_4_gib_is_automatic() {
    let (nz, ny, nx) = (1040, 1024, 1024);
    let dir = std::env::temp_dir().join(format!("qobm-tiff-4g-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("big.tif");
    {
        let g = Grid::new([nz, ny, nx], [0.5, 0.1, 0.1]).unwrap();
        let a =
            ndarray::Array3::from_shape_fn((nz, ny, nx), |(z, y, x)| (z * 3 + y + x % 7) as f32);
        let v = Volume::new(g, a).unwrap();
        let t0 = Instant::now();
        tiff::write_f32(&p, &v).unwrap();
        println!(
            "wrote {} bytes in {:.1} s",
            std::fs::metadata(&p).unwrap().len(),
            t0.elapsed().as_secs_f64()
        );
    }
    let head = {
        use std::io::Read;
        let mut h = [0u8; 8];
        std::fs::File::open(&p).unwrap().read_exact(&mut h).unwrap();
        h
    };
    assert_eq!(
        &head, b"II\x2b\x00\x08\x00\x00\x00",
        "BigTIFF chosen automatically"
    );
    let t0 = Instant::now();
    let s = tiff::read(&p).unwrap();
    println!("read in {:.1} s", t0.elapsed().as_secs_f64());
    assert!(s.bigtiff);
    let v = &s.channels[0];
    assert_eq!(v.shape(), [nz, ny, nx]);
    for (z, y, x) in [(0, 0, 0), (1039, 1023, 1023), (700, 5, 900)] {
        assert_eq!(v.view()[[z, y, x]], (z * 3 + y + x % 7) as f32);
    }
    drop(s);
    std::fs::remove_dir_all(&dir).unwrap();
}
