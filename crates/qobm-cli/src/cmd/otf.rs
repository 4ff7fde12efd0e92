//! `qobm otf`: compute a 3D OTF and write it as a 2-channel (real, imaginary) TIFF.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use qobm_core::fft::fftshift;
use qobm_core::tiff::{self, WriteOptions};
use qobm_core::{Grid, Optics, Volume};
use qobm_optics::{otf3d_cached, pair, Illumination, OtfCache, Source};
use qobm_script::prims::{core::optics_from, core::optics_spec, optics::otf3d_spec, optics::otf_options};

use super::spec_args::{SpecArgs, SpecSource};

/// The `optics` primitive's declaration (`--wavelength-um`, `--n0`, `--na`).
#[derive(Debug)]
pub struct OpticsSpec;

impl SpecSource for OpticsSpec {
    fn spec() -> qobm_script::PrimitiveSpec {
        optics_spec()
    }
    const ALIASES: &'static [(&'static str, &'static str)] = &[("wavelength_um", "wavelength")];
}

/// The `otf3d` primitive's declaration (`--target`, `--method`, `--pad-z`, `--pad-xy`,
/// `--no-cache`).
#[derive(Debug)]
pub struct Otf3dSpec;

impl SpecSource for Otf3dSpec {
    fn spec() -> qobm_script::PrimitiveSpec {
        otf3d_spec()
    }
}

/// Arguments of `qobm otf`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Grid shape Z,Y,X (voxels).
    #[arg(long, value_parser = parse3::<usize>)]
    pub grid: [usize; 3],
    /// Voxel size DZ,DY,DX in µm (DZ = focal step inside the sample).
    #[arg(long, value_parser = parse3::<f64>)]
    pub voxel: [f64; 3],
    /// The optics, as the `optics` primitive declares them.
    #[command(flatten)]
    pub optics: SpecArgs<OpticsSpec>,
    /// Source: disc:NA_ILL | annulus:NA_IN,NA_OUT | half:NA_ILL,AZ_DEG | ramp:NA_ILL,AZ_DEG |
    /// lobe:CENTRE_NA,AZ_DEG,WIDTH_NA | file:PATH (source.tif, fftshift order).
    #[arg(long)]
    pub source: String,
    /// Opposed pair: the source rotated by this azimuth (°) and by +180°; the OTF of
    /// (I1 − I2)/(I1 + I2). Without it: one LED, the OTF of I/I0 − 1.
    #[arg(long)]
    pub pair: Option<f64>,
    /// The OTF options, as the `otf3d` primitive declares them.
    #[command(flatten)]
    pub otf: SpecArgs<Otf3dSpec>,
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
    let optics = optics_from(&args.optics).map_err(|e| anyhow::anyhow!("{e}"))?;
    let s = source(&args.source, &grid, &optics)?;
    let illum = match args.pair {
        Some(az) => pair(&s, az),
        None => Illumination::Single(s),
    };
    let (opts, use_cache) = otf_options(&args.otf)?;
    let cache = if use_cache {
        OtfCache::from_env()
    } else {
        None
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
    put("wavelength_um", optics.wavelength_um().to_string());
    put("n0", optics.n0().to_string());
    put("na", optics.na().to_string());
    put("source", args.source.replace('=', ":"));
    put(
        "pair_azimuth_deg",
        args.pair
            .map(|a| a.to_string())
            .unwrap_or_else(|| "none".into()),
    );
    put("target", args.otf.str("target")?);
    put("method", args.otf.str("method")?);
    for k in ["pad_z", "pad_xy"] {
        let v = args.otf.opt_i64(k);
        put(k, v.map_or_else(|| "default".into(), |p| p.to_string()));
    }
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
