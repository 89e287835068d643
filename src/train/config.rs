//! `[train]`: the stages, the optimizer and the schedule. The defaults are `configs/wrgbd.toml`'s:
//! the paper's values (Section IV.C) where it gives them, the authors' released Washington script
//! where the paper is silent; docs/protocol.md sources each one.

use std::path::PathBuf;

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use crate::data::processed::Validation;
use crate::runs::Stage;

/// Where the fusion stage starts its two ResNet-18 streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FusionInit {
    /// From `[model] rgb_weights` / `depth_weights` (torchvision's ImageNet ResNet-18): the
    /// paper's end-to-end training. The `rgb` and `depth` stages are then only the single-stream
    /// baselines, in any order or not at all.
    #[default]
    Imagenet,
    /// From the split's `rgb` and `depth` stage checkpoints, which must exist (or be trained
    /// first in the same run): the authors' released code.
    Stages,
}

impl FusionInit {
    pub fn name(self) -> &'static str {
        match self {
            FusionInit::Imagenet => "imagenet",
            FusionInit::Stages => "stages",
        }
    }
}

/// Over which axes of a weight matrix `[inputs, outputs]` the max-norm constraint bounds the
/// norm (Keras' `MaxNorm(axis=…)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormAxes {
    /// Each output unit's incoming weights (Keras `axis=0`).
    Columns,
    /// Each input's outgoing weights (Keras `axis=1`).
    Rows,
    /// The whole matrix as one vector (Keras `axis=[0, 1]`).
    Whole,
    /// Not constrained.
    None,
}

/// `[train.max_norm_axes]`: which weights `max_norm` bounds, and over which axes. The
/// defaults are the authors' code's (the paper names no layers): the GRU's input kernel as a
/// whole, its recurrent kernel per row, the classifier not at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MaxNormAxes {
    /// The GRU's input weights W_i{r,z,n} `[2D, 3M]`.
    pub gru_input: NormAxes,
    /// The GRU's recurrent weights W_h{r,z,n} `[M, 3M]`.
    pub gru_recurrent: NormAxes,
    /// The classifier's weights `[M, K]` (or `[512, K]` in a single-stream stage).
    pub classifier: NormAxes,
}

impl Default for MaxNormAxes {
    fn default() -> Self {
        Self {
            gru_input: NormAxes::Whole,
            gru_recurrent: NormAxes::Rows,
            classifier: NormAxes::None,
        }
    }
}

/// `[train]`. Defaults: `configs/wrgbd.toml`'s (the paper's, else the authors' Washington
/// script's; docs/protocol.md).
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
    /// Max-norm weight constraint, applied after each step to the weights `max_norm_axes` names.
    pub max_norm: Option<f64>,
    pub max_norm_axes: MaxNormAxes,
    /// Rescales the gradients so that their global L2 norm (over all trained parameters) is at
    /// most this, before each step.
    pub clip_grad_norm: Option<f64>,
    /// Initialisations of the non-pretrained parts tried for one epoch each; the best on
    /// validation goes on (the paper's multi-start). 1 trains a single initialisation.
    pub multi_start: usize,
    /// Where the fusion stage starts its streams: `imagenet` (the paper) or `stages` (the
    /// authors' code).
    pub fusion_init: FusionInit,
    /// In the fusion stage, train only the projection blocks, fusion and classifier, keeping
    /// the streams as they start (the authors' released code, with `fusion_init = "stages"`).
    pub freeze_backbones: bool,
    /// From the learning-rate decay on, leave the projection blocks as they are (the authors'
    /// released code sets their learning rate to 0 after half the epochs).
    pub freeze_projections_at_decay: bool,
    /// How the validation subset that selects the best epoch is carved out of the training
    /// instances: `instances`, `frames`, or `none` (train on all, keep the last epoch).
    pub validation: Validation,
    /// Run folder: one sub-folder per split and stage.
    pub output: PathBuf,
    /// Save a step checkpoint (model, optimizer, place in the epoch) every this many training
    /// steps, so that `--resume` loses at most that much of an epoch. Unset: one after every
    /// [`STEP_CHECKPOINT_INTERVAL`] of training, which keeps a checkpoint's cost (a second or two
    /// for the fusion network) well under 1 % of the work it saves.
    pub checkpoint_every_steps: Option<usize>,
    /// Write TensorBoard event files into each stage folder: per step the loss, learning
    /// rate and pairs/s, per epoch the accuracies and losses, and the config as text.
    pub tensorboard: bool,
}

/// How much training a step checkpoint saves when `checkpoint_every_steps` is not set.
pub const STEP_CHECKPOINT_INTERVAL: std::time::Duration = std::time::Duration::from_secs(600);

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            stages: Stage::ALL.to_vec(),
            epochs: 30,
            batch_size: 64,
            learning_rate: 1e-3,
            momentum: 0.0,
            alpha: 0.9,
            epsilon: 1e-7,
            weight_decay: 2e-4,
            lr_decay_at: 0.5,
            lr_decay: 0.1,
            max_norm: Some(4.0),
            max_norm_axes: MaxNormAxes::default(),
            clip_grad_norm: None,
            multi_start: 3,
            fusion_init: FusionInit::Imagenet,
            freeze_backbones: false,
            freeze_projections_at_decay: false,
            validation: Validation::None,
            output: PathBuf::from("runs/wrgbd"),
            checkpoint_every_steps: None,
            tensorboard: true,
        }
    }
}

impl TrainConfig {
    /// Floats a parameter the optimizer keeps as its state: RMSprop's squared averages, and
    /// its momentum buffers where momentum is on.
    pub fn optimizer_state_copies(&self) -> usize {
        if self.momentum > 0.0 { 2 } else { 1 }
    }

    /// Checks the values that serde cannot: counts, rates and fractions.
    pub fn validate(&self) -> Result<()> {
        if self.stages.is_empty() {
            bail!("train.stages is empty: name at least one of \"rgb\", \"depth\", \"fusion\"");
        }
        for (i, stage) in self.stages.iter().enumerate() {
            if self.stages[..i].contains(stage) {
                bail!("train.stages lists \"{}\" twice", stage.name());
            }
        }
        for (name, value) in [
            ("epochs", self.epochs),
            ("batch_size", self.batch_size),
            ("multi_start", self.multi_start),
            (
                "checkpoint_every_steps",
                self.checkpoint_every_steps.unwrap_or(1),
            ),
        ] {
            if value == 0 {
                bail!("train.{name} must be at least 1");
            }
        }
        let positive = [
            ("learning_rate", Some(self.learning_rate)),
            ("lr_decay", Some(self.lr_decay)),
            ("epsilon", Some(self.epsilon as f64)),
            ("max_norm", self.max_norm),
            ("clip_grad_norm", self.clip_grad_norm),
        ];
        for (name, value) in positive {
            if let Some(v) = value
                && !(v.is_finite() && v > 0.0)
            {
                bail!("train.{name} must be a positive number, got {v}");
            }
        }
        let fractions = [
            ("lr_decay_at", self.lr_decay_at, true),
            ("momentum", self.momentum as f64, false),
            ("alpha", self.alpha as f64, false),
        ];
        for (name, v, closed) in fractions {
            let inside = if closed {
                (0.0..=1.0).contains(&v)
            } else {
                (0.0..1.0).contains(&v)
            };
            if !inside {
                let range = if closed { "[0, 1]" } else { "[0, 1)" };
                bail!("train.{name} must be in {range}, got {v}");
            }
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            bail!(
                "train.weight_decay must be zero or positive, got {}",
                self.weight_decay
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_every_out_of_range_value_is_named() {
        TrainConfig::default().validate().unwrap();
        type Spoil = fn(&mut TrainConfig);
        let cases: [(&str, Spoil); 15] = [
            ("stages is empty", |t| t.stages.clear()),
            ("lists \"rgb\" twice", |t| {
                t.stages = vec![Stage::Rgb, Stage::Rgb]
            }),
            ("epochs must be at least 1", |t| t.epochs = 0),
            ("batch_size must be at least 1", |t| t.batch_size = 0),
            ("multi_start must be at least 1", |t| t.multi_start = 0),
            ("checkpoint_every_steps must be at least 1", |t| {
                t.checkpoint_every_steps = Some(0)
            }),
            ("learning_rate must be a positive", |t| {
                t.learning_rate = 0.0
            }),
            ("learning_rate must be a positive", |t| {
                t.learning_rate = f64::NAN
            }),
            ("lr_decay must be a positive", |t| t.lr_decay = -0.1),
            ("epsilon must be a positive", |t| t.epsilon = 0.0),
            ("max_norm must be a positive", |t| t.max_norm = Some(0.0)),
            ("clip_grad_norm must be a positive", |t| {
                t.clip_grad_norm = Some(-1.0)
            }),
            ("lr_decay_at must be in [0, 1]", |t| t.lr_decay_at = 1.5),
            ("alpha must be in [0, 1)", |t| t.alpha = 1.0),
            ("weight_decay must be zero or positive", |t| {
                t.weight_decay = -1e-4
            }),
        ];
        for (expected, spoil) in cases {
            let mut t = TrainConfig::default();
            spoil(&mut t);
            let err = t.validate().expect_err(expected);
            assert!(err.to_string().contains(expected), "{expected}: {err}");
        }
    }
}
