//! One stage of one split: its epochs, the paper's multi-start, validation-based model
//! selection and the checkpoints `--resume` continues from.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;

use super::config::{FusionInit, STEP_CHECKPOINT_INTERVAL};
use super::state::{
    SavedStart, StageState, Starting, StepPoint, epoch_seed, param_ids, read_state, step_seed,
    with_param_ids,
};
use super::tensorboard::EventWriter;
use super::{Event, Observer, Setup, Stepper, Trainable};
use crate::data::loader::{Batch, Loader, LoaderOptions};
use crate::data::processed::{ProcessedSet, Subset, Validation};
use crate::inference::{Validation as Validated, validate};
use crate::model::checkpoint::{self, CheckpointInfo, Provenance};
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

/// Where an epoch saves its step checkpoints: the stage's state, which names the latest, what
/// the checkpoints carry, and the multi-start initialisation being trained (0 outside one).
struct StepSaving<'a> {
    state: &'a mut StageState,
    info: &'a CheckpointInfo,
    start: usize,
}

/// Writes an optimizer's state to `path` atomically.
fn save_optimizer(stepper: &Stepper, path: &Path) -> Result<()> {
    atomic::write_with(path, |tmp| {
        stepper
            .optim
            .save(tmp)
            .map_err(|e| anyhow::anyhow!("cannot write optimizer state {}: {e:?}", tmp.display()))
    })
}

/// Removes files a newer checkpoint has replaced (one that is already gone is no loss).
fn remove_old(dir: &Path, names: impl IntoIterator<Item = String>) {
    for name in names {
        let _ = std::fs::remove_file(dir.join(name));
    }
}

/// One stage of one split, as `train_split` asks for it.
pub(super) struct StageRun<'a> {
    pub setup: &'a Setup<'a>,
    pub set: &'a ProcessedSet,
    pub split: u32,
    pub stage: Stage,
    pub observer: Observer<'a>,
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
    /// Steps in an epoch.
    steps_per_epoch: usize,
    /// The stage's TensorBoard log (none with `tensorboard = false`), opened once the stage
    /// knows where it resumes.
    log: RefCell<Option<EventWriter>>,
}

impl EpochInputs {
    /// Logs `values` at TensorBoard step `step`, where the stage logs.
    fn log(&self, step: u64, values: &[(&str, f64)]) -> Result<()> {
        match self.log.borrow_mut().as_mut() {
            Some(log) => log.scalars(step as i64, values),
            None => Ok(()),
        }
    }

    /// Pushes the TensorBoard log to the disk.
    fn flush_log(&self) -> Result<()> {
        match self.log.borrow_mut().as_mut() {
            Some(log) => log.flush(),
            None => Ok(()),
        }
    }

    /// The TensorBoard step of step `steps` (from 1) of epoch `epoch` (from 0).
    fn global_step(&self, epoch: usize, steps: usize) -> u64 {
        (epoch * self.steps_per_epoch + steps) as u64
    }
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
    /// The mean loss on the validation subset.
    validation_loss: Option<f64>,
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
/// epoch or step checkpoint (none before the first).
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
        if t.tensorboard {
            self.open_log(&inputs, &progress.state)?;
        }
        for epoch in progress.state.epochs_done..t.epochs {
            let lr = self.learning_rate(epoch);
            let trained = match progress.model.take() {
                None if t.multi_start > 1 => {
                    let winner =
                        self.multi_start(&fresh, &inputs, lr, &mut progress.state, &info)?;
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
                    let saving = StepSaving {
                        state: &mut progress.state,
                        info: &info,
                        start: 0,
                    };
                    let stepper = &mut progress.stepper;
                    self.epoch(start, stepper, &inputs, epoch, lr, "", Some(saving))?
                }
            };
            self.record(&mut progress.state, &inputs, epoch, lr, &trained)?;
            self.keep_if_best(&mut progress.state, &inputs, &info, &trained)?;
            self.commit(&mut progress, &inputs, &info, epoch, trained)?;
        }
        Ok(progress.state.best_validation)
    }

    /// Opens a new TensorBoard file in the stage folder, with the config as text. A stage
    /// resumed past its multi-start tells TensorBoard to drop what an earlier file logged from
    /// the first step trained again (the starts of a multi-start share steps, so a resumed
    /// multi-start keeps what was logged).
    fn open_log(&self, inputs: &EpochInputs, state: &StageState) -> Result<()> {
        let multi_start = self.setup.train.multi_start > 1 && state.epochs_done == 0;
        let resumed_at = match &state.within {
            _ if multi_start => None,
            Some(p) => Some(inputs.global_step(p.epoch, p.steps) + 1),
            None if state.epochs_done > 0 => Some(inputs.global_step(state.epochs_done, 1)),
            None => None,
        };
        let mut log = EventWriter::create(
            &inputs.dir,
            &runs::host_name(),
            resumed_at.map(|s| s as i64),
        )?;
        let config = format!("```toml\n{}\n```", self.setup.config_text.trim_end());
        log.text(0, "config", &config)?;
        *inputs.log.borrow_mut() = Some(log);
        Ok(())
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
        let train_ix = subset(Subset::Train)?;
        let inputs = EpochInputs {
            steps_per_epoch: train_ix.len().div_ceil(t.batch_size),
            log: RefCell::new(None),
            train_ix,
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
            provenance: Some(Provenance {
                commit: crate::COMMIT.into(),
                config_digest: self.setup.config_digest.clone(),
            }),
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
        let fusion_init = (self.stage == Stage::Fusion).then_some(t.fusion_init);
        let state = if self.resume && state_path.is_file() {
            read_state(&state_path)?
        } else {
            StageState {
                validation: t.validation,
                fusion_init,
                ..StageState::default()
            }
        };
        // A fusion state from before the setting started its streams from the stages.
        let started = state
            .fusion_init
            .or((self.stage == Stage::Fusion).then_some(FusionInit::Stages));
        if started != fusion_init {
            bail!(
                "cannot resume {}: {} started its streams with fusion_init = \"{}\", the config says \"{}\"; restore it, or train without --resume",
                self.label(),
                state_path.display(),
                started.map_or("", FusionInit::name),
                t.fusion_init.name()
            );
        }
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
        let latest = state.within.as_ref().map(|p| &p.weights);
        if let Some(weights) = latest.or(state.weights.as_ref()) {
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
        if state.epochs_done == 0 && t.multi_start > 1 {
            // The multi-start takes up its own starts and step checkpoints.
            if state.starting.is_some() || state.within.is_some() {
                let done = state.starting.as_ref().map_or(0, |s| s.scores.len());
                progress::say(format_args!(
                    "{}: resuming the multi-start after {done} of {} starts",
                    self.label(),
                    t.multi_start
                ));
            }
        } else {
            let saved = match &state.within {
                Some(p) => Some((&p.weights, &p.optimizer, &p.param_ids)),
                None => state
                    .weights
                    .as_ref()
                    .zip(state.optimizer.as_ref())
                    .map(|(w, o)| (w, o, &state.param_ids)),
            };
            if let Some((weights, optimizer, ids)) = saved {
                let (resumed, restored) = self.restore(inputs, fresh, weights, optimizer, ids)?;
                (model, stepper) = (Some(resumed), restored);
                match &state.within {
                    Some(p) => progress::say(format_args!(
                        "{}: resuming epoch {} after step {}",
                        self.label(),
                        p.epoch + 1,
                        p.steps
                    )),
                    None => progress::say(format_args!(
                        "{}: resuming after epoch {}",
                        self.label(),
                        state.epochs_done
                    )),
                }
            }
        }
        Ok(Resumed::Going(Progress {
            state,
            stepper,
            model,
        }))
    }

    /// A model and its optimizer as a checkpoint saved them: the weights, the optimizer state
    /// and the parameter identities that tie the two together.
    fn restore<M: Trainable>(
        &self,
        inputs: &EpochInputs,
        fresh: &impl Fn(usize) -> Result<M>,
        weights: &str,
        optimizer: &str,
        ids: &[u64],
    ) -> Result<(M, Stepper)> {
        let mut model = fresh(0)?;
        checkpoint::fill(&mut model, &inputs.dir.join(weights))?;
        let model = with_param_ids(model, ids)
            .with_context(|| format!("{}", self.state_path().display()))?;
        let mut stepper = Stepper::new(self.setup.train, inputs.devices.clone());
        let path = inputs.dir.join(optimizer);
        stepper.optim = stepper.optim.load(&path).map_err(|e| {
            anyhow::anyhow!("cannot read optimizer state {}: {e:?}", path.display())
        })?;
        Ok((model, stepper))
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
            validation_loss: trained.validation_loss,
        };
        state.history.push(m.clone());
        runs::write_metrics(&inputs.dir, &state.history)?;
        let mut scalars = vec![
            ("epoch/train_loss", m.train_loss),
            ("epoch/train_accuracy", m.train_accuracy),
            ("epoch/learning_rate", m.learning_rate),
        ];
        scalars.extend(
            m.validation_accuracy
                .map(|v| ("epoch/validation_accuracy", v)),
        );
        scalars.extend(m.validation_loss.map(|v| ("epoch/validation_loss", v)));
        inputs.log(inputs.global_step(epoch + 1, 0), &scalars)?;
        inputs.flush_log()?;
        (self.observer)(&Event::Epoch {
            split: self.split,
            stage: self.stage,
            epochs: self.setup.train.epochs,
            metrics: &m,
        });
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
        save_optimizer(&progress.stepper, &dir.join(&optimizer))?;
        let state = &mut progress.state;
        let mut previous = vec![
            state.weights.replace(weights),
            state.optimizer.replace(optimizer),
        ];
        if let Some(step) = state.within.take() {
            previous.extend([Some(step.weights), Some(step.optimizer)]);
        }
        if let Some(starting) = state.starting.take() {
            previous.extend([Some(starting.best.weights), Some(starting.best.optimizer)]);
        }
        state.epochs_done = epoch + 1;
        state.param_ids = param_ids(&trained.model);
        state.finished = state.epochs_done == self.setup.train.epochs;
        self.write_state(state)?;
        remove_old(dir, previous.into_iter().flatten());
        progress.model = Some(trained.model);
        Ok(())
    }

    /// Writes the stage's state file.
    fn write_state(&self, state: &StageState) -> Result<()> {
        atomic::write(
            &self.state_path(),
            serde_json::to_string_pretty(state)?.as_bytes(),
        )
    }

    /// Saves a step checkpoint after `point.steps` steps of the epoch under way: its model
    /// and optimizer, then the state that names them, then the step checkpoint before goes.
    fn save_step<M: Trainable>(
        &self,
        saving: &mut StepSaving,
        inputs: &EpochInputs,
        model: &M,
        stepper: &Stepper,
        point: StepPoint,
    ) -> Result<()> {
        let dir = &inputs.dir;
        let network = model.valid().into_network(self.stage.modality());
        checkpoint::save(&network, saving.info, &dir.join(&point.weights))?;
        save_optimizer(stepper, &dir.join(&point.optimizer))?;
        let previous = saving.state.within.replace(point);
        // What TensorBoard was told of the steps so far reaches the disk before the state that
        // a resume continues after.
        inputs.flush_log()?;
        self.write_state(saving.state)?;
        if let Some(old) = previous {
            remove_old(dir, [old.weights, old.optimizer]);
        }
        Ok(())
    }

    /// The paper's multi-start: each initialisation trains for the first epoch with its own
    /// optimizer, and the best on validation goes on. Between starts, the state keeps the
    /// scores so far and the best start's model and optimizer; inside one, its step checkpoints:
    /// a resume takes up both.
    fn multi_start<M: Trainable>(
        &self,
        fresh: &impl Fn(usize) -> Result<M>,
        inputs: &EpochInputs,
        lr: f64,
        state: &mut StageState,
        info: &CheckpointInfo,
    ) -> Result<Winner<M>> {
        let t = self.setup.train;
        let mut starts = Vec::with_capacity(t.multi_start);
        let mut best: Option<(Epoch<M>, Stepper, f64)> = None;
        if let Some(so_far) = &state.starting {
            let saved = &so_far.best;
            let (model, stepper) = self.restore(
                inputs,
                fresh,
                &saved.weights,
                &saved.optimizer,
                &saved.param_ids,
            )?;
            let epoch = Epoch {
                network: model.valid().into_network(self.stage.modality()),
                model,
                figures: EpochFigures {
                    loss: saved.loss,
                    accuracy: saved.accuracy,
                    pairs_per_s: saved.pairs_per_s,
                },
                validation: saved.validation,
                validation_loss: saved.validation_loss,
            };
            let score = epoch.score();
            starts.clone_from(&so_far.scores);
            best = Some((epoch, stepper, score));
        }
        for start in starts.len()..t.multi_start {
            let resumed = state
                .within
                .clone()
                .filter(|p| p.epoch == 0 && p.start == start);
            let (model, mut stepper) = match &resumed {
                Some(p) => self.restore(inputs, fresh, &p.weights, &p.optimizer, &p.param_ids)?,
                None => (fresh(start)?, Stepper::new(t, inputs.devices.clone())),
            };
            self.hold(0, &mut stepper);
            let tag = format!(" start {}/{}", start + 1, t.multi_start);
            let saving = StepSaving { state, info, start };
            let epoch = self.epoch(model, &mut stepper, inputs, 0, lr, &tag, Some(saving))?;
            let score = epoch.score();
            let after = epoch
                .validation
                .map_or(format!("training loss {:.3}", epoch.figures.loss), |v| {
                    format!("validation {:.1}%", 100.0 * v)
                });
            progress::say(format_args!(
                "{}{tag}: {after} after one epoch",
                self.label()
            ));
            starts.push(score);
            let better = best.as_ref().is_none_or(|(_, _, b)| score > *b);
            if better {
                best = Some((epoch, stepper, score));
            }
            if start + 1 < t.multi_start {
                let (kept, kept_stepper, _) = best.as_ref().context("a start was trained")?;
                self.keep_start(
                    state,
                    inputs,
                    &starts,
                    better.then_some((kept, kept_stepper, info)),
                )?;
            }
        }
        let (epoch, stepper, score) = best.context("multi_start must be at least 1")?;
        let chosen = starts.iter().position(|&v| v == score).unwrap_or(0);
        progress::say(format_args!(
            "{}: start {} goes on",
            self.label(),
            chosen + 1
        ));
        Ok(Winner {
            epoch,
            starts,
            stepper,
        })
    }

    /// Records a finished start of a multi-start for a resume: the scores so far and, where
    /// `new_best` gives it, the best start's model and optimizer (else the best saved before
    /// stays); the start's step checkpoint and a replaced best go.
    fn keep_start<M: Trainable>(
        &self,
        state: &mut StageState,
        inputs: &EpochInputs,
        scores: &[f64],
        new_best: Option<(&Epoch<M>, &Stepper, &CheckpointInfo)>,
    ) -> Result<()> {
        let dir = &inputs.dir;
        let mut old = Vec::new();
        let best = match (new_best, state.starting.take()) {
            (Some((epoch, stepper, info)), before) => {
                let n = scores.len();
                let saved = SavedStart {
                    weights: format!("start_{n}.bpk"),
                    optimizer: format!("start_{n}.optim.bpk"),
                    param_ids: param_ids(&epoch.model),
                    loss: epoch.figures.loss,
                    accuracy: epoch.figures.accuracy,
                    pairs_per_s: epoch.figures.pairs_per_s,
                    validation: epoch.validation,
                    validation_loss: epoch.validation_loss,
                };
                checkpoint::save(&epoch.network, info, &dir.join(&saved.weights))?;
                save_optimizer(stepper, &dir.join(&saved.optimizer))?;
                if let Some(b) = before {
                    old.extend([b.best.weights, b.best.optimizer]);
                }
                saved
            }
            (None, Some(before)) => before.best,
            (None, None) => bail!("a multi-start has no best start to keep"),
        };
        state.starting = Some(Starting {
            scores: scores.to_vec(),
            best,
        });
        if let Some(step) = state.within.take() {
            old.extend([step.weights, step.optimizer]);
        }
        self.write_state(state)?;
        remove_old(dir, old);
        Ok(())
    }

    /// Trains `model` for one epoch (epoch index `epoch`, 0-based), from its step checkpoint
    /// where `saving`'s state holds one, saving step checkpoints as `[train]` asks where
    /// `saving` is given.
    #[allow(clippy::too_many_arguments)]
    fn epoch<M: Trainable>(
        &self,
        mut model: M,
        stepper: &mut Stepper,
        inputs: &EpochInputs,
        epoch: usize,
        lr: f64,
        tag: &str,
        mut saving: Option<StepSaving>,
    ) -> Result<Epoch<M>> {
        let t = self.setup.train;
        let seed = epoch_seed(self.setup.seed, self.stage, epoch);
        let from = saving
            .as_ref()
            .and_then(|s| s.state.within.clone().filter(|p| p.start == s.start))
            .filter(|p| p.epoch == epoch);
        let (mut steps, mut loss_sum, mut correct, mut seen, seconds_before) = from
            .map_or((0, 0.0, 0, 0, 0.0), |p| {
                (p.steps, p.loss_sum, p.correct, p.seen, p.seconds)
            });
        let bar = progress::bar(
            inputs.train_ix.len() as u64,
            true,
            "{prefix} {bar:30} {pos}/{len} {msg} eta {eta}",
        );
        let multi_start =
            (t.multi_start > 1 && epoch == 0).then(|| saving.as_ref().map_or(0, |s| s.start) + 1);
        let tags: [String; 3] = ["train/loss", "train/learning_rate", "train/pairs_per_s"].map(
            |tag| match multi_start {
                Some(start) => format!("start_{start}/{tag}"),
                None => tag.to_string(),
            },
        );
        bar.set_prefix(format!(
            "{}{tag} epoch {}/{}",
            self.label(),
            epoch + 1,
            t.epochs
        ));
        bar.set_position(seen as u64);
        let start = Instant::now();
        let seconds = || seconds_before + start.elapsed().as_secs_f64();
        let mut last_saved = Instant::now();
        let batches = Loader::from_batch(
            self.set,
            &inputs.train_ix,
            &inputs.options,
            epoch as u64,
            steps,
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
            // Each step draws its dropout masks from a seed of its own, so that a resumed epoch
            // draws what an uninterrupted one would; each device its own, the main one as a
            // single device would.
            for (i, device) in inputs.devices.iter().enumerate() {
                device.seed(step_seed(seed, steps).wrapping_add((i as u64) << 56));
            }
            let n = batch.indices.len();
            let stepping = Instant::now();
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
            steps += 1;
            correct += right;
            loss_sum += loss_value * n as f64;
            seen += n;
            let step_rate = n as f64 / stepping.elapsed().as_secs_f64();
            let global = inputs.global_step(epoch, steps);
            inputs.log(
                global,
                &[
                    (&tags[0], loss_value),
                    (&tags[1], lr),
                    (&tags[2], step_rate),
                ],
            )?;
            (self.observer)(&Event::Step {
                split: self.split,
                stage: self.stage,
                epoch: epoch + 1,
                start: multi_start,
                step: global,
                loss: loss_value,
                learning_rate: lr,
                pairs_per_s: step_rate,
            });
            bar.inc(n as u64);
            bar.set_message(format!(
                "loss {:.3} acc {:.1}% {:.1} pairs/s",
                loss_sum / seen as f64,
                100.0 * correct as f64 / seen as f64,
                seen as f64 / seconds()
            ));
            let due = match t.checkpoint_every_steps {
                Some(every) => steps % every == 0,
                None => last_saved.elapsed() >= STEP_CHECKPOINT_INTERVAL,
            };
            // The epoch's last step is followed by the epoch's own checkpoint.
            if let Some(saving) = saving.as_mut()
                && due
                && steps < inputs.steps_per_epoch
            {
                let name = match saving.start {
                    0 if t.multi_start == 1 || epoch > 0 => {
                        format!("epoch_{}_step_{steps}", epoch + 1)
                    }
                    start => format!("epoch_{}_start_{}_step_{steps}", epoch + 1, start + 1),
                };
                let point = StepPoint {
                    start: saving.start,
                    epoch,
                    steps,
                    weights: format!("{name}.bpk"),
                    optimizer: format!("{name}.optim.bpk"),
                    param_ids: param_ids(&model),
                    loss_sum,
                    correct,
                    seen,
                    seconds: seconds(),
                };
                self.save_step(saving, inputs, &model, stepper, point)?;
                last_saved = Instant::now();
            }
        }
        bar.finish_and_clear();
        let figures = EpochFigures {
            loss: loss_sum / seen.max(1) as f64,
            accuracy: correct as f64 / seen.max(1) as f64,
            pairs_per_s: seen as f64 / seconds(),
        };
        let network = model.valid().into_network(self.stage.modality());
        let validation = if inputs.val_ix.is_empty() {
            None
        } else {
            Some(validate(
                &network,
                self.set,
                &inputs.val_ix,
                t.batch_size,
                &inputs.plain,
                format!("{}{tag} epoch {} validation", self.label(), epoch + 1),
            )?)
        };
        Ok(Epoch {
            model,
            figures,
            validation: validation.map(|v: Validated| v.accuracy),
            validation_loss: validation.map(|v| v.loss),
            network,
        })
    }
}
