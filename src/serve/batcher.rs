//! The inference thread: jobs from a bounded queue, run together in batches.
//!
//! The queue counts pairs, not requests, so the memory held by waiting inputs is bounded
//! however large the requests are: a request that does not fit is refused at once.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use super::metrics::Metrics;
use crate::predict::{Prediction, Predictor, PreparedPair, rank};

/// How requests that arrive together are run together.
#[derive(Debug, Clone, Copy)]
pub struct Batching {
    /// The most pairs in one forward pass.
    pub max_batch: usize,
    /// How long the first job of a batch waits for others to fill it.
    pub max_wait: Duration,
}

/// What a job's sender gets back: one prediction per pair, or why there are none, and how
/// long the job waited in the queue and its batch ran the network.
pub struct Answer {
    pub predictions: Result<Vec<Prediction>, String>,
    pub queue_wait: Duration,
    pub inference: Duration,
}

/// Pairs to run, and where their answers go.
pub struct Job {
    pub pairs: Vec<PreparedPair>,
    pub top_k: usize,
    pub reply: oneshot::Sender<Answer>,
    queued: Instant,
    /// The pairs' place in the queue, given back when the job's batch starts.
    slot: Option<Reservation>,
}

impl Job {
    pub fn new(pairs: Vec<PreparedPair>, top_k: usize, reply: oneshot::Sender<Answer>) -> Self {
        Self {
            pairs,
            top_k,
            reply,
            queued: Instant::now(),
            slot: None,
        }
    }
}

/// Room for some pairs in the queue; dropping it gives the room back.
pub struct Reservation {
    pairs: usize,
    queue: Arc<Shared>,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        let left = self.queue.waiting.fetch_sub(self.pairs, Ordering::AcqRel) - self.pairs;
        self.queue.metrics.queue_depth.set(left as i64);
    }
}

struct Shared {
    waiting: AtomicUsize,
    capacity: usize,
    metrics: Metrics,
}

/// The sending side of the queue; cheap to clone.
#[derive(Clone)]
pub struct Queue {
    jobs: SyncSender<Job>,
    shared: Arc<Shared>,
}

/// Why a job was not queued.
#[derive(Debug, PartialEq, Eq)]
pub enum Refused {
    /// The queue holds as many pairs as it may.
    Full,
    /// The request alone has more pairs than the queue may hold.
    TooLarge { pairs: usize, capacity: usize },
    /// The inference thread has stopped.
    Stopped,
}

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refused::Full => write!(f, "the queue is full; retry shortly"),
            Refused::TooLarge { pairs, capacity } => write!(
                f,
                "{pairs} pairs in one request exceed the queue's {capacity} (--queue); split the request"
            ),
            Refused::Stopped => write!(f, "inference has stopped"),
        }
    }
}

/// The receiving end of a [`Queue`], for [`run`].
pub struct Jobs {
    receiver: Receiver<Job>,
    shared: Arc<Shared>,
}

impl Jobs {
    /// Pairs admitted and not yet in a batch: queued, or still being decoded.
    fn admitted(&self) -> usize {
        self.shared.waiting.load(Ordering::Acquire)
    }
}

/// A queue holding at most `capacity` pairs, and its receiving end.
pub fn queue(capacity: usize, metrics: Metrics) -> (Queue, Jobs) {
    // Every queued job holds at least one pair, so the channel never fills before the count.
    let (jobs, receiver) = sync_channel(capacity.max(1));
    let shared = Arc::new(Shared {
        waiting: AtomicUsize::new(0),
        capacity,
        metrics,
    });
    (
        Queue {
            jobs,
            shared: shared.clone(),
        },
        Jobs { receiver, shared },
    )
}

impl Queue {
    /// Room for `pairs` pairs, or why there is none; taken before a request's images are
    /// decoded, so refused requests cost nothing.
    pub fn reserve(&self, pairs: usize) -> Result<Reservation, Refused> {
        let capacity = self.shared.capacity;
        if pairs > capacity {
            return Err(Refused::TooLarge { pairs, capacity });
        }
        self.shared
            .waiting
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |w| {
                (w + pairs <= capacity).then_some(w + pairs)
            })
            .map_err(|_| Refused::Full)?;
        self.shared
            .metrics
            .queue_depth
            .set(self.shared.waiting.load(Ordering::Acquire) as i64);
        Ok(Reservation {
            pairs,
            queue: self.shared.clone(),
        })
    }

    /// Queues a job whose pairs hold `slot`.
    pub fn submit(&self, mut job: Job, slot: Reservation) -> Result<(), Refused> {
        job.queued = Instant::now();
        job.slot = Some(slot);
        self.jobs.try_send(job).map_err(|e| match e {
            TrySendError::Full(_) => Refused::Full,
            TrySendError::Disconnected(_) => Refused::Stopped,
        })
    }

    /// Queues a job, waiting for room: for a caller that reads its requests in order and
    /// should slow down rather than be refused (`--stdio`).
    pub fn submit_waiting(&self, job: Job) -> Result<(), Refused> {
        self.jobs.send(job).map_err(|_| Refused::Stopped)
    }
}

/// How much longer than `max_wait` a batch waits for pairs that were admitted and are still
/// being decoded. They arrive within their decoding time, and the cores are busy decoding them
/// meanwhile, so waiting costs little and spares a batch cut in two.
const DECODING_GRACE: Duration = Duration::from_millis(100);

/// How often a batch waiting for decoded pairs looks again (a request that fails to decode
/// gives its room back without sending anything).
const POLL: Duration = Duration::from_millis(2);

/// Runs jobs until every [`Queue`] is dropped and the queue is empty: the first job waiting
/// opens a batch, which takes whatever else arrives within `max_wait` (longer for pairs
/// already admitted and being decoded) up to `max_batch` pairs. A job too large for one
/// forward pass runs in several.
pub fn run(predictor: &Predictor, jobs: &Jobs, batching: Batching, metrics: &Metrics) {
    let max_batch = batching.max_batch.max(1);
    let mut held: Option<Job> = None;
    loop {
        let first = match held.take() {
            Some(job) => job,
            None => match jobs.receiver.recv() {
                Ok(job) => job,
                Err(_) => return,
            },
        };
        let opened = Instant::now();
        let mut pairs = first.pairs.len();
        let mut batch = vec![first];
        while pairs < max_batch {
            let decoding = jobs.admitted() > pairs;
            let until = opened
                + batching.max_wait
                + if decoding {
                    DECODING_GRACE
                } else {
                    Duration::ZERO
                };
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            match jobs
                .receiver
                .recv_timeout(if decoding { left.min(POLL) } else { left })
            {
                Ok(job) if pairs + job.pairs.len() <= max_batch => {
                    pairs += job.pairs.len();
                    batch.push(job);
                }
                Ok(job) => {
                    held = Some(job);
                    break;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        run_batch(predictor, batch, max_batch, metrics);
    }
}

fn run_batch(predictor: &Predictor, mut batch: Vec<Job>, max_batch: usize, metrics: &Metrics) {
    let started = Instant::now();
    for job in &mut batch {
        metrics
            .queue_wait
            .observe(started.duration_since(job.queued).as_secs_f64());
        job.slot = None;
    }
    let inputs: Vec<&PreparedPair> = batch.iter().flat_map(|job| &job.pairs).collect();
    let rows = forward(predictor, &inputs, max_batch, metrics);
    let inference = started.elapsed();
    drop(inputs);
    let classes = &predictor.info().classes;
    let mut rows = rows.map(Vec::into_iter);
    for job in batch {
        let predictions = match &mut rows {
            Ok(rows) => Ok(rows
                .by_ref()
                .take(job.pairs.len())
                .map(|p| rank(classes, p, job.top_k))
                .collect()),
            Err(e) => Err(e.clone()),
        };
        // A caller that has gone away no longer wants its answer.
        let _ = job.reply.send(Answer {
            predictions,
            queue_wait: started.duration_since(job.queued),
            inference,
        });
    }
}

/// Class probabilities for `inputs`, `max_batch` at a time. A panic in the network is an
/// answer for these jobs, not the end of the server.
fn forward(
    predictor: &Predictor,
    inputs: &[&PreparedPair],
    max_batch: usize,
    metrics: &Metrics,
) -> Result<Vec<Vec<f32>>, String> {
    let mut rows = Vec::with_capacity(inputs.len());
    for chunk in inputs.chunks(max_batch) {
        let start = Instant::now();
        let out = std::panic::catch_unwind(AssertUnwindSafe(|| predictor.probabilities(chunk)));
        metrics.inference.observe(start.elapsed().as_secs_f64());
        metrics.batch_size.observe(chunk.len() as f64);
        match out {
            Ok(Ok(r)) => rows.extend(r),
            Ok(Err(e)) => return Err(format!("inference failed: {e:#}")),
            Err(panic) => {
                let what = panic
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| panic.downcast_ref::<&str>().copied())
                    .unwrap_or("a panic");
                return Err(format!("inference failed: {what}"));
            }
        }
    }
    metrics.pairs.inc_by(inputs.len() as u64);
    Ok(rows)
}
