//! `qobm primitives [NAME]`

/// Arguments of `qobm primitives`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Show only the primitive with this name.
    pub name: Option<String>,
}

/// Prints the registry (name, signature, one-line doc, options with type/default/unit).
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let rt = g.runtime();
    let reg = rt.registry();
    match &args.name {
        None => print!("{}", reg.render()),
        Some(n) => {
            let Some(spec) = reg.get(n) else {
                let names: Vec<&str> = reg.iter().map(|p| p.name).collect();
                anyhow::bail!("no primitive named '{n}'; known: {}", names.join(", "));
            };
            let mut one = qobm_script::Registry::new();
            one.add((**spec).clone());
            print!("{}", one.render());
        }
    }
    Ok(())
}
