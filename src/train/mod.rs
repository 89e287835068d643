//! `rcfusion train`: the paper's stages on one split of a processed set — `rgb` and `depth`
//! (one ResNet-18 + classifier each), then `fusion` (RCFusion, its streams started from the
//! stage checkpoints) — with RMSprop, a step LR decay, the max-norm constraint on the GRU and
//! classifier weights, and model selection on the validation subset.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::backend;
use crate::config::{Config, Modality};
use crate::data::loader::{Batch, Loader, LoaderOptions, ProcessedSet, Subset};
use crate::model::checkpoint::{self, CheckpointInfo};
use crate::model::{Network, NetworkConfig, RcFusion, SingleStream};
use crate::{atomic, progress};

mod rmsprop;
mod step;
pub use step::{Stepper, Trainable, time_steps, training_devices};

/// One training stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Rgb,
    Depth,
    Fusion,
}

impl Stage {
    pub const ALL: [Stage; 3] = [Stage::Rgb, Stage::Depth, Stage::Fusion];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Rgb => "rgb",
            Stage::Depth => "depth",
            Stage::Fusion => "fusion",
        }
    }

    pub fn modality(self) -> Modality {
        match self {
            Stage::Rgb => Modality::Rgb,
            Stage::Depth => Modality::Depth,
            Stage::Fusion => Modality::Rgbd,
        }
    }
}

/// `[train]`. Defaults follow the paper (Section IV.C).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub stages: Vec<Stage>,
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub momentum: f32,
    pub alpha: f32,
    pub epsilon: f32,
    pub weight_decay: f32,
    /// Fraction of the epochs after which the learning rate is multiplied by `lr_decay`.
    pub lr_decay_at: f64,
    pub lr_decay: f64,
    /// Max-norm weight constraint on the GRU and classifier weights, applied after each step.
    pub max_norm: Option<f64>,
    /// Rescales the gradients so that their global L2 norm (over all trained parameters) is at
    /// most this, before each step.
    pub clip_grad_norm: Option<f64>,
    /// Initialisations of the non-pretrained parts tried for one epoch each; the best on
    /// validation goes on (the paper's multi-start). 1 trains a single initialisation.
    pub multi_start: usize,
    /// In the fusion stage, train only the projection blocks, fusion and classifier, keeping
    /// the streams the rgb and depth stages fine-tuned (the authors' released code).
    pub freeze_backbones: bool,
    /// Run folder: one sub-folder per split and stage.
    pub output: PathBuf,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            stages: Stage::ALL.to_vec(),
            epochs: 10,
            batch_size: 64,
            learning_rate: 1e-3,
            momentum: 0.9,
            alpha: 0.99,
            epsilon: 1e-5,
            weight_decay: 2e-4,
            lr_decay_at: 0.5,
            lr_decay: 0.1,
            max_norm: Some(4.0),
            clip_grad_norm: None,
            multi_start: 1,
            freeze_backbones: false,
            output: PathBuf::from("runs/wrgbd"),
        }
    }
}

/// Where a stage of a split keeps its files.
pub fn stage_dir(output: &Path, split: u32, stage: Stage) -> PathBuf {
    output.join(format!("split_{split}")).join(stage.name())
}

/// The checkpoint selected on validation.
pub fn best_checkpoint(output: &Path, split: u32, stage: Stage) -> PathBuf {
    stage_dir(output, split, stage).join("best.bpk")
}

/// One epoch's figures, as written to `metrics.jsonl` and `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub learning_rate: f64,
    pub train_loss: f64,
    pub train_accuracy: f64,
    pub validation_accuracy: f64,
    pub pairs_per_s: f64,
}

/// Set by Ctrl-C; the training loop stops at the next batch.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Makes Ctrl-C stop training cleanly: the last finished epoch stays saved for `--resume`.
pub fn install_interrupt_handler() -> Result<()> {
    ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")
}

/// Where a stage stands, committed after each epoch (the file names it points to are written
/// first, so the state never refers to a half-written file).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageState {
    pub epochs_done: usize,
    pub best_validation: f64,
    pub history: Vec<EpochMetrics>,
    /// Weights and optimizer state after the last finished epoch (file names in the stage folder).
    pub weights: Option<String>,
    pub optimizer: Option<String>,
    /// Parameter identities of the model the optimizer state belongs to.
    pub param_ids: Vec<u64>,
    pub finished: bool,
    /// Validation accuracy after the first epoch of each multi-start initialisation.
    #[serde(default)]
    pub starts: Vec<f64>,
}

fn read_state(path: &Path) -> Result<StageState> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not a training state", path.display()))
}

/// The generator seed of a stage's epoch: a function of the epoch alone, so a resumed run draws
/// what an uninterrupted one would.
fn epoch_seed(seed: u64, stage: Stage, epoch: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((stage as u64) << 32) ^ epoch as u64
}

/// The generator seed that initialises a stage's network: start `start` of a multi-start.
fn init_seed(seed: u64, stage: Stage, start: usize) -> u64 {
    seed.wrapping_add(stage as u64)
        .wrapping_add((start as u64) << 40)
}

/// The identities of a module's trainable parameters, in visit order: optimizer state is keyed
/// by them. (Running statistics and frozen parameters have none.)
fn param_ids<M: Module>(module: &M) -> Vec<u64> {
    struct Ids(Vec<u64>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.val().is_require_grad() {
                self.0.push(param.id.val());
            }
        }
    }
    let mut ids = Ids(Vec::new());
    module.visit(&mut ids);
    ids.0
}

/// Gives a module's parameters the identities `ids` (in visit order), so that a module rebuilt
/// from a checkpoint matches the optimizer state saved beside it.
fn with_param_ids<M: Module>(module: M, ids: &[u64]) -> Result<M> {
    struct Assign<'a> {
        ids: &'a [u64],
        next: usize,
    }
    impl ModuleMapper for Assign<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (mut id, tensor, mapper) = param.consume();
            if tensor.is_require_grad() {
                id = self.ids.get(self.next).map_or(id, |&v| ParamId::from(v));
                self.next += 1;
            }
            Param::from_mapped_value(id, tensor, mapper)
        }
    }
    let count = param_ids(&module).len();
    if count != ids.len() {
        bail!(
            "the saved state has {} parameter identities for {count} parameters",
            ids.len()
        );
    }
    let mut assign = Assign { ids, next: 0 };
    Ok(module.map(&mut assign))
}

/// A depth-only batch is fed to the single stream through its `rgb` slot.
fn for_stage(batch: Batch, stage: Stage) -> Batch {
    match stage {
        Stage::Depth => Batch {
            rgb: batch.normals.clone(),
            ..batch
        },
        _ => batch,
    }
}

/// An integer tensor's values, read back to the host.
fn int_values(t: Tensor<1, burn::tensor::Int>) -> Result<Vec<i64>> {
    t.into_data()
        .convert::<i64>()
        .try_to_vec()
        .map_err(|e| anyhow::anyhow!("cannot read back predictions: {e:?}"))
}

/// What a network says about each sample of a subset, in the subset's order.
#[derive(Debug, Clone, Default)]
pub struct Inference {
    /// Sample indices into the processed set.
    pub indices: Vec<usize>,
    pub predicted: Vec<usize>,
    /// The representation the classifier reads, one row per sample (empty unless asked for).
    pub features: Vec<Vec<f32>>,
}

impl Inference {
    pub fn accuracy(&self, set: &ProcessedSet) -> f64 {
        let correct = self
            .indices
            .iter()
            .zip(&self.predicted)
            .filter(|&(&i, &p)| set.samples[i].label == p)
            .count();
        correct as f64 / self.indices.len().max(1) as f64
    }
}

/// Runs `network` over `indices` with no augmentation; `features` also keeps what the
/// classifier reads.
pub fn infer(
    network: &Network,
    set: &ProcessedSet,
    indices: &[usize],
    batch_size: usize,
    device: &Device,
    features: bool,
) -> Result<Inference> {
    let options = LoaderOptions {
        batch_size,
        shuffle: false,
        augment: None,
        seed: 0,
        prefetch: 2,
    };
    let mut out = Inference::default();
    for batch in Loader::new(set, indices, &options, 0, device) {
        let batch = batch?;
        let (feats, logits) = network.outputs(batch.rgb, batch.normals);
        let predicted = int_values(logits.argmax(1).flatten(0, 1))?;
        out.predicted.extend(predicted.iter().map(|&p| p as usize));
        if features {
            let width = feats.dims()[1];
            let values: Vec<f32> = feats
                .into_data()
                .convert::<f32>()
                .try_to_vec()
                .map_err(|e| anyhow::anyhow!("cannot read back features: {e:?}"))?;
            out.features
                .extend(values.chunks(width).map(|row| row.to_vec()));
        }
        out.indices.extend(batch.indices);
    }
    Ok(out)
}

/// Accuracy of `network` on `indices`, with no augmentation.
pub fn accuracy(
    network: &Network,
    set: &ProcessedSet,
    indices: &[usize],
    batch_size: usize,
    device: &Device,
) -> Result<f64> {
    Ok(infer(network, set, indices, batch_size, device, false)?.accuracy(set))
}

struct StageRun<'a> {
    config: &'a Config,
    set: &'a ProcessedSet,
    split: u32,
    stage: Stage,
    progress: bool,
    resume: bool,
}

/// What every epoch of a stage reads.
struct EpochInputs {
    dir: PathBuf,
    train_ix: Vec<usize>,
    val_ix: Vec<usize>,
    options: LoaderOptions,
    /// Training happens on `devices` (autodiff, the main one first), validation on `plain`
    /// (the main device without autodiff).
    devices: Vec<Device>,
    plain: Device,
}

/// One epoch's training figures, before validation.
struct EpochFigures {
    loss: f64,
    accuracy: f64,
    pairs_per_s: f64,
}

impl StageRun<'_> {
    fn label(&self) -> String {
        format!("split {} {}", self.split, self.stage.name())
    }

    /// Trains the stage; `init(start)` builds start `start`'s network (start 0 unless
    /// multi-start tries several). Returns the best validation accuracy.
    fn train<M: Trainable>(&self, init: impl Fn(usize) -> Result<M>) -> Result<f64> {
        let t = &self.config.train;
        let dir = stage_dir(&t.output, self.split, self.stage);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let plain = backend::of(self.config.training_devices()[0]);
        let inputs = EpochInputs {
            train_ix: self
                .set
                .subset(self.split, Subset::Train, self.config.seed)?,
            val_ix: self
                .set
                .subset(self.split, Subset::Validation, self.config.seed)?,
            options: LoaderOptions {
                batch_size: t.batch_size,
                shuffle: true,
                augment: Some(self.config.data.augment.clone()),
                seed: self.config.seed,
                prefetch: 2,
            },
            devices: training_devices(self.config),
            plain,
            dir,
        };
        if inputs.train_ix.is_empty() || inputs.val_ix.is_empty() {
            bail!(
                "split {}: {} training and {} validation samples; both must be non-empty",
                self.split,
                inputs.train_ix.len(),
                inputs.val_ix.len()
            );
        }
        let fresh = |start: usize| -> Result<M> {
            let model = init(start)?;
            Ok(if t.freeze_backbones {
                model.freeze_backbones()
            } else {
                model
            })
        };
        let info = CheckpointInfo {
            network: NetworkConfig::new(
                crate::config::ModelConfig {
                    modality: self.stage.modality(),
                    ..self.config.model.clone()
                },
                self.set.classes.len(),
            ),
            classes: self.set.classes.clone(),
            preprocessing: Some(self.set.settings.clone()),
        };
        let dir = &inputs.dir;
        let decay_epoch = (t.epochs as f64 * t.lr_decay_at).round() as usize;
        let state_path = dir.join("state.json");
        let mut state = if self.resume && state_path.is_file() {
            read_state(&state_path)?
        } else {
            StageState {
                best_validation: f64::NEG_INFINITY,
                ..StageState::default()
            }
        };
        // A resumed stage, finished or not, must be the network the config describes now.
        if let Some(weights) = &state.weights {
            let path = dir.join(weights);
            let saved = checkpoint::read_info(&path)?;
            let changed = saved.network.differences(&info.network);
            if !changed.is_empty() {
                bail!(
                    "cannot resume {}: {} was trained with other [model] settings ({}, checkpoint → config); restore them, or train without --resume",
                    self.label(),
                    path.display(),
                    changed.join(", ")
                );
            }
            if saved.classes != info.classes {
                bail!(
                    "{} was trained on other classes than the processed set's: train without --resume",
                    path.display()
                );
            }
        }
        if state.finished {
            return Ok(state.best_validation);
        }
        let mut stepper = Stepper::new(t, inputs.devices.clone());
        let mut model = None;
        if let (Some(weights), Some(optimizer)) = (&state.weights, &state.optimizer) {
            let mut resumed = fresh(0)?;
            checkpoint::fill(&mut resumed, &dir.join(weights))?;
            let resumed = with_param_ids(resumed, &state.param_ids)
                .with_context(|| format!("{}", state_path.display()))?;
            let path = dir.join(optimizer);
            stepper.optim = stepper.optim.load(&path).map_err(|e| {
                anyhow::anyhow!("cannot read optimizer state {}: {e:?}", path.display())
            })?;
            model = Some(resumed);
            if self.progress {
                eprintln!(
                    "{}: resuming after epoch {}",
                    self.label(),
                    state.epochs_done
                );
            }
        }
        for epoch in state.epochs_done..t.epochs {
            let lr = if epoch >= decay_epoch {
                t.learning_rate * t.lr_decay
            } else {
                t.learning_rate
            };
            let (trained, figures, val_acc, network) = if model.is_none() && t.multi_start > 1 {
                let (trained, figures, val_acc, network, starts, chosen) =
                    self.multi_start(&fresh, &inputs, lr)?;
                stepper = chosen;
                state.starts = starts;
                (trained, figures, val_acc, network)
            } else {
                let start = match model.take() {
                    Some(m) => m,
                    None => fresh(0)?,
                };
                self.epoch(start, &mut stepper, &inputs, epoch, lr, "")?
            };
            let m = EpochMetrics {
                epoch: epoch + 1,
                learning_rate: lr,
                train_loss: figures.loss,
                train_accuracy: figures.accuracy,
                validation_accuracy: val_acc,
                pairs_per_s: figures.pairs_per_s,
            };
            state.history.push(m.clone());
            write_metrics(dir, &state.history)?;
            if self.progress {
                eprintln!(
                    "{} epoch {}/{}: loss {:.3}, train {:.1}%, validation {:.1}%, {:.1} pairs/s",
                    self.label(),
                    m.epoch,
                    t.epochs,
                    m.train_loss,
                    100.0 * m.train_accuracy,
                    100.0 * val_acc,
                    m.pairs_per_s
                );
            }
            if val_acc > state.best_validation {
                state.best_validation = val_acc;
                checkpoint::save(&network, &info, &dir.join("best.bpk"))?;
            }
            let weights = format!("epoch_{}.bpk", epoch + 1);
            let optimizer = format!("epoch_{}.optim.bpk", epoch + 1);
            checkpoint::save(&network, &info, &dir.join(&weights))?;
            atomic::write_with(&dir.join(&optimizer), |tmp| {
                stepper.optim.save(tmp).map_err(|e| {
                    anyhow::anyhow!("cannot write optimizer state {}: {e:?}", tmp.display())
                })
            })?;
            let previous = [
                state.weights.replace(weights),
                state.optimizer.replace(optimizer),
            ];
            state.epochs_done = epoch + 1;
            state.param_ids = param_ids(&trained);
            state.finished = state.epochs_done == t.epochs;
            atomic::write(
                &state_path,
                serde_json::to_string_pretty(&state)?.as_bytes(),
            )?;
            for old in previous.into_iter().flatten() {
                let _ = std::fs::remove_file(dir.join(old));
            }
            model = Some(trained);
        }
        Ok(state.best_validation)
    }

    /// The paper's multi-start: each initialisation trains for the first epoch with its own
    /// optimizer, and the best on validation goes on. Returns the winner, its figures, its
    /// validation accuracy and network, every start's validation accuracy, and its optimizer.
    #[allow(clippy::type_complexity)]
    fn multi_start<M: Trainable>(
        &self,
        fresh: &impl Fn(usize) -> Result<M>,
        inputs: &EpochInputs,
        lr: f64,
    ) -> Result<(M, EpochFigures, f64, Network, Vec<f64>, Stepper)> {
        let t = &self.config.train;
        let mut starts = Vec::with_capacity(t.multi_start);
        let mut best: Option<(M, EpochFigures, f64, Network, Stepper)> = None;
        for start in 0..t.multi_start {
            let mut stepper = Stepper::new(t, inputs.devices.clone());
            let tag = format!(" start {}/{}", start + 1, t.multi_start);
            let (trained, figures, val_acc, network) =
                self.epoch(fresh(start)?, &mut stepper, inputs, 0, lr, &tag)?;
            if self.progress {
                eprintln!(
                    "{}{tag}: validation {:.1}% after one epoch",
                    self.label(),
                    100.0 * val_acc
                );
            }
            starts.push(val_acc);
            if best.as_ref().is_none_or(|b| val_acc > b.2) {
                best = Some((trained, figures, val_acc, network, stepper));
            }
        }
        let (trained, figures, val_acc, network, stepper) =
            best.context("multi_start must be at least 1")?;
        if self.progress {
            let chosen = starts.iter().position(|&v| v == val_acc).unwrap_or(0);
            eprintln!("{}: start {} goes on", self.label(), chosen + 1);
        }
        Ok((trained, figures, val_acc, network, starts, stepper))
    }

    /// Trains `model` for one epoch (epoch index `epoch`, 0-based); returns it with the
    /// epoch's figures, its validation accuracy and its inference network.
    fn epoch<M: Trainable>(
        &self,
        mut model: M,
        stepper: &mut Stepper,
        inputs: &EpochInputs,
        epoch: usize,
        lr: f64,
        tag: &str,
    ) -> Result<(M, EpochFigures, f64, Network)> {
        let t = &self.config.train;
        let seed = epoch_seed(self.config.seed, self.stage, epoch);
        for (i, device) in inputs.devices.iter().enumerate() {
            // Each device draws its own dropout masks; the main one as a single device would.
            device.seed(seed.wrapping_add((i as u64) << 56));
        }
        let bar = progress::bar(
            inputs.train_ix.len() as u64,
            self.progress,
            "{prefix} {bar:30} {pos}/{len} {msg} eta {eta}",
        );
        bar.set_prefix(format!(
            "{}{tag} epoch {}/{}",
            self.label(),
            epoch + 1,
            t.epochs
        ));
        let start = Instant::now();
        let (mut loss_sum, mut correct, mut seen) = (0.0, 0usize, 0usize);
        let batches = Loader::new(
            self.set,
            &inputs.train_ix,
            &inputs.options,
            epoch as u64,
            &inputs.devices[0],
        );
        for batch in batches {
            if INTERRUPTED.load(Ordering::SeqCst) {
                bail!(
                    "interrupted in epoch {} of {}; `rcfusion train --resume` continues after the last finished epoch",
                    epoch + 1,
                    self.label()
                );
            }
            let batch = for_stage(batch?, self.stage);
            let n = batch.indices.len();
            let (stepped, loss_value, right) =
                stepper.step(model, &batch, lr).with_context(|| {
                    format!(
                        "{} epoch {}: the last good checkpoint is {}",
                        self.label(),
                        epoch + 1,
                        inputs.dir.join("best.bpk").display()
                    )
                })?;
            model = stepped;
            correct += right;
            loss_sum += loss_value * n as f64;
            seen += n;
            bar.inc(n as u64);
            bar.set_message(format!(
                "loss {:.3} acc {:.1}% {:.1} pairs/s",
                loss_sum / seen as f64,
                100.0 * correct as f64 / seen as f64,
                seen as f64 / start.elapsed().as_secs_f64()
            ));
        }
        bar.finish_and_clear();
        let figures = EpochFigures {
            loss: loss_sum / seen.max(1) as f64,
            accuracy: correct as f64 / seen.max(1) as f64,
            pairs_per_s: seen as f64 / start.elapsed().as_secs_f64(),
        };
        let network = model.valid().into_network(self.stage.modality());
        let val_acc = accuracy(
            &network,
            self.set,
            &inputs.val_ix,
            t.batch_size,
            &inputs.plain,
        )?;
        Ok((model, figures, val_acc, network))
    }
}

/// `metrics.jsonl` and `metrics.csv` from the epochs so far.
fn write_metrics(dir: &Path, history: &[EpochMetrics]) -> Result<()> {
    let mut jsonl = String::new();
    let mut csv = String::from(
        "epoch,learning_rate,train_loss,train_accuracy,validation_accuracy,pairs_per_s\n",
    );
    for m in history {
        jsonl.push_str(&serde_json::to_string(m)?);
        jsonl.push('\n');
        csv.push_str(&format!(
            "{},{},{},{},{},{}\n",
            m.epoch,
            m.learning_rate,
            m.train_loss,
            m.train_accuracy,
            m.validation_accuracy,
            m.pairs_per_s
        ));
    }
    atomic::write(&dir.join("metrics.jsonl"), jsonl.as_bytes())?;
    atomic::write(&dir.join("metrics.csv"), csv.as_bytes())
}

/// Starts a stream of the fusion network from a trained single-modality checkpoint.
fn stream_from_stage(path: &Path, device: &Device) -> Result<crate::model::resnet::ResNet18> {
    let (network, _) = checkpoint::load(path, device)?;
    match network {
        Network::Single { net, .. } => Ok(net.backbone),
        Network::Fusion(_) => bail!(
            "{} is a fusion checkpoint, not a single-modality one",
            path.display()
        ),
    }
}

/// Trains the configured stages on one split; returns each stage's best validation accuracy.
pub fn train_split(
    config: &Config,
    split: u32,
    progress: bool,
    resume: bool,
) -> Result<Vec<(Stage, f64)>> {
    let set = ProcessedSet::open(&config.data.processed)?;
    if set.settings.image_size != config.model.image_size {
        bail!(
            "{} holds {}² images but [model] image_size is {}: rerun `rcfusion preprocess` with this config",
            set.dir.display(),
            set.settings.image_size,
            config.model.image_size
        );
    }
    let device = training_devices(config).swap_remove(0);
    let mut results = Vec::new();
    for &stage in &config.train.stages {
        let run = StageRun {
            config,
            set: &set,
            split,
            stage,
            progress,
            resume,
        };
        let network_config = NetworkConfig::new(
            crate::config::ModelConfig {
                modality: stage.modality(),
                ..config.model.clone()
            },
            set.classes.len(),
        );
        // Start `start`'s network: fresh non-pretrained parts (initialisation draws from the
        // device's generator), streams from their weights or their stage's checkpoint.
        let build = |start: usize| -> Result<Network> {
            device.seed(init_seed(config.seed, stage, start));
            let mut network = network_config.init_with_backbones(&device)?;
            if let Network::Fusion(net) = &mut network {
                for (which, stream) in [(Stage::Rgb, &mut net.rgb), (Stage::Depth, &mut net.depth)]
                {
                    let path = best_checkpoint(&config.train.output, split, which);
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

#[cfg(test)]
mod tests {
    use super::*;
    use step::tests::rgb_stream;

    #[test]
    fn a_module_refilled_from_a_checkpoint_gets_its_parameter_identities_back() {
        let (cfg, original, device) = rgb_stream();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.bpk");
        let info = CheckpointInfo {
            network: NetworkConfig::new(cfg.clone(), 3),
            classes: vec!["a".into(), "b".into(), "c".into()],
            preprocessing: None,
        };
        let network = original.valid().into_network(Modality::Rgb);
        checkpoint::save(&network, &info, &path).unwrap();
        let mut refilled = SingleStream::new(&cfg, 3, &device);
        checkpoint::fill(&mut refilled, &path).unwrap();
        let refilled = with_param_ids(refilled, &param_ids(&original)).unwrap();
        assert_eq!(param_ids(&refilled), param_ids(&original));
        assert!(refilled.classifier.weight.val().is_require_grad());
        assert!(with_param_ids(refilled, &[1, 2]).is_err());
    }
}
