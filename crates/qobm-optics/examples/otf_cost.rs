//! What an OTF costs at tile sizes: computing it ([`otf3d`], fast method; its half spectrum
//! alone, [`qobm_optics::otf3d_half`]) against storing
//! it in and reading it back from the on-disk cache, to place the cache's entry limit.
//!
//! ```text
//! cargo run --release -p qobm-optics --example otf_cost -- DIR Z,Y,X [Z,Y,X ...]
//! cargo run --release -p qobm-optics --example otf_cost -- --no-cache Z,Y,X ...
//! ```
//!
//! Shapes are the padded shapes (padding 0), voxel 0.5 × 0.119 × 0.119 µm, NA 0.7, λ0
//! 0.72 µm, n0 1.4, the default lobe pair at 0°. `DIR` (a cache directory, emptied first and
//! removed after) is written with one entry per shape.

use std::time::Instant;

use qobm_core::progress::Job;
use qobm_core::{Grid, Optics};
use qobm_optics::{otf3d, otf3d_cached, otf3d_half, pair, OtfCache, OtfOptions, Source};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (dir, shapes) = match args.split_first() {
        Some((d, rest)) if d == "--no-cache" => (None, rest),
        Some((d, rest)) => (Some(std::path::PathBuf::from(d)), rest),
        None => return Err("usage: otf_cost DIR|--no-cache Z,Y,X [Z,Y,X ...]".into()),
    };
    let optics = Optics::new(0.72, 1.4, 0.7)?;
    let opts = OtfOptions {
        pad_z: Some(0),
        pad_xy: Some(0),
        ..Default::default()
    };
    println!("threads: {}", rayon::current_num_threads());
    println!("| shape | entry MB | otf3d s | otf3d_half s | store s | hit s |");
    println!("|---|---|---|---|---|---|");
    for s in shapes {
        let v: Vec<usize> = s
            .split(',')
            .map(|x| x.trim().parse())
            .collect::<Result<_, _>>()?;
        let [nz, ny, nx] = v[..] else {
            return Err(format!("{s}: expected Z,Y,X").into());
        };
        let g = Grid::new([nz, ny, nx], [0.5, 0.119, 0.119])?;
        let il = pair(&Source::default_lobe(&g, &optics)?, 0.0);
        let mb = OtfCache::entry_bytes(&g, &optics, &opts) as f64 / 1e6;
        let t = Instant::now();
        let otf = otf3d(&g, &optics, &il, &opts, &Job::silent())?;
        let compute = t.elapsed().as_secs_f64();
        drop(otf);
        let t = Instant::now();
        drop(otf3d_half(&g, &optics, &il, &opts, &Job::silent())?);
        let half = t.elapsed().as_secs_f64();
        let (store, hit) = match &dir {
            None => (f64::NAN, f64::NAN),
            Some(d) => {
                let _ = std::fs::remove_dir_all(d);
                let c = OtfCache::at(d).with_limits(u64::MAX, u64::MAX);
                let t = Instant::now();
                drop(otf3d_cached(
                    &g,
                    &optics,
                    &il,
                    &opts,
                    Some(&c),
                    &Job::silent(),
                )?);
                let store = t.elapsed().as_secs_f64() - compute;
                let t = Instant::now();
                let h = c.lookup(&g, &optics, &il, &opts).ok_or("no cache hit")?;
                let hit = t.elapsed().as_secs_f64();
                drop(h);
                std::fs::remove_dir_all(d)?;
                (store, hit)
            }
        };
        println!("| {nz}×{ny}×{nx} | {mb:.0} | {compute:.2} | {half:.2} | {store:.2} | {hit:.2} |");
    }
    Ok(())
}
