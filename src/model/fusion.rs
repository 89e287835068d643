//! RCFusion and the single-modality baselines.

use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::config::{Fusion, ModelConfig};
use super::gru::PaperGru;
use super::projection::{ProjectionBlock, XAVIER};
use super::resnet::{FEATURE_DIM, LEVEL_CHANNELS, LEVEL_STRIDES, ResNet18};
use crate::backend;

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
    /// The GRU's input and recurrent dropout (`gru_dropout`, `gru_recurrent_dropout`).
    pub gru_input_dropout: Dropout,
    pub gru_recurrent_dropout: Dropout,
    pub classifier: Linear,
    /// The first of the nine stream levels that feeds the fusion ([`super::Levels::first`]):
    /// 0 all, 1 the residual blocks, 8 "RCFusion - res5".
    pub first_level: usize,
}

impl RcFusion {
    pub fn new(config: &ModelConfig, classes: usize, device: &Device) -> Self {
        let used = config.levels.used();
        let d = config.projection_dim;
        let m = config.memory;
        let projections = || -> Vec<ProjectionBlock> {
            used.clone()
                .map(|l| {
                    let height = config.image_size / LEVEL_STRIDES[l];
                    ProjectionBlock::new(LEVEL_CHANNELS[l], height, d, device)
                })
                .collect()
        };
        let (gru, fc) = match config.fusion {
            Fusion::Gru => (Some(PaperGru::new(2 * d, config, device)), None),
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
            gru_input_dropout: DropoutConfig::new(config.gru_dropout).init(),
            gru_recurrent_dropout: DropoutConfig::new(config.gru_recurrent_dropout).init(),
            classifier: classifier(m, classes, device),
            first_level: config.levels.first(),
        }
    }

    /// Runs the network and keeps the intermediate results.
    pub fn trace(&self, rgb: Tensor<4>, normals: Tensor<4>) -> FusionTrace {
        let project = |stream: &ResNet18, blocks: &[ProjectionBlock], x: Tensor<4>| {
            let mut maps = stream.levels(x);
            maps.drain(..self.first_level);
            blocks
                .iter()
                .zip(maps)
                .map(|(block, map)| block.forward(map))
                .collect::<Vec<_>>()
        };
        let autodiff = rgb.device().is_autodiff();
        let rgb_stream = || project(&self.rgb, &self.proj_rgb, rgb);
        let depth_stream = || project(&self.depth, &self.proj_depth, normals);
        // A pass on an autodiff device (a training step) keeps one thread: burn's batch norms
        // keep their running statistics per thread (`backend::on_worker_thread`).
        let (p_rgb, p_depth) = if autodiff {
            (rgb_stream(), depth_stream())
        } else {
            backend::side_by_side(rgb_stream, depth_stream)
        };
        let steps: Vec<Tensor<2>> = p_rgb
            .iter()
            .zip(&p_depth)
            .map(|(r, d)| Tensor::cat(vec![r.clone(), d.clone()], 1))
            .collect();
        let sequence: Tensor<3> = Tensor::stack(steps, 1);
        let [batch, len, _] = sequence.dims();

        let (states, fused) = match (&self.gru, &self.fc) {
            (Some(gru), _) => {
                let [_, _, width] = sequence.dims();
                let device = sequence.device();
                // A mask per sequence, drawn only where dropout is active (training on an
                // autodiff device): the ones it scales stay ones otherwise.
                let mask = |dropout: &Dropout, width: usize| {
                    (device.is_autodiff() && dropout.prob > 0.0)
                        .then(|| dropout.forward(Tensor::ones([batch, width], &device)))
                };
                let states = gru.forward_masked(
                    sequence,
                    mask(&self.gru_input_dropout, width),
                    mask(&self.gru_recurrent_dropout, gru.units),
                );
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

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};

    use super::*;
    use crate::backend::{self, BackendKind};
    use crate::model::layers::tests::values;

    /// GRU dropout as the authors ran it: active in training only, one mask per sequence on
    /// the inputs and one on the state, and no change at all to evaluation.
    #[test]
    fn gru_dropout_masks_training_and_leaves_evaluation_alone() {
        let device = backend::device(BackendKind::Flex).autodiff();
        let config = ModelConfig {
            projection_dim: 4,
            memory: 3,
            image_size: 32,
            dropout: 0.0,
            gru_dropout: 0.5,
            gru_recurrent_dropout: 0.5,
            ..ModelConfig::default()
        };
        let _draws = backend::seed_for_test(&device, 11);
        let net = RcFusion::new(&config, 2, &device);
        let input = || Tensor::<4>::random([2, 3, 32, 32], Distribution::Normal(0.0, 1.0), &device);
        let (rgb, normals) = (input(), input());
        let a = values(net.forward(rgb.clone(), normals.clone()));
        let b = values(net.forward(rgb.clone(), normals.clone()));
        assert_ne!(a, b, "training draws new masks");

        // Evaluation: no dropout, the same as a network built without it.
        let plain = crate::backend::device(BackendKind::Flex);
        let eval = net.clone().valid();
        let without = RcFusion {
            gru_input_dropout: DropoutConfig::new(0.0).init(),
            gru_recurrent_dropout: DropoutConfig::new(0.0).init(),
            ..net.valid()
        };
        let (rgb, normals) = (rgb.to_device(&plain), normals.to_device(&plain));
        assert_eq!(
            values(eval.forward(rgb.clone(), normals.clone())),
            values(without.forward(rgb, normals))
        );

        // The masks are the same at every step: zeroing input j at every step is zeroing
        // column j of the input weights.
        let gru = eval.gru.unwrap();
        plain.seed(13); // still under `_draws`
        let sequence = Tensor::<3>::random([2, 5, 8], Distribution::Normal(0.0, 1.0), &plain);
        let mut mask = vec![1.0f32; 2 * 8];
        mask[3] = 0.0;
        mask[8 + 3] = 0.0;
        let mask = Tensor::<2>::from_data(burn::tensor::TensorData::new(mask, [2, 8]), &plain);
        let masked = gru.forward_masked(sequence.clone(), Some(mask), None);
        let mut zeroed = gru.clone();
        let w = zeroed.input.weight.val();
        let keep = Tensor::<2>::ones([8, 9], &plain)
            .slice_assign([3..4, 0..9], Tensor::zeros([1, 9], &plain));
        zeroed.input.weight = burn::module::Param::from_tensor(w * keep);
        let expected = zeroed.forward(sequence);
        let flat = |t: Tensor<3>| t.flatten::<2>(0, 1);
        for (x, y) in values(flat(masked)).iter().zip(values(flat(expected))) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
    }
}
