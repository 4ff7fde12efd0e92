//! Subcommands, one per file. **To add one** (e.g. `otf`):
//!
//! 1. Create `cmd/otf.rs` with
//!    ```ignore
//!    /// Arguments of `qobm otf` (the doc comment of each field is its --help text).
//!    #[derive(clap::Args, Debug)]
//!    pub struct Args { #[arg(long)] pub out: std::path::PathBuf, /* ... */ }
//!
//!    pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
//!        // long kernels take &g.job (progress bar + Ctrl-C); errors bubble up with
//!        // context (`.with_context(|| format!("writing {}", path.display()))`).
//!        Ok(())
//!    }
//!    ```
//! 2. Add one line to the `subcommands!` list below: a doc comment (the one-line help)
//!    and `Otf => otf,`. Nothing else: the macro declares the module, the clap variant
//!    and the dispatch.
//!
//! Exit codes are the binary's, not the subcommand's: `Ok` → 0, `Err` → 1 (printed with
//! its cause chain), usage errors → 2 (clap), an error from a `--timeout`/`--max-ops`
//! limit → 124, an error after Ctrl-C or SIGTERM → 130 (see `main.rs`).

pub mod bench_tikhonov;
pub mod spec_args;

macro_rules! subcommands {
    ($($(#[$doc:meta])* $variant:ident => $module:ident,)*) => {
        $(pub mod $module;)*

        /// Every subcommand.
        #[derive(clap::Subcommand, Debug)]
        pub enum Command {
            $($(#[$doc])* $variant($module::Args),)*
        }

        impl Command {
            /// Runs the chosen subcommand.
            pub fn run(self, g: &crate::Global) -> anyhow::Result<()> {
                match self {
                    $(Command::$variant(a) => $module::run(a, g),)*
                }
            }
        }
    };
}

subcommands! {
    /// Run a Rhai script (protocol) with --set parameters
    Run => run,
    /// Show a TIFF file's shape, pixel type, voxel size, min/max/mean and metadata
    Info => info,
    /// List every script primitive with its signature, options and doc
    Primitives => primitives,
    /// Compute a 3D OTF (first Born, epi-mode) and write it as a (real, imaginary) TIFF
    Otf => otf,
    /// Monte Carlo: MCML slab validation (`mc slab`) and the qOBM source S(u) (`mc source`)
    Mc => mc,
    /// Simulate a qOBM acquisition folder (first-Born or multi-slice, camera noise) of a scene
    Simulate => simulate,
    /// Reconstruct an acquisition folder into dn.tif, ri.tif, previews and provenance
    Reconstruct => reconstruct,
    /// Simulate a bead acquisition and reconstruct it end to end (writes ./qobm-demo)
    Demo => demo,
    /// Benchmarks (`bench recon`: reconstruction speed against error)
    Bench => bench,
    /// Emulate a serial device (arduino-led, mcm3001, xy) on a pseudo-terminal; prints its port
    Emulate => emulate,
    /// Process every acquisition that lands in a folder, exactly once (journal, crash-safe)
    Watch => watch,
    /// Acquire a through-focus stack on a rig (sim, serial devices, folder camera) by a plan
    Acquire => acquire,
    /// Import a format labs already have (labview-bin, hyperstack) as an acquisition folder
    Import => import,
    /// Re-run a recorded run (provenance.json) after checking its inputs; compare every output
    Reproduce => reproduce,
    /// Interactive prompt on the script engine (:help NAME shows a primitive, :quit leaves)
    Repl => repl,
    /// A mosaic on a Slurm cluster or one workstation into one OME-Zarr store (plan, run-task, status, run-local)
    Cluster => cluster,
}
