//! Which plan runs each convolution: timed on this machine the first time a shape is seen, and
//! kept in a per-user cache file keyed by CPU, thread count, pass, shape and the number of
//! streams it runs among (as burn's autotune and oneDNN's dispatch keep theirs), so that later
//! runs start with the winners.
//!
//! The jobs are apart: [`cache`] the file, [`timing`] how candidates are timed against each
//! other, [`context`] what a thread's convolutions run under (policy, streams, profile), and
//! [`report`] what the tuner tells the program, which prints it. This module holds the
//! process's state and decides, call by call, whether a shape runs on a plan it holds or is
//! timed first ([`choose`]).
//!
//! A convolution of one of the two streams of an inference pass ([`beside`]) shares the pool
//! with the other stream's, and is timed that way: each candidate runs beside a copy of itself,
//! as the plans rank differently there (docs/performance.md, "Plans timed as the streams run").
//!
//! Set by the environment, read once by [`configure_from_env`]:
//! - `RCFUSION_TUNE`: `on` (time what the cache lacks, within a budget), `off` (the default
//!   plans, bit for bit the same from run to run), `winograd` (Winograd F(4×4, 3×3) wherever
//!   it applies) or `winograd-2x2` (F(2×2, 3×3) wherever it applies).
//!   A program that never calls [`configure_from_env`] runs `off`.
//! - `RCFUSION_TUNE_BUDGET_S`: seconds a process may spend timing (default 5); what is left
//!   runs on the defaults and is tuned by a later run or by `rcfusion bench --mode tune`.
//! - `RCFUSION_CACHE_DIR`: the cache folder (else `$XDG_CACHE_HOME/rcfusion`, else
//!   `~/.cache/rcfusion`); the file is `conv-plans.json`.
//!
//! A missing, stale or corrupt cache, or one tuned on another CPU, falls back to the defaults
//! with a warning and is rewritten by the next tuning; it is never an error.

mod cache;
mod context;
mod report;
mod timing;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

pub use cache::{Entry, FORMAT, cache_path, candidates, digest, load, store};
pub use context::{Calls, Policy, Profile, beside, carried, profiled, streams_ended, with_policy};
pub use report::{Event, set_reporter};
pub use timing::{run_as_streams, threads_per_stream};

use self::cache::Key;
use self::context::context;
use self::report::report;
use self::timing::{threads, time_candidates};
use super::geometry::Geometry;
use super::machine::Machine;
use super::plan::{Pass, Plan};

/// The process's tuning state.
struct Tuner {
    policy: Policy,
    budget: Duration,
    spent: Duration,
    path: Option<PathBuf>,
    plans: HashMap<Key, Plan>,
    /// What this process timed, in order.
    tuned: Vec<Entry>,
    announced: bool,
    budget_told: bool,
    store_failed: bool,
    /// No more timing: see [`close`].
    closed: bool,
    /// A thread is timing a shape's candidates; the shapes other threads meet meanwhile run
    /// on what is held for them ([`choose`]).
    timing: bool,
}

static TUNER: OnceLock<Mutex<Tuner>> = OnceLock::new();
/// Winograd runs of the forward, the input gradient and the weight gradient.
static WINOGRAD_RUNS: [AtomicUsize; 3] = [const { AtomicUsize::new(0) }; 3];

fn lock() -> std::sync::MutexGuard<'static, Tuner> {
    TUNER
        .get_or_init(|| Mutex::new(Tuner::new(Policy::Off, Duration::from_secs(5), None)))
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
}

impl Tuner {
    fn new(policy: Policy, budget: Duration, path: Option<PathBuf>) -> Self {
        Tuner {
            policy,
            budget,
            spent: Duration::ZERO,
            path,
            plans: HashMap::new(),
            tuned: Vec::new(),
            announced: false,
            budget_told: false,
            store_failed: false,
            closed: false,
            timing: false,
        }
    }

    /// Says once that the budget is spent and the shapes left run on the defaults.
    fn tell_budget_spent(&mut self) {
        if !std::mem::replace(&mut self.budget_told, true) {
            report(Event::BudgetSpent {
                budget: self.budget,
            });
        }
    }

    /// Says once, before the first shape is timed, what is tuned and where it is kept.
    fn announce(&mut self, policy: Policy, machine: &Machine) {
        if !std::mem::replace(&mut self.announced, true) {
            report(Event::Started {
                cpu: machine.cpu.clone(),
                threads: threads(),
                budget: (policy == Policy::On).then_some(self.budget),
                cache: self.path.clone(),
            });
        }
    }
}

/// Sets the policy, the budget and the cache from the environment (the module's head says
/// which variables), and loads the cache. The binary calls this first, after installing its
/// reporter ([`set_reporter`]), which hears of anything unusable.
pub fn configure_from_env() {
    let policy =
        Policy::from_env(std::env::var("RCFUSION_TUNE").ok().as_deref()).unwrap_or_else(|why| {
            report(Event::Warning(why));
            Policy::On
        });
    let budget = match std::env::var("RCFUSION_TUNE_BUDGET_S") {
        Err(_) => Duration::from_secs(5),
        Ok(text) => match text.trim().parse::<f64>() {
            Ok(s) if s.is_finite() && s >= 0.0 => Duration::from_secs_f64(s),
            _ => {
                report(Event::Warning(format!(
                    "RCFUSION_TUNE_BUDGET_S={text:?} is not a number of seconds; 5 s"
                )));
                Duration::from_secs(5)
            }
        },
    };
    configure(policy, budget, cache_path());
}

/// Sets the policy, the timing budget and the cache file (loaded now; what makes it unusable
/// is reported).
pub fn configure(policy: Policy, budget: Duration, path: Option<PathBuf>) {
    let mut t = lock();
    *t = Tuner::new(policy, budget, path);
    if let Some(path) = &t.path {
        let (plans, warnings) = load(path, Machine::current(), threads());
        for w in warnings {
            report(Event::Warning(w));
        }
        t.plans = plans;
    }
}

/// Changes the policy only, keeping what was loaded and tuned.
pub fn set_policy(policy: Policy) {
    lock().policy = policy;
}

/// The policy of the convolutions called from this thread: its own ([`with_policy`]), else
/// the process's ([`set_policy`]).
fn policy() -> Policy {
    context().policy.unwrap_or_else(|| lock().policy)
}

/// Whether the convolutions called from this thread are tuned afresh ([`Policy::Retune`]).
pub fn retuning() -> bool {
    policy() == Policy::Retune
}

/// Ends timing in this process: shapes the cache lacks run on the default plans from now on.
/// A server calls it once warmed up, so that no request waits while a new batch size is timed.
pub fn close() {
    lock().closed = true;
}

/// What this process has timed so far.
pub fn tuned() -> Vec<Entry> {
    lock().tuned.clone()
}

/// How many convolutions' `pass` has run as Winograd in this process.
pub fn winograd_runs(pass: Pass) -> usize {
    WINOGRAD_RUNS[pass.index()].load(Ordering::Relaxed)
}

/// The tuning procedure of `rcfusion bench --mode tune`: every shape that `training_step` and
/// `inference` reach is timed afresh, whatever the cache holds, and what was timed is returned.
/// One training step reaches the three passes of every convolution it runs, and inference the
/// convolutions only it runs (the projection blocks' fused forms). Tuned afresh, an inference
/// pass's two streams run one after the other (`backend::side_by_side`), so one pass meets
/// them all; a shape met inside another convolution while that is timed runs untimed, so
/// inference passes go on (up to four) until one times nothing new. The process's policy is
/// `on` afterwards.
pub fn tune_every_shape<E>(
    training_step: impl FnOnce() -> Result<(), E>,
    mut inference: impl FnMut() -> Result<(), E>,
) -> Result<Vec<Entry>, E> {
    set_policy(Policy::Retune);
    let passes = || {
        training_step()?;
        let mut known = tuned().len();
        for _ in 0..4 {
            inference()?;
            let now = tuned().len();
            if now == known {
                break;
            }
            known = now;
        }
        Ok(())
    };
    let ran = passes();
    set_policy(Policy::On);
    ran.map(|()| tuned())
}

/// Runs one convolution `pass` on `g` by the plan this process holds for it (`run` computes
/// the result by a given plan), timing the candidates first where the policy asks.
pub fn choose(pass: Pass, g: &Geometry, run: impl Fn(Plan) -> Vec<f32> + Sync) -> Vec<f32> {
    let run = |plan: Plan| {
        if matches!(plan, Plan::Winograd(_)) {
            WINOGRAD_RUNS[pass.index()].fetch_add(1, Ordering::Relaxed);
        }
        run(plan)
    };
    let machine = Machine::current();
    let default = Plan::default_for(pass, g, machine);
    let context = context();
    let policy = policy();
    match policy {
        Policy::Off => return context.counted(pass, g, default, run),
        Policy::Winograd(form) => {
            let winograd = super::select::candidates(pass, g, machine, threads())
                .into_iter()
                .find(|p| matches!(p, Plan::Winograd(t) if t.form == form));
            return context.counted(pass, g, winograd.unwrap_or(default), run);
        }
        Policy::On | Policy::Retune => {}
    }
    let key = (pass, *g, context.streams);
    // Decided under the lock, run after it is released: a thread waiting inside a
    // convolution's parallel loop may take up another convolution (the other stream's, or
    // another request's) and would block on the lock it holds itself. One thread times at a
    // time; a shape met meanwhile runs on what is held for it, untimed, and is timed at a later
    // call: waiting for the timing would hold up the other stream, and a thread that waits
    // inside a convolution could hold up the timing itself.
    let (decided, cached) = {
        let mut t = lock();
        let tuned_here = t.tuned.iter().any(|e| e.key() == key);
        let cached = t.plans.get(&key).copied();
        let decided = match (policy, cached) {
            (Policy::On, Some(plan)) => Some(plan),
            (Policy::Retune, Some(plan)) if tuned_here => Some(plan),
            _ if t.closed => Some(default),
            _ if policy == Policy::On && t.spent >= t.budget => {
                t.tell_budget_spent();
                Some(default)
            }
            _ if t.timing => Some(cached.unwrap_or(default)),
            _ => {
                t.announce(policy, machine);
                t.timing = true;
                None
            }
        };
        (decided, cached)
    };
    if let Some(plan) = decided {
        return context.counted(pass, g, plan, run);
    }
    let started = Instant::now();
    let timing = Timing;
    // Retuned, a shape has the plan its cache held, if any, to beat.
    let (entry, output) = time_candidates(pass, g, machine, context.streams, cached, run);
    drop(timing);
    let mut t = lock();
    t.spent += started.elapsed();
    t.plans.insert(key, entry.plan);
    if let Some(path) = t.path.clone()
        && let Err(e) = store(&path, &entry)
        && !std::mem::replace(&mut t.store_failed, true)
    {
        report(Event::Warning(format!(
            "cannot keep tuned plans in {}: {e:#}",
            path.display()
        )));
    }
    t.tuned.push(entry);
    report(Event::Timed {
        shapes: t.tuned.len(),
        spent: t.spent,
    });
    output
}

/// Clears [`Tuner::timing`] when a timing ends, returned or unwound: a candidate that panicked
/// (in a server, which lives on) must not leave every later shape untimed.
struct Timing;

impl Drop for Timing {
    fn drop(&mut self) {
        lock().timing = false;
    }
}

#[cfg(test)]
mod tests;
