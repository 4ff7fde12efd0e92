//! `qobm bench wide [--field 2048 --planes 208]`: the seed's field size end to end.
//!
//! Writes a four-LED 16-bit (Big)TIFF acquisition of a periodic bead scene — first Born on
//! one periodic cell (OTF without lateral padding, so the cell's data are exactly periodic),
//! the cell repeated laterally, shot noise added, streamed page by page with `StackWriter` —
//! then reconstructs it with Tikhonov (and with `--tv`, TV) through
//! `tile::run::reconstruct_to_dir` — in the `--tile` cores, or with `--auto` as
//! `qobm reconstruct` chooses (Tikhonov on the whole field's lateral band when it fits) —
//! and prints wall time by stage, peak RSS (VmHWM, reset
//! before each run through /proc/self/clear_refs), voxels per second, and the wall time in
//! units of one complex 3D FFT of a padded tile and of one read of the whole input, both
//! measured in this process. The acquisition and outputs are deleted unless `--keep`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use ndarray::{Array3, Axis};
use rand::SeedableRng;
use rand_distr::Distribution;

use qobm_core::fft::{self, Direction};
use qobm_core::progress::Job;
use qobm_core::tiff::{StackReader, StackWriter, StreamKind};
use qobm_core::{Grid, Optics, C32};
use qobm_optics::{otf3d, pair, OtfOptions, Target};
use qobm_recon::pipeline::{default_source, Method, ReconOptions};
use qobm_recon::tile::run::{reconstruct_to_dir, TileRequest, TiledOutput};

/// Arguments of `qobm bench wide`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Lateral field size (voxels, a multiple of the 128-voxel cell).
    #[arg(long, default_value_t = 2048)]
    pub field: usize,
    /// Focus planes.
    #[arg(long, default_value_t = 208)]
    pub planes: usize,
    /// Tile cores "Y,X" (voxels, multiples of 64); the same tile at every field size.
    #[arg(long, default_value = "512,512")]
    pub tile: String,
    /// Memory budget (e.g. 12G; default half of MemTotal).
    #[arg(long)]
    pub max_memory: Option<String>,
    /// Force this overlap (voxels per side) instead of the estimator's data-weighted reach.
    #[arg(long)]
    pub overlap: Option<usize>,
    /// Let the reconstruction choose as `qobm reconstruct` does: Tikhonov on the whole
    /// field's lateral band when that fits the budget, else tiles. `--tile` (with
    /// `--overlap`, default 128) then only sets the tile whose FFT is the time unit.
    #[arg(long)]
    pub auto: bool,
    /// Largest side (voxels) of the central region α and the overlap are measured on.
    #[arg(long, default_value_t = qobm_recon::tile::run::PROBE_MAX)]
    pub probe: usize,
    /// Also reconstruct with TV (defaults) and report its time and peak.
    #[arg(long)]
    pub tv: bool,
    /// Working folder (created; a temporary one by default).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Keep the acquisition and the outputs.
    #[arg(long)]
    pub keep: bool,
}

const CELL: usize = 128;
const VOXEL: [f64; 3] = [0.5, 0.119, 0.119];
const PHOTONS: f64 = 20000.0;
const OFFSET: f64 = 100.0;

/// First-Born normalised differences of the two opposed pairs (0°, 90°) of a periodic cell
/// of beads.
fn cell_differences(nz: usize, optics: &Optics, job: &Job) -> anyhow::Result<Vec<Array3<f32>>> {
    let g = Grid::new([nz, CELL, CELL], VOXEL)?;
    let beads = [(0.3, 0.25, 0.3, 1.5), (0.5, 0.7, 0.6, 2.0), (0.6, 0.2, 0.8, 1.2)];
    let x = Array3::from_shape_fn((nz, CELL, CELL), |(z, y, xi)| {
        let mut v = 0f32;
        for &(fz, fy, fx, r) in &beads {
            let per = |i: usize, f: f64, n: usize, d: f64| {
                let t = i as f64 - f * n as f64;
                let t = t - (t / n as f64).round() * n as f64; // periodic distance
                t * d
            };
            let dz = (z as f64 - fz * nz as f64) * VOXEL[0];
            let (dy, dx) = (per(y, fy, CELL, VOXEL[1]), per(xi, fx, CELL, VOXEL[2]));
            if (dz * dz + dy * dy + dx * dx).sqrt() <= r {
                v += 0.01;
            }
        }
        v
    });
    let src = default_source(&g, optics)?;
    let oo = OtfOptions {
        target: Target::Dn,
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    [0.0, 90.0]
        .iter()
        .map(|&az| Ok(otf3d(&g, optics, &pair(&src, az), &oo, job)?.apply(x.view())?))
        .collect()
}

/// Writes the acquisition folder: four 16-bit stacks page by page, the manifest last.
fn write_acquisition(dir: &Path, field: usize, d: &[Array3<f32>]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let nz = d[0].dim().0;
    let mut leds = String::new();
    for (k, name, az, sign) in [
        (0, "a", 0.0, 1.0),
        (1, "b", 90.0, 1.0),
        (0, "c", 180.0, -1.0),
        (1, "e", 270.0, -1.0),
    ] {
        let file = format!("led_{name}.tif");
        let path = dir.join(&file);
        let mut w = StackWriter::create(&path, [field, field], StreamKind::U16, VOXEL, nz)?;
        let mut page = vec![0u16; field * field];
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(k as u64 * 2 + (sign > 0.0) as u64);
        let normal = rand_distr::StandardNormal;
        for (z, plane) in d[k].axis_iter(Axis(0)).enumerate() {
            for (i, p) in page.iter_mut().enumerate() {
                let (y, x) = (i / field, i % field);
                let i0 = PHOTONS * (1.0 + sign * plane[[y % CELL, x % CELL]] as f64);
                let n: f64 = normal.sample(&mut rng);
                *p = (OFFSET + i0 + i0.sqrt() * n).round().clamp(0.0, 65535.0) as u16;
            }
            w.push_u16(&page).with_context(|| format!("{}: plane {z}", path.display()))?;
        }
        w.finish()?;
        leds += &format!("[[leds]]\nname = \"{name}\"\nazimuth_deg = {az:.1}\nstack = \"{file}\"\n\n");
    }
    let manifest = format!(
        "format = \"qobm-acquisition/1\"\ncomplete = true\n\n[optics]\nwavelength_um = 0.72\nn0 = 1.4\nna = 0.7\n\n\
         [grid]\ndx_um = {}\ndy_um = {}\ndz_um = {}\n\n{leds}[camera]\noffset_adu = {OFFSET:.1}\n",
        VOXEL[2], VOXEL[1], VOXEL[0]
    );
    qobm_core::atomic::write_bytes(&dir.join("acquisition.toml"), manifest.as_bytes())?;
    Ok(())
}

/// Seconds to read every plane of every stack once.
fn read_once(dir: &Path) -> anyhow::Result<f64> {
    let t = Instant::now();
    for name in ["a", "b", "c", "e"] {
        let mut r = StackReader::open(&dir.join(format!("led_{name}.tif")))?;
        for z in 0..r.header().shape[0] {
            std::hint::black_box(r.read_plane_u16(z)?);
        }
    }
    Ok(t.elapsed().as_secs_f64())
}

/// Runs the benchmark.
pub fn run(a: Args, g: &crate::Global) -> anyhow::Result<()> {
    let tmp = a.dir.is_none();
    let dir = match &a.dir {
        Some(d) => d.clone(),
        None => tempfile_dir()?,
    };
    let r = bench(&a, &dir, g);
    // the acquisition (GBs) goes whatever happened, unless asked to keep it
    if !a.keep && (tmp || r.is_ok()) {
        let _ = std::fs::remove_dir_all(&dir);
    }
    r
}

fn bench(a: &Args, dir: &Path, g: &crate::Global) -> anyhow::Result<()> {
    if a.field == 0 || !a.field.is_multiple_of(CELL) || a.planes == 0 {
        anyhow::bail!("--field must be a positive multiple of {CELL} and --planes positive");
    }
    let acq = dir.join("acq");
    let optics = Optics::new(0.72, 1.4, 0.7)?;
    let t = Instant::now();
    let d = cell_differences(a.planes, &optics, &g.job)?;
    write_acquisition(&acq, a.field, &d)?;
    drop(d);
    let t_write = t.elapsed().as_secs_f64();
    let t_read = read_once(&acq)?;
    let mut core = a.tile.split(',').map(|v| v.trim().parse::<usize>());
    let core = match (core.next(), core.next(), core.next()) {
        (Some(Ok(y)), Some(Ok(x)), None) => [y, x],
        _ => anyhow::bail!("--tile {:?}: expected Y,X", a.tile),
    };
    let budget = match &a.max_memory {
        Some(s) => qobm_recon::tile::parse_size(s)?,
        None => qobm_recon::tile::default_budget(),
    };
    let voxels = (a.field * a.field * a.planes) as f64;
    println!(
        "bench wide: {}×{}×{} ({:.0} M voxels per LED), input written in {t_write:.1} s, read once in {t_read:.2} s",
        a.planes,
        a.field,
        a.field,
        voxels / 1e6
    );
    let methods: &[Method] = if a.tv { &[Method::Tikhonov, Method::Tv] } else { &[Method::Tikhonov] };
    let mut tile_shape = None;
    let mut prov_overlap = None;
    let mut rows = Vec::new();
    for &m in methods {
        let opts = ReconOptions {
            method: m,
            ..Default::default()
        };
        let req = TileRequest {
            core: (!a.auto).then_some(core),
            probe_max: a.probe,
            overlap: if a.auto { None } else { a.overlap },
            ..TileRequest::with_budget(budget)
        };
        let out = TiledOutput {
            dir: dir.join(format!("out_{m:?}").to_lowercase()),
            format: qobm_core::blocks::OutputFormat::Tiff,
            params: serde_json::json!({"bench": "wide", "method": format!("{m:?}")}),
        };
        // best effort: without clear_refs the peak includes what came before
        let _ = std::fs::write("/proc/self/clear_refs", "5");
        let t = Instant::now();
        let (r, _) = reconstruct_to_dir(&acq, &opts, &req, &out, None, &g.job)?.context(
            "the field fits the budget untiled: this bench measures the tiled or band-limited path (lower --max-memory)",
        )?;
        let wall = t.elapsed().as_secs_f64();
        let peak = crate::cmd::reconstruct::peak_rss_kb().unwrap_or(0);
        let prov: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.dir.join("provenance.json"))?)?;
        // the tile pad covers the larger of the two overlaps (one is 0 when the field is
        // a single tile across)
        if prov["tiling"]["whole_field_band_limited"] == true {
            // no tile was solved: the unit is the tile --tile and --overlap describe
            let ov = a.overlap.unwrap_or(128);
            prov_overlap = prov_overlap.or(Some(ov));
            tile_shape = tile_shape.or(Some(vec![a.planes, core[0] + 2 * ov, core[1] + 2 * ov]));
        } else {
            prov_overlap = prov["tiling"]["overlap_yx"]
                .as_array()
                .and_then(|v| v.iter().filter_map(|x| x.as_u64()).max())
                .map(|v| v as usize);
            tile_shape = prov["tiling"]["tile_shape_zyx"].as_array().map(|v| {
                v.iter().filter_map(|x| x.as_u64()).map(|x| x as usize).collect::<Vec<_>>()
            });
        }
        // the per-plane seam lists stay in the provenance; the line gives their summary
        let mut tiling = prov["tiling"].clone();
        if let Some(t) = tiling.as_object_mut() {
            t.remove("seams");
        }
        rows.push((m, wall, peak, r.timings.clone(), tiling, r.seams.clone()));
    }
    // one complex 3D FFT of a padded tile
    let ts = tile_shape.context("no tile shape in the provenance")?;
    let ts = [ts[0], ts[1], ts[2]];
    let z = qobm_recon::tile::solve_shape(ts, VOXEL, &optics, Some(0))?[0];
    let ov = prov_overlap.unwrap_or(0);
    let p = qobm_recon::tile::tile_pad_xy(ts, VOXEL, &optics, Some(0), ov)?;
    let pad = [z, ts[1] + p, ts[2] + p];
    let mut buf = Array3::<C32>::from_elem((pad[0], pad[1], pad[2]), C32::new(1.0, 0.5));
    fft::fft3(&mut buf, Direction::Forward);
    let t = Instant::now();
    fft::fft3(&mut buf, Direction::Forward);
    let t_fft = t.elapsed().as_secs_f64();
    drop(buf);
    println!("one complex 3D FFT of a padded tile {pad:?}: {t_fft:.2} s");
    for (m, wall, peak, timings, tiling, seam) in rows {
        let st: Vec<String> = timings.iter().map(|(k, v)| format!("{k} {v:.1} s")).collect();
        println!(
            "{m:?}: wall {wall:.1} s ({}), peak RSS {:.2} GiB, {:.2} M voxels/s, {:.1} tile FFTs, {:.1} input reads, seam ratio {}; tiling {tiling}",
            st.join(", "),
            peak as f64 / (1u64 << 20) as f64,
            voxels / wall / 1e6,
            wall / t_fft,
            wall / t_read,
            seam.as_ref().map_or("-".to_string(), |r| r.summary()),
        );
    }
    Ok(())
}

/// A fresh folder under the system temp dir.
fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("qobm-bench-wide-{}", std::process::id()));
    std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    Ok(d)
}
