//! `rcfusion train`: the stages on one split of a processed set — `rgb` and `depth` (one
//! ResNet-18 + classifier each: Table I's single-modality columns), and `fusion` (RCFusion, its
//! streams started from ImageNet as the paper trains it end to end, or from the stage
//! checkpoints as the authors' code does: `fusion_init`) — with RMSprop, a step LR decay, the
//! max-norm constraint, and model selection on the validation subset. Owns `[train]`.
//!
//! - `config`, the `[train]` section;
//! - `stage`, one stage's epochs, multi-start and checkpoints;
//! - `state`, what `--resume` reads back;
//! - `step`, one optimisation step, over one device or several;
//! - `rmsprop`, the optimizer;
//! - `tensorboard`, the event files TensorBoard reads.

mod config;
mod rmsprop;
mod stage;
mod state;
mod step;
mod tensorboard;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use burn::tensor::Device;

pub use config::{FusionInit, MaxNormAxes, NormAxes, STEP_CHECKPOINT_INTERVAL, TrainConfig};
pub use step::{Stepper, Trainable, max_norm, synthetic_steps};

use crate::backend::{self, DeviceSpec};
use crate::data::DataConfig;
use crate::data::processed::ProcessedSet;
use crate::model::checkpoint;
use crate::model::import::TORCHVISION_RESNET18;
use crate::model::resnet::ResNet18;
use crate::model::{Modality, ModelConfig, Network, NetworkConfig, RcFusion, SingleStream};
use crate::progress;
use crate::runs::{EpochMetrics, RunDir, Stage};
use stage::StageRun;
use state::init_seed;

/// What training reads: its own `[train]` section and the sections it composes with.
#[derive(Debug, Clone)]
pub struct Setup<'a> {
    pub model: &'a ModelConfig,
    /// The processed set and the augmentation.
    pub data: &'a DataConfig,
    pub train: &'a TrainConfig,
    /// The training devices, the one that keeps the model first.
    pub devices: Vec<DeviceSpec>,
    pub seed: u64,
    /// The digest of the whole configuration ([`crate::config::digest`]), which the stage
    /// checkpoints carry.
    pub config_digest: String,
    /// The whole configuration as TOML, as the TensorBoard logs show it.
    pub config_text: String,
}

impl Setup<'_> {
    /// What the sections cannot check alone: settings that mean nothing to `train`.
    pub fn check(&self) -> Result<()> {
        if self.model.modality != Modality::Rgbd {
            bail!(
                "[model] modality = \"{}\" means nothing to train: its stages decide what each trains (rgb, depth, fusion); remove the key or set it to \"rgbd\"",
                self.model.modality.name()
            );
        }
        Ok(())
    }
}

/// What training says while it runs, for whoever watches (the command line prints it).
#[derive(Debug, Clone, Copy)]
pub enum Event<'a> {
    /// One optimisation step: `step` counts the stage's steps from 1 over its epochs
    /// (TensorBoard's step); `start` is the multi-start's initialisation (from 1) while several
    /// are tried.
    Step {
        split: u32,
        stage: Stage,
        epoch: usize,
        start: Option<usize>,
        step: u64,
        loss: f64,
        learning_rate: f64,
        pairs_per_s: f64,
    },
    /// A finished epoch, as `metrics.jsonl` records it, of `epochs`.
    Epoch {
        split: u32,
        stage: Stage,
        epochs: usize,
        metrics: &'a EpochMetrics,
    },
    /// A finished stage (or one found finished by `--resume`) and its best validation
    /// accuracy (none without validation).
    Stage {
        split: u32,
        stage: Stage,
        best: Option<f64>,
    },
}

/// Hears training's [`Event`]s.
pub type Observer<'a> = &'a (dyn Fn(&Event) + Sync);

/// The events as lines on stderr: a line per epoch and per stage, per step too with `-v`;
/// nothing with `-q`.
pub fn say(event: &Event) {
    match *event {
        Event::Step {
            split,
            stage,
            epoch,
            start,
            step,
            loss,
            learning_rate,
            pairs_per_s,
        } if progress::verbose() => {
            let start = start.map_or(String::new(), |s| format!(" start {s}"));
            eprintln!(
                "split {split} {}{start} epoch {epoch} step {step}: loss {loss}, learning rate {learning_rate}, {pairs_per_s:.1} pairs/s",
                stage.name()
            );
        }
        Event::Step { .. } => {}
        Event::Epoch {
            split,
            stage,
            epochs,
            metrics: m,
        } => {
            let validation = m.validation_accuracy.map_or("no validation".into(), |v| {
                format!("validation {:.1}%", 100.0 * v)
            });
            progress::say(format_args!(
                "split {split} {} epoch {}/{epochs}: loss {:.3}, train {:.1}%, {validation}, {:.1} pairs/s",
                stage.name(),
                m.epoch,
                m.train_loss,
                100.0 * m.train_accuracy,
                m.pairs_per_s
            ));
        }
        Event::Stage { split, stage, best } => progress::say(format_args!(
            "split {split} {}: {}",
            stage.name(),
            outcome(best)
        )),
    }
}

/// What a finished stage's best validation accuracy says of it.
pub fn outcome(best: Option<f64>) -> String {
    match best {
        Some(best) => format!("best validation accuracy {:.1}%", 100.0 * best),
        None => "trained without validation; the last epoch is kept".into(),
    }
}

/// Set by Ctrl-C; the training loop stops at the next batch.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Makes Ctrl-C stop training cleanly: the last finished epoch stays saved for `--resume`.
pub fn install_interrupt_handler() -> Result<()> {
    ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")
}

/// Whether Ctrl-C stopped (or is stopping) training.
pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// Starts a stream of the fusion network from a trained single-modality checkpoint.
fn stream_from_stage(path: &Path, device: &Device) -> Result<ResNet18> {
    let (network, _) = checkpoint::load(path, device)?;
    match network {
        Network::Single { net, .. } => Ok(net.backbone),
        Network::Fusion(_) => bail!(
            "{} is a fusion checkpoint, not a single-modality one",
            path.display()
        ),
    }
}

/// Refuses a stage whose network would start a stream from random weights, unless
/// `[model] from_scratch` allows it, and a fusion stage under `fusion_init = "stages"` whose
/// stage checkpoints neither exist nor are trained before it in this run.
pub fn check_pretrained(setup: &Setup, split: u32, stage: Stage) -> Result<()> {
    let model = setup.model;
    let runs = RunDir::new(&setup.train.output);
    if stage == Stage::Fusion && setup.train.fusion_init == FusionInit::Stages {
        let stages = &setup.train.stages;
        let fusion_at = stages.iter().position(|&s| s == Stage::Fusion);
        for stream in [Stage::Rgb, Stage::Depth] {
            let path = runs.best_checkpoint(split, stream);
            let trained_before = stages
                .iter()
                .position(|&s| s == stream)
                .is_some_and(|at| Some(at) < fusion_at);
            if !trained_before && !path.is_file() {
                bail!(
                    "split {split} fusion: train.fusion_init = \"stages\" starts the {} stream from {}, which does not exist: train the {} stage first (list it before \"fusion\" in train.stages), or set fusion_init = \"imagenet\" to start both streams from [model]'s ImageNet weights",
                    stream.name(),
                    path.display(),
                    stream.name()
                );
            }
        }
        return Ok(());
    }
    if model.from_scratch {
        return Ok(());
    }
    let streams = match stage {
        Stage::Rgb => vec![Stage::Rgb],
        Stage::Depth => vec![Stage::Depth],
        Stage::Fusion => vec![Stage::Rgb, Stage::Depth],
    };
    for stream in streams {
        let (weights, key, name) = match stream {
            Stage::Depth => (&model.depth_weights, "depth_weights", "depth"),
            _ => (&model.rgb_weights, "rgb_weights", "RGB"),
        };
        if weights.is_none() {
            bail!(
                "split {split} {}: the {name} stream would start from random weights. The paper starts \
                 both streams from ImageNet: get torchvision's {TORCHVISION_RESNET18} (published by \
                 PyTorch; f37072fd is the start of its SHA-256) and set [model] {key} to it (the \
                 shipped configs expect weights/{TORCHVISION_RESNET18} in the repository), or set \
                 [model] from_scratch = true to train from random initialisation",
                stage.name()
            );
        }
    }
    Ok(())
}

/// What `train` does with a stage whose folder already holds files of an earlier run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Existing {
    /// Refuse to touch it (the default: days of training are not thrown away by a typo).
    Refuse,
    /// Continue it from its last checkpoint; a finished stage is kept as it is (`--resume`).
    Resume,
    /// Remove what it holds and train it again from the start (`--overwrite`).
    Overwrite,
}

impl Existing {
    /// What `--resume` and `--overwrite` (which clap keeps apart) ask for.
    pub fn from_flags(resume: bool, overwrite: bool) -> Self {
        match (resume, overwrite) {
            (true, _) => Existing::Resume,
            (_, true) => Existing::Overwrite,
            _ => Existing::Refuse,
        }
    }
}

/// The files of an earlier run in a stage folder, by name (temporary files of killed writers
/// aside: those are removed before training).
fn earlier_files(dir: &Path) -> Result<Vec<String>> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(Vec::new());
    };
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.with_context(|| format!("cannot list {}", dir.display()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if entry.path().is_file() && !name.ends_with(".tmp") {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Refuses, under [`Existing::Refuse`], to train split `split` where one of the configured
/// stages already holds an earlier run's files; the message names the folder, the files and
/// both ways on. Checking every split before the first is trained means a long multi-split
/// run cannot stop on this after hours.
pub fn check_existing(setup: &Setup, split: u32, existing: Existing) -> Result<()> {
    if existing != Existing::Refuse {
        return Ok(());
    }
    let runs = RunDir::new(&setup.train.output);
    for &stage in &setup.train.stages {
        let dir = runs.stage_dir(split, stage);
        let files = earlier_files(&dir)?;
        if !files.is_empty() {
            bail!(
                "split {split} {}: {} already holds a run ({}); pass --resume to continue it (a finished stage is kept), or --overwrite to train it again from the start, replacing those files",
                stage.name(),
                dir.display(),
                files.join(", ")
            );
        }
    }
    Ok(())
}

/// Trains the configured stages on one split; returns each stage's best validation accuracy
/// (none with `validation = "none"`, where the last epoch is kept). `existing` says what to do
/// with stages an earlier run left files in; `observer` hears the steps, epochs and stages.
pub fn train_split(
    setup: &Setup,
    split: u32,
    observer: Observer,
    existing: Existing,
) -> Result<Vec<(Stage, Option<f64>)>> {
    setup.check()?;
    // A device that cannot be opened is said before anything is removed or locked.
    for &spec in &setup.devices {
        backend::available(spec)?;
    }
    let set = ProcessedSet::open(&setup.data.processed)?;
    if set.settings.image_size != setup.model.image_size {
        bail!(
            "{} holds {}² images but [model] image_size is {}: rerun `rcfusion preprocess` with this config",
            set.dir.display(),
            set.settings.image_size,
            setup.model.image_size
        );
    }
    for &stage in &setup.train.stages {
        check_pretrained(setup, split, stage)?;
    }
    let runs = RunDir::new(&setup.train.output);
    let _lock = runs.lock_split(split)?;
    check_existing(setup, split, existing)?;
    for &stage in &setup.train.stages {
        let dir = runs.stage_dir(split, stage);
        // A run killed while writing a checkpoint leaves it under a temporary name.
        crate::atomic::remove_leftovers(&dir)?;
        if existing == Existing::Overwrite {
            let files = earlier_files(&dir)?;
            if !files.is_empty() {
                progress::say(format_args!(
                    "split {split} {}: --overwrite: training again from the start, replacing {} in {}",
                    stage.name(),
                    files.join(", "),
                    dir.display()
                ));
            }
            for name in files {
                let path = dir.join(name);
                std::fs::remove_file(&path)
                    .with_context(|| format!("cannot remove {}", path.display()))?;
            }
        }
    }
    let device = backend::autodiff_devices(&setup.devices).swap_remove(0);
    let mut results = Vec::new();
    for &stage in &setup.train.stages {
        let run = StageRun {
            setup,
            set: &set,
            split,
            stage,
            observer,
            resume: existing == Existing::Resume,
        };
        let network_config =
            NetworkConfig::for_modality(setup.model, stage.modality(), set.classes.len());
        // Start `start`'s network: fresh non-pretrained parts (initialisation draws from the
        // device's generator), streams from their ImageNet weights or, for a fusion stage under
        // `fusion_init = "stages"`, their stage's checkpoint.
        let build = |start: usize| -> Result<Network> {
            device.seed(init_seed(setup.seed, stage, start));
            let mut network = network_config.init_with_backbones(&device)?;
            if let Network::Fusion(net) = &mut network
                && setup.train.fusion_init == FusionInit::Stages
            {
                for (which, stream) in [(Stage::Rgb, &mut net.rgb), (Stage::Depth, &mut net.depth)]
                {
                    let path = runs.best_checkpoint(split, which);
                    *stream = stream_from_stage(&path, &device).with_context(|| {
                        format!(
                            "train.fusion_init = \"stages\": cannot start the {} stream",
                            which.name()
                        )
                    })?;
                }
            }
            // From this start's seed: each start of a multi-start its own initialisation.
            network.initialise_now();
            Ok(network)
        };
        let best = match stage {
            Stage::Fusion => run.train(|start| RcFusion::from_network(build(start)?))?,
            _ => run.train(|start| SingleStream::from_network(build(start)?))?,
        };
        observer(&Event::Stage { split, stage, best });
        results.push((stage, best));
    }
    Ok(results)
}
