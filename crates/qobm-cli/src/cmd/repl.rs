//! `qobm repl [--set key=value]...`: an interactive prompt on the script engine, to try a
//! primitive before writing a protocol.
//!
//! Variables and functions persist between entries; an entry with an open brace, bracket
//! or string continues on the next line (an empty line ends it). `:help` lists the
//! primitives, `:help NAME` prints one's registry entry, `:quit` (or Ctrl-D) leaves.
//! Errors are printed and the prompt stays. Ctrl-C while an entry runs cancels that
//! entry; at the prompt it clears the line.
//!
//! On a terminal, line editing and history come from `rustyline`; the history is kept in
//! the user's data folder (`$XDG_DATA_HOME/qobm/repl_history` on Linux). With stdin not a
//! terminal (a script piped in) lines are read plainly, without prompt or history.

use std::io::{BufRead, IsTerminal};
use std::path::PathBuf;

use anyhow::Context;
use qobm_script::{Registry, Session};
use rustyline::error::ReadlineError;

/// Arguments of `qobm repl`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A constant visible to every entry, as in `qobm run --set`. Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_set)]
    pub sets: Vec<(String, String)>,
    /// Keep no history file.
    #[arg(long)]
    pub no_history: bool,
}

fn parse_set(s: &str) -> Result<(String, String), String> {
    qobm_script::parse_set(s).map_err(|e| e.message)
}

/// One line of input, or why there is none.
enum Input {
    Line(String),
    /// Ctrl-C at the prompt.
    Interrupted,
    Eof,
}

/// Where lines come from: an editor on a terminal, plain stdin otherwise.
enum Lines {
    Editor {
        editor: Box<rustyline::DefaultEditor>,
        history: Option<PathBuf>,
    },
    Plain(std::io::StdinLock<'static>),
}

/// `<data dir>/qobm/repl_history`.
fn history_path() -> Option<PathBuf> {
    dirs::data_dir().map(|d| d.join("qobm").join("repl_history"))
}

impl Lines {
    fn open(keep_history: bool) -> anyhow::Result<Lines> {
        if !std::io::stdin().is_terminal() {
            return Ok(Lines::Plain(std::io::stdin().lock()));
        }
        let mut editor = rustyline::DefaultEditor::new().context("starting the line editor")?;
        let history = history_path().filter(|_| keep_history);
        if let Some(h) = &history {
            if h.is_file() {
                if let Err(e) = editor.load_history(h) {
                    tracing::warn!("history {}: {e}", h.display());
                }
            }
        }
        Ok(Lines::Editor {
            editor: Box::new(editor),
            history,
        })
    }

    fn read(&mut self, prompt: &str) -> anyhow::Result<Input> {
        match self {
            Lines::Editor { editor, .. } => match editor.readline(prompt) {
                Ok(l) => Ok(Input::Line(l)),
                Err(ReadlineError::Interrupted) => Ok(Input::Interrupted),
                Err(ReadlineError::Eof) => Ok(Input::Eof),
                Err(e) => Err(e).context("reading a line"),
            },
            Lines::Plain(stdin) => {
                let mut l = String::new();
                if stdin.read_line(&mut l).context("reading stdin")? == 0 {
                    return Ok(Input::Eof);
                }
                Ok(Input::Line(l.trim_end_matches(['\n', '\r']).to_string()))
            }
        }
    }

    fn remember(&mut self, entry: &str) {
        if let Lines::Editor { editor, .. } = self {
            let _ = editor.add_history_entry(entry);
        }
    }

    /// Writes the history file (creating its folder); a failure is a warning.
    fn save(&mut self) {
        let Lines::Editor {
            editor,
            history: Some(h),
        } = self
        else {
            return;
        };
        let saved = h
            .parent()
            .map_or(Ok(()), std::fs::create_dir_all)
            .map_err(ReadlineError::from)
            .and_then(|()| editor.save_history(h));
        if let Err(e) = saved {
            tracing::warn!("cannot save the history to {}: {e}", h.display());
        }
    }
}

/// Every primitive with its one-line doc.
fn list_primitives(reg: &Registry) -> String {
    let width = reg.iter().map(|p| p.name.len()).max().unwrap_or(0);
    let mut s = String::new();
    for p in reg.iter() {
        s.push_str(&format!("  {:<width$}  {}\n", p.name, p.doc));
    }
    s.push_str(":help NAME for a primitive's signature and options; :quit to leave\n");
    s
}

/// A `:command`; `false` to leave.
fn command(line: &str, session: &Session<'_>) -> bool {
    let mut words = line.split_whitespace();
    match (words.next(), words.next()) {
        (Some(":quit" | ":q" | ":exit"), None) => return false,
        (Some(":help" | ":h"), None) => print!("{}", list_primitives(session.registry())),
        (Some(":help" | ":h"), Some(name)) => match session.registry().get(name) {
            Some(spec) => print!("{}", spec.render()),
            None => {
                let close: Vec<&str> = session
                    .registry()
                    .iter()
                    .map(|p| p.name)
                    .filter(|n| n.contains(name) || name.contains(n))
                    .collect();
                eprintln!(
                    "error: no primitive named '{name}'{}",
                    if close.is_empty() {
                        " (:help lists them)".to_string()
                    } else {
                        format!("; did you mean {}?", close.join(", "))
                    }
                );
            }
        },
        _ => eprintln!("error: unknown command '{line}' (:help, :help NAME, :quit)"),
    }
    true
}

/// Runs the prompt until `:quit` or end of input.
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    let mut rt = g.runtime();
    let mut session = rt.session("repl", &args.sets);
    let mut lines = Lines::open(!args.no_history)?;
    if matches!(lines, Lines::Editor { .. }) {
        println!("qobm repl {} — :help lists the primitives, :quit leaves", env!("CARGO_PKG_VERSION"));
    }
    let mut entry = String::new();
    loop {
        let prompt = if entry.is_empty() { "qobm> " } else { "...   " };
        let line = match lines.read(prompt)? {
            Input::Line(l) => l,
            Input::Interrupted => {
                entry.clear();
                continue;
            }
            Input::Eof => break,
        };
        if entry.is_empty() && line.trim_start().starts_with(':') {
            lines.remember(line.trim());
            if !command(line.trim(), &session) {
                break;
            }
            continue;
        }
        entry.push_str(&line);
        entry.push('\n');
        if !line.trim().is_empty() && !session.is_complete(&entry) {
            continue;
        }
        let text = std::mem::take(&mut entry);
        if text.trim().is_empty() {
            continue;
        }
        lines.remember(text.trim_end());
        let job = g.line_job();
        match session.eval(&text, &job) {
            Ok(v) if v.is_unit() => {}
            Ok(v) => println!("{v}"),
            Err(e) => eprintln!("error: {e}"),
        }
    }
    lines.save();
    Ok(())
}
