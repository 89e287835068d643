//! `[model]`: the network's shape, with the paper's values as defaults (Section IV.C).

use std::path::PathBuf;

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// How the per-level vectors of the two streams are fused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    /// The paper's recurrent fusion: the 9-step sequence through a GRU.
    #[default]
    Gru,
    /// "RCFusion - fc": the concatenated vectors through one fully connected layer.
    Fc,
}

/// Which levels of the streams feed the fusion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Levels {
    /// All nine levels (conv1 and the eight residual blocks): the paper's.
    #[default]
    All,
    /// The eight residual blocks without conv1: the authors' released Washington script.
    Residual,
    /// "RCFusion - res5": only the last residual block.
    Last,
}

impl Levels {
    /// The first of the nine stream levels (0 = conv1 … 8 = layer4.1) that feeds the fusion;
    /// every deeper one does too.
    pub fn first(self) -> usize {
        match self {
            Levels::All => 0,
            Levels::Residual => 1,
            Levels::Last => 8,
        }
    }

    /// The stream levels that feed the fusion, shallow to deep.
    pub fn used(self) -> std::ops::Range<usize> {
        self.first()..9
    }
}

/// The activation of the GRU's reset and update gates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateActivation {
    /// The logistic sigmoid of the paper's equations (2) and (3).
    #[default]
    Sigmoid,
    /// Keras 2's `hard_sigmoid`, clip(0.2 x + 0.5, 0, 1): the default `recurrent_activation` of
    /// the Keras 2.2.4 GRU the authors' code uses.
    HardSigmoid,
}

/// How the GRU's recurrent weights W_h{r,z,n} are initialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RecurrentInit {
    /// Xavier (Glorot) uniform, as the paper initialises everything not pretrained.
    #[default]
    Xavier,
    /// A random matrix with orthonormal rows: Keras' `recurrent_initializer="orthogonal"`, the
    /// authors' code's default.
    Orthogonal,
}

/// Which inputs the network sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Modality {
    /// RCFusion over both streams.
    #[default]
    Rgbd,
    /// One ResNet-18 on the RGB image.
    Rgb,
    /// One ResNet-18 on the surface-normal image.
    Depth,
}

impl Modality {
    pub fn name(self) -> &'static str {
        match self {
            Modality::Rgbd => "rgbd",
            Modality::Rgb => "rgb",
            Modality::Depth => "depth",
        }
    }
}

/// `[model]`: the network's shape. Defaults follow the paper (Section IV.C).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// D: the length of each projected level vector.
    pub projection_dim: usize,
    /// M: the number of GRU units (or of the fc fusion layer).
    pub memory: usize,
    pub fusion: Fusion,
    pub levels: Levels,
    pub modality: Modality,
    /// Dropout probability on the fused state before the classifier (training only). The paper
    /// has none, nor does the authors' Keras model (its dropout is inside the GRU).
    pub dropout: f64,
    /// S: input images are S×S; a multiple of 32, at least 32.
    pub image_size: usize,
    /// Input dropout of the GRU: one mask per sequence on the projected vectors (training only;
    /// the authors' code used 0.4).
    pub gru_dropout: f64,
    /// Recurrent dropout of the GRU: one mask per sequence on the state it reads (training
    /// only; the authors' code used 0.4).
    pub gru_recurrent_dropout: f64,
    /// The reset and update gates' activation: `sigmoid` (the paper) or `hard_sigmoid` (the
    /// authors' Keras GRU).
    pub gru_recurrent_activation: GateActivation,
    /// The recurrent weights' initialisation: `xavier` (the paper) or `orthogonal` (Keras).
    pub gru_recurrent_init: RecurrentInit,
    /// torchvision ResNet-18 state dict for the RGB stream (`resnet18-f37072fd.pth`).
    pub rgb_weights: Option<PathBuf>,
    /// torchvision ResNet-18 state dict for the depth stream.
    pub depth_weights: Option<PathBuf>,
    /// Let `train` start a stream from random weights when no state dict is given. Off, a
    /// stream without weights is an error: the paper starts both from ImageNet.
    pub from_scratch: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            projection_dim: 512,
            memory: 50,
            fusion: Fusion::Gru,
            levels: Levels::All,
            modality: Modality::Rgbd,
            dropout: 0.0,
            image_size: 224,
            gru_dropout: 0.0,
            gru_recurrent_dropout: 0.0,
            gru_recurrent_activation: GateActivation::Sigmoid,
            gru_recurrent_init: RecurrentInit::Xavier,
            rgb_weights: None,
            depth_weights: None,
            from_scratch: false,
        }
    }
}

impl ModelConfig {
    /// Checks the values that serde cannot: sizes and probabilities.
    pub fn validate(&self) -> Result<()> {
        let s = self.image_size;
        if s < 32 || !s.is_multiple_of(32) {
            bail!("model.image_size must be a multiple of 32 and at least 32, got {s}");
        }
        if self.projection_dim == 0 {
            bail!("model.projection_dim must be at least 1");
        }
        if self.memory == 0 {
            bail!("model.memory must be at least 1");
        }
        for (name, p) in [
            ("dropout", self.dropout),
            ("gru_dropout", self.gru_dropout),
            ("gru_recurrent_dropout", self.gru_recurrent_dropout),
        ] {
            if !(0.0..1.0).contains(&p) {
                bail!("model.{name} must be in [0, 1), got {p}");
            }
        }
        Ok(())
    }
}
