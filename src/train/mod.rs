//! `rcfusion train`: the paper's stages on one split of a processed set — `rgb` and `depth`
//! (one ResNet-18 + classifier each), then `fusion` (RCFusion, its streams started from the
//! stage checkpoints) — with RMSprop, a step LR decay, the max-norm constraint on the GRU and
//! classifier weights, and model selection on the validation subset. Owns `[train]`.
//!
//! - `config`, the `[train]` section;
//! - `stage`, one stage's epochs, multi-start and checkpoints;
//! - `state`, what `--resume` reads back;
//! - `step`, one optimisation step, over one device or several;
//! - `rmsprop`, the optimizer.

mod config;
mod rmsprop;
mod stage;
mod state;
mod step;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use burn::tensor::Device;

pub use config::TrainConfig;
pub use step::{Stepper, Trainable, synthetic_steps};

use crate::backend::{self, DeviceSpec};
use crate::data::DataConfig;
use crate::data::processed::ProcessedSet;
use crate::model::checkpoint;
use crate::model::import::TORCHVISION_RESNET18;
use crate::model::resnet::ResNet18;
use crate::model::{Modality, ModelConfig, Network, NetworkConfig, RcFusion, SingleStream};
use crate::runs::{RunDir, Stage};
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

/// Set by Ctrl-C; the training loop stops at the next batch.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Makes Ctrl-C stop training cleanly: the last finished epoch stays saved for `--resume`.
pub fn install_interrupt_handler() -> Result<()> {
    ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")
}

fn interrupted() -> bool {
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
/// `[model] from_scratch` allows it. A fusion stream starts from its stage's checkpoint when
/// there is one (or will be: the stage runs first), else from its state dict.
pub fn check_pretrained(setup: &Setup, split: u32, stage: Stage) -> Result<()> {
    let model = setup.model;
    if model.from_scratch {
        return Ok(());
    }
    let runs = RunDir::new(&setup.train.output);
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
        let from_stage = stage == Stage::Fusion
            && (setup.train.stages.contains(&stream)
                || runs.best_checkpoint(split, stream).is_file());
        if weights.is_none() && !from_stage {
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

/// Trains the configured stages on one split; returns each stage's best validation accuracy
/// (none with `validation = "none"`, where the last epoch is kept).
pub fn train_split(
    setup: &Setup,
    split: u32,
    progress: bool,
    resume: bool,
) -> Result<Vec<(Stage, Option<f64>)>> {
    setup.check()?;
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
    for &stage in &setup.train.stages {
        // A run killed while writing a checkpoint leaves it under a temporary name.
        crate::atomic::remove_leftovers(&runs.stage_dir(split, stage))?;
    }
    let device = backend::autodiff_devices(&setup.devices).swap_remove(0);
    let mut results = Vec::new();
    for &stage in &setup.train.stages {
        let run = StageRun {
            setup,
            set: &set,
            split,
            stage,
            progress,
            resume,
        };
        let network_config =
            NetworkConfig::for_modality(setup.model, stage.modality(), set.classes.len());
        // Start `start`'s network: fresh non-pretrained parts (initialisation draws from the
        // device's generator), streams from their weights or their stage's checkpoint.
        let build = |start: usize| -> Result<Network> {
            device.seed(init_seed(setup.seed, stage, start));
            let mut network = network_config.init_with_backbones(&device)?;
            if let Network::Fusion(net) = &mut network {
                for (which, stream) in [(Stage::Rgb, &mut net.rgb), (Stage::Depth, &mut net.depth)]
                {
                    let path = runs.best_checkpoint(split, which);
                    if path.is_file() {
                        *stream = stream_from_stage(&path, &device)?;
                    }
                }
            }
            Ok(network)
        };
        let best = match stage {
            Stage::Fusion => run.train(|start| RcFusion::from_network(build(start)?))?,
            _ => run.train(|start| SingleStream::from_network(build(start)?))?,
        };
        results.push((stage, best));
    }
    Ok(results)
}
