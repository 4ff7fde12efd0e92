//! Command-line flags built from a primitive's option declaration ([`PrimitiveSpec`]), so
//! a subcommand that shares an option set with a primitive (`qobm reconstruct` and
//! `reconstruct`, `qobm simulate` and `simulate`, `qobm otf` and `otf3d`/`optics`) never
//! re-declares it: each option `tv_iter` becomes `--tv-iter`, its help is the declared doc,
//! unit, range and default, a choice lists its possible values, a value is checked by the
//! declaration while clap parses (so a bad one is a usage error, exit code 2), declared
//! conflicts are clap conflicts, and the parsed values come back as the primitive's
//! [`Opts`] through [`PrimitiveSpec::parse`] — the same parser a script's options map
//! goes through.
//!
//! A `Bool` option with default `true` is the flag `--no-<name>`; one with default `false`
//! is `--<name>`. Options of a script-only type (`OptType::Any`: a Volume, a Source) have
//! no flag; the subcommand adds its own (e.g. `--flat FILE`).

use std::fmt;
use std::marker::PhantomData;
use std::ops::Deref;

use clap::builder::PossibleValuesParser;
use clap::{Arg, ArgAction, ArgMatches, Command};
use qobm_script::rhai::{Dynamic, Map};
use qobm_script::{OptType, OptionSpec, Opts, PrimitiveSpec};

/// Which declaration a [`SpecArgs`] is built from.
pub trait SpecSource {
    /// The primitive's declaration.
    fn spec() -> PrimitiveSpec;
    /// Options that get no flag (the subcommand provides them another way).
    const SKIP: &'static [&'static str] = &[];
    /// Extra visible flag names, `(option, alias)`, kept for older command lines.
    const ALIASES: &'static [(&'static str, &'static str)] = &[];
}

/// The options of [`SpecSource::spec`] as parsed from the command line (flattened into a
/// subcommand's derived `Args`); dereferences to the primitive's [`Opts`].
pub struct SpecArgs<S> {
    opts: Opts,
    _source: PhantomData<S>,
}

impl<S> Deref for SpecArgs<S> {
    type Target = Opts;
    fn deref(&self) -> &Opts {
        &self.opts
    }
}

impl<S> fmt::Debug for SpecArgs<S> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(&self.opts, f)
    }
}

/// A flag name lives as long as the command (clap's builder takes `&'static str` names).
fn leak(s: String) -> &'static str {
    Box::leak(s.into_boxed_str())
}

fn has_flag(o: &OptionSpec, skip: &[&str]) -> bool {
    !matches!(o.ty, OptType::Any(_)) && !skip.contains(&o.name)
}

fn default_true(o: &OptionSpec) -> bool {
    o.default.as_ref().and_then(|d| d.as_bool().ok()) == Some(true)
}

fn value_name(o: &OptionSpec) -> &'static str {
    match o.ty {
        OptType::Float => "NUM",
        OptType::Int => "INT",
        OptType::FloatOr(_) => "NUM|NAME",
        OptType::Range => "START,END",
        OptType::Vec3 => "Z,Y,X",
        OptType::FloatList => "NUM,...",
        OptType::Choice(_) => "NAME",
        _ => "VALUE",
    }
}

/// The help line: doc, then unit, range and default from the declaration.
fn help(o: &OptionSpec) -> String {
    let mut h = o.doc.to_string();
    if !o.unit.is_empty() {
        h.push_str(&format!(" [unit: {}]", o.unit));
    }
    let c = o.constraint_text();
    if let OptType::FloatOr(names) = o.ty {
        let num = if c.is_empty() {
            "a number".to_string()
        } else {
            format!("a number {c}")
        };
        h.push_str(&format!(" [{num}, or one of: {}]", names.join(", ")));
    } else if !c.is_empty() {
        h.push_str(&format!(" [{c}]"));
    }
    if !matches!(o.ty, OptType::Bool) {
        if let Some(d) = &o.default {
            h.push_str(&format!(" [default: {d}]"));
        }
    }
    h
}

/// Adds one flag per option of `spec` (see the module docs).
fn add_args(
    mut cmd: Command,
    spec: &PrimitiveSpec,
    skip: &[&str],
    aliases: &[(&str, &'static str)],
) -> Command {
    for o in spec.options.iter().filter(|o| has_flag(o, skip)) {
        let kebab = o.name.replace('_', "-");
        let mut arg = match o.ty {
            OptType::Bool if default_true(o) => Arg::new(o.name)
                .long(leak(format!("no-{kebab}")))
                .action(ArgAction::SetTrue)
                .help(format!("Do not: {}", o.doc)),
            OptType::Bool => Arg::new(o.name)
                .long(leak(kebab))
                .action(ArgAction::SetTrue)
                .help(o.doc),
            OptType::Choice(names) => Arg::new(o.name)
                .long(leak(kebab))
                .value_name(value_name(o))
                .value_parser(PossibleValuesParser::new(names.iter().copied()))
                .help(help(o)),
            _ => {
                let (prim, decl) = (spec.name, o.clone());
                Arg::new(o.name)
                    .long(leak(kebab))
                    .value_name(value_name(o))
                    .allow_negative_numbers(true)
                    .value_parser(move |s: &str| -> Result<String, String> {
                        decl.parse_text(prim, s)
                            .map(|_| s.to_string())
                            .map_err(|e| e.to_string())
                    })
                    .help(help(o))
            }
        };
        arg = arg.required(o.required);
        for c in &o.conflicts {
            arg = arg.conflicts_with(*c);
        }
        for (_, a) in aliases.iter().filter(|(n, _)| *n == o.name) {
            arg = arg.visible_alias(*a);
        }
        cmd = cmd.arg(arg);
    }
    cmd
}

/// The options given on the command line, parsed by the declaration.
fn from_matches(
    m: &ArgMatches,
    spec: &PrimitiveSpec,
    skip: &[&str],
) -> Result<Opts, qobm_script::OptionError> {
    let mut map = Map::new();
    for o in spec.options.iter().filter(|o| has_flag(o, skip)) {
        if matches!(o.ty, OptType::Bool) {
            if m.get_flag(o.name) {
                map.insert(o.name.into(), Dynamic::from_bool(!default_true(o)));
            }
        } else if let Some(s) = m.get_one::<String>(o.name) {
            map.insert(o.name.into(), o.parse_text(spec.name, s)?);
        }
    }
    spec.parse(Some(map))
}

impl<S: SpecSource> clap::Args for SpecArgs<S> {
    fn augment_args(cmd: Command) -> Command {
        add_args(cmd, &S::spec(), S::SKIP, S::ALIASES)
    }
    fn augment_args_for_update(cmd: Command) -> Command {
        Self::augment_args(cmd)
    }
}

impl<S: SpecSource> clap::FromArgMatches for SpecArgs<S> {
    fn from_arg_matches(m: &ArgMatches) -> Result<Self, clap::Error> {
        let opts = from_matches(m, &S::spec(), S::SKIP).map_err(|e| {
            clap::Error::raw(clap::error::ErrorKind::ValueValidation, format!("{e}\n"))
        })?;
        Ok(SpecArgs {
            opts,
            _source: PhantomData,
        })
    }
    fn update_from_arg_matches(&mut self, m: &ArgMatches) -> Result<(), clap::Error> {
        *self = Self::from_arg_matches(m)?;
        Ok(())
    }
}
