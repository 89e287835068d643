//! What the convolutions called from a thread run under: a policy over the process's, how many
//! streams run side by side, and the profile that counts them. The context follows the work
//! onto the threads it is [`carried`] to.

use std::cell::RefCell;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::kernels::geometry::Geometry;
use crate::kernels::plan::{Form, Pass, Plan};

/// What a process does with a shape it has no plan for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// The default plans.
    Off,
    /// The cached plan, else time the candidates within the budget.
    On,
    /// Time every shape once in this process, whatever the cache holds, with no budget.
    Retune,
    /// Winograd in this form wherever it applies, else the default.
    Winograd(Form),
}

impl Policy {
    /// The policy `RCFUSION_TUNE` names, or why it names none.
    pub fn from_env(value: Option<&str>) -> Result<Policy, String> {
        match value.map(str::trim) {
            None | Some("" | "on" | "1") => Ok(Policy::On),
            Some("off" | "0") => Ok(Policy::Off),
            Some("winograd" | "winograd-4x4") => Ok(Policy::Winograd(Form::F4x4)),
            Some("winograd-2x2") => Ok(Policy::Winograd(Form::F2x2)),
            Some(other) => Err(format!(
                "RCFUSION_TUNE={other:?} is not one of on, off, winograd, winograd-4x4, winograd-2x2; tuning is on"
            )),
        }
    }
}

/// The calling thread's context.
#[derive(Clone)]
pub(super) struct Context {
    /// A policy over the process's.
    pub policy: Option<Policy>,
    /// How many convolutions run side by side on the pool: 1 alone, 2 for a stream of an
    /// inference pass ([`beside`]).
    pub streams: usize,
    /// Where its calls are counted, under [`profiled`].
    profile: Option<Recorder>,
}

thread_local! {
    static CONTEXT: RefCell<Context> = const {
        RefCell::new(Context {
            policy: None,
            streams: 1,
            profile: None,
        })
    };
}

/// The calling thread's context.
pub(super) fn context() -> Context {
    CONTEXT.with(|c| c.borrow().clone())
}

/// Runs `f` under `context`, the thread's own restored after it, returned or unwound.
fn within<T>(context: Context, f: impl FnOnce() -> T) -> T {
    struct Restore(Option<Context>);
    impl Drop for Restore {
        fn drop(&mut self) {
            if let Some(own) = self.0.take() {
                CONTEXT.with(|c| c.replace(own));
            }
        }
    }
    let _restore = Restore(Some(CONTEXT.with(|c| c.replace(context))));
    f()
}

/// Runs `f` with the convolutions called from this thread under `policy`.
pub fn with_policy<T>(policy: Policy, f: impl FnOnce() -> T) -> T {
    within(
        Context {
            policy: Some(policy),
            ..context()
        },
        f,
    )
}

/// `f`, to be run on another thread under this one's policy ([`with_policy`]), streams and
/// profile (the work a forward pass hands to rayon's threads).
pub fn carried<T>(f: impl FnOnce() -> T + Send) -> impl FnOnce() -> T + Send {
    let context = context();
    move || within(context, f)
}

/// [`carried`], for work that runs beside one other of its kind (one of the two streams of an
/// inference pass): its convolutions use the plans timed among twice this thread's streams.
pub fn beside<T>(f: impl FnOnce() -> T + Send) -> impl FnOnce() -> T + Send {
    let context = context();
    let streams = 2 * context.streams;
    move || within(Context { streams, ..context }, f)
}

/// What one [`profiled`] stretch of work has run so far. The calls are one element per pass,
/// shape, streams and plan (a few dozen for the network, so a search is as quick as a hash),
/// with their wall times summed whole: microseconds truncated call by call would undercount
/// the short ones.
#[derive(Default)]
struct Recording {
    calls: Vec<(Calls, Duration)>,
    stream_ends: Vec<[Duration; 2]>,
}

/// A [`profiled`] stretch's recording, shared by every thread its work runs on.
type Recorder = Arc<Mutex<Recording>>;

fn recording(recorder: &Recorder) -> std::sync::MutexGuard<'_, Recording> {
    recorder.lock().unwrap_or_else(PoisonError::into_inner)
}

/// What a [`profiled`] stretch of work ran.
#[derive(Debug, Default)]
pub struct Profile {
    /// The convolutions it ran on plans already chosen (those the tuner timed while it ran are
    /// its own), the longest first.
    pub calls: Vec<Calls>,
    /// For each pass of two streams side by side ([`streams_ended`]), when its first and its
    /// second stream ended, from the pass's start.
    pub stream_ends: Vec<[Duration; 2]>,
}

/// One pass, shape and plan's calls in a [`profiled`] stretch of work.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calls {
    pub pass: Pass,
    pub shape: Geometry,
    /// 2 for a stream of an inference pass, whose calls run beside the other stream's, so
    /// that two calls' wall times overlap.
    pub streams: usize,
    pub plan: Plan,
    pub calls: u64,
    /// The calls' wall times, summed, in microseconds.
    pub micros: u64,
}

/// `f`'s result, and what it ran: each convolution with its calls and their summed wall time,
/// and when the streams of its side-by-side passes ended. That is where a pass's time goes, in
/// its place in the network rather than alone as in `cargo bench --bench conv`. The recording
/// follows the work onto the threads it is [`carried`] to; a profile inside `f` keeps what
/// runs under it to itself, and profiles on other threads are each their own.
pub fn profiled<T>(f: impl FnOnce() -> T) -> (T, Profile) {
    let recorder = Recorder::default();
    let out = within(
        Context {
            profile: Some(recorder.clone()),
            ..context()
        },
        f,
    );
    let Recording { calls, stream_ends } = std::mem::take(&mut *recording(&recorder));
    let mut calls: Vec<Calls> = calls
        .into_iter()
        .map(|(calls, time)| Calls {
            micros: time.as_micros() as u64,
            ..calls
        })
        .collect();
    calls.sort_by_key(|c| std::cmp::Reverse(c.micros));
    (out, Profile { calls, stream_ends })
}

/// Keeps, for the calling thread's [`profiled`] stretch if any, when the two streams of a pass
/// run side by side ended, from the pass's start: a pair waits for the later one, and a thread
/// slowed by the host shows as one stream ending well after the other.
pub fn streams_ended(ends: [Duration; 2]) {
    if let Some(recorder) = &context().profile {
        recording(recorder).stream_ends.push(ends);
    }
}

impl Context {
    /// `run(plan)`, counted where the context is [`profiled`].
    pub(super) fn counted(
        &self,
        pass: Pass,
        g: &Geometry,
        plan: Plan,
        run: impl FnOnce(Plan) -> Vec<f32>,
    ) -> Vec<f32> {
        let Some(recorder) = &self.profile else {
            return run(plan);
        };
        let started = Instant::now();
        let output = run(plan);
        let elapsed = started.elapsed();
        let mut recording = recording(recorder);
        let same = |(c, _): &&mut (Calls, Duration)| {
            c.pass == pass && c.shape == *g && c.streams == self.streams && c.plan == plan
        };
        match recording.calls.iter_mut().find(same) {
            Some((c, time)) => {
                c.calls += 1;
                *time += elapsed;
            }
            None => recording.calls.push((
                Calls {
                    pass,
                    shape: *g,
                    streams: self.streams,
                    plan,
                    calls: 1,
                    micros: 0,
                },
                elapsed,
            )),
        }
        output
    }
}
