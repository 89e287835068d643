//! RCFusion and the single-modality baselines.

use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::gru::PaperGru;
use super::projection::{ProjectionBlock, XAVIER};
use super::resnet::{FEATURE_DIM, LEVEL_CHANNELS, LEVEL_STRIDES, ResNet18};
use super::config::{Fusion, Levels, ModelConfig};

fn classifier(d_in: usize, classes: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, classes)
        .with_initializer(XAVIER)
        .init(device)
}

/// Everything the fusion network computes on the way to its logits, for inspection and parity
/// checks against other implementations.
pub struct FusionTrace {
    /// Projected RGB vectors `[B, D]`, one per used level, shallow to deep.
    pub rgb: Vec<Tensor<2>>,
    /// Projected depth vectors `[B, D]`, one per used level.
    pub depth: Vec<Tensor<2>>,
    /// GRU states `[B, L, M]` (absent for fc fusion).
    pub states: Option<Tensor<3>>,
    /// The fused representation the classifier reads `[B, M]` (the last GRU state).
    pub features: Tensor<2>,
    /// Class scores before softmax `[B, K]`.
    pub logits: Tensor<2>,
}

/// The two-stream recurrent convolutional fusion network.
#[derive(Module, Debug)]
pub struct RcFusion {
    pub rgb: ResNet18,
    pub depth: ResNet18,
    pub proj_rgb: Vec<ProjectionBlock>,
    pub proj_depth: Vec<ProjectionBlock>,
    pub gru: Option<PaperGru>,
    /// The "RCFusion - fc" alternative to the GRU.
    pub fc: Option<Linear>,
    pub dropout: Dropout,
    pub classifier: Linear,
    /// "RCFusion - res5": only the deepest level feeds the fusion.
    pub last_only: bool,
}

impl RcFusion {
    pub fn new(config: &ModelConfig, classes: usize, device: &Device) -> Self {
        let last_only = config.levels == Levels::Last;
        let used: Vec<usize> = if last_only { vec![8] } else { (0..9).collect() };
        let d = config.projection_dim;
        let m = config.memory;
        let projections = || -> Vec<ProjectionBlock> {
            used.iter()
                .map(|&l| {
                    let height = config.image_size / LEVEL_STRIDES[l];
                    ProjectionBlock::new(LEVEL_CHANNELS[l], height, d, device)
                })
                .collect()
        };
        let (gru, fc) = match config.fusion {
            Fusion::Gru => (Some(PaperGru::new(2 * d, m, device)), None),
            Fusion::Fc => (None, Some(classifier(used.len() * 2 * d, m, device))),
        };
        Self {
            rgb: ResNet18::new(device),
            depth: ResNet18::new(device),
            proj_rgb: projections(),
            proj_depth: projections(),
            gru,
            fc,
            dropout: DropoutConfig::new(config.dropout).init(),
            classifier: classifier(m, classes, device),
            last_only,
        }
    }

    /// Runs the network and keeps the intermediate results.
    pub fn trace(&self, rgb: Tensor<4>, normals: Tensor<4>) -> FusionTrace {
        let project = |stream: &ResNet18, blocks: &[ProjectionBlock], x: Tensor<4>| {
            let mut maps = stream.levels(x);
            if self.last_only {
                maps.drain(..maps.len() - 1);
            }
            blocks
                .iter()
                .zip(maps)
                .map(|(block, map)| block.forward(map))
                .collect::<Vec<_>>()
        };
        let p_rgb = project(&self.rgb, &self.proj_rgb, rgb);
        let p_depth = project(&self.depth, &self.proj_depth, normals);
        let steps: Vec<Tensor<2>> = p_rgb
            .iter()
            .zip(&p_depth)
            .map(|(r, d)| Tensor::cat(vec![r.clone(), d.clone()], 1))
            .collect();
        let sequence: Tensor<3> = Tensor::stack(steps, 1);
        let [batch, len, _] = sequence.dims();

        let (states, fused) = match (&self.gru, &self.fc) {
            (Some(gru), _) => {
                let states = gru.forward(sequence);
                let m = gru.units;
                let last = states
                    .clone()
                    .slice([0..batch, len - 1..len, 0..m])
                    .flatten(1, 2);
                (Some(states), last)
            }
            (None, Some(fc)) => (None, relu(fc.forward(sequence.flatten(1, 2)))),
            (None, None) => unreachable!("RcFusion is built with a GRU or an fc fusion layer"),
        };
        let logits = self.classifier.forward(self.dropout.forward(fused.clone()));
        FusionTrace {
            rgb: p_rgb,
            depth: p_depth,
            states,
            features: fused,
            logits,
        }
    }

    pub fn forward(&self, rgb: Tensor<4>, normals: Tensor<4>) -> Tensor<2> {
        self.trace(rgb, normals).logits
    }
}

/// One ResNet-18 with global average pooling and a linear classifier: the RGB and Depth
/// columns of the paper's tables, and the per-modality training that initialises the fusion.
#[derive(Module, Debug)]
pub struct SingleStream {
    pub backbone: ResNet18,
    pub dropout: Dropout,
    pub classifier: Linear,
}

impl SingleStream {
    pub fn new(config: &ModelConfig, classes: usize, device: &Device) -> Self {
        Self {
            backbone: ResNet18::new(device),
            dropout: DropoutConfig::new(config.dropout).init(),
            classifier: classifier(FEATURE_DIM, classes, device),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        self.outputs(x).1
    }

    /// The pooled features the classifier reads `[B, 512]`, and the class scores.
    pub fn outputs(&self, x: Tensor<4>) -> (Tensor<2>, Tensor<2>) {
        let features = self.backbone.pooled(x);
        let logits = self
            .classifier
            .forward(self.dropout.forward(features.clone()));
        (features, logits)
    }
}
