//! `rcfusion check`: the preflight before a days-long job. It reads everything `preprocess`,
//! `train` and `eval` will need and reports, check by check, what is there and what is missing,
//! without training: the dataset, what `preprocess` would skip, the stream weights, the
//! processed set, the output folder, the devices, and the time an epoch will take.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::backend::{self, BackendKind, DeviceSpec};
use crate::config::Config;
use crate::data::DataFormat;
use crate::data::dataset::Dataset;
use crate::data::processed::{self, ProcessedSet, Settings, Subset, Validation};
use crate::data::reader;
use crate::model::checkpoint;
use crate::model::import::{self, TORCHVISION_RESNET18};
use crate::model::resnet::ResNet18;
use crate::model::{Modality, NetworkConfig};
use crate::runs::Stage;
use crate::{progress, train};

/// The Washington RGB-D evaluation set as distributed (`rgbd-dataset_eval`): crops,
/// categories, instances, trials.
pub const WASHINGTON_EVAL: [usize; 4] = [41_877, 51, 300, 10];

/// The classes of OCID's ARID20 / ARID10 semantic crops (the RCFusion paper, §IV-A). Their crop
/// counts are published nowhere we could read, so `check` compares the classes alone.
pub const OCID_CLASSES: usize = 49;

/// How one check came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ok,
    /// Worth a look; the run can start.
    Warning,
    /// The run cannot start (or would fail) until this is fixed.
    Fail,
}

/// One check: what was looked at, how it came out, and what was found.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: &'static str,
    pub status: Status,
    pub message: String,
}

/// Every check, and whether the run can start (no check failed).
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub ok: bool,
    pub checks: Vec<Check>,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for c in &self.checks {
            let status = match c.status {
                Status::Ok => "ok",
                Status::Warning => "warning",
                Status::Fail => "FAIL",
            };
            writeln!(f, "{status:<8} {:<10} {}", c.name, c.message)?;
        }
        if self.ok {
            write!(f, "the run can start")
        } else {
            write!(f, "the run cannot start: fix the checks marked FAIL")
        }
    }
}

/// What `check` may skip.
#[derive(Debug, Clone)]
pub struct Options {
    /// Time one training step to estimate an epoch.
    pub timing: bool,
    /// The splits the run will train (checked against the dataset's trials); none: every
    /// trial for the disk estimate, split 1 for the epoch estimate.
    pub splits: Option<Vec<u32>>,
}

/// Runs every check on `config`.
pub fn run(config: &Config, options: Options) -> Report {
    let mut checks = Vec::new();
    let dataset = dataset_checks(config, &mut checks);
    checks.extend(weights_checks(config));
    checks.push(processed_check(config, dataset.as_ref()));
    if let Some(splits) = &options.splits {
        checks.push(splits_check(config, splits, dataset.as_ref()));
    }
    let network = NetworkConfig::for_modality(
        &config.model,
        Modality::Rgbd,
        classes(config, dataset.as_ref()),
    );
    checks.push(output_check(
        config,
        &network,
        dataset.as_ref(),
        options.splits.as_ref().map(Vec::len),
    ));
    checks.push(devices_check(config));
    if options.timing {
        let split = options.splits.as_ref().and_then(|s| s.first().copied());
        checks.push(timing_check(
            config,
            &network,
            dataset.as_ref(),
            split.unwrap_or(1),
        ));
    }
    let ok = checks.iter().all(|c| c.status != Status::Fail);
    Report { ok, checks }
}

/// `splits`: every split asked for is one of the dataset's trials.
fn splits_check(config: &Config, splits: &[u32], dataset: Option<&Dataset>) -> Check {
    let list: Vec<String> = splits.iter().map(u32::to_string).collect();
    let Some(dataset) = dataset else {
        return check(
            "splits",
            Status::Warning,
            format!(
                "splits {} cannot be checked without the dataset",
                list.join(", ")
            ),
        );
    };
    let trials = dataset.trials.len();
    let missing: Vec<String> = splits
        .iter()
        .filter(|&&s| s == 0 || s as usize > trials)
        .map(u32::to_string)
        .collect();
    if missing.is_empty() {
        check(
            "splits",
            Status::Ok,
            format!(
                "splits {} of the dataset's {trials} trials",
                list.join(", ")
            ),
        )
    } else {
        check(
            "splits",
            Status::Fail,
            format!(
                "split {} not among the {trials} trials of {} (splits are numbered from 1)",
                missing.join(", "),
                config.data.root.display()
            ),
        )
    }
}

fn check(name: &'static str, status: Status, message: impl Into<String>) -> Check {
    Check {
        name,
        status,
        message: message.into(),
    }
}

/// The class count the run will have: the dataset's categories, else the paper's 51.
fn classes(config: &Config, dataset: Option<&Dataset>) -> usize {
    dataset
        .map(|d| {
            d.samples
                .iter()
                .map(|s| s.category.as_str())
                .collect::<BTreeSet<_>>()
                .len()
        })
        .filter(|&k| k > 0)
        .unwrap_or(match config.data.format {
            DataFormat::Ocid => OCID_CLASSES,
            _ => WASHINGTON_EVAL[1],
        })
}

/// `dataset`: what the reader finds; `skips`: what `preprocess` would skip and why.
/// What to download and unpack as the dataset root of a `format`, as README says at length.
fn where_to_get(format: DataFormat) -> &'static str {
    match format {
        DataFormat::Wrgbd => {
            "download the RGB-D Object Dataset's evaluation set (rgbd-dataset_eval, the cropped objects) and the ten trials' testinstance_ids.txt, and unpack both there (README, \"Washington RGB-D\")"
        }
        DataFormat::Ocid => {
            "unpack the RCFusion authors' OCID crops there (ARID20_crops/, ARID10_crops/, split_files_and_labels/; README, \"OCID\")"
        }
        DataFormat::List => "the list's image paths are read against this folder",
    }
}

fn dataset_checks(config: &Config, checks: &mut Vec<Check>) -> Option<Dataset> {
    let data = &config.data;
    let set = match reader::read(data) {
        Ok(set) => set,
        Err(e) => {
            let mut message = format!("{e:#}");
            if !data.root.is_dir() {
                message += &format!(": {}", where_to_get(data.format));
            }
            checks.push(check("dataset", Status::Fail, message));
            return None;
        }
    };
    let categories: BTreeSet<&str> = set.samples.iter().map(|s| s.category.as_str()).collect();
    let instances: BTreeSet<&str> = set.samples.iter().map(|s| s.instance.as_str()).collect();
    let counts = [
        set.samples.len(),
        categories.len(),
        instances.len(),
        set.trials.len(),
    ];
    let mut message = format!(
        "{} pairs (every_nth = {} selected them of {} complete pairs found), {} categories, {} instances, {} trials in {}",
        counts[0],
        data.every_nth,
        set.found,
        counts[1],
        counts[2],
        counts[3],
        data.root.display()
    );
    let mut status = if set.samples.is_empty() {
        Status::Fail
    } else {
        Status::Ok
    };
    if data.format == DataFormat::Wrgbd {
        let [crops, cats, insts, trials] = WASHINGTON_EVAL;
        message +=
            &format!("; the Washington evaluation set has {crops} / {cats} / {insts} / {trials}");
        if counts[1..] != WASHINGTON_EVAL[1..] || set.found != crops {
            status = status.max_with(Status::Warning);
            message += " (this is not all of it)";
        } else if counts[0] != crops {
            status = status.max_with(Status::Warning);
            message += &format!(
                " (every_nth = {} thins frames that are already every 5th video frame)",
                data.every_nth
            );
        }
    }
    let published = data
        .expected_classes
        .or((data.format == DataFormat::Ocid).then_some(OCID_CLASSES));
    if let Some(classes) = published {
        message += &format!("; the dataset is published with {classes} classes");
        if counts[1] != classes {
            status = status.max_with(Status::Warning);
            message += " (this is not all of it)";
        }
    }
    checks.push(check("dataset", status, message));
    checks.push(skips_check(&set));
    checks.push(validation_check(config, &set));
    Some(set)
}

/// `validation`: whether the subset that selects the best epoch shares frames' neighbours with
/// training. Held-out instances (or OCID sequences) do not; a tenth of the frames of a category
/// with fewer than three groups to hold out, or `validation = "frames"`, are near-duplicates of
/// training frames, and their accuracy flatters the model.
fn validation_check(config: &Config, set: &Dataset) -> Check {
    let mode = config.train.validation;
    let held: BTreeSet<&str> = set
        .trials
        .first()
        .map(|t| t.test_instances.iter().map(String::as_str).collect())
        .unwrap_or_default();
    let mut groups: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
    for s in set
        .samples
        .iter()
        .filter(|s| !held.contains(s.instance.as_str()))
    {
        groups
            .entry(s.category.as_str())
            .or_default()
            .insert(s.instance.as_str());
    }
    let unit = if config.data.format == DataFormat::Ocid {
        "sequences"
    } else {
        "instances"
    };
    let short: Vec<&str> = groups
        .iter()
        .filter(|(_, g)| g.len() < 3)
        .map(|(c, _)| *c)
        .collect();
    match mode {
        Validation::None => check(
            "validation",
            Status::Ok,
            "validation = \"none\": every training frame trains and the last epoch is kept",
        ),
        Validation::Frames => check(
            "validation",
            Status::Warning,
            format!(
                "validation = \"frames\" holds out a tenth of each category's frames, whose neighbours in their video train: near-duplicates, so validation accuracy flatters the model; \"instances\" holds out whole {unit}"
            ),
        ),
        Validation::Instances if short.is_empty() => check(
            "validation",
            Status::Ok,
            format!(
                "validation = \"instances\" holds out one of the training {unit} of every category"
            ),
        ),
        Validation::Instances => {
            let shown: Vec<&str> = short.iter().take(5).copied().collect();
            let more = if short.len() > 5 {
                format!(" and {} more", short.len() - 5)
            } else {
                String::new()
            };
            check(
                "validation",
                Status::Warning,
                format!(
                    "{} of {} categories ({}{more}) have fewer than three training {unit} to hold one out, so their validation frames are a tenth of frames whose neighbours train: near-duplicates, which flatter validation accuracy{}",
                    short.len(),
                    groups.len(),
                    shown.join(", "),
                    if unit == "sequences" {
                        " (crops listed without a sequence folder carry no sequence)"
                    } else {
                        ""
                    }
                ),
            )
        }
    }
}

impl Status {
    /// The worse of two.
    fn max_with(self, other: Status) -> Status {
        let rank = |s| match s {
            Status::Ok => 0,
            Status::Warning => 1,
            Status::Fail => 2,
        };
        if rank(other) > rank(self) {
            other
        } else {
            self
        }
    }
}

fn skips_check(set: &Dataset) -> Check {
    if set.skips.is_empty() {
        return check(
            "skips",
            Status::Ok,
            "the reader skips nothing (images that do not decode are found by preprocess)",
        );
    }
    let mut by_reason: BTreeMap<String, (usize, &str)> = BTreeMap::new();
    for s in &set.skips {
        // Reasons naming a file differ per item; group by their first words.
        let key: String = s.reason.split(':').next().unwrap_or(&s.reason).to_string();
        by_reason.entry(key).or_insert((0, &s.item)).0 += 1;
    }
    let reasons: Vec<String> = by_reason
        .iter()
        .map(|(reason, (n, first))| format!("{n} × {reason} (first: {first})"))
        .collect();
    check(
        "skips",
        Status::Warning,
        format!(
            "preprocess would skip {}: {}",
            set.skips.len(),
            reasons.join("; ")
        ),
    )
}

/// `weights`: each stream's state dict present, loadable and matching the hash in its name;
/// or the refusal `train` would give.
fn weights_checks(config: &Config) -> Vec<Check> {
    let setup = config.training();
    if let Some(e) = setup
        .train
        .stages
        .iter()
        .find_map(|&stage| train::check_pretrained(&setup, 1, stage).err())
    {
        return vec![check("weights", Status::Fail, format!("{e:#}"))];
    }
    let model = &config.model;
    let mut paths: BTreeMap<&Path, Vec<&str>> = BTreeMap::new();
    let needs = |stage: Stage| config.train.stages.contains(&stage);
    for (path, stream, stage) in [
        (&model.rgb_weights, "RGB", Stage::Rgb),
        (&model.depth_weights, "depth", Stage::Depth),
    ] {
        if let Some(path) = path
            && (needs(stage) || needs(Stage::Fusion))
        {
            paths.entry(path).or_default().push(stream);
        }
    }
    if paths.is_empty() {
        return vec![check(
            "weights",
            Status::Ok,
            "from_scratch = true: the streams start from random weights",
        )];
    }
    paths
        .into_iter()
        .map(|(path, streams)| {
            let streams = streams.join(" and ");
            match weights_file(path) {
                Ok(found) => check(
                    "weights",
                    Status::Ok,
                    format!("{streams} stream: {} ({found})", path.display()),
                ),
                Err(e) => check("weights", Status::Fail, format!("{streams} stream: {e:#}")),
            }
        })
        .collect()
}

/// Loads a stream's state dict as `train` will; describes what was found.
fn weights_file(path: &Path) -> Result<String> {
    if !path.is_file() {
        anyhow::bail!(
            "{} does not exist: put torchvision's {TORCHVISION_RESNET18} there (published by PyTorch; f37072fd is the start of its SHA-256)",
            path.display()
        );
    }
    let size = std::fs::metadata(path)?.len();
    // `load_backbone` refuses a file whose contents miss the hash in its name.
    let mut stream = ResNet18::new(&backend::device(BackendKind::Flex));
    let report = import::load_backbone(&mut stream, path)?;
    let hash = import::sha256(path)?;
    Ok(format!(
        "{:.1} MB, SHA-256 {}…, {} tensors loaded",
        size as f64 / 1e6,
        &hash[..16],
        report.applied
    ))
}

/// `processed`: missing, stale (other settings, or other pairs than the dataset's) or current.
fn processed_check(config: &Config, dataset: Option<&Dataset>) -> Check {
    let dir = &config.data.processed;
    if !processed::exists(dir) {
        return check(
            "processed",
            Status::Warning,
            format!(
                "{} holds no processed set yet: `rcfusion preprocess` writes it",
                dir.display()
            ),
        );
    }
    let set = match ProcessedSet::open(dir) {
        Ok(set) => set,
        Err(e) => {
            return check(
                "processed",
                Status::Fail,
                format!("{e:#}: rerun `rcfusion preprocess`"),
            );
        }
    };
    let wanted = Settings::new(&config.data, config.model.image_size);
    if set.settings != wanted {
        return check(
            "processed",
            Status::Warning,
            format!(
                "{} is stale: made with other settings ({:?}; the config asks for {:?}); `rcfusion preprocess` redoes it",
                dir.display(),
                set.settings,
                wanted
            ),
        );
    }
    if let Some(d) = dataset {
        let have: BTreeSet<&str> = set.samples.iter().map(|s| s.id.as_str()).collect();
        let missing = d
            .samples
            .iter()
            .filter(|s| !have.contains(s.id.as_str()))
            .count();
        if missing > 0 {
            return check(
                "processed",
                Status::Warning,
                format!(
                    "{} is stale: {missing} of the dataset's {} pairs are not in it; `rcfusion preprocess` adds them",
                    dir.display(),
                    d.samples.len()
                ),
            );
        }
    }
    check(
        "processed",
        Status::Ok,
        format!(
            "{} is current: {} pairs, {} classes, {} trials",
            dir.display(),
            set.samples.len(),
            set.classes.len(),
            set.trials.len()
        ),
    )
}

/// `output`: the run folder writable, and room for what the run writes there.
fn output_check(
    config: &Config,
    network: &NetworkConfig,
    dataset: Option<&Dataset>,
    splits: Option<usize>,
) -> Check {
    let out = &config.train.output;
    // The folder, or the nearest one above it that `train` would create it in: nothing is
    // created, and a probe file is written and removed.
    let existing = out
        .ancestors()
        .find(|p| p.exists())
        .unwrap_or(Path::new("."));
    let probe = || -> Result<()> {
        if !existing.is_dir() {
            anyhow::bail!(
                "{} cannot be created: {} is not a folder",
                out.display(),
                existing.display()
            );
        }
        let file = existing.join(format!(".rcfusion-check.{}", std::process::id()));
        std::fs::write(&file, b"probe")
            .with_context(|| format!("{} is not writable", existing.display()))?;
        std::fs::remove_file(&file).with_context(|| format!("cannot remove {}", file.display()))
    };
    if let Err(e) = probe() {
        return check("output", Status::Fail, format!("{e:#}"));
    }
    let stage_bytes: u64 = config
        .train
        .stages
        .iter()
        .map(|s| {
            let network =
                NetworkConfig::for_modality(&network.model, s.modality(), network.num_classes);
            checkpoint::stage_bytes(&network, config.train.optimizer_state_copies())
        })
        .sum();
    let splits =
        splits.unwrap_or_else(|| dataset.map_or(WASHINGTON_EVAL[3], |d| d.trials.len().max(1)));
    let needed = stage_bytes * splits as u64;
    let gb = |b: u64| b as f64 / 1e9;
    match free_bytes(existing) {
        Some(free) if free < needed => check(
            "output",
            Status::Fail,
            format!(
                "{}: {:.1} GB free, the run writes about {:.1} GB ({} splits × the stages' checkpoints and optimizer state)",
                out.display(),
                gb(free),
                gb(needed),
                splits
            ),
        ),
        Some(free) => check(
            "output",
            Status::Ok,
            format!(
                "{} is writable: {:.1} GB free, the run writes about {:.1} GB ({splits} splits)",
                out.display(),
                gb(free),
                gb(needed)
            ),
        ),
        None => check(
            "output",
            Status::Warning,
            format!(
                "{} is writable; its free space cannot be read here (the run writes about {:.1} GB)",
                out.display(),
                gb(needed)
            ),
        ),
    }
}

#[cfg(unix)]
fn free_bytes(path: &Path) -> Option<u64> {
    let stat = rustix::fs::statvfs(path).ok()?;
    Some(stat.f_bavail.saturating_mul(stat.f_frsize))
}

#[cfg(not(unix))]
fn free_bytes(_: &Path) -> Option<u64> {
    None
}

/// `devices`: each training device answers a small computation.
fn devices_check(config: &Config) -> Check {
    let specs = config.training_devices();
    let mut failed = Vec::new();
    for &spec in &specs {
        if let Err(e) = probe_device(spec) {
            failed.push(format!("{spec}: {e}"));
        }
    }
    let names: Vec<String> = specs.iter().map(ToString::to_string).collect();
    if failed.is_empty() {
        check(
            "devices",
            Status::Ok,
            format!("{} answer(s)", names.join(", ")),
        )
    } else {
        check(
            "devices",
            Status::Fail,
            format!("not available: {}", failed.join("; ")),
        )
    }
}

/// A device that has no adapter panics inside its backend; that is caught and reported.
fn probe_device(spec: DeviceSpec) -> std::result::Result<(), String> {
    // The caller names the device; the reason alone is said here.
    backend::available(spec).map_err(|e| e.root_cause().to_string())?;
    let outcome = std::panic::catch_unwind(|| {
        let device = backend::of(spec);
        let x = burn::tensor::Tensor::<1>::from_floats([1.0, 2.0, 3.0], &device);
        x.sum().into_scalar::<f32>()
    });
    match outcome {
        Ok(sum) if (sum - 6.0).abs() < 1e-6 => Ok(()),
        Ok(sum) => Err(format!("1 + 2 + 3 came out as {sum}")),
        Err(panic) => Err(panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "the backend panicked".into())),
    }
}

/// `epoch`: one timed training step of the fusion network at the configured batch, scaled to
/// `split`'s training subset.
fn timing_check(
    config: &Config,
    network: &NetworkConfig,
    dataset: Option<&Dataset>,
    split: u32,
) -> Check {
    let batch = config.train.batch_size;
    let pairs = ProcessedSet::open(&config.data.processed)
        .ok()
        .and_then(|set| {
            set.subset_with(split, Subset::Train, config.seed, config.train.validation)
                .ok()
        })
        .map(|ix| (ix.len(), format!("split {split}'s training pairs")))
        .or(dataset.map(|d| {
            (
                d.samples.len(),
                "all pairs, an upper bound until preprocessed".to_string(),
            )
        }));
    let job = progress::Job::spinner("check: timing a training step");
    let start = Instant::now();
    let rate = train::synthetic_steps(
        &config.training(),
        network.num_classes,
        config.train.freeze_backbones,
        batch,
    )
    .and_then(|mut step| {
        // The first step warms up; the second is timed.
        step()?;
        let started = Instant::now();
        step()?;
        Ok(batch as f64 / started.elapsed().as_secs_f64())
    });
    job.finish();
    match (rate, pairs) {
        (Ok(rate), Some((n, what))) => {
            let seconds = n as f64 / rate;
            check(
                "epoch",
                Status::Ok,
                format!(
                    "{rate:.2} pairs/s at batch {batch} on {} ({:.0} s to measure): a fusion epoch over {n} pairs ({what}) takes about {}",
                    config.training_devices()[0],
                    start.elapsed().as_secs_f64(),
                    duration(seconds)
                ),
            )
        }
        (Ok(rate), None) => check(
            "epoch",
            Status::Warning,
            format!(
                "{rate:.2} pairs/s at batch {batch}; without a dataset the epoch cannot be sized"
            ),
        ),
        (Err(e), _) => check(
            "epoch",
            Status::Fail,
            format!("a training step failed: {e:#}"),
        ),
    }
}

fn duration(seconds: f64) -> String {
    if seconds < 120.0 {
        format!("{seconds:.0} s")
    } else if seconds < 7200.0 {
        format!("{:.0} min", seconds / 60.0)
    } else {
        format!("{:.1} h", seconds / 3600.0)
    }
}
