//! `qobm info FILE`

use std::path::PathBuf;

use anyhow::Context;
use qobm_script::stats::stats;

/// Arguments of `qobm info`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A TIFF stack (plain, ImageJ hyperstack or BigTIFF).
    pub file: PathBuf,
}

/// Prints shape, pixel type, voxel size, per-channel min/max/mean and the description.
pub fn run(args: Args, _g: &crate::Global) -> anyhow::Result<()> {
    let stack = qobm_core::tiff::read(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    println!("file:     {}", args.file.display());
    println!("format:   {}", if stack.bigtiff { "BigTIFF" } else { "TIFF" });
    println!("dtype:    {}", stack.sample);
    println!("channels: {}", stack.channels.len());
    if let Some(first) = stack.channels.first() {
        let g = first.grid();
        let [nz, ny, nx] = g.shape();
        let [dz, dy, dx] = g.voxel_um();
        println!("shape:    [z, y, x] = [{nz}, {ny}, {nx}]");
        println!("voxel:    [dz, dy, dx] = [{dz}, {dy}, {dx}] µm");
    }
    for (i, ch) in stack.channels.iter().enumerate() {
        let s = stats(ch.view());
        let bad = if s.nonfinite > 0 { format!(", {} non-finite", s.nonfinite) } else { String::new() };
        println!("channel {i}: min {:.6e}, max {:.6e}, mean {:.6e}{bad}", s.min, s.max, s.mean);
        for (k, v) in ch.meta() {
            println!("  meta {k} = {v}");
        }
    }
    match &stack.description {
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
