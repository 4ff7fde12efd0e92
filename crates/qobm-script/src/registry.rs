//! The primitive registry: every primitive's name, signature, one-line doc and options.
//!
//! A primitive is registered in two halves that live side by side in its
//! `prims/<domain>.rs` file: its [`PrimitiveSpec`] goes into the [`Registry`] (which
//! `qobm primitives` prints), and its Rust function goes into the Rhai engine. Options
//! arrive as a Rhai map and are parsed **only** by [`PrimitiveSpec::parse`], which rejects
//! unknown keys (listing the accepted ones), checks types and applies the defaults, so a
//! primitive's documentation and its behaviour cannot drift apart.
//!
//! ```
//! use qobm_script::registry::{OptType, OptionSpec, PrimitiveSpec, Registry};
//! let mut reg = Registry::new();
//! let spec = reg.add(
//!     PrimitiveSpec::new("blur", "blur(vol: Volume, opts?: Map) -> Volume", "Gaussian blur")
//!         .option(OptionSpec::new("sigma_um", OptType::Float, "width of the kernel").default(1.0).unit("µm")),
//! );
//! let mut m = rhai::Map::new();
//! m.insert("sigma".into(), 2.0_f64.into());
//! let err = spec.parse(Some(m)).unwrap_err().to_string();
//! assert!(err.contains("sigma_um"), "{err}");
//! let opts = spec.parse(None).unwrap();
//! assert_eq!(opts.f64("sigma_um").unwrap(), 1.0);
//! ```

use std::collections::BTreeMap;
use std::fmt;
use std::sync::Arc;

use rhai::{Array, Dynamic, EvalAltResult, Map, INT};

/// Result type of every function exposed to Rhai.
pub type RhaiResult<T> = Result<T, Box<EvalAltResult>>;

/// The type of one option value.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum OptType {
    /// A real number; integers are accepted and converted.
    Float,
    /// An integer.
    Int,
    /// `true` / `false`.
    Bool,
    /// Any string.
    Str,
    /// One string out of a fixed list.
    Choice(&'static [&'static str]),
    /// A half-open index range `[start, end]` (two integers).
    Range,
    /// An array of numbers of any length (integers converted to float).
    FloatList,
    /// An array of exactly three numbers, `[z, y, x]` order.
    Vec3,
    /// Any value; the primitive checks it itself (e.g. a Volume or a Source). `name` is
    /// shown in `qobm primitives`.
    Any(&'static str),
}

impl fmt::Display for OptType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OptType::Float => f.write_str("float"),
            OptType::Int => f.write_str("int"),
            OptType::Bool => f.write_str("bool"),
            OptType::Str => f.write_str("string"),
            OptType::Choice(c) => write!(
                f,
                "{}",
                c.iter()
                    .map(|s| format!("\"{s}\""))
                    .collect::<Vec<_>>()
                    .join("|")
            ),
            OptType::Range => f.write_str("[int, int]"),
            OptType::FloatList => f.write_str("[float...]"),
            OptType::Vec3 => f.write_str("[float, float, float]"),
            OptType::Any(n) => f.write_str(n),
        }
    }
}

/// One named option of a primitive.
#[derive(Debug, Clone)]
pub struct OptionSpec {
    /// Key in the options map, with its unit in the name where ambiguous (`radius_um`).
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
}

impl OptionSpec {
    /// An optional option with no default and no unit.
    pub fn new(name: &'static str, ty: OptType, doc: &'static str) -> Self {
        OptionSpec {
            name,
            ty,
            default: None,
            required: false,
            unit: "",
            doc,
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

    /// Checks `v` against the type and normalises it (ints to floats for `Float`, ...).
    fn check(&self, prim: &str, v: Dynamic) -> Result<Dynamic, OptionError> {
        let bad = |v: &Dynamic| OptionError::WrongType {
            primitive: prim.to_string(),
            key: self.name.to_string(),
            expected: self.ty.to_string(),
            got: describe(v),
        };
        let num = |v: &Dynamic| -> Option<f64> {
            if let Ok(f) = v.as_float() {
                Some(f)
            } else {
                v.as_int().ok().map(|i| i as f64)
            }
        };
        match &self.ty {
            OptType::Float => num(&v).map(Dynamic::from_float).ok_or_else(|| bad(&v)),
            OptType::Int => v.as_int().map(Dynamic::from_int).map_err(|_| bad(&v)),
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
                let out: Option<Array> =
                    a.iter().map(|x| num(x).map(Dynamic::from_float)).collect();
                out.map(Dynamic::from_array).ok_or_else(|| bad(&v))
            }
            OptType::Any(_) => Ok(v),
        }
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

/// An error in a primitive's options map.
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

/// Everything `qobm primitives` prints about one primitive.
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

    /// Parses an options map: unknown keys, wrong types and missing required keys are
    /// errors; absent keys take their default. `None` means "no map given".
    pub fn parse(&self, map: Option<Map>) -> Result<Opts, OptionError> {
        let mut values = BTreeMap::new();
        let mut map = map.unwrap_or_default();
        for (k, _) in map.iter() {
            if !self.options.iter().any(|o| o.name == k.as_str()) {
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
        Ok(Opts {
            primitive: self.name,
            values,
        })
    }
}

/// Parsed options of one call: every value type-checked, defaults filled in.
///
/// The getters return `Ok(None)`-free values for options with a default; asking for an
/// absent option without default is an error naming it (use the `opt_*` getters instead).
#[derive(Debug, Clone)]
pub struct Opts {
    primitive: &'static str,
    values: BTreeMap<&'static str, Dynamic>,
}

impl Opts {
    fn need(&self, key: &str) -> RhaiResult<&Dynamic> {
        self.values
            .get(key)
            .ok_or_else(|| format!("{}: missing option '{key}'", self.primitive).into())
    }
    /// Whether the option has a value (given or default).
    pub fn has(&self, key: &str) -> bool {
        self.values.contains_key(key)
    }
    /// The raw value, if any.
    pub fn get(&self, key: &str) -> Option<&Dynamic> {
        self.values.get(key)
    }
    /// A `Float` option.
    pub fn f64(&self, key: &str) -> RhaiResult<f64> {
        Ok(self.need(key)?.as_float()?)
    }
    /// A `Float` option that may be absent.
    pub fn opt_f64(&self, key: &str) -> Option<f64> {
        self.values.get(key).and_then(|v| v.as_float().ok())
    }
    /// An `Int` option.
    pub fn i64(&self, key: &str) -> RhaiResult<i64> {
        Ok(self.need(key)?.as_int()?)
    }
    /// An `Int` option that may be absent.
    pub fn opt_i64(&self, key: &str) -> Option<i64> {
        self.values.get(key).and_then(|v| v.as_int().ok())
    }
    /// A `Bool` option.
    pub fn bool(&self, key: &str) -> RhaiResult<bool> {
        Ok(self.need(key)?.as_bool()?)
    }
    /// A `Str` or `Choice` option.
    pub fn str(&self, key: &str) -> RhaiResult<String> {
        Ok(self.need(key)?.clone().into_string()?)
    }
    /// A `Str` or `Choice` option that may be absent.
    pub fn opt_str(&self, key: &str) -> Option<String> {
        self.values
            .get(key)
            .and_then(|v| v.clone().into_string().ok())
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
            for sig in p.signature.lines() {
                s.push_str(&format!("{sig}\n"));
            }
            s.push_str(&format!("    {}\n", p.doc));
            for o in &p.options {
                let mut line = format!("    - {}: {}", o.name, o.ty);
                if o.required {
                    line.push_str(", required");
                } else if let Some(d) = &o.default {
                    let d = if d.is_string() {
                        format!("\"{d}\"")
                    } else {
                        d.to_string()
                    };
                    line.push_str(&format!(" = {d}"));
                }
                if !o.unit.is_empty() {
                    line.push_str(&format!(" [{}]", o.unit));
                }
                line.push_str(&format!("  {}\n", o.doc));
                s.push_str(&line);
            }
        }
        s
    }
}
