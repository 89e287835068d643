//! What long jobs say while they run: progress bars drawn on a terminal only, plain lines on
//! stderr otherwise, and the command line's `-q` / `-v` level that governs both.

use std::fmt::Display;
use std::io::IsTerminal;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// How much the commands say on stderr besides their results and errors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// `-q`: errors and warnings only; no bars, no progress lines.
    Quiet,
    /// Bars on a terminal, a line per finished job or epoch.
    Normal,
    /// `-v`: also a line per training step and per tuned convolution shape.
    Verbose,
}

static LEVEL: AtomicU8 = AtomicU8::new(Level::Normal as u8);

/// Sets the level for the whole process (the command line does, once).
pub fn set_level(level: Level) {
    LEVEL.store(level as u8, Ordering::Relaxed);
}

pub fn level() -> Level {
    match LEVEL.load(Ordering::Relaxed) {
        0 => Level::Quiet,
        1 => Level::Normal,
        _ => Level::Verbose,
    }
}

/// Whether progress lines are wanted (not `-q`).
pub fn talking() -> bool {
    level() >= Level::Normal
}

/// Whether per-step detail is wanted (`-v`).
pub fn verbose() -> bool {
    level() >= Level::Verbose
}

/// Says `line` on stderr unless `-q`.
pub fn say(line: impl Display) {
    if talking() {
        eprintln!("{line}");
    }
}

/// A bar of `len` steps in `template`'s style: drawn on stderr where it is a terminal and
/// `shown` holds and the level is not quiet, hidden otherwise.
pub fn bar(len: u64, shown: bool, template: &str) -> ProgressBar {
    let drawn = shown && talking() && std::io::stderr().is_terminal();
    let bar = ProgressBar::with_draw_target(
        Some(len),
        if drawn {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        },
    );
    bar.set_style(ProgressStyle::with_template(template).expect("valid template"));
    bar
}

/// One job of a known size (`len` items of `unit`): a bar on a terminal; where stderr is not
/// one, a plain line when it finishes, with the count and the time taken.
pub struct Job {
    bar: ProgressBar,
    label: String,
    unit: &'static str,
    started: Instant,
    /// Whether a plain line is said at the end where no bar was drawn.
    line: bool,
}

impl Job {
    pub fn new(label: impl Into<String>, len: u64, unit: &'static str) -> Job {
        let label = label.into();
        let bar = bar(
            len,
            true,
            &format!("{{prefix}} {{bar:30}} {{pos}}/{{len}} {unit} {{msg}} eta {{eta}}"),
        );
        bar.set_prefix(label.clone());
        Job {
            bar,
            label,
            unit,
            started: Instant::now(),
            line: true,
        }
    }

    /// A job that shows nothing and says nothing.
    pub fn hidden() -> Job {
        Job {
            bar: ProgressBar::hidden(),
            label: String::new(),
            unit: "",
            started: Instant::now(),
            line: false,
        }
    }

    /// A job whose size is not known ahead (it counts no unit): a spinner with the time so
    /// far on a terminal.
    pub fn spinner(label: impl Into<String>) -> Job {
        let job = Job::new(label, 0, "");
        job.bar.set_style(
            ProgressStyle::with_template("{prefix} {spinner} {elapsed} {msg}")
                .expect("valid template"),
        );
        if !job.bar.is_hidden() {
            job.bar
                .enable_steady_tick(std::time::Duration::from_millis(200));
        }
        job
    }

    /// No plain line at the end: for a job whose caller says its outcome itself.
    pub fn without_line(mut self) -> Job {
        self.line = false;
        self
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
    }

    /// Clears the bar; without a terminal, says what was done.
    pub fn finish(self) {
        let drawn = !self.bar.is_hidden();
        self.bar.finish_and_clear();
        if drawn || !self.line {
            return;
        }
        let seconds = self.started.elapsed().as_secs_f64();
        if !self.unit.is_empty() {
            say(format_args!(
                "{}: {} {} in {seconds:.1} s",
                self.label,
                self.bar.position(),
                self.unit
            ));
        } else {
            say(format_args!("{}: done in {seconds:.1} s", self.label));
        }
    }
}
