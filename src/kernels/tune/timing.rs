//! How a shape's candidates are timed against each other: each once, the closest few again,
//! each as many copies at once as streams run side by side, and the fastest kept.

use std::time::{Duration, Instant};

use super::cache::{Entry, candidates, digest};
use crate::kernels::geometry::Geometry;
use crate::kernels::machine::Machine;
use crate::kernels::plan::{Pass, Plan};

/// Candidates timed again after the first round: those within this factor of the fastest...
const CLOSE_TO_FASTEST: f64 = 1.3;
/// ...at most this many of them (the default is timed again besides)...
const FINALISTS: usize = 4;
/// ...this many times more each, keeping each one's fastest time.
const RETIMES: usize = 2;
/// A plan the cache held for a shape tuned again stays unless a candidate is this many times
/// faster: the best few plans of a shape lie within a few per cent of each other, and a
/// retune in a noisy sitting would otherwise trade them by chance.
const BEATS_HELD: f64 = 1.1;

/// The threads of the pool the calling thread runs on.
pub fn threads() -> usize {
    rayon::current_num_threads()
}

/// The pool's threads a convolution gets among `streams` run side by side: what its
/// candidates are offered for.
pub fn threads_per_stream(streams: usize) -> usize {
    (threads() / streams.max(1)).max(1)
}

/// `f` run `streams` times at once on the pool, as side-by-side streams run one convolution
/// each; the first run's result. On fewer threads than runs, some run one after another.
pub fn run_as_streams<T: Send>(streams: usize, f: &(impl Fn() -> T + Sync)) -> T {
    if streams <= 1 {
        return f();
    }
    rayon::join(f, || run_as_streams(streams - 1, f)).0
}

/// Times every candidate once, then the fastest few, the default and the `held` plan (the
/// cache's, where a shape is tuned again) [`RETIMES`] more times each, and returns the
/// winner's entry and the result of a run of it; `held` wins unless beaten by [`BEATS_HELD`].
/// One timing is not enough where calls vary from run to run: the mean of a batch-1 layer can
/// lie well above its fastest run, further than the gaps between the best plans. Among
/// `streams`, each candidate runs beside copies of itself ([`run_as_streams`]) and is offered
/// as for the pool's share of one stream.
pub(super) fn time_candidates(
    pass: Pass,
    g: &Geometry,
    machine: &Machine,
    streams: usize,
    held: Option<Plan>,
    run: impl Fn(Plan) -> Vec<f32> + Sync,
) -> (Entry, Vec<f32>) {
    let plans = candidates(pass, g, machine, threads(), streams);
    let held = held.and_then(|plan| plans.iter().position(|&p| p == plan));
    let timed = |plan: Plan| {
        let start = Instant::now();
        let out = run_as_streams(streams, &|| run(plan));
        (start.elapsed(), out)
    };
    // A plan that reads the weight packed (or transformed) packs it at its first run, once
    // for all later calls where the caller keeps the packs (inference): timed from its second
    // run, as the calls after the first take. Timed on its first, the packing would leave it
    // out of the finalists. Where the packs are not kept, every run packs and every time
    // counts it.
    let mut times: Vec<Duration> = plans
        .iter()
        .map(|&plan| {
            if plan.reads_packed_weight() {
                timed(plan);
            }
            timed(plan).0
        })
        .collect();
    let mut by_time: Vec<usize> = (0..plans.len()).collect();
    by_time.sort_by_key(|&i| times[i]);
    let close = times[by_time[0]].mul_f64(CLOSE_TO_FASTEST);
    let mut finalists: Vec<usize> = by_time
        .into_iter()
        .filter(|&i| times[i] <= close)
        .take(FINALISTS)
        .collect();
    for i in std::iter::once(0).chain(held) {
        if !finalists.contains(&i) {
            finalists.push(i);
        }
    }
    // The fastest so far (a tie keeps the default), and the output of its latest run.
    let leader = |times: &[Duration]| {
        (0..times.len())
            .min_by_key(|&i| (times[i], i != 0))
            .unwrap_or(0)
    };
    let mut kept: Option<(usize, Vec<f32>)> = None;
    for _ in 0..RETIMES {
        for &i in &finalists {
            let (time, out) = timed(plans[i]);
            times[i] = times[i].min(time);
            if leader(&times) == i {
                kept = Some((i, out));
            }
        }
    }
    let winner = match held {
        Some(h) if times[leader(&times)].mul_f64(BEATS_HELD) > times[h] => h,
        _ => leader(&times),
    };
    let output = match kept {
        Some((i, out)) if i == winner => out,
        _ => run(plans[winner]),
    };
    let micros = |d: Duration| d.as_micros().min(u64::MAX as u128) as u64;
    let entry = Entry {
        cpu: machine.cpu.clone(),
        threads: threads(),
        pass,
        shape: *g,
        streams,
        plan: plans[winner],
        micros: micros(times[winner]),
        default_micros: micros(times[0]),
        candidates: digest(&plans),
    };
    (entry, output)
}
