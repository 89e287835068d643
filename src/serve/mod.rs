//! `rcfusion serve`: a trained model kept loaded and answering, over HTTP (a subset of the Open
//! Inference Protocol, with Prometheus metrics) or as JSON lines on stdin and stdout.
//!
//! Requests are decoded and prepared where they arrive; one inference thread owns the network
//! and runs whatever is queued together, in batches ([`batcher`]).

pub mod batcher;
pub mod http;
pub mod metrics;
pub mod oip;
pub mod request;
mod stdio;

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};

use anyhow::{Context, Result, anyhow};
use tokio::sync::oneshot;

use crate::kernels::tune;
use crate::model::checkpoint::CheckpointInfo;
use crate::predict::{InputSpec, Predictor};
use batcher::Batching;
use metrics::Metrics;

pub use oip::MODEL_NAME;
pub use stdio::run_stdio;

/// How `serve` logs its HTTP requests on stderr: a line each (none with `-q`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// `POST /v2/models/{name}/infer 200: 4 pairs, queue 1.2 ms, inference 35.0 ms, 40.1 ms in all`.
    #[default]
    Text,
    /// One JSON object: {"time", "method", "route", "status", "pairs", "queue_wait_ms",
    /// "inference_ms", "total_ms"}.
    Json,
}

/// How the server batches and what it accepts.
pub struct Options {
    pub batching: Batching,
    /// The most pairs waiting for inference; a request that does not fit gets 503.
    pub queue: usize,
    /// The largest request body, in bytes (413 above it).
    pub max_body: usize,
    /// Classes listed when a request does not say `top_k`.
    pub top_k: usize,
    /// How long a request body may take to arrive: a client still sending after it gets 408
    /// and its connection closed.
    pub body_timeout: std::time::Duration,
    /// The request log's format; none logs nothing (`bench --mode serve`, whose clients would
    /// time the log).
    pub log_format: Option<LogFormat>,
}

/// Opens the model on the inference thread (a device and its network stay on the thread that
/// made them).
pub type Open = Box<dyn FnOnce() -> Result<Predictor> + Send>;

/// Opens the model, warms it up with one forward pass, says so through `loaded`, then runs
/// jobs until the queue is dropped.
pub(crate) fn inference_thread(
    open: Open,
    jobs: batcher::Jobs,
    batching: Batching,
    metrics: Metrics,
    loaded: oneshot::Sender<Result<(CheckpointInfo, InputSpec)>>,
) -> std::thread::JoinHandle<()> {
    std::thread::Builder::new()
        .name("inference".into())
        .spawn(move || {
            // Warm-up passes at batch 1 and at the largest batch: they fault in the memory a
            // full batch takes and time the plans of both shapes, after which no request waits
            // for plans to be timed (`tune::close`).
            let predictor = match open().and_then(|p| {
                let blank = p.input_spec().blank();
                for size in [1, batching.max_batch.max(1)] {
                    p.probabilities(&vec![&blank; size])
                        .context("warm-up forward pass")?;
                }
                tune::close();
                Ok(p)
            }) {
                Ok(p) => p,
                Err(e) => {
                    let _ = loaded.send(Err(e));
                    return;
                }
            };
            let _ = loaded.send(Ok((
                predictor.info().clone(),
                predictor.input_spec().clone(),
            )));
            batcher::run(&predictor, &jobs, batching, &metrics);
        })
        .expect("the inference thread starts")
}

/// Serves HTTP on `listen` until SIGTERM or Ctrl-C, then stops accepting, answers every
/// request already accepted and returns. Live at once; ready once the model is loaded and
/// warmed up. A model that cannot be opened ends the server with that error.
pub fn run_http(open: Open, listen: SocketAddr, options: Options) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("http")
        .build()
        .context("cannot start the HTTP runtime")?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .with_context(|| format!("cannot listen on {listen}"))?;
        serve_http(open, listener, options, signalled()).await
    })
}

/// Serves HTTP on `listener` until `stop` resolves, then answers every request already
/// accepted and returns.
pub async fn serve_http(
    open: Open,
    listener: tokio::net::TcpListener,
    options: Options,
    stop: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let address = listener.local_addr()?;
    let metrics = Metrics::default();
    let (queue, jobs) = batcher::queue(options.queue, metrics.clone());
    let shared = Arc::new(http::Shared {
        model: OnceLock::new(),
        queue,
        metrics: metrics.clone(),
        default_top_k: options.top_k,
        max_body: options.max_body,
        body_timeout: options.body_timeout,
        log_format: options.log_format,
    });
    let (loaded_tx, loaded_rx) = oneshot::channel();
    let worker = inference_thread(open, jobs, options.batching, metrics, loaded_tx);
    crate::progress::say(format_args!(
        "listening on http://{address} (ready once the model is loaded)"
    ));

    let load_failed = Arc::new(tokio::sync::Notify::new());
    let load_error: Arc<OnceLock<anyhow::Error>> = Arc::new(OnceLock::new());
    {
        let (shared, load_failed, load_error) =
            (shared.clone(), load_failed.clone(), load_error.clone());
        tokio::spawn(async move {
            let error = match loaded_rx.await {
                Ok(Ok((info, spec))) => {
                    let _ = shared.model.set(http::Loaded::new(&info, spec));
                    crate::progress::say(format_args!(
                        "ready: http://{address}/v2/models/{MODEL_NAME}"
                    ));
                    return;
                }
                Ok(Err(e)) => e,
                Err(_) => anyhow!("the inference thread ended while loading"),
            };
            let _ = load_error.set(error);
            load_failed.notify_one();
        });
    }
    let app = http::router(shared);
    let until = async move {
        tokio::select! {
            _ = stop => crate::progress::say("stopping: answering the requests already accepted"),
            _ = load_failed.notified() => {}
        }
    };
    axum::serve(listener, app)
        .with_graceful_shutdown(until)
        .await
        .context("the HTTP server failed")?;
    // Every handler has answered and the router, with its queue, is gone: the inference
    // thread drains what is left and ends.
    tokio::task::spawn_blocking(move || worker.join())
        .await?
        .map_err(|_| anyhow!("the inference thread panicked"))?;
    if let Some(e) = Arc::try_unwrap(load_error)
        .ok()
        .and_then(OnceLock::into_inner)
    {
        return Err(e.context("cannot load the model"));
    }
    crate::progress::say("stopped: every accepted request was answered");
    Ok(())
}

/// SIGINT and SIGTERM, caught from when they are installed.
pub(crate) struct Signals {
    #[cfg(unix)]
    interrupt: tokio::signal::unix::Signal,
    #[cfg(unix)]
    terminate: tokio::signal::unix::Signal,
}

impl Signals {
    /// Installs the handlers (inside a tokio runtime).
    pub(crate) fn install() -> Result<Self> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(Signals {
                interrupt: signal(SignalKind::interrupt()).context("cannot catch SIGINT")?,
                terminate: signal(SignalKind::terminate()).context("cannot catch SIGTERM")?,
            })
        }
        #[cfg(not(unix))]
        Ok(Signals {})
    }

    /// Resolves on the first of them.
    pub(crate) async fn recv(mut self) {
        #[cfg(unix)]
        tokio::select! {
            _ = self.interrupt.recv() => {}
            _ = self.terminate.recv() => {}
        }
        #[cfg(not(unix))]
        {
            let _ = &mut self;
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Resolves on SIGTERM or Ctrl-C (where they cannot be caught, never).
async fn signalled() {
    match Signals::install() {
        Ok(signals) => signals.recv().await,
        Err(_) => std::future::pending::<()>().await,
    }
}
