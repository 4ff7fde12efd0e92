//! `qobm primitives [NAME] [--markdown]`

/// Arguments of `qobm primitives`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Show only the primitive with this name.
    pub name: Option<String>,
    /// Print Markdown (what docs/PRIMITIVES.md holds:
    /// `qobm primitives --markdown > docs/PRIMITIVES.md`).
    #[arg(long)]
    pub markdown: bool,
}

/// Prints the registry (name, signature, one-line doc, options with type, default, unit
/// and allowed values), as text or Markdown — both from the primitives' declarations.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let rt = g.runtime();
    let reg = rt.registry();
    match &args.name {
        None if args.markdown => print!("{}", reg.render_markdown()),
        None => print!("{}", reg.render()),
        Some(n) => {
            let Some(spec) = reg.get(n) else {
                let names: Vec<&str> = reg.iter().map(|p| p.name).collect();
                anyhow::bail!("no primitive named '{n}'; known: {}", names.join(", "));
            };
            if args.markdown {
                print!("{}", spec.render_markdown());
            } else {
                print!("{}", spec.render());
            }
        }
    }
    Ok(())
}
