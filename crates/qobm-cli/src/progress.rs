//! An indicatif progress bar behind [`qobm_core::progress::Progress`].

use std::io::IsTerminal;
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use qobm_core::progress::Progress;

/// Draws one bar per task on stderr; draws nothing when disabled (`-q`, or stderr is
/// not a terminal).
pub struct BarProgress {
    enabled: bool,
    bar: Mutex<Option<ProgressBar>>,
}

impl BarProgress {
    /// A bar shown only if `!quiet` and stderr is a terminal.
    pub fn new(quiet: bool) -> Self {
        BarProgress {
            enabled: !quiet && std::io::stderr().is_terminal(),
            bar: Mutex::new(None),
        }
    }

    fn with_bar(&self, f: impl FnOnce(&mut Option<ProgressBar>)) {
        match self.bar.lock() {
            Ok(mut g) => f(&mut g),
            Err(p) => f(&mut p.into_inner()),
        }
    }
}

impl Progress for BarProgress {
    fn start(&self, name: &str, total: u64) {
        if !self.enabled {
            return;
        }
        let pb = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        let style = ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
        pb.set_style(style);
        pb.set_message(name.to_string());
        self.with_bar(|b| {
            if let Some(old) = b.replace(pb) {
                old.finish_and_clear();
            }
        });
    }
    fn inc(&self, n: u64) {
        self.with_bar(|b| {
            if let Some(b) = b {
                b.inc(n);
            }
        });
    }
    fn finish(&self) {
        self.with_bar(|b| {
            if let Some(b) = b.take() {
                b.finish_and_clear();
            }
        });
    }
}
