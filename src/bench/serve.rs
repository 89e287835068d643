//! `bench --mode serve`: the HTTP server driven over TCP by concurrent clients, beside the
//! forward passes it is built on, in one sitting.

use std::sync::Barrier;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use base64::Engine;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use super::median;
use crate::backend;
use crate::config::Config;
use crate::data::processed::Settings;
use crate::model::NetworkConfig;
use crate::model::checkpoint::CheckpointInfo;
use crate::predict::{Predictor, PreparedPair};
use crate::serve::{self, Options, batcher::Batching};

/// Requests each client sends in one timed round.
const PER_ROUND: usize = 4;

/// What the server adds to the network's own time.
#[derive(Debug, Clone, Serialize)]
pub struct ServeFigures {
    /// Concurrent clients, each sending one pair per request.
    pub clients: usize,
    /// A direct forward pass of `clients` pairs (what the server's batches run), pairs/s.
    pub forward_pairs_per_s: f64,
    /// Served pairs/s ÷ direct pairs/s.
    pub throughput_ratio: f64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    /// Mean pairs per forward pass while the clients ran, from the server's `/metrics`.
    pub mean_batch: f64,
    /// One request on an idle server, median.
    pub idle_request_ms: f64,
    /// A direct batch-1 forward pass, median.
    pub forward_1_ms: f64,
}

pub(super) fn predictor(config: &Config, classes: usize) -> Result<Predictor> {
    let device = backend::open(backend::DeviceSpec::of(config.backend))?;
    let network = NetworkConfig::new(config.model.clone(), classes);
    let info = CheckpointInfo {
        network: network.clone(),
        classes: (0..classes).map(|i| format!("class_{i}")).collect(),
        preprocessing: Some(Settings::new(&config.data, config.model.image_size)),
        provenance: None,
    };
    Ok(Predictor::new(network.init(&device)?, info, device))
}

/// Seconds of each of `steps` calls of `step`, after one warm-up call.
pub(super) fn seconds(steps: usize, mut step: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    step()?;
    (0..steps.max(1))
        .map(|_| {
            let start = Instant::now();
            step().map(|()| start.elapsed().as_secs_f64())
        })
        .collect()
}

/// A request body of one pair of noise images at `size`².
fn request(size: u32, seed: u64) -> Result<String> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut png = || -> Result<String> {
        let img = image::RgbImage::from_fn(size, size, |_, _| image::Rgb(rng.random()));
        let mut bytes = std::io::Cursor::new(Vec::new());
        img.write_to(&mut bytes, image::ImageFormat::Png)?;
        Ok(base64::engine::general_purpose::STANDARD.encode(bytes.into_inner()))
    };
    let (rgb, normals) = (png()?, png()?);
    Ok(serde_json::json!({
        "inputs": [
            {"name": "rgb", "datatype": "BYTES", "shape": [1], "data": [rgb]},
            {"name": "normals", "datatype": "BYTES", "shape": [1], "data": [normals]},
        ],
        "parameters": {"top_k": 1},
    })
    .to_string())
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(600)))
        .build()
        .into()
}

/// Posts `body`, failing unless the answer is 200; returns the seconds it took.
fn post(agent: &ureq::Agent, url: &str, body: &str) -> Result<f64> {
    let start = Instant::now();
    let mut response = agent
        .post(url)
        .header("content-type", "application/json")
        .send(body)?;
    let status = response.status();
    let text = response.body_mut().read_to_string()?;
    if status != 200 {
        bail!("the server answered {status}: {text}");
    }
    Ok(start.elapsed().as_secs_f64())
}

/// The server's pairs inferred and forward passes run so far, from its `/metrics` (NaN where
/// it cannot be read).
fn batch_sizes(agent: &ureq::Agent, base: &str) -> (f64, f64) {
    let read = || -> Result<String> {
        Ok(agent
            .get(format!("{base}/metrics"))
            .call()?
            .body_mut()
            .read_to_string()?)
    };
    let Ok(text) = read() else {
        return (f64::NAN, f64::NAN);
    };
    let value = |name: &str| -> f64 {
        text.lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
            .unwrap_or(0.0)
    };
    (
        value("rcfusion_batch_size_sum"),
        value("rcfusion_batch_size_count"),
    )
}

pub(super) fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

/// Served pairs/s of each round with `clients` concurrent clients, and the figures around it.
pub fn measure(
    config: &Config,
    clients: usize,
    steps: usize,
    classes: usize,
) -> Result<(Vec<f64>, ServeFigures)> {
    let size = config.model.image_size;
    // The forward passes on their own, first, with the same network the server will load.
    let (forward, forward_1) = {
        let direct = predictor(config, classes)?;
        let blank = direct.input_spec().blank();
        let batch: Vec<&PreparedPair> = vec![&blank; clients];
        let full = seconds(steps, || direct.probabilities(&batch).map(drop))?;
        let single = seconds(2 * steps, || direct.probabilities(&batch[..1]).map(drop))?;
        (full, single)
    };
    let forward_pairs_per_s = clients as f64 / median(&forward);
    let forward_1_ms = 1e3 * median(&forward_1);

    let bodies: Vec<String> = (0..clients)
        .map(|c| request(size as u32, c as u64))
        .collect::<Result<_>>()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let address = listener.local_addr()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let options = Options {
        batching: Batching {
            max_batch: clients,
            max_wait: Duration::from_millis(5),
        },
        queue: 4 * clients,
        max_body: 64 << 20,
        top_k: 1,
        body_timeout: Duration::from_secs(30),
        log_format: None,
    };
    let (config_for_server, server_classes) = (config.clone(), classes);
    let open: serve::Open = Box::new(move || predictor(&config_for_server, server_classes));
    let server = runtime.spawn(serve::serve_http(open, listener, options, async {
        let _ = stopped.await;
    }));

    let base = format!("http://{address}");
    let agent = agent();
    let deadline = Instant::now() + Duration::from_secs(600);
    while agent
        .get(format!("{base}/v2/health/ready"))
        .call()
        .map_or(true, |r| r.status() != 200)
    {
        if Instant::now() > deadline || server.is_finished() {
            bail!("the server did not become ready");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let infer = format!("{base}/v2/models/{}/infer", serve::MODEL_NAME);

    let idle = seconds(2 * steps, || post(&agent, &infer, &bodies[0]).map(drop))?;
    let idle_request_ms = 1e3 * median(&idle);

    let barrier = Barrier::new(clients + 1);
    type Phase = (Vec<f64>, Vec<f64>, (f64, f64));
    let (rounds, mut latencies, batches_before) = std::thread::scope(|scope| -> Result<Phase> {
        let workers: Vec<_> = bodies
            .iter()
            .map(|body| {
                let (barrier, infer) = (&barrier, &infer);
                // A failed request is kept for the end: leaving early would strand the
                // others at the barrier.
                scope.spawn(move || -> Result<Vec<f64>> {
                    let agent = self::agent();
                    let mut failure = post(&agent, infer, body).err();
                    barrier.wait();
                    let mut times = Vec::new();
                    for _ in 0..steps.max(1) {
                        barrier.wait();
                        for _ in 0..PER_ROUND {
                            match post(&agent, infer, body) {
                                Ok(t) => times.push(t),
                                Err(e) => failure = failure.or(Some(e)),
                            }
                        }
                        barrier.wait();
                    }
                    failure.map_or(Ok(times), Err)
                })
            })
            .collect();
        barrier.wait();
        let before = batch_sizes(&agent, &base);
        let mut rounds = Vec::new();
        for _ in 0..steps.max(1) {
            barrier.wait();
            let start = Instant::now();
            barrier.wait();
            rounds.push((clients * PER_ROUND) as f64 / start.elapsed().as_secs_f64());
        }
        let mut latencies = Vec::new();
        for worker in workers {
            latencies.extend(worker.join().expect("a client thread panicked")?);
        }
        Ok((rounds, latencies, before))
    })?;
    latencies.sort_by(f64::total_cmp);
    let batches_after = batch_sizes(&agent, &base);
    // The load phase's batches only: the clients' warm-up requests and the idle ones ran alone.
    let mean_batch =
        (batches_after.0 - batches_before.0) / (batches_after.1 - batches_before.1).max(1.0);

    let _ = stop.send(());
    runtime
        .block_on(server)
        .context("the server task failed")??;

    let throughput_ratio = median(&rounds) / forward_pairs_per_s;
    Ok((
        rounds,
        ServeFigures {
            clients,
            forward_pairs_per_s,
            throughput_ratio,
            latency_p50_ms: 1e3 * percentile(&latencies, 0.5),
            latency_p99_ms: 1e3 * percentile(&latencies, 0.99),
            mean_batch,
            idle_request_ms,
            forward_1_ms,
        },
    ))
}
