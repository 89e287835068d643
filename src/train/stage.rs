//! One stage of one split: its epochs, the paper's multi-start, validation-based model
//! selection and the checkpoints `--resume` continues from.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;

use super::state::{StageState, epoch_seed, param_ids, read_state, with_param_ids};
use super::{Setup, Stepper, Trainable};
use crate::data::loader::{Batch, Loader, LoaderOptions};
use crate::data::processed::{ProcessedSet, Subset, Validation};
use crate::inference::accuracy;
use crate::model::checkpoint::{self, CheckpointInfo};
use crate::model::{Network, NetworkConfig};
use crate::runs::{self, EpochMetrics, RunDir, Stage};
use crate::{atomic, backend, progress};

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

/// One stage of one split, as `train_split` asks for it.
pub(super) struct StageRun<'a> {
    pub setup: &'a Setup<'a>,
    pub set: &'a ProcessedSet,
    pub split: u32,
    pub stage: Stage,
    pub progress: bool,
    pub resume: bool,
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

/// A model after one epoch of training.
struct Epoch<M> {
    model: M,
    figures: EpochFigures,
    /// Accuracy on the validation subset; none with `validation = "none"`.
    validation: Option<f64>,
    /// `model` in evaluation mode, as a checkpoint holds it.
    network: Network,
}

impl<M> Epoch<M> {
    /// What multi-start ranks starts by: validation accuracy, or without validation the
    /// negated training loss.
    fn score(&self) -> f64 {
        self.validation.unwrap_or(-self.figures.loss)
    }
}

/// The multi-start initialisation that goes on.
struct Winner<M> {
    epoch: Epoch<M>,
    /// Every start's score after its first epoch ([`Epoch::score`]), in order.
    starts: Vec<f64>,
    /// Its optimizer.
    stepper: Stepper,
}

/// Where `--resume` finds a stage.
// Made once a stage: boxing the larger variant buys nothing.
#[allow(clippy::large_enum_variant)]
enum Resumed<M> {
    /// Trained to its last epoch already, with its best validation accuracy.
    Finished(Option<f64>),
    Going(Progress<M>),
}

/// A stage under way: where it stands, the optimizer, and the model after the last finished
/// epoch (none before the first).
struct Progress<M> {
    state: StageState,
    stepper: Stepper,
    model: Option<M>,
}

impl StageRun<'_> {
    fn label(&self) -> String {
        format!("split {} {}", self.split, self.stage.name())
    }

    /// Trains the stage; `init(start)` builds start `start`'s network (start 0 unless
    /// multi-start tries several). Returns the best validation accuracy (none without
    /// validation).
    pub(super) fn train<M: Trainable>(
        &self,
        init: impl Fn(usize) -> Result<M>,
    ) -> Result<Option<f64>> {
        let t = self.setup.train;
        let inputs = self.inputs()?;
        let fresh = |start: usize| -> Result<M> {
            let model = init(start)?;
            Ok(if t.freeze_backbones {
                model.freeze_backbones()
            } else {
                model
            })
        };
        let info = self.checkpoint_info();
        let mut progress = match self.resumed(&inputs, &info, &fresh)? {
            Resumed::Finished(best) => return Ok(best),
            Resumed::Going(progress) => progress,
        };
        for epoch in progress.state.epochs_done..t.epochs {
            let lr = self.learning_rate(epoch);
            let trained = match progress.model.take() {
                None if t.multi_start > 1 => {
                    let winner = self.multi_start(&fresh, &inputs, lr)?;
                    progress.stepper = winner.stepper;
                    progress.state.starts = winner.starts;
                    winner.epoch
                }
                model => {
                    let start = match model {
                        Some(m) => m,
                        None => fresh(0)?,
                    };
                    self.hold(epoch, &mut progress.stepper);
                    self.epoch(start, &mut progress.stepper, &inputs, epoch, lr, "")?
                }
            };
            self.record(&mut progress.state, &inputs, epoch, lr, &trained)?;
            self.keep_if_best(&mut progress.state, &inputs, &info, &trained)?;
            self.commit(&mut progress, &inputs, &info, epoch, trained)?;
        }
        Ok(progress.state.best_validation)
    }

    /// What every epoch reads: the stage folder (made here), the split's training and
    /// validation subsets, the loader's options and the devices.
    fn inputs(&self) -> Result<EpochInputs> {
        let t = self.setup.train;
        let dir = RunDir::new(&t.output).stage_dir(self.split, self.stage);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let subset = |subset| {
            self.set
                .subset_with(self.split, subset, self.setup.seed, t.validation)
        };
        let inputs = EpochInputs {
            train_ix: subset(Subset::Train)?,
            val_ix: subset(Subset::Validation)?,
            options: LoaderOptions {
                batch_size: t.batch_size,
                shuffle: true,
                augment: self.setup.data.augment.clone(),
                seed: self.setup.seed,
                prefetch: 2,
            },
            devices: backend::autodiff_devices(&self.setup.devices),
            plain: backend::of(self.setup.devices[0]),
            dir,
        };
        let validates = t.validation != Validation::None;
        if inputs.train_ix.is_empty() || (validates && inputs.val_ix.is_empty()) {
            bail!(
                "split {}: {} training and {} validation samples (validation = \"{}\"); both must be non-empty",
                self.split,
                inputs.train_ix.len(),
                inputs.val_ix.len(),
                t.validation.name()
            );
        }
        Ok(inputs)
    }

    /// What the stage's checkpoints carry.
    fn checkpoint_info(&self) -> CheckpointInfo {
        CheckpointInfo {
            network: NetworkConfig::for_modality(
                self.setup.model,
                self.stage.modality(),
                self.set.classes.len(),
            ),
            classes: self.set.classes.clone(),
            preprocessing: Some(self.set.settings.clone()),
        }
    }

    fn state_path(&self) -> PathBuf {
        RunDir::new(&self.setup.train.output).state(self.split, self.stage)
    }

    /// The epoch from which the learning rate decays.
    fn decay_epoch(&self) -> usize {
        let t = self.setup.train;
        (t.epochs as f64 * t.lr_decay_at).round() as usize
    }

    fn learning_rate(&self, epoch: usize) -> f64 {
        let t = self.setup.train;
        if epoch >= self.decay_epoch() {
            t.learning_rate * t.lr_decay
        } else {
            t.learning_rate
        }
    }

    /// Holds the projection blocks from the decay on, where the config asks.
    fn hold(&self, epoch: usize, stepper: &mut Stepper) {
        stepper.hold_projections =
            self.setup.train.freeze_projections_at_decay && epoch >= self.decay_epoch();
    }

    /// Where the stage stands: from its state file under `--resume` (the network it names
    /// checked against the config, the model and optimizer restored), else from the start.
    fn resumed<M: Trainable>(
        &self,
        inputs: &EpochInputs,
        info: &CheckpointInfo,
        fresh: &impl Fn(usize) -> Result<M>,
    ) -> Result<Resumed<M>> {
        let t = self.setup.train;
        let state_path = self.state_path();
        let state = if self.resume && state_path.is_file() {
            read_state(&state_path)?
        } else {
            StageState {
                validation: t.validation,
                ..StageState::default()
            }
        };
        if state.validation != t.validation {
            bail!(
                "cannot resume {}: {} was trained with validation = \"{}\", the config says \"{}\"; restore it, or train without --resume",
                self.label(),
                state_path.display(),
                state.validation.name(),
                t.validation.name()
            );
        }
        // A resumed stage, finished or not, must be the network the config describes now.
        if let Some(weights) = &state.weights {
            let path = inputs.dir.join(weights);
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
            return Ok(Resumed::Finished(state.best_validation));
        }
        let mut stepper = Stepper::new(t, inputs.devices.clone());
        let mut model = None;
        if let (Some(weights), Some(optimizer)) = (&state.weights, &state.optimizer) {
            let mut resumed = fresh(0)?;
            checkpoint::fill(&mut resumed, &inputs.dir.join(weights))?;
            let resumed = with_param_ids(resumed, &state.param_ids)
                .with_context(|| format!("{}", state_path.display()))?;
            let path = inputs.dir.join(optimizer);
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
        Ok(Resumed::Going(Progress {
            state,
            stepper,
            model,
        }))
    }

    /// Adds the epoch's figures to the stage's metrics files, and says them.
    fn record<M>(
        &self,
        state: &mut StageState,
        inputs: &EpochInputs,
        epoch: usize,
        lr: f64,
        trained: &Epoch<M>,
    ) -> Result<()> {
        let m = EpochMetrics {
            epoch: epoch + 1,
            learning_rate: lr,
            train_loss: trained.figures.loss,
            train_accuracy: trained.figures.accuracy,
            validation_accuracy: trained.validation,
            pairs_per_s: trained.figures.pairs_per_s,
        };
        state.history.push(m.clone());
        runs::write_metrics(&inputs.dir, &state.history)?;
        if self.progress {
            let validation = trained.validation.map_or("no validation".into(), |v| {
                format!("validation {:.1}%", 100.0 * v)
            });
            eprintln!(
                "{} epoch {}/{}: loss {:.3}, train {:.1}%, {validation}, {:.1} pairs/s",
                self.label(),
                m.epoch,
                self.setup.train.epochs,
                m.train_loss,
                100.0 * m.train_accuracy,
                m.pairs_per_s
            );
        }
        Ok(())
    }

    /// Model selection: the epoch becomes `best.bpk` where its validation accuracy is the
    /// best so far (without validation, every epoch does, so the last is kept).
    fn keep_if_best<M>(
        &self,
        state: &mut StageState,
        inputs: &EpochInputs,
        info: &CheckpointInfo,
        trained: &Epoch<M>,
    ) -> Result<()> {
        let better = match (trained.validation, state.best_validation) {
            (Some(v), Some(best)) => v > best,
            _ => true,
        };
        if better {
            state.best_validation = trained.validation;
            checkpoint::save(&trained.network, info, &inputs.dir.join("best.bpk"))?;
        }
        Ok(())
    }

    /// Commits the finished epoch: its weights and optimizer state, then the state file that
    /// names them (written last, so it never names a file not yet complete), then the previous
    /// epoch's files go.
    fn commit<M: Trainable>(
        &self,
        progress: &mut Progress<M>,
        inputs: &EpochInputs,
        info: &CheckpointInfo,
        epoch: usize,
        trained: Epoch<M>,
    ) -> Result<()> {
        let dir = &inputs.dir;
        let weights = format!("epoch_{}.bpk", epoch + 1);
        let optimizer = format!("epoch_{}.optim.bpk", epoch + 1);
        checkpoint::save(&trained.network, info, &dir.join(&weights))?;
        atomic::write_with(&dir.join(&optimizer), |tmp| {
            progress.stepper.optim.save(tmp).map_err(|e| {
                anyhow::anyhow!("cannot write optimizer state {}: {e:?}", tmp.display())
            })
        })?;
        let state = &mut progress.state;
        let previous = [
            state.weights.replace(weights),
            state.optimizer.replace(optimizer),
        ];
        state.epochs_done = epoch + 1;
        state.param_ids = param_ids(&trained.model);
        state.finished = state.epochs_done == self.setup.train.epochs;
        atomic::write(
            &self.state_path(),
            serde_json::to_string_pretty(&state)?.as_bytes(),
        )?;
        for old in previous.into_iter().flatten() {
            let _ = std::fs::remove_file(dir.join(old));
        }
        progress.model = Some(trained.model);
        Ok(())
    }

    /// The paper's multi-start: each initialisation trains for the first epoch with its own
    /// optimizer, and the best on validation goes on.
    fn multi_start<M: Trainable>(
        &self,
        fresh: &impl Fn(usize) -> Result<M>,
        inputs: &EpochInputs,
        lr: f64,
    ) -> Result<Winner<M>> {
        let t = self.setup.train;
        let mut starts = Vec::with_capacity(t.multi_start);
        let mut best: Option<(Epoch<M>, Stepper, f64)> = None;
        for start in 0..t.multi_start {
            let mut stepper = Stepper::new(t, inputs.devices.clone());
            self.hold(0, &mut stepper);
            let tag = format!(" start {}/{}", start + 1, t.multi_start);
            let epoch = self.epoch(fresh(start)?, &mut stepper, inputs, 0, lr, &tag)?;
            let score = epoch.score();
            if self.progress {
                let after = epoch
                    .validation
                    .map_or(format!("training loss {:.3}", epoch.figures.loss), |v| {
                        format!("validation {:.1}%", 100.0 * v)
                    });
                eprintln!("{}{tag}: {after} after one epoch", self.label());
            }
            starts.push(score);
            if best.as_ref().is_none_or(|(_, _, b)| score > *b) {
                best = Some((epoch, stepper, score));
            }
        }
        let (epoch, stepper, score) = best.context("multi_start must be at least 1")?;
        if self.progress {
            let chosen = starts.iter().position(|&v| v == score).unwrap_or(0);
            eprintln!("{}: start {} goes on", self.label(), chosen + 1);
        }
        Ok(Winner {
            epoch,
            starts,
            stepper,
        })
    }

    /// Trains `model` for one epoch (epoch index `epoch`, 0-based).
    fn epoch<M: Trainable>(
        &self,
        mut model: M,
        stepper: &mut Stepper,
        inputs: &EpochInputs,
        epoch: usize,
        lr: f64,
        tag: &str,
    ) -> Result<Epoch<M>> {
        let t = self.setup.train;
        let seed = epoch_seed(self.setup.seed, self.stage, epoch);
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
            if super::interrupted() {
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
        let validation = if inputs.val_ix.is_empty() {
            None
        } else {
            Some(accuracy(
                &network,
                self.set,
                &inputs.val_ix,
                t.batch_size,
                &inputs.plain,
            )?)
        };
        Ok(Epoch {
            model,
            figures,
            validation,
            network,
        })
    }
}
