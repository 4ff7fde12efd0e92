//! The primitive registry: every primitive's name, signature, one-line doc and options.
//!
//! An option set is **declared once**, as a [`PrimitiveSpec`]: each [`OptionSpec`] names
//! its key, type (a choice is an [`OptEnum`], α-like options are [`OptType::FloatOr`]),
//! default, unit, range and the options it conflicts with. From that one declaration
//! come the Rhai options map parser ([`PrimitiveSpec::parse`]: unknown keys, types,
//! ranges, conflicts and defaults), the command-line flags of the `qobm` subcommands that
//! share the option set (built from [`OptionSpec::parse_text`] and the same metadata),
//! `qobm primitives` ([`Registry::render`]) and `docs/PRIMITIVES.md`
//! ([`Registry::render_markdown`]) — so the documentation and the behaviour cannot drift
//! apart.
//!
//! ```
//! use qobm_script::registry::{OptType, OptionSpec, PrimitiveSpec, Registry};
//! let mut reg = Registry::new();
//! let spec = reg.add(
//!     PrimitiveSpec::new("blur", "blur(vol: Volume, opts?: Map) -> Volume", "Gaussian blur")
//!         .option(OptionSpec::new("sigma_um", OptType::Float, "width of the kernel").default(1.0).unit("µm").gt(0.0)),
//! );
//! let mut m = rhai::Map::new();
//! m.insert("sigma".into(), 2.0_f64.into());
//! let err = spec.parse(Some(m)).unwrap_err().to_string();
//! assert!(err.contains("sigma_um"), "{err}");
//! let mut m = rhai::Map::new();
//! m.insert("sigma_um".into(), (-1.0_f64).into());
//! let err = spec.parse(Some(m)).unwrap_err().to_string();
//! assert!(err.contains("'sigma_um' = -1: must be > 0"), "{err}");
//! let opts = spec.parse(None).unwrap();
//! assert_eq!(opts.f64("sigma_um").unwrap(), 1.0);
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::sync::Arc;

use rhai::{Array, Dynamic, EvalAltResult, Map, INT};

/// Result type of every function exposed to Rhai.
pub type RhaiResult<T> = Result<T, Box<EvalAltResult>>;

/// A fixed set of named values: the Rust side of a [`OptType::Choice`] option (like
/// clap's `ValueEnum`). Implement it with [`opt_enum!`](crate::opt_enum), which keeps
/// names and values in one list.
pub trait OptEnum: Copy + 'static {
    /// Accepted names, in the order `qobm primitives` and `--help` list them.
    const NAMES: &'static [&'static str];
    /// The value of each name (parallel to [`OptEnum::NAMES`]; two names may share one).
    const VALUES: &'static [Self];
    /// The value named `s`, if any.
    fn from_name(s: &str) -> Option<Self> {
        Self::NAMES
            .iter()
            .position(|n| *n == s)
            .and_then(|i| Self::VALUES.get(i).copied())
    }
}

/// Implements [`OptEnum`] from one `"name" => value` list:
///
/// ```
/// #[derive(Debug, Clone, Copy, PartialEq)]
/// enum Edge { Zero, Reflect }
/// qobm_script::opt_enum!(Edge { "zero" => Edge::Zero, "reflect" => Edge::Reflect });
/// use qobm_script::registry::OptEnum;
/// assert_eq!(Edge::from_name("reflect"), Some(Edge::Reflect));
/// assert_eq!(Edge::NAMES, &["zero", "reflect"]);
/// ```
#[macro_export]
macro_rules! opt_enum {
    ($ty:ty { $($name:literal => $val:expr),+ $(,)? }) => {
        impl $crate::registry::OptEnum for $ty {
            const NAMES: &'static [&'static str] = &[$($name),+];
            const VALUES: &'static [Self] = &[$($val),+];
        }
    };
}

/// The type of one option value.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum OptType {
    /// A finite real number; integers are accepted and converted.
    Float,
    /// An integer.
    Int,
    /// `true` / `false`.
    Bool,
    /// Any string (a path, a name): never a fixed set of values, which is a `Choice`.
    Str,
    /// One string out of a fixed list (build it with [`OptType::choice`]).
    Choice(&'static [&'static str]),
    /// A finite number, or one string out of a fixed list (e.g. α: a number, `"auto"` or
    /// `"discrepancy"`; build it with [`OptType::float_or`]). The range applies to the
    /// number.
    FloatOr(&'static [&'static str]),
    /// A half-open index range `[start, end]` (two integers).
    Range,
    /// An array of numbers of any length (integers converted to float).
    FloatList,
    /// An array of exactly three numbers, `[z, y, x]` order.
    Vec3,
    /// Any value; the primitive checks it itself (e.g. a Volume or a Source). `name` is
    /// shown in `qobm primitives`. Cannot be given as text (on a command line).
    Any(&'static str),
}

impl OptType {
    /// A choice among the names of `T`.
    pub fn choice<T: OptEnum>() -> OptType {
        OptType::Choice(T::NAMES)
    }
    /// A number or one of the names of `T`.
    pub fn float_or<T: OptEnum>() -> OptType {
        OptType::FloatOr(T::NAMES)
    }
    /// The fixed names a `Choice` or `FloatOr` accepts (empty for other types).
    pub fn choices(&self) -> &'static [&'static str] {
        match self {
            OptType::Choice(c) | OptType::FloatOr(c) => c,
            _ => &[],
        }
    }
}

fn quoted_list(c: &[&str]) -> String {
    c.iter()
        .map(|s| format!("\"{s}\""))
        .collect::<Vec<_>>()
        .join("|")
}

impl fmt::Display for OptType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OptType::Float => f.write_str("float"),
            OptType::Int => f.write_str("int"),
            OptType::Bool => f.write_str("bool"),
            OptType::Str => f.write_str("string"),
            OptType::Choice(c) => f.write_str(&quoted_list(c)),
            OptType::FloatOr(c) => write!(f, "float|{}", quoted_list(c)),
            OptType::Range => f.write_str("[int, int]"),
            OptType::FloatList => f.write_str("[float...]"),
            OptType::Vec3 => f.write_str("[float, float, float]"),
            OptType::Any(n) => f.write_str(n),
        }
    }
}

/// The allowed interval of a numeric option (each end open or closed, or absent).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Range {
    /// Lower end and whether it is included.
    pub min: Option<(f64, bool)>,
    /// Upper end and whether it is included.
    pub max: Option<(f64, bool)>,
}

impl Range {
    /// Whether `x` lies in the interval.
    pub fn contains(&self, x: f64) -> bool {
        let lo = self
            .min
            .is_none_or(|(a, incl)| if incl { x >= a } else { x > a });
        let hi = self
            .max
            .is_none_or(|(b, incl)| if incl { x <= b } else { x < b });
        lo && hi
    }
    /// Whether no end is set.
    pub fn is_unbounded(&self) -> bool {
        self.min.is_none() && self.max.is_none()
    }
}

impl fmt::Display for Range {
    /// `>= 1`, `> 0`, `<= 1`, `in (0, 2)`, `in [0, 1]`; empty when unbounded.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.min, self.max) {
            (None, None) => Ok(()),
            (Some((a, i)), None) => write!(f, "{} {a}", if i { ">=" } else { ">" }),
            (None, Some((b, i))) => write!(f, "{} {b}", if i { "<=" } else { "<" }),
            (Some((a, ia)), Some((b, ib))) => write!(
                f,
                "in {}{a}, {b}{}",
                if ia { "[" } else { "(" },
                if ib { "]" } else { ")" }
            ),
        }
    }
}

/// One named option of a primitive: the single declaration its map parser, the command
/// line and the docs are built from.
#[derive(Debug, Clone)]
pub struct OptionSpec {
    /// Key in the options map, with its unit in the name where ambiguous (`radius_um`);
    /// on the command line `--radius-um`.
    pub name: &'static str,
    /// Accepted type.
    pub ty: OptType,
    /// Value used when the key is absent (`None`: the option is simply absent).
    pub default: Option<Dynamic>,
    /// Whether the key must be given.
    pub required: bool,
    /// Physical unit, e.g. `µm`, `cycles/µm` (empty if dimensionless).
    pub unit: &'static str,
    /// One-line description.
    pub doc: &'static str,
    /// Allowed interval of the number(s) (unbounded by default).
    pub range: Range,
    /// Another option whose value this one must stay strictly below (e.g. `na` below
    /// `n0`), checked when both have a value.
    pub below: Option<&'static str>,
    /// Options that may not be given together with this one.
    pub conflicts: Vec<&'static str>,
}

impl OptionSpec {
    /// An optional option with no default, no unit and no range.
    pub fn new(name: &'static str, ty: OptType, doc: &'static str) -> Self {
        OptionSpec {
            name,
            ty,
            default: None,
            required: false,
            unit: "",
            doc,
            range: Range::default(),
            below: None,
            conflicts: Vec::new(),
        }
    }
    /// Sets the default value.
    pub fn default(mut self, v: impl Into<Dynamic>) -> Self {
        self.default = Some(v.into());
        self
    }
    /// Marks the option as required.
    pub fn required(mut self) -> Self {
        self.required = true;
        self
    }
    /// Sets the unit.
    pub fn unit(mut self, unit: &'static str) -> Self {
        self.unit = unit;
        self
    }
    /// Values must be `>= v`.
    pub fn min(mut self, v: f64) -> Self {
        self.range.min = Some((v, true));
        self
    }
    /// Values must be `> v`.
    pub fn gt(mut self, v: f64) -> Self {
        self.range.min = Some((v, false));
        self
    }
    /// Values must be `<= v`.
    pub fn max(mut self, v: f64) -> Self {
        self.range.max = Some((v, true));
        self
    }
    /// Values must be `< v`.
    pub fn lt(mut self, v: f64) -> Self {
        self.range.max = Some((v, false));
        self
    }
    /// The value must stay strictly below option `other`'s value.
    pub fn below(mut self, other: &'static str) -> Self {
        self.below = Some(other);
        self
    }
    /// This option and `other` may not be given together.
    pub fn conflicts_with(mut self, other: &'static str) -> Self {
        self.conflicts.push(other);
        self
    }

    /// The constraints in words (`> 0`, `in (0, 2)`, `< n0`), empty if none.
    pub fn constraint_text(&self) -> String {
        let mut parts = Vec::new();
        if !self.range.is_unbounded() {
            parts.push(self.range.to_string());
        }
        if let Some(b) = self.below {
            parts.push(format!("< {b}"));
        }
        parts.join(", ")
    }

    /// The default as shown in docs (`"auto"`, `0.72`), if any.
    pub fn default_text(&self) -> Option<String> {
        self.default.as_ref().map(|d| {
            if d.is_string() {
                format!("\"{d}\"")
            } else {
                d.to_string()
            }
        })
    }

    fn out_of_range(&self, prim: &str, x: f64) -> OptionError {
        OptionError::OutOfRange {
            primitive: prim.to_string(),
            key: self.name.to_string(),
            value: x,
            range: self.range.to_string(),
        }
    }

    /// Checks `v` against the type and range and normalises it (ints to floats for
    /// `Float`, ...). `prim` names the primitive in errors.
    pub fn check(&self, prim: &str, v: Dynamic) -> Result<Dynamic, OptionError> {
        let bad = |v: &Dynamic| OptionError::WrongType {
            primitive: prim.to_string(),
            key: self.name.to_string(),
            expected: self.ty.to_string(),
            got: describe(v),
        };
        let num = |v: &Dynamic| -> Option<f64> {
            let x = if let Ok(f) = v.as_float() {
                f
            } else {
                v.as_int().ok()? as f64
            };
            x.is_finite().then_some(x)
        };
        let in_range = |x: f64| {
            if self.range.contains(x) {
                Ok(x)
            } else {
                Err(self.out_of_range(prim, x))
            }
        };
        match &self.ty {
            OptType::Float => {
                let x = num(&v).ok_or_else(|| bad(&v))?;
                Ok(Dynamic::from_float(in_range(x)?))
            }
            OptType::Int => {
                let i = v.as_int().map_err(|_| bad(&v))?;
                in_range(i as f64)?;
                Ok(Dynamic::from_int(i))
            }
            OptType::Bool => v.as_bool().map(Dynamic::from_bool).map_err(|_| bad(&v)),
            OptType::Str => {
                if v.is_string() {
                    Ok(v)
                } else {
                    Err(bad(&v))
                }
            }
            OptType::Choice(choices) => {
                let s = v.clone().into_string().map_err(|_| bad(&v))?;
                if choices.contains(&s.as_str()) {
                    Ok(v)
                } else {
                    Err(OptionError::BadChoice {
                        primitive: prim.to_string(),
                        key: self.name.to_string(),
                        got: s,
                        accepted: choices.iter().map(|s| s.to_string()).collect(),
                    })
                }
            }
            OptType::FloatOr(choices) => {
                if let Ok(s) = v.clone().into_string() {
                    if choices.contains(&s.as_str()) {
                        return Ok(v);
                    }
                    return Err(bad(&v));
                }
                let x = num(&v).ok_or_else(|| bad(&v))?;
                Ok(Dynamic::from_float(in_range(x)?))
            }
            OptType::Range => {
                let a = v.clone().into_array().map_err(|_| bad(&v))?;
                if a.len() != 2 || a.iter().any(|x| !x.is_int()) {
                    return Err(bad(&v));
                }
                Ok(v)
            }
            OptType::FloatList | OptType::Vec3 => {
                let a = v.clone().into_array().map_err(|_| bad(&v))?;
                if matches!(self.ty, OptType::Vec3) && a.len() != 3 {
                    return Err(bad(&v));
                }
                let mut out = Array::with_capacity(a.len());
                for x in &a {
                    let x = num(x).ok_or_else(|| bad(&v))?;
                    out.push(Dynamic::from_float(in_range(x)?));
                }
                Ok(Dynamic::from_array(out))
            }
            OptType::Any(_) => Ok(v),
        }
    }

    /// Parses the option from text (a command-line value): numbers, `true`/`false`,
    /// names, `A,B` index ranges and comma-separated number lists, then checks it like
    /// [`OptionSpec::check`].
    ///
    /// ```
    /// use qobm_script::registry::{OptType, OptionSpec};
    /// let o = OptionSpec::new("tv_iter", OptType::Int, "iterations").min(1.0);
    /// assert_eq!(o.parse_text("reconstruct", "5").unwrap().as_int().unwrap(), 5);
    /// let e = o.parse_text("reconstruct", "0").unwrap_err().to_string();
    /// assert!(e.contains("'tv_iter' = 0: must be >= 1"), "{e}");
    /// ```
    pub fn parse_text(&self, prim: &str, s: &str) -> Result<Dynamic, OptionError> {
        let t = s.trim();
        let bad = || OptionError::WrongType {
            primitive: prim.to_string(),
            key: self.name.to_string(),
            expected: self.ty.to_string(),
            got: format!("\"{t}\""),
        };
        let floats = |t: &str| -> Result<Array, OptionError> {
            t.split(',')
                .map(|x| {
                    x.trim()
                        .parse::<f64>()
                        .map(Dynamic::from_float)
                        .map_err(|_| bad())
                })
                .collect()
        };
        let v = match &self.ty {
            OptType::Float => Dynamic::from_float(t.parse::<f64>().map_err(|_| bad())?),
            OptType::Int => Dynamic::from_int(t.parse::<INT>().map_err(|_| bad())?),
            OptType::Bool => match t {
                "true" | "yes" | "on" => Dynamic::TRUE,
                "false" | "no" | "off" => Dynamic::FALSE,
                _ => return Err(bad()),
            },
            OptType::Str | OptType::Choice(_) => Dynamic::from(t.to_string()),
            OptType::FloatOr(c) if c.contains(&t) => Dynamic::from(t.to_string()),
            OptType::FloatOr(_) => Dynamic::from_float(t.parse::<f64>().map_err(|_| bad())?),
            OptType::Range => {
                let a: Result<Array, _> = t
                    .split(',')
                    .map(|x| x.trim().parse::<INT>().map(Dynamic::from_int))
                    .collect();
                Dynamic::from_array(a.map_err(|_| bad())?)
            }
            OptType::FloatList | OptType::Vec3 => Dynamic::from_array(floats(t)?),
            OptType::Any(_) => {
                return Err(OptionError::NotText {
                    primitive: prim.to_string(),
                    key: self.name.to_string(),
                    ty: self.ty.to_string(),
                })
            }
        };
        self.check(prim, v)
    }
}

/// Short description of a value for error messages: type and value.
fn describe(v: &Dynamic) -> String {
    let t = v.type_name();
    let short = t.rsplit("::").next().unwrap_or(t);
    if v.is_string() || v.is_int() || v.is_float() || v.is_bool() || v.is_array() {
        let s = v.to_string();
        let s = if s.len() > 40 {
            format!("{}...", &s[..s.floor_char_boundary(40)])
        } else {
            s
        };
        let s = if v.is_string() { format!("\"{s}\"") } else { s };
        format!("{short} {s}")
    } else {
        short.to_string()
    }
}

/// An error in a primitive's options map (or in a command-line value of the same option).
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum OptionError {
    /// A key the primitive does not know.
    #[error(
        "{primitive}: unknown option '{key}'; accepted options: {}",
        fmt_list(accepted)
    )]
    UnknownKey {
        /// Primitive name.
        primitive: String,
        /// The key given.
        key: String,
        /// Every key the primitive accepts.
        accepted: Vec<String>,
    },
    /// A value of the wrong type.
    #[error("{primitive}: option '{key}' must be {expected}, got {got}")]
    WrongType {
        /// Primitive name.
        primitive: String,
        /// The key.
        key: String,
        /// The expected type, as printed by `qobm primitives`.
        expected: String,
        /// The value given (type and value).
        got: String,
    },
    /// A number outside the declared range.
    #[error("{primitive}: option '{key}' = {value}: must be {range}")]
    OutOfRange {
        /// Primitive name.
        primitive: String,
        /// The key.
        key: String,
        /// The value given.
        value: f64,
        /// The allowed range, e.g. `>= 1` or `in (0, 2)`.
        range: String,
    },
    /// A value not below the option it must stay below (e.g. `na` >= `n0`).
    #[error("{primitive}: option '{key}' = {value} must be below '{other}' = {other_value}")]
    NotBelow {
        /// Primitive name.
        primitive: String,
        /// The key.
        key: String,
        /// Its value.
        value: f64,
        /// The option it must stay below.
        other: String,
        /// That option's value.
        other_value: f64,
    },
    /// Two options that exclude each other were both given.
    #[error("{primitive}: options '{key}' and '{other}' conflict: give one of them")]
    Conflict {
        /// Primitive name.
        primitive: String,
        /// One key.
        key: String,
        /// The other key.
        other: String,
    },
    /// A string outside the allowed choices.
    #[error(
        "{primitive}: option '{key}' = \"{got}\" is not one of {}",
        fmt_list(accepted)
    )]
    BadChoice {
        /// Primitive name.
        primitive: String,
        /// The key.
        key: String,
        /// The value given.
        got: String,
        /// The allowed values.
        accepted: Vec<String>,
    },
    /// A required key is missing.
    #[error("{primitive}: missing required option '{key}'")]
    Missing {
        /// Primitive name.
        primitive: String,
        /// The key.
        key: String,
    },
    /// An option of a script-only type (a Volume, a Source) given as text.
    #[error("{primitive}: option '{key}' ({ty}) cannot be given as text")]
    NotText {
        /// Primitive name.
        primitive: String,
        /// The key.
        key: String,
        /// Its type.
        ty: String,
    },
}

fn fmt_list(v: &[String]) -> String {
    if v.is_empty() {
        "(none)".into()
    } else {
        v.join(", ")
    }
}

impl From<OptionError> for Box<EvalAltResult> {
    fn from(e: OptionError) -> Self {
        e.to_string().into()
    }
}

/// Everything `qobm primitives` prints about one primitive: its declaration.
#[derive(Debug, Clone)]
pub struct PrimitiveSpec {
    /// Name as called from a script.
    pub name: &'static str,
    /// Signature, e.g. `save(vol: Volume, path: String, opts?: Map) -> ()`. A primitive with
    /// several overloads lists them separated by `\n`.
    pub signature: &'static str,
    /// One-line description (units of the result where they matter).
    pub doc: &'static str,
    /// Accepted keys of the options map (empty: the primitive takes no options map).
    pub options: Vec<OptionSpec>,
}

impl PrimitiveSpec {
    /// A primitive without options.
    pub fn new(name: &'static str, signature: &'static str, doc: &'static str) -> Self {
        PrimitiveSpec {
            name,
            signature,
            doc,
            options: Vec::new(),
        }
    }
    /// Adds one option.
    pub fn option(mut self, o: OptionSpec) -> Self {
        self.options.push(o);
        self
    }
    /// The declaration of option `name`, if any.
    pub fn get(&self, name: &str) -> Option<&OptionSpec> {
        self.options.iter().find(|o| o.name == name)
    }

    /// Parses an options map: unknown keys, wrong types, out-of-range values, conflicting
    /// keys, `below` relations and missing required keys are errors; absent keys take
    /// their default. `None` means "no map given".
    pub fn parse(&self, map: Option<Map>) -> Result<Opts, OptionError> {
        let mut values = BTreeMap::new();
        let mut given = BTreeSet::new();
        let mut map = map.unwrap_or_default();
        for (k, _) in map.iter() {
            if self.get(k.as_str()).is_none() {
                return Err(OptionError::UnknownKey {
                    primitive: self.name.to_string(),
                    key: k.to_string(),
                    accepted: self.options.iter().map(|o| o.name.to_string()).collect(),
                });
            }
        }
        for o in &self.options {
            match map.remove(o.name) {
                Some(v) if !v.is_unit() => {
                    values.insert(o.name, o.check(self.name, v)?);
                    given.insert(o.name);
                }
                _ => {
                    if o.required {
                        return Err(OptionError::Missing {
                            primitive: self.name.to_string(),
                            key: o.name.to_string(),
                        });
                    }
                    if let Some(d) = &o.default {
                        values.insert(o.name, d.clone());
                    }
                }
            }
        }
        for o in &self.options {
            if let Some(&other) = o
                .conflicts
                .iter()
                .find(|c| given.contains(o.name) && given.contains(*c))
            {
                return Err(OptionError::Conflict {
                    primitive: self.name.to_string(),
                    key: o.name.to_string(),
                    other: other.to_string(),
                });
            }
            let num = |k: &str| values.get(k).and_then(|v: &Dynamic| v.as_float().ok());
            if let (Some(b), Some(v)) = (o.below, num(o.name)) {
                if let Some(w) = num(b).filter(|w| v >= *w) {
                    return Err(OptionError::NotBelow {
                        primitive: self.name.to_string(),
                        key: o.name.to_string(),
                        value: v,
                        other: b.to_string(),
                        other_value: w,
                    });
                }
            }
        }
        Ok(Opts {
            primitive: self.name,
            values,
            given,
        })
    }

    /// The text `qobm primitives` prints for this primitive.
    pub fn render(&self) -> String {
        let mut s = String::new();
        for sig in self.signature.lines() {
            s.push_str(&format!("{sig}\n"));
        }
        s.push_str(&format!("    {}\n", self.doc));
        for o in &self.options {
            let mut line = format!("    - {}: {}", o.name, o.ty);
            let c = o.constraint_text();
            if !c.is_empty() {
                line.push_str(&format!(" ({c})"));
            }
            if o.required {
                line.push_str(", required");
            } else if let Some(d) = o.default_text() {
                line.push_str(&format!(" = {d}"));
            }
            if !o.unit.is_empty() {
                line.push_str(&format!(" [{}]", o.unit));
            }
            line.push_str(&format!("  {}", o.doc));
            if !o.conflicts.is_empty() {
                line.push_str(&format!(" (not with {})", o.conflicts.join(", ")));
            }
            s.push_str(&line);
            s.push('\n');
        }
        s
    }

    /// This primitive as a Markdown section (`docs/PRIMITIVES.md`).
    pub fn render_markdown(&self) -> String {
        let cell = |s: &str| s.replace('|', "\\|");
        let mut s = format!(
            "### `{}`\n\n```text\n{}\n```\n\n{}\n",
            self.name, self.signature, self.doc
        );
        if !self.options.is_empty() {
            s.push_str("\n| option | type | default | unit | allowed | description |\n");
            s.push_str("|---|---|---|---|---|---|\n");
            for o in &self.options {
                let default = if o.required {
                    "required".to_string()
                } else {
                    o.default_text().unwrap_or_else(|| "—".into())
                };
                let mut doc = o.doc.to_string();
                if !o.conflicts.is_empty() {
                    doc.push_str(&format!(" (not with {})", o.conflicts.join(", ")));
                }
                s.push_str(&format!(
                    "| `{}` | `{}` | {} | {} | {} | {} |\n",
                    o.name,
                    cell(&o.ty.to_string()),
                    cell(&default),
                    o.unit,
                    cell(&o.constraint_text()),
                    cell(&doc)
                ));
            }
        }
        s
    }
}

/// A [`OptType::FloatOr`] value: the number, or the named choice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FloatOr<T> {
    /// A number (range-checked).
    Float(f64),
    /// One of the names.
    Choice(T),
}

/// Parsed options of one call: every value type- and range-checked, defaults filled in.
///
/// The getters return values for options with a default; asking for an absent option
/// without default is an error naming it (use the `opt_*` getters instead).
#[derive(Debug, Clone)]
pub struct Opts {
    primitive: &'static str,
    values: BTreeMap<&'static str, Dynamic>,
    given: BTreeSet<&'static str>,
}

impl Opts {
    fn need(&self, key: &str) -> Result<&Dynamic, OptionError> {
        self.values.get(key).ok_or_else(|| OptionError::Missing {
            primitive: self.primitive.to_string(),
            key: key.to_string(),
        })
    }
    fn wrong(&self, key: &str, expected: &str) -> OptionError {
        OptionError::WrongType {
            primitive: self.primitive.to_string(),
            key: key.to_string(),
            expected: expected.to_string(),
            got: self.values.get(key).map(describe).unwrap_or_default(),
        }
    }
    /// The primitive these options belong to.
    pub fn primitive(&self) -> &'static str {
        self.primitive
    }
    /// Whether the option has a value (given or default).
    pub fn has(&self, key: &str) -> bool {
        self.values.contains_key(key)
    }
    /// Whether the option was given explicitly (not filled in from its default).
    pub fn given(&self, key: &str) -> bool {
        self.given.contains(key)
    }
    /// The raw value, if any.
    pub fn get(&self, key: &str) -> Option<&Dynamic> {
        self.values.get(key)
    }
    /// A `Float` option.
    pub fn f64(&self, key: &str) -> Result<f64, OptionError> {
        self.need(key)?
            .as_float()
            .map_err(|_| self.wrong(key, "float"))
    }
    /// A `Float` option that may be absent.
    pub fn opt_f64(&self, key: &str) -> Option<f64> {
        self.values.get(key).and_then(|v| v.as_float().ok())
    }
    /// An `Int` option.
    pub fn i64(&self, key: &str) -> Result<i64, OptionError> {
        self.need(key)?.as_int().map_err(|_| self.wrong(key, "int"))
    }
    /// An `Int` option that may be absent.
    pub fn opt_i64(&self, key: &str) -> Option<i64> {
        self.values.get(key).and_then(|v| v.as_int().ok())
    }
    /// An `Int` option declared `>= 0`, as a count or size.
    pub fn usize(&self, key: &str) -> Result<usize, OptionError> {
        let v = self.i64(key)?;
        usize::try_from(v).map_err(|_| OptionError::OutOfRange {
            primitive: self.primitive.to_string(),
            key: key.to_string(),
            value: v as f64,
            range: ">= 0".into(),
        })
    }
    /// An `Int` option declared `>= 0` that may be absent.
    pub fn opt_usize(&self, key: &str) -> Result<Option<usize>, OptionError> {
        if self.has(key) {
            self.usize(key).map(Some)
        } else {
            Ok(None)
        }
    }
    /// A `Bool` option.
    pub fn bool(&self, key: &str) -> Result<bool, OptionError> {
        self.need(key)?
            .as_bool()
            .map_err(|_| self.wrong(key, "bool"))
    }
    /// A `Str` or `Choice` option.
    pub fn str(&self, key: &str) -> Result<String, OptionError> {
        self.need(key)?
            .clone()
            .into_string()
            .map_err(|_| self.wrong(key, "string"))
    }
    /// A `Str` or `Choice` option that may be absent.
    pub fn opt_str(&self, key: &str) -> Option<String> {
        self.values
            .get(key)
            .and_then(|v| v.clone().into_string().ok())
    }
    /// A `Choice` option as its Rust enum.
    pub fn choice<T: OptEnum>(&self, key: &str) -> Result<T, OptionError> {
        let s = self.str(key)?;
        T::from_name(&s).ok_or_else(|| OptionError::BadChoice {
            primitive: self.primitive.to_string(),
            key: key.to_string(),
            got: s,
            accepted: T::NAMES.iter().map(|s| s.to_string()).collect(),
        })
    }
    /// A `FloatOr` option: the number, or the choice as its Rust enum.
    pub fn float_or<T: OptEnum>(&self, key: &str) -> Result<FloatOr<T>, OptionError> {
        if let Ok(x) = self.need(key)?.as_float() {
            return Ok(FloatOr::Float(x));
        }
        self.choice::<T>(key).map(FloatOr::Choice)
    }
    /// A `Range` option `[start, end]`, if given.
    pub fn range(&self, key: &str) -> Option<[INT; 2]> {
        let a = self.values.get(key)?.clone().into_array().ok()?;
        Some([a.first()?.as_int().ok()?, a.get(1)?.as_int().ok()?])
    }
    /// An `Any` option holding a custom type (e.g. a `Source`), if given; an error naming
    /// the option if it holds another type.
    pub fn cast<T: Clone + Send + Sync + 'static>(&self, key: &str) -> RhaiResult<Option<T>> {
        match self.values.get(key) {
            None => Ok(None),
            Some(v) => v.clone().try_cast::<T>().map(Some).ok_or_else(|| {
                let want = std::any::type_name::<T>();
                let want = want.rsplit("::").next().unwrap_or(want);
                format!(
                    "{}: option '{key}' must be {want}, got {}",
                    self.primitive,
                    describe(v)
                )
                .into()
            }),
        }
    }
    /// A `FloatList` or `Vec3` option, if given.
    pub fn floats(&self, key: &str) -> Option<Vec<f64>> {
        let a = self.values.get(key)?.clone().into_array().ok()?;
        a.iter().map(|v| v.as_float().ok()).collect()
    }
    /// A `Vec3` option as `[z, y, x]`, if given.
    pub fn vec3(&self, key: &str) -> Option<[f64; 3]> {
        self.floats(key).and_then(|v| <[f64; 3]>::try_from(v).ok())
    }
    /// Every value that can be written as JSON (numbers, bools, strings, lists; not
    /// Volumes or Sources), given or default: the parameters a provenance record keeps.
    pub fn to_json(&self) -> serde_json::Value {
        let m = self
            .values
            .iter()
            .filter(|(_, v)| {
                v.is_int() || v.is_float() || v.is_bool() || v.is_string() || v.is_array()
            })
            .map(|(k, v)| (k.to_string(), crate::runtime::dynamic_to_json(v)))
            .collect();
        serde_json::Value::Object(m)
    }
}

/// The set of every registered primitive, in registration order.
#[derive(Debug, Default, Clone)]
pub struct Registry {
    prims: Vec<Arc<PrimitiveSpec>>,
    /// Module of each primitive (parallel to `prims`).
    modules: Vec<&'static str>,
    current: &'static str,
}

impl Registry {
    /// An empty registry.
    pub fn new() -> Self {
        Registry::default()
    }
    /// Adds a primitive and returns the shared spec (capture it in the Rhai closure to
    /// parse options). Registering the same name twice replaces the first spec: keep names
    /// unique across domains.
    pub fn add(&mut self, spec: PrimitiveSpec) -> Arc<PrimitiveSpec> {
        let spec = Arc::new(spec);
        if let Some(i) = self.prims.iter().position(|p| p.name == spec.name) {
            tracing::warn!(
                name = spec.name,
                "primitive registered twice; the later spec wins"
            );
            self.prims[i] = spec.clone();
            self.modules[i] = self.current;
        } else {
            self.prims.push(spec.clone());
            self.modules.push(self.current);
        }
        spec
    }
    /// Sets the module name recorded for the primitives added next (the runtime calls
    /// this before each entry of [`crate::prims::MODULES`]).
    pub fn set_module(&mut self, module: &'static str) {
        self.current = module;
    }
    /// The module a primitive was registered by (empty if none was set).
    pub fn module_of(&self, name: &str) -> Option<&'static str> {
        self.prims
            .iter()
            .position(|p| p.name == name)
            .map(|i| self.modules[i])
    }
    /// Looks a primitive up by name.
    pub fn get(&self, name: &str) -> Option<&Arc<PrimitiveSpec>> {
        self.prims.iter().find(|p| p.name == name)
    }
    /// Every primitive, in registration order.
    pub fn iter(&self) -> impl Iterator<Item = &Arc<PrimitiveSpec>> {
        self.prims.iter()
    }
    /// Number of primitives.
    pub fn len(&self) -> usize {
        self.prims.len()
    }
    /// Whether no primitive is registered.
    pub fn is_empty(&self) -> bool {
        self.prims.is_empty()
    }

    /// Human-readable listing (what `qobm primitives` prints).
    pub fn render(&self) -> String {
        let mut s = String::new();
        let mut last = "";
        for (p, &m) in self.prims.iter().zip(&self.modules) {
            if !m.is_empty() && m != last {
                s.push_str(&format!(
                    "{}== {m} ==\n",
                    if last.is_empty() { "" } else { "\n" }
                ));
                last = m;
            }
            s.push_str(&p.render());
        }
        s
    }

    /// The Markdown reference `docs/PRIMITIVES.md` (what `qobm primitives --markdown`
    /// prints), one section per module.
    pub fn render_markdown(&self) -> String {
        let mut s = String::from(
            "# qobm primitives\n\n\
             <!-- Generated from the primitives' option declarations by \
             `qobm primitives --markdown > docs/PRIMITIVES.md`; do not edit by hand \
             (a test fails when this file is stale). -->\n\n\
             Every primitive a protocol can call, with its options map: type, default, unit \
             and allowed values. The `qobm` subcommands that share an option set \
             (`reconstruct`, `simulate`, `otf`) take the same options as flags \
             (`tv_iter` → `--tv-iter`), checked by the same declarations.\n",
        );
        let mut last = "";
        for (p, &m) in self.prims.iter().zip(&self.modules) {
            if m != last {
                s.push_str(&format!("\n## {m}\n"));
                last = m;
            }
            s.push('\n');
            s.push_str(&p.render_markdown());
        }
        s
    }
}
