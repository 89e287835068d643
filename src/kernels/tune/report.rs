//! What the tuner has to tell: it reports [`Event`]s to the reporter the program installs (the
//! binary prints them on stderr), and says nothing where none is installed.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;

/// Something the tuner did or found.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Before the first shape is timed: for which CPU and thread count, within which budget
    /// (`None`: every shape), and where the plans are kept.
    Started {
        cpu: String,
        threads: usize,
        budget: Option<Duration>,
        cache: Option<PathBuf>,
    },
    /// A shape was timed: `shapes` so far in this process, in `spent`.
    Timed { shapes: usize, spent: Duration },
    /// The budget is spent: the shapes not yet tuned run on the default plans.
    BudgetSpent { budget: Duration },
    /// The plan cache or the environment cannot be used as it is; the defaults stand in.
    Warning(String),
}

impl std::fmt::Display for Event {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Event::Started {
                cpu,
                threads,
                budget,
                cache,
            } => {
                let budget = match budget {
                    Some(b) => format!("at most {:.1} s this run", b.as_secs_f64()),
                    None => "every shape".into(),
                };
                let kept = cache
                    .as_ref()
                    .map(|p| format!("; kept in {}", p.display()))
                    .unwrap_or_default();
                write!(
                    f,
                    "tuning convolution plans for {cpu} with {threads} threads ({budget}{kept})"
                )
            }
            Event::Timed { shapes, spent } => {
                write!(f, "tuning: {shapes} shapes in {:.1} s", spent.as_secs_f64())
            }
            Event::BudgetSpent { budget } => write!(
                f,
                "tuning: the {:.1} s budget is spent; shapes not yet tuned run on the default \
                 plans (a later run goes on, `rcfusion bench --mode tune` tunes all)",
                budget.as_secs_f64()
            ),
            Event::Warning(why) => write!(f, "warning: {why}"),
        }
    }
}

type Reporter = Box<dyn Fn(&Event) + Send + Sync>;

static REPORTER: OnceLock<Reporter> = OnceLock::new();

/// Hands every later event to `reporter`. The first reporter installed stays; it may be
/// called from any thread.
pub fn set_reporter(reporter: impl Fn(&Event) + Send + Sync + 'static) {
    let _ = REPORTER.set(Box::new(reporter));
}

/// Tells the reporter, if one is installed.
pub(super) fn report(event: Event) {
    if let Some(reporter) = REPORTER.get() {
        reporter(&event);
    }
}
