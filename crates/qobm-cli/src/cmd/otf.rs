//! `qobm otf`: compute a 3D OTF and write it as a 2-channel (real, imaginary) TIFF.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use qobm_core::fft::fftshift;
use qobm_core::tiff::{self, WriteOptions};
use qobm_core::{Grid, Optics, Volume};
use qobm_optics::{otf3d_cached, pair, Illumination, Method, OtfCache, OtfOptions, Source, Target};

/// Arguments of `qobm otf`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Grid shape Z,Y,X (voxels).
    #[arg(long, value_parser = parse3::<usize>)]
    pub grid: [usize; 3],
    /// Voxel size DZ,DY,DX in µm (DZ = focal step inside the sample).
    #[arg(long, value_parser = parse3::<f64>)]
    pub voxel: [f64; 3],
    /// Vacuum wavelength λ0 in µm.
    #[arg(long, default_value_t = 0.72)]
    pub wavelength: f64,
    /// Background refractive index n0.
    #[arg(long)]
    pub n0: f64,
    /// Detection numerical aperture.
    #[arg(long)]
    pub na: f64,
    /// Source: disc:NA_ILL | annulus:NA_IN,NA_OUT | half:NA_ILL,AZ_DEG | ramp:NA_ILL,AZ_DEG |
    /// lobe:CENTRE_NA,AZ_DEG,WIDTH_NA | file:PATH (source.tif, fftshift order).
    #[arg(long)]
    pub source: String,
    /// Opposed pair: the source rotated by this azimuth (°) and by +180°; the OTF of
    /// (I1 − I2)/(I1 + I2). Without it: one LED, the OTF of I/I0 − 1.
    #[arg(long)]
    pub pair: Option<f64>,
    /// What the OTF maps from: dn (Δn) or v (scattering potential).
    #[arg(long, default_value = "dn", value_parser = ["dn", "v"])]
    pub target: String,
    /// Evaluation method.
    #[arg(long, default_value = "fast", value_parser = ["fast", "reference"])]
    pub method: String,
    /// Planes added along z (default: from the PSF extent; 0 = exactly the grid).
    #[arg(long)]
    pub pad_z: Option<usize>,
    /// Pixels added along y and x (default: from the PSF extent; 0 = exactly the grid).
    #[arg(long)]
    pub pad_xy: Option<usize>,
    /// Do not read or write the OTF cache.
    #[arg(long)]
    pub no_cache: bool,
    /// Output TIFF: channels (real, imaginary), DC at the centre, axes [q_z, q_y, q_x].
    #[arg(long)]
    pub out: PathBuf,
}

fn parse3<T: std::str::FromStr>(s: &str) -> Result<[T; 3], String>
where
    T::Err: std::fmt::Display,
{
    let v: Vec<&str> = s.split(',').map(str::trim).collect();
    if v.len() != 3 {
        return Err(format!(
            "expected three comma-separated values Z,Y,X, got {s:?}"
        ));
    }
    let p = |x: &str| x.parse::<T>().map_err(|e| format!("{x:?}: {e}"));
    Ok([p(v[0])?, p(v[1])?, p(v[2])?])
}

fn nums(spec: &str, rest: &str, n: usize) -> anyhow::Result<Vec<f64>> {
    let v: Vec<f64> = rest
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--source {spec}: numbers expected"))?;
    if v.len() != n {
        bail!(
            "--source {spec}: expected {n} comma-separated numbers, got {}",
            v.len()
        );
    }
    Ok(v)
}

/// Builds the source from a SPEC string.
fn source(spec: &str, g: &Grid, o: &Optics) -> anyhow::Result<Source> {
    let (kind, rest) = spec
        .split_once(':')
        .with_context(|| format!("--source {spec:?}: expected KIND:PARAMS"))?;
    let s = match kind {
        "disc" => Source::disc(g, o, nums(spec, rest, 1)?[0])?,
        "annulus" => {
            let v = nums(spec, rest, 2)?;
            Source::annulus(g, o, v[0], v[1])?
        }
        "half" => {
            let v = nums(spec, rest, 2)?;
            Source::half_disc(g, o, v[0], v[1])?
        }
        "ramp" => {
            let v = nums(spec, rest, 2)?;
            Source::ramp(g, o, v[0], v[1])?
        }
        "lobe" => {
            let v = nums(spec, rest, 3)?;
            Source::lobe(g, o, v[0], v[1], v[2])?
        }
        "file" => Source::read(std::path::Path::new(rest), g)?,
        k => bail!("--source: unknown kind {k:?} (disc, annulus, half, ramp, lobe, file)"),
    };
    Ok(s)
}

/// Computes the OTF and writes it.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let grid = Grid::new(args.grid, args.voxel)?;
    let optics = Optics::new(args.wavelength, args.n0, args.na)?;
    let s = source(&args.source, &grid, &optics)?;
    let illum = match args.pair {
        Some(az) => pair(&s, az),
        None => Illumination::Single(s),
    };
    let opts = OtfOptions {
        target: if args.target == "v" {
            Target::V
        } else {
            Target::Dn
        },
        method: if args.method == "reference" {
            Method::Reference
        } else {
            Method::Fast
        },
        pad_z: args.pad_z,
        pad_xy: args.pad_xy,
    };
    let cache = if args.no_cache {
        None
    } else {
        OtfCache::from_env()
    };
    let otf = otf3d_cached(&grid, &optics, &illum, &opts, cache.as_ref(), &g.job)?;
    let [nz, ny, nx] = otf.pad;
    let [dz, dy, dx] = otf.grid.voxel_um();
    let pitch = [
        1.0 / (nz as f64 * dz),
        1.0 / (ny as f64 * dy),
        1.0 / (nx as f64 * dx),
    ];
    let shifted = fftshift(otf.data.view());
    let fgrid = Grid::new(otf.pad, pitch)?;
    let re = Volume::new(fgrid, shifted.map(|v| v.re))?;
    let im = Volume::new(fgrid, shifted.map(|v| v.im))?;
    let mut extra = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        extra.insert(k.to_string(), v);
    };
    put(
        "qobm_kind",
        "otf3d: channels (real, imaginary); DC at centre (fftshift); axes [q_z, q_y, q_x]".into(),
    );
    put("qobm_version", env!("CARGO_PKG_VERSION").into());
    put(
        "frequency_pitch_cycles_per_um",
        format!("{},{},{}", pitch[0], pitch[1], pitch[2]),
    );
    put(
        "grid",
        format!("{},{},{}", args.grid[0], args.grid[1], args.grid[2]),
    );
    put(
        "voxel_um",
        format!("{},{},{}", args.voxel[0], args.voxel[1], args.voxel[2]),
    );
    put("padded_grid", format!("{nz},{ny},{nx}"));
    put("wavelength_um", args.wavelength.to_string());
    put("n0", args.n0.to_string());
    put("na", args.na.to_string());
    put("source", args.source.replace('=', ":"));
    put(
        "pair_azimuth_deg",
        args.pair
            .map(|a| a.to_string())
            .unwrap_or_else(|| "none".into()),
    );
    put("target", args.target.clone());
    put("method", args.method.clone());
    put(
        "pad_z",
        args.pad_z
            .map(|p| p.to_string())
            .unwrap_or_else(|| "default".into()),
    );
    put(
        "pad_xy",
        args.pad_xy
            .map(|p| p.to_string())
            .unwrap_or_else(|| "default".into()),
    );
    put("i0", otf.i0.to_string());
    let wopts = WriteOptions {
        extra,
        ..WriteOptions::default()
    };
    tiff::write(&args.out, &[&re, &im], &wopts)
        .with_context(|| format!("writing {}", args.out.display()))?;
    if !g.quiet {
        let mx = otf.data.iter().fold(0f32, |m, v| m.max(v.norm()));
        println!(
            "wrote {}: OTF {} on padded grid [{nz}, {ny}, {nx}] (requested {:?}), max |T| = {mx:.4e}",
            args.out.display(),
            if otf.pair { "of the pair difference" } else { "of one LED" },
            args.grid
        );
    }
    Ok(())
}
