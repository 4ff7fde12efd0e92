//! `qobm reproduce provenance.json [--out DIR]`: re-runs a recorded run and checks that it
//! gives the same bytes.
//!
//! 1. Every recorded input file is hashed again; a missing or changed one is reported by
//!    name and nothing runs.
//! 2. The recorded outputs still on disk are hashed against the record (a changed one is
//!    a difference).
//! 3. The run is repeated into a fresh folder with the recorded thread count: a script
//!    record re-runs the recorded script text with its `--set` arguments as given; a
//!    record without a script (e.g. `qobm reconstruct`) re-runs its recorded command line.
//!    The run's output folder is the deepest folder holding every recorded output; each
//!    argument naming it or a path inside it is pointed into the fresh folder instead (an
//!    argument must name it: a run that cannot be redirected is refused, so the recorded
//!    outputs are never written over).
//! 4. Every recorded output is compared by SHA-256 with its re-run twin; each difference
//!    is printed as `file: expected …, got …` and the command fails.

use std::path::{Component, Path, PathBuf};

use anyhow::{bail, Context};
use clap::Parser;
use qobm_recon::provenance::{sha256_file, sha256_hex, FileRecord, Provenance};

/// Arguments of `qobm reproduce`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A provenance.json written by `qobm run` (a script) or `qobm reconstruct`.
    pub provenance: PathBuf,
    /// Folder for the re-run's outputs (must not exist or be empty; default: a new
    /// `<output folder>-reproduced-N` beside the recorded one).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// `a/./b/../c` → `a/c`, without touching the file system (a path the run named may not
/// exist any more).
fn normalize(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                if !out.pop() {
                    out.push("..");
                }
            }
            c => out.push(c),
        }
    }
    out
}

/// Resolves the paths of a record against the run's working folder.
struct Resolver {
    cwd: PathBuf,
}

impl Resolver {
    fn abs(&self, p: &Path) -> PathBuf {
        normalize(&self.cwd.join(p))
    }
}

/// The deepest folder holding every output.
fn output_root(outputs: &[FileRecord], r: &Resolver) -> anyhow::Result<PathBuf> {
    let mut paths = outputs.iter().map(|o| r.abs(&o.path));
    let Some(first) = paths.next() else {
        bail!("the record lists no output files: nothing to reproduce");
    };
    let mut root = first.parent().map(Path::to_path_buf).unwrap_or_default();
    for p in paths {
        while !p.starts_with(&root) {
            if !root.pop() {
                break;
            }
        }
    }
    Ok(root)
}

/// Maps paths in the recorded output folder to the fresh folder.
struct Redirect {
    resolver: Resolver,
    from: PathBuf,
    to: PathBuf,
}

impl Redirect {
    /// `value` (a path, possibly quoted) pointed into the fresh folder, if it names the
    /// output folder or a path in it.
    fn path(&self, value: &str) -> Option<String> {
        let (inner, quoted) = match value.strip_prefix('"').and_then(|v| v.strip_suffix('"')) {
            Some(v) => (v, true),
            None => (value, false),
        };
        if inner.is_empty() {
            return None;
        }
        let rel = self.resolver.abs(Path::new(inner));
        let rest = rel.strip_prefix(&self.from).ok()?;
        let new = self.to.join(rest).display().to_string();
        Some(if quoted { format!("\"{new}\"") } else { new })
    }
    /// An argument (`PATH`, `--flag=PATH` or `key=PATH`) with its path redirected.
    fn arg(&self, a: &str) -> Option<String> {
        if let Some(new) = self.path(a) {
            return Some(new);
        }
        let (k, v) = a.split_once('=')?;
        self.path(v).map(|new| format!("{k}={new}"))
    }
}

/// One output that does not match the record.
struct Difference {
    file: PathBuf,
    what: String,
}

fn check_inputs(rec: &Provenance, r: &Resolver) -> anyhow::Result<()> {
    let mut bad = Vec::new();
    for f in &rec.inputs {
        let p = r.abs(&f.path);
        match sha256_file(&p) {
            Ok((sha, _)) if sha == f.sha256 => {}
            Ok((sha, _)) => bad.push(format!(
                "{}: changed since the run (expected sha256 {}, found {sha})",
                p.display(),
                f.sha256
            )),
            Err(e) => bad.push(format!("{}: cannot read ({e})", p.display())),
        }
    }
    if !bad.is_empty() {
        for b in &bad {
            eprintln!("input {b}");
        }
        bail!(
            "{} of {} recorded input file(s) missing or changed (listed above): not re-running",
            bad.len(),
            rec.inputs.len()
        );
    }
    Ok(())
}

/// Compares files against the record: `locate` maps a recorded output to the file to
/// hash; `missing_is_difference` says whether a missing file is a difference (or only a
/// warning).
fn compare(
    outputs: &[FileRecord],
    locate: impl Fn(&FileRecord) -> PathBuf,
    label: &str,
    missing_is_difference: bool,
) -> Vec<Difference> {
    let mut diffs = Vec::new();
    for o in outputs {
        let p = locate(o);
        match sha256_file(&p) {
            Ok((sha, _)) if sha == o.sha256 => {}
            Ok((sha, _)) => diffs.push(Difference {
                file: p,
                what: format!("{label}: expected sha256 {}, got {sha}", o.sha256),
            }),
            Err(_) if !missing_is_difference => {
                tracing::warn!("{}: no longer on disk (compared with the record only)", p.display())
            }
            Err(e) => diffs.push(Difference {
                file: p,
                what: format!("{label}: expected sha256 {}, got no file ({e})", o.sha256),
            }),
        }
    }
    diffs
}

/// A folder that does not exist yet (or is empty) outside `root`, created.
fn fresh_folder(out: Option<&Path>, root: &Path) -> anyhow::Result<PathBuf> {
    let dir = match out {
        Some(d) => std::path::absolute(d).with_context(|| format!("--out {}", d.display()))?,
        None => {
            let name = root.file_name().map(|n| n.to_string_lossy().into_owned());
            let base = name.unwrap_or_else(|| "run".into());
            (1..)
                .map(|k| root.with_file_name(format!("{base}-reproduced-{k}")))
                .find(|d| !d.exists())
                .unwrap_or_else(|| root.join("reproduced"))
        }
    };
    let dir = normalize(&dir);
    if dir.starts_with(root) || root.starts_with(&dir) {
        bail!(
            "--out {}: must lie outside the recorded output folder {}",
            dir.display(),
            root.display()
        );
    }
    if let Ok(mut rd) = std::fs::read_dir(&dir) {
        if rd.next().is_some() {
            bail!("--out {}: not empty (reproduce writes into a fresh folder)", dir.display());
        }
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// Re-runs the recorded script text with its `--set` arguments, redirected.
fn rerun_script(rec: &Provenance, to: &Redirect, g: &crate::Global) -> anyhow::Result<()> {
    let s = &rec.script;
    if sha256_hex(s.text.as_bytes()) != s.sha256 {
        bail!("the recorded script text does not match its recorded sha256 {}", s.sha256);
    }
    let mut sets = Vec::new();
    let mut redirected = false;
    for a in &s.sets {
        let (k, v) = qobm_script::parse_set(a)?;
        let v = match to.path(&v) {
            Some(new) => {
                redirected = true;
                new
            }
            None => v,
        };
        sets.push((k, v));
    }
    if !redirected {
        bail!(
            "no --set argument of the recorded run names its output folder {}: re-running \
             would write over the recorded outputs (recorded --set: {:?})",
            to.from.display(),
            s.sets
        );
    }
    let name = s.path.as_ref().map(|p| p.display().to_string());
    let mut rt = g.runtime();
    rt.run_source(name.as_deref().unwrap_or("script"), &s.text, &sets, &g.job)?;
    Ok(())
}

/// Re-runs the recorded command line (a subcommand that records no script), redirected.
fn rerun_command(rec: &Provenance, to: &Redirect, g: &crate::Global) -> anyhow::Result<()> {
    if rec.command.is_empty() {
        bail!("the record has neither a script nor a command line: cannot re-run it");
    }
    let mut redirected = false;
    let argv: Vec<String> = rec
        .command
        .iter()
        .enumerate()
        .map(|(i, a)| match to.arg(a).filter(|_| i > 0) {
            Some(new) => {
                redirected = true;
                new
            }
            None => a.clone(),
        })
        .collect();
    if !redirected {
        bail!(
            "no argument of the recorded command names its output folder {}: {:?}",
            to.from.display(),
            rec.command
        );
    }
    let cli = crate::Cli::try_parse_from(&argv)
        .with_context(|| format!("the recorded command line {:?}", rec.command))?;
    use super::Command as C;
    match cli.command {
        c @ (C::Reconstruct(_) | C::Simulate(_)) => c.run(g),
        _ => bail!(
            "reproduce re-runs scripts, `qobm reconstruct` and `qobm simulate`, not {:?}",
            rec.tool
        ),
    }
}

/// Checks the inputs, re-runs, compares every output; fails on any difference.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let rec = Provenance::read(&args.provenance)
        .with_context(|| format!("reading {}", args.provenance.display()))?;
    let here = std::env::current_dir().context("the current folder")?;
    let cwd = match &rec.cwd {
        Some(c) => c.clone(),
        None => {
            tracing::warn!("the record has no `cwd`: resolving its paths against {}", here.display());
            here.clone()
        }
    };
    let resolver = Resolver { cwd: cwd.clone() };
    check_inputs(&rec, &resolver)?;
    let root = output_root(&rec.outputs, &resolver)?;
    let mut diffs = compare(&rec.outputs, |o| resolver.abs(&o.path), "recorded output changed", false);
    let fresh = fresh_folder(args.out.as_deref(), &root)?;
    let to = Redirect {
        resolver: Resolver { cwd: cwd.clone() },
        from: root.clone(),
        to: fresh.clone(),
    };
    std::env::set_current_dir(&cwd)
        .with_context(|| format!("entering the run's working folder {}", cwd.display()))?;
    let threads = rec.threads.max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("building the thread pool")?;
    println!(
        "{} input(s) unchanged; re-running into {} with {threads} thread(s)",
        rec.inputs.len(),
        fresh.display()
    );
    pool.install(|| {
        if rec.script.text.is_empty() {
            rerun_command(&rec, &to, g)
        } else {
            rerun_script(&rec, &to, g)
        }
    })
    .with_context(|| format!("re-running the run recorded in {}", args.provenance.display()))?;
    let rerun = |o: &FileRecord| {
        let p = resolver.abs(&o.path);
        fresh.join(p.strip_prefix(&root).unwrap_or(&p))
    };
    diffs.extend(compare(&rec.outputs, rerun, "re-run output", true));
    if diffs.is_empty() {
        println!("reproduced: {} output(s) identical", rec.outputs.len());
        return Ok(());
    }
    for d in &diffs {
        println!("DIFFERS {}: {}", d.file.display(), d.what);
    }
    let names: Vec<String> = diffs.iter().map(|d| d.file.display().to_string()).collect();
    bail!(
        "{} of {} output(s) differ from the record: {}",
        diffs.len(),
        rec.outputs.len(),
        names.join(", ")
    )
}
