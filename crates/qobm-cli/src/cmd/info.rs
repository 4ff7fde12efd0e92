//! `qobm info FILE`

use std::path::PathBuf;

use anyhow::Context;
use qobm_core::tiff::StackReader;

/// Arguments of `qobm info`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A TIFF stack (plain, ImageJ hyperstack or BigTIFF; uncompressed, LZW, Deflate or
    /// PackBits), or an OME-Zarr store (a folder with `zarr.json`, NGFF 0.5).
    pub file: PathBuf,
    /// Also print per-channel min / max / mean, read plane by plane (one plane in memory).
    #[arg(long)]
    pub stats: bool,
}

/// Prints what the header says (shape, pixel type, voxel size, compression, ImageJ
/// metadata, description) without decoding pixels; with `--stats`, per-channel statistics
/// computed streaming over the planes.
pub fn run(args: Args, _g: &crate::Global) -> anyhow::Result<()> {
    let ctx = || format!("reading {}", args.file.display());
    if args.file.join("zarr.json").is_file() {
        anyhow::ensure!(
            !args.stats,
            "--stats reads TIFF stacks only; {} is an OME-Zarr store",
            args.file.display()
        );
        return zarr(&args.file);
    }
    let mut r = StackReader::open(&args.file).with_context(ctx)?;
    let h = r.header().clone();
    let [nz, ny, nx] = h.shape;
    let [dz, dy, dx] = h.voxel_um;
    println!("file:     {}", args.file.display());
    println!("format:   {}", if h.bigtiff { "BigTIFF" } else { "TIFF" });
    println!("dtype:    {}", h.sample);
    println!("compression: {}", h.compression);
    println!("channels: {}", h.channels);
    println!("shape:    [z, y, x] = [{nz}, {ny}, {nx}]");
    if h.frames > 1 {
        println!("frames:   {} x {} slices", h.frames, h.slices);
    }
    println!("voxel:    [dz, dy, dx] = [{}, {}, {}] µm", sig(dz), sig(dy), sig(dx));
    println!(
        "extent:   [z, y, x] = [{}, {}, {}] µm",
        sig(dz * nz as f64),
        sig(dy * ny as f64),
        sig(dx * nx as f64)
    );
    if let Some(m) = &h.imagej {
        if let Some(u) = &m.unit {
            println!("unit:     {u}");
        }
        for (k, v) in &m.extra {
            println!("  meta {k} = {v}");
        }
    }
    if args.stats {
        for c in 0..h.channels {
            let mut acc = Acc::default();
            for z in 0..nz {
                let plane: Vec<f32> = r.read_plane(c, z).with_context(ctx)?;
                acc.add(&plane);
            }
            println!("channel {c}: {}", acc.line());
        }
    }
    match &h.description {
        Some(d) => {
            println!("description:");
            for line in d.lines() {
                println!("  {line}");
            }
        }
        None => println!("description: (none)"),
    }
    Ok(())
}

/// Prints an OME-Zarr store's metadata: axes, units, and per level shape, chunks, voxel.
fn zarr(path: &std::path::Path) -> anyhow::Result<()> {
    let info = qobm_core::sink::zarr::read_info(path)
        .with_context(|| format!("reading {}", path.display()))?;
    let list = |v: &[String]| v.join(", ");
    let nums = |v: &[f64]| v.iter().map(|&x| sig(x)).collect::<Vec<_>>().join(", ");
    let ints = |v: &[u64]| v.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    println!("file:     {}", path.display());
    println!("format:   OME-Zarr (NGFF {})", info.version);
    println!("axes:     [{}] ({})", list(&info.axes), list(&info.units));
    println!("levels:   {}", info.levels.len());
    if let Some(l0) = info.levels.first() {
        println!("dtype:    {}", l0.data_type);
        println!("shape:    [{}] = [{}]", list(&info.axes), ints(&l0.shape));
        println!("voxel:    [{}] = [{}]", list(&info.axes), nums(&l0.scale));
    }
    for l in &info.levels {
        println!(
            "level {}:  shape [{}], chunks [{}], voxel [{}]",
            l.path,
            ints(&l.shape),
            ints(&l.chunks),
            nums(&l.scale)
        );
    }
    Ok(())
}

/// `v` to 6 significant digits, printed in its shortest form: a voxel of 0.11 µm stored
/// as the rational 1/9.090909 prints `0.11`, not `0.11000000110000001`.
fn sig(v: f64) -> String {
    match format!("{v:.5e}").parse::<f64>() {
        Ok(r) if v.is_finite() => format!("{r}"),
        _ => format!("{v}"),
    }
}

/// Running min / max / sum over the finite values, and the non-finite count.
struct Acc {
    n: u64,
    bad: u64,
    min: f64,
    max: f64,
    sum: f64,
}

impl Default for Acc {
    fn default() -> Acc {
        Acc {
            n: 0,
            bad: 0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            sum: 0.0,
        }
    }
}

impl Acc {
    fn add(&mut self, plane: &[f32]) {
        let mut s = 0.0;
        for &v in plane {
            if v.is_finite() {
                let v = v as f64;
                self.min = self.min.min(v);
                self.max = self.max.max(v);
                s += v;
                self.n += 1;
            } else {
                self.bad += 1;
            }
        }
        self.sum += s;
    }

    fn line(&self) -> String {
        let bad = if self.bad > 0 { format!(", {} non-finite", self.bad) } else { String::new() };
        if self.n == 0 {
            return format!("no finite value{bad}");
        }
        let mean = self.sum / self.n as f64;
        format!("min {:.6e}, max {:.6e}, mean {:.6e}{bad}", self.min, self.max, mean)
    }
}
