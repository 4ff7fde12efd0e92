//! Running scripts: the engine with every primitive, `--set` parameters, errors with
//! `file:line:column`, cancellation, bounds on a run ([`Limits`]) and interactive
//! sessions ([`Session`]).

use std::path::Path;
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use qobm_core::progress::Job;
use rhai::{Dynamic, Engine, EvalAltResult, Map, Position, Scope, AST};

use crate::{prims, values, Ctx, Provenance, Registry};

/// What went wrong in a script run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The script file could not be read.
    Io,
    /// The script does not parse.
    Syntax,
    /// An error while running (a `throw`, a failing primitive, a type error...).
    Runtime,
    /// The run was cancelled (Ctrl-C, SIGTERM, or the caller's [`Job::cancel`]).
    Cancelled,
    /// The run performed more script operations than [`Limits::max_ops`].
    MaxOps,
    /// The run lasted longer than [`Limits::timeout`].
    Timeout,
    /// A `--set key=value` argument is malformed.
    BadSet,
}

/// An error from a script run. Displays as `file:line:column: message` when the position
/// is known, then the script call stack (`in call to 'f' at file:line:column`).
#[derive(Debug, Clone)]
pub struct ScriptError {
    /// Category.
    pub kind: ErrorKind,
    /// Script file (or source name).
    pub file: String,
    /// 1-based line, if known.
    pub line: Option<usize>,
    /// 1-based column, if known.
    pub column: Option<usize>,
    /// The message, without position.
    pub message: String,
    /// Script functions the error passed through, innermost last.
    pub call_stack: Vec<String>,
}

impl std::fmt::Display for ScriptError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (self.line, self.column) {
            (Some(l), Some(c)) => write!(f, "{}:{l}:{c}: ", self.file)?,
            (Some(l), None) => write!(f, "{}:{l}: ", self.file)?,
            _ => write!(f, "{}: ", self.file)?,
        }
        match self.kind {
            ErrorKind::Syntax => write!(f, "syntax error: {}", self.message)?,
            _ => f.write_str(&self.message)?,
        }
        for c in &self.call_stack {
            write!(f, "\n  {c}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ScriptError {}

fn pos_parts(p: Position) -> (Option<usize>, Option<usize>) {
    (p.line(), p.position())
}

fn fmt_pos(file: &str, p: Position) -> String {
    match (p.line(), p.position()) {
        (Some(l), Some(c)) => format!("{file}:{l}:{c}"),
        (Some(l), None) => format!("{file}:{l}"),
        _ => file.to_string(),
    }
}

impl ScriptError {
    fn from_rhai(file: &str, err: EvalAltResult) -> ScriptError {
        let mut stack = Vec::new();
        let mut err = err;
        // Descend to the innermost error: its position is where the failure happened.
        loop {
            match err {
                EvalAltResult::ErrorInFunctionCall(name, src, inner, pos) => {
                    let f = if src.is_empty() {
                        file.to_string()
                    } else {
                        src
                    };
                    stack.push(format!("in call to '{name}' at {}", fmt_pos(&f, pos)));
                    err = *inner;
                }
                EvalAltResult::ErrorInModule(name, inner, pos) => {
                    stack.push(format!("in module '{name}' at {}", fmt_pos(file, pos)));
                    err = *inner;
                }
                other => {
                    err = other;
                    break;
                }
            }
        }
        stack.reverse();
        let pos = err.take_position();
        let (line, column) = pos_parts(pos);
        let kind = match &err {
            EvalAltResult::ErrorTerminated(..) => ErrorKind::Cancelled,
            EvalAltResult::ErrorParsing(..) => ErrorKind::Syntax,
            _ => ErrorKind::Runtime,
        };
        let message = match &err {
            EvalAltResult::ErrorRuntime(v, _) => {
                if v.is_unit() {
                    "runtime error".to_string()
                } else {
                    v.to_string()
                }
            }
            EvalAltResult::ErrorTerminated(..) => "cancelled".to_string(),
            EvalAltResult::ErrorParsing(p, _) => p.to_string(),
            e => e.to_string(),
        };
        ScriptError {
            kind,
            file: file.to_string(),
            line,
            column,
            message,
            call_stack: stack,
        }
    }
}

/// Parses a `--set` value: integer, then float, then `true`/`false`, else string
/// (surrounding double quotes force a string: `--set name="42"`).
///
/// ```
/// use qobm_script::parse_set_value;
/// assert_eq!(parse_set_value("3").as_int().unwrap(), 3);
/// assert_eq!(parse_set_value("1e-3").as_float().unwrap(), 1e-3);
/// assert!(parse_set_value("true").as_bool().unwrap());
/// assert_eq!(parse_set_value("\"42\"").into_string().unwrap(), "42");
/// assert_eq!(parse_set_value("out/dir").into_string().unwrap(), "out/dir");
/// ```
pub fn parse_set_value(v: &str) -> Dynamic {
    if v.len() >= 2 && v.starts_with('"') && v.ends_with('"') {
        return Dynamic::from(v[1..v.len() - 1].to_string());
    }
    if let Ok(i) = v.parse::<rhai::INT>() {
        return Dynamic::from_int(i);
    }
    if let Ok(f) = v.parse::<rhai::FLOAT>() {
        if f.is_finite() {
            return Dynamic::from_float(f);
        }
    }
    match v {
        "true" => Dynamic::from_bool(true),
        "false" => Dynamic::from_bool(false),
        _ => Dynamic::from(v.to_string()),
    }
}

/// Splits `key=value` (the `--set` syntax); the key must be a script identifier.
pub fn parse_set(arg: &str) -> Result<(String, String), ScriptError> {
    let bad = |reason: &str| ScriptError {
        kind: ErrorKind::BadSet,
        file: "--set".into(),
        line: None,
        column: None,
        message: format!("'{arg}': {reason}"),
        call_stack: vec![],
    };
    let (k, v) = arg
        .split_once('=')
        .ok_or_else(|| bad("expected key=value"))?;
    let mut chars = k.chars();
    let ok_start = chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_');
    if !ok_start || !chars.all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return Err(bad(
            "the key must be an identifier (letters, digits, _; not starting with a digit)",
        ));
    }
    Ok((k.to_string(), v.to_string()))
}

/// Bounds on one run, for unattended use (`qobm run --max-ops N --timeout SECONDS`).
///
/// `max_ops` counts Rhai operations (each expression, statement and function call is
/// one); a run past it stops at once with [`ErrorKind::MaxOps`]. `timeout` is wall-clock
/// time from the start of the run: when it passes, the run's [`Job`] is cancelled, which
/// stops the script within 256 operations and a running primitive at its next
/// cancellation check, with [`ErrorKind::Timeout`].
///
/// ```
/// use std::time::Duration;
/// use qobm_script::{ErrorKind, Limits, Runtime};
/// let job = qobm_core::progress::Job::silent();
/// let mut rt = Runtime::new();
/// rt.set_limits(Limits { max_ops: Some(10_000), timeout: None });
/// let e = rt.run_source("spin", "loop {}", &[], &job).unwrap_err();
/// assert_eq!(e.kind, ErrorKind::MaxOps);
/// rt.set_limits(Limits { max_ops: None, timeout: Some(Duration::from_millis(50)) });
/// let e = rt.run_source("spin", "loop {}", &[], &job).unwrap_err();
/// assert_eq!(e.kind, ErrorKind::Timeout);
/// assert!(job.is_cancelled(), "a timeout cancels the run's job");
/// ```
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Limits {
    /// Stop after this many script operations (`None`: no bound).
    pub max_ops: Option<u64>,
    /// Stop after this much wall-clock time (`None`: no bound).
    pub timeout: Option<Duration>,
}

const HIT_NONE: u8 = 0;
const HIT_MAX_OPS: u8 = 1;
const HIT_TIMEOUT: u8 = 2;

/// What the engine's progress callback and the timeout watchdog share: the operation
/// bound of the current run and which limit (if any) stopped it.
#[derive(Debug)]
struct Guard {
    max_ops: AtomicU64,
    hit: AtomicU8,
}

impl Guard {
    fn hit(&self, what: u8) {
        let _ = self
            .hit
            .compare_exchange(HIT_NONE, what, Ordering::SeqCst, Ordering::SeqCst);
    }
}

/// Cancels `job` when `timeout` passes, unless dropped first.
struct Watchdog {
    stop: Option<mpsc::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Watchdog {
    fn start(timeout: Option<Duration>, guard: &Arc<Guard>, job: &Job) -> Watchdog {
        let Some(t) = timeout else {
            return Watchdog {
                stop: None,
                thread: None,
            };
        };
        let (tx, rx) = mpsc::channel::<()>();
        let (guard, job) = (guard.clone(), job.clone());
        let thread = std::thread::spawn(move || {
            if let Err(mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(t) {
                guard.hit(HIT_TIMEOUT);
                tracing::warn!(seconds = t.as_secs_f64(), "timeout: cancelling the run");
                job.cancel();
            }
        });
        Watchdog {
            stop: Some(tx),
            thread: Some(thread),
        }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The outcome of a successful run.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The value of the script's last expression.
    pub value: Dynamic,
    /// The provenance record the run built (not written anywhere unless the script or
    /// the caller writes it).
    pub provenance: Provenance,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// An engine with every primitive registered, plus the registry describing them.
///
/// One run at a time (`&mut self`); the engine and registry are built once and reused
/// (the watch mode runs many scripts on one `Runtime`).
///
/// ```
/// let mut rt = qobm_script::Runtime::new();
/// let job = qobm_core::progress::Job::silent();
/// let sets = vec![("n".to_string(), "4".to_string())];
/// let r = rt.run_source("inline", "let g = grid([n, n, n], [1.0, 1.0, 1.0]); g.len", &sets, &job).unwrap();
/// assert_eq!(r.value.as_int().unwrap(), 64);
/// let err = rt.run_source("inline", "let x = 1;\nx + undefined_var", &[], &job).unwrap_err();
/// assert_eq!((err.line, err.column), (Some(2), Some(5)));
/// ```
pub struct Runtime {
    engine: Engine,
    registry: Registry,
    ctx: Ctx,
    commit: String,
    limits: Limits,
    guard: Arc<Guard>,
}

impl Default for Runtime {
    fn default() -> Self {
        Runtime::new()
    }
}

impl std::fmt::Debug for Runtime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runtime")
            .field("primitives", &self.registry.len())
            .finish_non_exhaustive()
    }
}

impl Runtime {
    /// Builds the engine and registers every primitive module (see [`crate::prims`]).
    pub fn new() -> Runtime {
        let ctx = Ctx::new();
        let mut engine = Engine::new();
        let mut registry = Registry::new();
        values::register_types(&mut engine);
        for (module, register) in prims::MODULES {
            registry.set_module(module);
            register(&mut engine, &mut registry, &ctx);
        }
        engine.set_max_expr_depths(256, 256);
        engine.on_debug(|s, src, pos| tracing::debug!(source = src.unwrap_or(""), %pos, "{s}"));
        let c = ctx.clone();
        let guard = Arc::new(Guard {
            max_ops: AtomicU64::new(u64::MAX),
            hit: AtomicU8::new(HIT_NONE),
        });
        let g = guard.clone();
        engine.on_progress(move |ops| {
            if ops > g.max_ops.load(Ordering::Relaxed) {
                g.hit(HIT_MAX_OPS);
                return Some(Dynamic::from("max-ops".to_string()));
            }
            // Checked every 256 operations: cheap, and a loop stops within microseconds.
            if ops % 256 == 0 && c.job().is_cancelled() {
                Some(Dynamic::from("cancelled".to_string()))
            } else {
                None
            }
        });
        Runtime {
            engine,
            registry,
            ctx,
            commit: "unknown".into(),
            limits: Limits::default(),
            guard,
        }
    }
    /// Bounds every later run (and every [`Session`] line) by `limits`.
    pub fn set_limits(&mut self, limits: Limits) {
        self.limits = limits;
    }
    /// The bounds in force.
    pub fn limits(&self) -> Limits {
        self.limits
    }
    /// Sets the git commit recorded in provenance (the CLI passes its build's commit).
    pub fn with_commit(mut self, commit: impl Into<String>) -> Self {
        self.commit = commit.into();
        self
    }
    /// The registry of every primitive.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }
    /// The Rhai engine (e.g. to compile without running).
    pub fn engine(&self) -> &Engine {
        &self.engine
    }
    /// The run context primitives see.
    pub fn ctx(&self) -> &Ctx {
        &self.ctx
    }

    /// Compiles a script (syntax check only), errors with `file:line:column`.
    pub fn compile(&self, name: &str, src: &str) -> Result<AST, ScriptError> {
        let mut ast = self.engine.compile(src).map_err(|e| {
            let (line, column) = pos_parts(e.1);
            ScriptError {
                kind: ErrorKind::Syntax,
                file: name.to_string(),
                line,
                column,
                message: e.0.to_string(),
                call_stack: vec![],
            }
        })?;
        ast.set_source(name);
        Ok(ast)
    }

    /// Reads and runs a script file. `sets` are `--set` pairs (see [`parse_set`]).
    pub fn run_file(
        &mut self,
        path: &Path,
        sets: &[(String, String)],
        job: &Job,
    ) -> Result<RunReport, ScriptError> {
        let name = path.display().to_string();
        let src = std::fs::read_to_string(path).map_err(|e| ScriptError {
            kind: ErrorKind::Io,
            file: name.clone(),
            line: None,
            column: None,
            message: format!("cannot read script: {e}"),
            call_stack: vec![],
        })?;
        self.run_inner(&name, Some(path), &src, sets, job)
    }

    /// Runs script text; `name` is the file name used in error messages.
    pub fn run_source(
        &mut self,
        name: &str,
        src: &str,
        sets: &[(String, String)],
        job: &Job,
    ) -> Result<RunReport, ScriptError> {
        self.run_inner(name, None, src, sets, job)
    }

    fn run_inner(
        &mut self,
        name: &str,
        path: Option<&Path>,
        src: &str,
        sets: &[(String, String)],
        job: &Job,
    ) -> Result<RunReport, ScriptError> {
        let t0 = Instant::now();
        let mut params = Map::new();
        let mut prov = Provenance::new(env!("CARGO_PKG_VERSION"), &self.commit);
        prov.script.sets = sets.iter().map(|(k, v)| format!("{k}={v}")).collect();
        prov.set_script(path, src);
        for (k, v) in sets {
            let val = parse_set_value(v);
            prov.param(k.clone(), dynamic_to_json(&val));
            params.insert(k.as_str().into(), val);
        }
        self.ctx.reset(job.clone(), prov, params.clone());
        let ast = self.compile(name, src)?;
        let mut scope = Scope::new();
        for (k, v) in &params {
            scope.push_constant_dynamic(k.to_string(), v.clone());
        }
        scope.push_constant("params", params);
        tracing::info!(script = name, "running");
        let value = self.eval_bounded(name, &mut scope, &ast, job)?;
        let seconds = t0.elapsed().as_secs_f64();
        let mut provenance = self.ctx.provenance().clone();
        provenance.timing("total", seconds);
        Ok(RunReport {
            value,
            provenance,
            seconds,
        })
    }
}

impl Runtime {
    /// Evaluates `ast` in `scope` under the run's [`Limits`]; an error says which limit
    /// stopped it ([`ErrorKind::MaxOps`], [`ErrorKind::Timeout`]) before anything else.
    fn eval_bounded(
        &self,
        name: &str,
        scope: &mut Scope<'static>,
        ast: &AST,
        job: &Job,
    ) -> Result<Dynamic, ScriptError> {
        let max = self.limits.max_ops.unwrap_or(u64::MAX);
        self.guard.max_ops.store(max, Ordering::Relaxed);
        self.guard.hit.store(HIT_NONE, Ordering::SeqCst);
        let watchdog = Watchdog::start(self.limits.timeout, &self.guard, job);
        let result = self.engine.eval_ast_with_scope::<Dynamic>(scope, ast);
        drop(watchdog);
        let hit = self.guard.hit.load(Ordering::SeqCst);
        result.map_err(|e| {
            let mut err = ScriptError::from_rhai(name, *e);
            match hit {
                HIT_MAX_OPS => {
                    err.kind = ErrorKind::MaxOps;
                    err.message = format!("stopped: more than {max} script operations (--max-ops)");
                }
                HIT_TIMEOUT => {
                    let t = self.limits.timeout.unwrap_or_default().as_secs_f64();
                    err.kind = ErrorKind::Timeout;
                    err.message = format!("stopped: the run took longer than {t} s (--timeout)");
                }
                _ => {
                    if job.is_cancelled() && err.kind == ErrorKind::Runtime {
                        // a primitive noticed the cancellation and returned its error
                        err.kind = ErrorKind::Cancelled;
                    }
                }
            }
            err
        })
    }

    /// Starts an interactive session (what `qobm repl` runs on): `let` variables and
    /// `fn` definitions persist from one [`Session::eval`] to the next; `sets` become
    /// constants as in a run.
    ///
    /// ```
    /// let mut rt = qobm_script::Runtime::new();
    /// let job = qobm_core::progress::Job::silent();
    /// let mut s = rt.session("repl", &[("n".into(), "3".into())]);
    /// s.eval("let g = grid([n, n, n], [1.0, 1.0, 1.0]);", &job).unwrap();
    /// s.eval("fn twice(x) { 2 * x }", &job).unwrap();
    /// assert_eq!(s.eval("twice(g.len)", &job).unwrap().as_int().unwrap(), 54);
    /// let e = s.eval("nope(1)", &job).unwrap_err();
    /// assert_eq!(e.line, Some(1));
    /// assert_eq!(s.eval("n", &job).unwrap().as_int().unwrap(), 3, "errors keep the session");
    /// ```
    pub fn session(&mut self, name: &str, sets: &[(String, String)]) -> Session<'_> {
        let mut prov = Provenance::new(env!("CARGO_PKG_VERSION"), &self.commit);
        prov.tool = "qobm repl".into();
        let mut params = Map::new();
        let mut scope = Scope::new();
        for (k, v) in sets {
            let val = parse_set_value(v);
            prov.param(k.clone(), dynamic_to_json(&val));
            scope.push_constant_dynamic(k.clone(), val.clone());
            params.insert(k.as_str().into(), val);
        }
        scope.push_constant("params", params.clone());
        self.ctx.reset(Job::silent(), prov, params.clone());
        Session {
            rt: self,
            name: name.to_string(),
            scope,
            fns: AST::empty(),
            params,
        }
    }
}

/// An interactive session on a [`Runtime`] (see [`Runtime::session`]).
pub struct Session<'a> {
    rt: &'a mut Runtime,
    name: String,
    scope: Scope<'static>,
    fns: AST,
    params: Map,
}

impl std::fmt::Debug for Session<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("name", &self.name)
            .field("variables", &self.scope.len())
            .finish_non_exhaustive()
    }
}

impl Session<'_> {
    /// Runs one entry (one or more statements) under `job`; returns the value of its last
    /// expression. After an error the session keeps what the statements before it did.
    pub fn eval(&mut self, text: &str, job: &Job) -> Result<Dynamic, ScriptError> {
        let prov = self.rt.ctx.provenance().clone();
        self.rt.ctx.reset(job.clone(), prov, self.params.clone());
        let ast = self.rt.compile(&self.name, text)?;
        let full = self.fns.merge(&ast);
        let value = self
            .rt
            .eval_bounded(&self.name, &mut self.scope, &full, job)?;
        self.fns = self.fns.merge(&ast.clone_functions_only());
        Ok(value)
    }
    /// The registry of every primitive (for `:help`).
    pub fn registry(&self) -> &Registry {
        self.rt.registry()
    }
    /// Whether `text` parses as a complete entry; `false` when more input could finish
    /// it (the script ends early, a string is open, or a bracket is left open), so a
    /// prompt can ask for another line.
    pub fn is_complete(&self, text: &str) -> bool {
        use rhai::{LexError, ParseErrorType as P};
        let Err(e) = self.rt.engine.compile(text) else {
            return true;
        };
        match *e.0 {
            P::UnexpectedEOF | P::BadInput(LexError::UnterminatedString) => false,
            P::MissingToken(..) => {
                let depth = |open: char, close: char| {
                    text.matches(open).count() as i64 - text.matches(close).count() as i64
                };
                depth('{', '}') <= 0 && depth('(', ')') <= 0 && depth('[', ']') <= 0
            }
            _ => true,
        }
    }
}

/// Converts a script value to JSON for provenance (custom types by their type name).
pub fn dynamic_to_json(v: &Dynamic) -> serde_json::Value {
    use serde_json::Value as J;
    if let Ok(i) = v.as_int() {
        J::from(i)
    } else if let Ok(f) = v.as_float() {
        J::from(f)
    } else if let Ok(b) = v.as_bool() {
        J::from(b)
    } else if v.is_string() {
        J::from(v.to_string())
    } else if v.is_unit() {
        J::Null
    } else if let Some(a) = v.read_lock::<rhai::Array>() {
        J::Array(a.iter().map(dynamic_to_json).collect())
    } else if let Some(m) = v.read_lock::<Map>() {
        J::Object(
            m.iter()
                .map(|(k, v)| (k.to_string(), dynamic_to_json(v)))
                .collect(),
        )
    } else {
        J::from(format!("<{}>", v.type_name()))
    }
}

/// Runs a script file on a fresh [`Runtime`] (what `qobm run` does).
pub fn run_script(
    path: &Path,
    sets: &[(String, String)],
    job: &Job,
) -> Result<RunReport, ScriptError> {
    Runtime::new().run_file(path, sets, job)
}
