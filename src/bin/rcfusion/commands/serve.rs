//! `rcfusion serve`.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use rcfusion::backend::BackendKind;
use rcfusion::serve::{self, Options, batcher::Batching};

#[derive(Args)]
pub struct ServeArgs {
    #[command(flatten)]
    model: super::ModelArgs,
    /// Address to listen on. Serving beyond this machine: 0.0.0.0:8000.
    #[arg(long, default_value = "127.0.0.1:8000", value_name = "ADDR")]
    listen: SocketAddr,
    /// The most pairs in one forward pass; requests that arrive together share one.
    #[arg(long, default_value_t = 16, value_name = "N")]
    max_batch: usize,
    /// How long a batch waits to fill before it runs.
    #[arg(long, default_value_t = 5, value_name = "T")]
    max_wait_ms: u64,
    /// The most pairs waiting for inference; past it a request gets 503 at once.
    #[arg(long, default_value_t = 128, value_name = "Q")]
    queue: usize,
    /// The largest request body, in MiB (413 above it).
    #[arg(long, default_value_t = 64, value_name = "MIB")]
    max_body_mib: usize,
    /// Classes listed when a request does not give top_k.
    #[arg(long, default_value_t = 5, value_name = "N")]
    top_k: usize,
    /// JSON lines on stdin and stdout instead of HTTP.
    #[arg(long)]
    stdio: bool,
    /// Backend, overriding the config's: flex, ndarray or wgpu (cuda in a build with the cuda
    /// feature).
    #[arg(long, value_enum)]
    backend: Option<BackendKind>,
    /// Seconds a request body may take to arrive once its headers have: a client still
    /// sending after that gets 408 and its connection closed.
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    body_timeout_s: f64,
    /// The HTTP request log on stderr, a line per request (route, status, pairs, queue wait,
    /// inference time): text or json. -q turns it off.
    #[arg(long, value_enum, default_value = "text")]
    log_format: serve::LogFormat,
}

pub fn exec(args: ServeArgs) -> Result<()> {
    for (name, value) in [
        ("--max-batch", args.max_batch),
        ("--queue", args.queue),
        ("--max-body-mib", args.max_body_mib),
        ("--top-k", args.top_k),
    ] {
        if value == 0 {
            bail!("{name} must be at least 1");
        }
    }
    let body_timeout = Duration::try_from_secs_f64(args.body_timeout_s)
        .ok()
        .filter(|d| !d.is_zero())
        .context("--body-timeout-s must be a positive number of seconds")?;
    let open = args.model.opener(args.backend)?;
    let options = Options {
        batching: Batching {
            max_batch: args.max_batch,
            max_wait: Duration::from_millis(args.max_wait_ms),
        },
        queue: args.queue,
        max_body: args.max_body_mib << 20,
        top_k: args.top_k,
        body_timeout,
        log_format: Some(args.log_format),
    };
    if args.stdio {
        serve::run_stdio(open, options, std::io::stdin().lock(), std::io::stdout())
    } else {
        serve::run_http(open, args.listen, options)
    }
}
