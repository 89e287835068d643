//! `rcfusion bench`: the real code paths, timed after warm-up.

use std::time::{Duration, Instant};

use anyhow::Result;

use serde::Serialize;

use crate::backend::{self, BackendKind, DeviceSpec};
use crate::config::Config;
use crate::data::augment::Augment;
use crate::data::loader::{Loader, LoaderOptions};
use crate::data::preprocess::{self, Options};
use crate::data::processed::{ProcessedSet, Subset};
use crate::data::synth::{SynthSpec, generate};
use crate::data::{DataConfig, DataFormat};
use crate::kernels::geometry::Geometry;
use crate::kernels::plan::{Pass, Plan};
use crate::kernels::tune;
use crate::model::{Modality, NetworkConfig, random_inputs};
use crate::train;

#[cfg(feature = "ros2")]
mod ros2;
mod serve;

pub use serve::ServeFigures;

/// What to time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Forward pass in eval mode on random inputs.
    Infer,
    /// A full training step (forward, backward, RMSprop, max-norm) on random inputs.
    Train,
    /// The same with both backbones frozen (the authors' released setup).
    TrainFrozen,
    /// Depth encoding, squaring and resizing of Washington-sized crops (crops/s).
    Preprocess,
    /// The loader with augmentation (`[data.augment]`, else the paper's) over a processed set
    /// (pairs/s).
    Load,
    /// `serve` over TCP: `--batch` concurrent clients sending one pair a request, beside a
    /// direct forward pass of that many pairs and the idle server's batch-1 latency.
    Serve,
    /// `rcfusion ros2` over DDS, driven by a Cyclone DDS peer (Python's `cyclonedds`):
    /// 640×480 frames with `--batch` regions each, one frame in flight; frames/s and latency
    /// p50/p99 from publishing a frame to its detections' arrival, beside a direct forward
    /// pass of `--batch` pairs. The rate is regions/s.
    #[cfg(feature = "ros2")]
    Ros2,
    /// Times every candidate plan of each convolution that inference and a training step
    /// run at `--batch`, keeps the winners in the plan cache (`RCFUSION_CACHE_DIR`, else
    /// ~/.cache/rcfusion), then times inference on them.
    Tune,
}

/// One benchmark's figures.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub mode: Mode,
    pub backend: BackendKind,
    /// What ran it: the training devices for the train modes, else the backend's device.
    pub devices: Vec<String>,
    pub batch: usize,
    /// The classifier's width of the benchmarked network (`--num-classes`).
    pub num_classes: usize,
    /// Median over the timed steps (pairs, or crops for `preprocess`, per second).
    pub pairs_per_s: f64,
    pub min_pairs_per_s: f64,
    pub max_pairs_per_s: f64,
    /// From the analytic FLOP count (`infer` and the train modes).
    pub gflops: Option<f64>,
    /// `100 × (max − min) / median` of the timed steps.
    pub spread_percent: f64,
    /// Every timed step's rate, in the order the steps ran: a warm-up or a slow stretch of
    /// the host shows as a run of low rates, where one slow step among many is noise.
    pub step_rates: Vec<f64>,
    /// Page faults the process took during the timed steps (Linux; none elsewhere).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub page_faults: Option<PageFaults>,
    pub peak_rss_mb: f64,
    /// `serve` mode: latencies and the direct passes it is compared with.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub serve: Option<ServeFigures>,
    /// `ros2` mode: frames/s and latencies from the peer's side, and the direct pass.
    #[cfg(feature = "ros2")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ros2: Option<ros2::Ros2Figures>,
    /// `tune` mode: the plan each convolution got, and its time against the default's.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub tuned: Vec<tune::Entry>,
    /// `--profile`: each pass, shape and plan's calls over all the timed steps and their
    /// summed wall time, the longest first.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub convolutions: Vec<tune::Calls>,
    /// `--profile` of `--mode infer` or `tune`: when the RGB and the depth stream of each
    /// timed pass ended, in ms from the pass's start (they run side by side, and the pair
    /// waits for the later one).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub streams_ms: Vec<[f64; 2]>,
}

/// Minor (the page was in memory: a fresh or copied mapping) and major (read from disk)
/// faults.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PageFaults {
    pub minor: u64,
    pub major: u64,
}

impl PageFaults {
    /// This process's faults so far, from /proc/self/stat.
    pub fn now() -> Option<PageFaults> {
        let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
        // The command name may hold spaces; the fields after it are plain numbers, the
        // minor faults 8th and the major ones 10th (fields 10 and 12 of proc(5)).
        let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
        Some(PageFaults {
            minor: fields.get(7)?.parse().ok()?,
            major: fields.get(9)?.parse().ok()?,
        })
    }

    fn since(self, before: PageFaults) -> PageFaults {
        PageFaults {
            minor: self.minor.saturating_sub(before.minor),
            major: self.major.saturating_sub(before.major),
        }
    }
}

/// One convolution's line: its pass (and how many streams ran beside it), shape and plan, then
/// `figures`.
fn write_convolution(
    f: &mut std::fmt::Formatter<'_>,
    pass: Pass,
    streams: usize,
    shape: &Geometry,
    plan: &Plan,
    figures: &str,
) -> std::fmt::Result {
    let pass = match streams {
        1 => format!("{pass:?}"),
        n => format!("{pass:?} ({n} streams)"),
    };
    let (shape, plan) = (shape.to_string(), plan.to_string());
    writeln!(f, "{pass:<21} {shape:<36} {plan:<42} {figures}")
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let unit = if self.mode == Mode::Preprocess {
            "crops/s"
        } else {
            "pairs/s"
        };
        for e in &self.tuned {
            let (ms, default_ms) = (e.micros as f64 / 1e3, e.default_micros as f64 / 1e3);
            let figures = format!(
                "{ms:>8.1} ms  ({:.2}× the default, {default_ms:.1} ms)",
                e.speedup()
            );
            write_convolution(f, e.pass, e.streams, &e.shape, &e.plan, &figures)?;
        }
        if !self.convolutions.is_empty() {
            let steps = self.step_rates.len().max(1) as f64;
            writeln!(
                f,
                "convolutions a timed step (wall time of each call, summed):"
            )?;
            for c in &self.convolutions {
                let (ms, calls) = (c.micros as f64 / 1e3 / steps, c.calls as f64 / steps);
                let figures = format!("{ms:>8.2} ms  ({calls} calls)");
                write_convolution(f, c.pass, c.streams, &c.shape, &c.plan, &figures)?;
            }
            let total: u64 = self.convolutions.iter().map(|c| c.micros).sum();
            writeln!(
                f,
                "{:.1} ms of convolutions a step, against a median step of {:.1} ms; the two \
                 streams of an inference pass run side by side, so their calls overlap",
                total as f64 / 1e3 / steps,
                self.batch as f64 * 1e3 / self.pairs_per_s
            )?;
        }
        if !self.streams_ms.is_empty() {
            let of =
                |f: fn(&[f64; 2]) -> f64| -> Vec<f64> { self.streams_ms.iter().map(f).collect() };
            let lags = of(|[rgb, depth]| (rgb - depth).abs());
            let rgb_last = self
                .streams_ms
                .iter()
                .filter(|[rgb, depth]| rgb > depth)
                .count();
            writeln!(
                f,
                "streams of a timed pass: RGB ended at a median {:.1} ms, depth at {:.1}; the \
                 later one {:.1} ms after the other (median; at most {:.1}), RGB the later in \
                 {rgb_last} of {}",
                median(&of(|[rgb, _]| *rgb)),
                median(&of(|[_, depth]| *depth)),
                median(&lags),
                lags.iter().copied().fold(0.0, f64::max),
                self.streams_ms.len()
            )?;
        }
        write!(
            f,
            "{:?} on {}, batch {}: {:.2} {unit} (median of {}; min {:.2}, max {:.2}, spread {:.0}%){}, \
             peak RSS {:.0} MB",
            self.mode,
            self.devices.join(" + "),
            self.batch,
            self.pairs_per_s,
            self.step_rates.len(),
            self.min_pairs_per_s,
            self.max_pairs_per_s,
            self.spread_percent,
            self.gflops
                .map(|g| format!(", {g:.1} GFLOP/s"))
                .unwrap_or_default(),
            self.peak_rss_mb
        )?;
        if let Some(p) = self.page_faults {
            write!(f, ", page faults {} minor, {} major", p.minor, p.major)?;
        }
        if let Some(s) = &self.serve {
            write!(
                f,
                "\n  {} clients: latency p50 {:.1} ms, p99 {:.1} ms, mean batch {:.1}; \
                 direct forward of {} pairs {:.2} pairs/s (served ÷ direct {:.2})\n  \
                 idle server, one request {:.1} ms; direct batch-1 forward {:.1} ms (ratio {:.2})",
                s.clients,
                s.latency_p50_ms,
                s.latency_p99_ms,
                s.mean_batch,
                s.clients,
                s.forward_pairs_per_s,
                s.throughput_ratio,
                s.idle_request_ms,
                s.forward_1_ms,
                s.idle_request_ms / s.forward_1_ms
            )?;
        }
        #[cfg(feature = "ros2")]
        if let Some(r) = &self.ros2 {
            write!(
                f,
                "\n  {}×{} frames with {} regions: {:.2} frames/s, latency p50 {:.1} ms, p99 {:.1} ms \
                 (publish to detections); direct forward of {} pairs {:.1} ms",
                r.width,
                r.height,
                r.regions_per_frame,
                r.frames_per_s,
                r.latency_p50_ms,
                r.latency_p99_ms,
                r.regions_per_frame,
                r.forward_ms
            )?;
        }
        Ok(())
    }
}

/// Peak resident memory of this process so far (Linux; 0 elsewhere).
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
            line.split_whitespace().nth(1)?.parse::<f64>().ok()
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// What a timing runs: `steps` timed steps at `batch` after one warm-up, their convolutions
/// counted where `profile` asks.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub batch: usize,
    pub steps: usize,
    pub profile: bool,
}

impl Timing {
    /// One unprofiled step: a pass that only has to reach every shape, or a rough rate.
    pub fn once(batch: usize) -> Self {
        Self {
            batch,
            steps: 1,
            profile: false,
        }
    }
}

/// Rates of timed steps, in the order they ran, the page faults taken while they ran, and
/// where profiled, the convolutions they ran and when the streams of each pass ended.
#[derive(Default)]
pub struct Timed {
    pub rates: Vec<f64>,
    pub faults: Option<PageFaults>,
    pub convolutions: Vec<tune::Calls>,
    pub stream_ends: Vec<[Duration; 2]>,
}

/// Times `step` (which handles `items` items) `steps` times after one warm-up, counting the
/// convolutions of the timed steps where `profile` asks.
fn time(
    steps: usize,
    items: usize,
    profile: bool,
    mut step: impl FnMut() -> Result<()>,
) -> Result<Timed> {
    step()?;
    let before = PageFaults::now();
    let mut timed_steps = || -> Result<Vec<f64>> {
        let mut rates = Vec::with_capacity(steps);
        for _ in 0..steps.max(1) {
            let start = Instant::now();
            step()?;
            rates.push(items as f64 / start.elapsed().as_secs_f64());
        }
        Ok(rates)
    };
    let (rates, convolutions, stream_ends) = if profile {
        let (rates, profile) = tune::profiled(timed_steps);
        (rates?, profile.calls, profile.stream_ends)
    } else {
        (timed_steps()?, Vec::new(), Vec::new())
    };
    let faults = PageFaults::now()
        .zip(before)
        .map(|(after, before)| after.since(before));
    Ok(Timed {
        rates,
        faults,
        convolutions,
        stream_ends,
    })
}

/// `data` pointed at a fresh synthetic Washington-layout set under `dir`, with crops of
/// Washington's sizes and no subsampling, and the number of crops in it.
fn synthetic_data(
    config: &Config,
    dir: &std::path::Path,
    frames: usize,
) -> Result<(DataConfig, usize)> {
    let spec = SynthSpec {
        categories: 4,
        instances: 4,
        frames: frames.div_ceil(16).max(1),
        seed: 1,
        crop: [100, 180],
    };
    generate(&dir.join("raw"), &spec)?;
    let data = DataConfig {
        format: DataFormat::Wrgbd,
        root: dir.join("raw"),
        splits: None,
        processed: dir.join("out"),
        every_nth: 1,
        ..config.data.clone()
    };
    Ok((data, spec.categories * spec.instances * spec.frames))
}

pub fn run(
    config: &Config,
    mode: Mode,
    batch: usize,
    steps: usize,
    classes: usize,
    profile: bool,
) -> Result<Report> {
    let batch = batch.max(1);
    if profile {
        check_profile(config, mode)?;
    }
    let size = config.model.image_size;
    let timing = Timing {
        batch,
        steps,
        profile,
    };
    let mut served = None;
    #[cfg(feature = "ros2")]
    let mut over_ros2 = None;
    let mut tuned = Vec::new();
    let (timed, gflops) = match mode {
        Mode::Serve => {
            let (rates, figures) = serve::measure(config, batch, steps, classes)?;
            served = Some(figures);
            forward_rates(config, classes, rates)
        }
        #[cfg(feature = "ros2")]
        Mode::Ros2 => {
            let (rates, figures) = ros2::measure(config, batch, steps, classes)?;
            over_ros2 = Some(figures);
            forward_rates(config, classes, rates)
        }
        Mode::Infer => infer(config, classes, timing)?,
        Mode::Tune => {
            if config.backend != BackendKind::Flex {
                anyhow::bail!(
                    "bench --mode tune times the flex kernels' plans; backend {} runs none of them",
                    config.backend.name()
                );
            }
            tuned = tune::tune_every_shape(
                || time_steps(config, classes, false, Timing::once(batch)).map(drop),
                || infer(config, classes, Timing::once(batch)).map(drop),
            )?;
            infer(config, classes, timing)?
        }
        Mode::Train | Mode::TrainFrozen => {
            let frozen = mode == Mode::TrainFrozen;
            let timed = time_steps(config, classes, frozen, timing)?;
            let network = NetworkConfig::for_modality(&config.model, Modality::Rgbd, classes);
            let g = network.training_flops(frozen) * median(&timed.rates) / 1e9;
            (timed, Some(g))
        }
        Mode::Preprocess => {
            let dir = tempfile_dir()?;
            let (data, crops) = synthetic_data(config, &dir, batch)?;
            let timed = time(steps, crops, false, || {
                let _ = std::fs::remove_dir_all(&data.processed);
                preprocess::run(&data, size, Options::default()).map(|_| ())
            })?;
            let _ = std::fs::remove_dir_all(&dir);
            (timed, None)
        }
        Mode::Load => {
            let dir = tempfile_dir()?;
            let (data, _) = synthetic_data(config, &dir, 4 * batch)?;
            preprocess::run(&data, size, Options::default())?;
            let set = ProcessedSet::open(&data.processed)?;
            let indices = set.subset(1, Subset::Train, config.seed)?;
            let options = LoaderOptions {
                batch_size: batch,
                shuffle: true,
                augment: Some(config.data.augment.clone().unwrap_or_else(Augment::paper)),
                seed: config.seed,
                prefetch: 2,
            };
            let device = backend::open(backend::DeviceSpec::of(config.backend))?;
            let mut epoch = 0;
            let timed = time(steps, indices.len(), false, || {
                epoch += 1;
                for b in Loader::new(&set, &indices, &options, epoch, &device) {
                    b?;
                }
                Ok(())
            })?;
            let _ = std::fs::remove_dir_all(&dir);
            (timed, None)
        }
    };
    let devices = match mode {
        Mode::Train | Mode::TrainFrozen => config.training_devices(),
        _ => vec![DeviceSpec::of(config.backend)],
    };
    let rates = timed.rates;
    let pairs_per_s = median(&rates);
    let min = rates.iter().copied().fold(f64::INFINITY, f64::min);
    let max = rates.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Ok(Report {
        mode,
        backend: config.backend,
        devices: devices.iter().map(|d| d.to_string()).collect(),
        batch,
        num_classes: classes,
        pairs_per_s,
        min_pairs_per_s: min,
        max_pairs_per_s: max,
        gflops,
        spread_percent: 100.0 * (max - min) / pairs_per_s,
        step_rates: rates,
        page_faults: timed.faults,
        peak_rss_mb: peak_rss_mb(),
        serve: served,
        #[cfg(feature = "ros2")]
        ros2: over_ros2,
        tuned,
        convolutions: timed.convolutions,
        streams_ms: timed
            .stream_ends
            .iter()
            .map(|ends| ends.map(|end| end.as_secs_f64() * 1e3))
            .collect(),
    })
}

/// Pairs/s measured outside the timing loop (served, or over DDS), with the GFLOP/s of the
/// forward passes they ran.
fn forward_rates(config: &Config, classes: usize, rates: Vec<f64>) -> (Timed, Option<f64>) {
    let flops = NetworkConfig::new(config.model.clone(), classes).forward_flops();
    let g = flops * median(&rates) / 1e9;
    let timed = Timed {
        rates,
        ..Timed::default()
    };
    (timed, Some(g))
}

/// Refuses `--profile` where the timed steps run no convolution of flex's kernels.
fn check_profile(config: &Config, mode: Mode) -> Result<()> {
    if !matches!(
        mode,
        Mode::Infer | Mode::Tune | Mode::Train | Mode::TrainFrozen
    ) {
        anyhow::bail!(
            "bench --profile counts the convolutions of --mode infer, tune, train and \
             train-frozen; --mode {} runs none",
            clap::ValueEnum::to_possible_value(&mode)
                .map_or_else(String::new, |v| v.get_name().to_owned())
        );
    }
    if config.backend != BackendKind::Flex {
        anyhow::bail!(
            "bench --profile counts the flex kernels' convolutions; backend {} runs none of them",
            config.backend.name()
        );
    }
    Ok(())
}

/// Forward passes in eval mode on random inputs, and their paper-FLOP rate.
fn infer(config: &Config, classes: usize, timing: Timing) -> Result<(Timed, Option<f64>)> {
    let Timing {
        batch,
        steps,
        profile,
    } = timing;
    let device = backend::open(backend::DeviceSpec::of(config.backend))?;
    let network_config = NetworkConfig::new(config.model.clone(), classes);
    let network = network_config.init(&device)?;
    let [rgb, normals] = random_inputs(batch, config.model.image_size, &device);
    let timed = time(steps, batch, profile, || {
        let logits = network.forward(rgb.clone(), normals.clone());
        // Reading the result back waits for the device.
        logits.into_data();
        Ok(())
    })?;
    let g = network_config.forward_flops() * median(&timed.rates) / 1e9;
    Ok((timed, Some(g)))
}

/// Pairs/s of `timing`'s training steps of the configured fusion network on random inputs
/// (`frozen`: backbones frozen), the step `train` takes, over the configured training devices.
fn time_steps(config: &Config, classes: usize, frozen: bool, timing: Timing) -> Result<Timed> {
    let Timing {
        batch,
        steps,
        profile,
    } = timing;
    let step = train::synthetic_steps(&config.training(), classes, frozen, batch)?;
    time(steps, batch, profile, step)
}

/// A fresh scratch folder under the system temp dir.
fn tempfile_dir() -> Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("rcfusion-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// The median of `values`, in any order (the mean of the middle two for an even count).
fn median(values: &[f64]) -> f64 {
    let sorted = sorted(values.to_vec());
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0,
    }
}

/// `values` from the lowest.
fn sorted(mut values: Vec<f64>) -> Vec<f64> {
    values.sort_by(f64::total_cmp);
    values
}

#[cfg(test)]
mod tests {
    use super::median;

    /// Steps are reported in the order they ran, so the median sorts for itself.
    #[test]
    fn the_median_of_rates_in_the_order_they_ran() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&[7.0]), 7.0);
        assert!(median(&[]).is_nan());
    }
}
