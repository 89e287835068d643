//! ResNet-18 with torchvision's structure and parameter names, minus the fc head, exposing the
//! nine feature levels RCFusion reads.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};

use super::layers;

/// Channels of the nine levels, shallow to deep: conv1 then layer1.0 … layer4.1.
pub const LEVEL_CHANNELS: [usize; 9] = [64, 64, 64, 128, 128, 256, 256, 512, 512];
/// Downsampling factor of each level relative to the input.
pub const LEVEL_STRIDES: [usize; 9] = [2, 4, 4, 8, 8, 16, 16, 32, 32];
/// Width of the final feature map (the input of a classifier head).
pub const FEATURE_DIM: usize = 512;

fn conv(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &Device) -> Conv2d {
    let pad = kernel / 2;
    Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_bias(false)
        .init(device)
}

fn bn(channels: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(channels).init(device)
}

/// torchvision's `downsample` Sequential (index 0 conv, 1 BN); import maps `.0.`/`.1.` here.
#[derive(Module, Debug)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    fn new(c_in: usize, c_out: usize, stride: usize, device: &Device) -> Self {
        let downsample = (stride != 1 || c_in != c_out).then(|| Downsample {
            conv: conv(c_in, c_out, 1, stride, device),
            bn: bn(c_out, device),
        });
        Self {
            conv1: conv(c_in, c_out, 3, stride, device),
            bn1: bn(c_out, device),
            conv2: conv(c_out, c_out, 3, 1, device),
            bn2: bn(c_out, device),
            downsample,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => layers::conv_bn(&d.conv, &d.bn, x.clone()),
            None => x.clone(),
        };
        let out = layers::conv_bn_relu(&self.conv1, &self.bn1, x);
        layers::conv_bn_add_relu(&self.conv2, &self.bn2, out, identity)
    }
}

/// One ResNet-18 stream.
#[derive(Module, Debug)]
pub struct ResNet18 {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub maxpool: MaxPool2d,
    pub layer1: Vec<BasicBlock>,
    pub layer2: Vec<BasicBlock>,
    pub layer3: Vec<BasicBlock>,
    pub layer4: Vec<BasicBlock>,
}

impl ResNet18 {
    /// A stream with PyTorch's default initialisation scheme (Kaiming for convolutions, BN at
    /// identity); pretrained weights are loaded over it by `model::import`.
    pub fn new(device: &Device) -> Self {
        let layer = |c_in, c_out, stride| {
            vec![
                BasicBlock::new(c_in, c_out, stride, device),
                BasicBlock::new(c_out, c_out, 1, device),
            ]
        };
        Self {
            conv1: conv(3, 64, 7, 2, device),
            bn1: bn(64, device),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layer1: layer(64, 64, 1),
            layer2: layer(64, 128, 2),
            layer3: layer(128, 256, 2),
            layer4: layer(256, 512, 2),
        }
    }

    fn blocks(&self) -> impl Iterator<Item = &BasicBlock> {
        [&self.layer1, &self.layer2, &self.layer3, &self.layer4]
            .into_iter()
            .flatten()
    }

    /// The nine levels: the ReLU after bn1 (before maxpool), then each BasicBlock's output.
    pub fn levels(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let stem = layers::conv_bn_relu(&self.conv1, &self.bn1, x);
        let mut levels = Vec::with_capacity(9);
        let mut x = layers::max_pool(&self.maxpool, stem.clone());
        levels.push(stem);
        for block in self.blocks() {
            x = block.forward(x);
            levels.push(x.clone());
        }
        levels
    }

    /// The last level, global-average pooled: `[B, 512]`, torchvision's input to `fc`.
    pub fn pooled(&self, x: Tensor<4>) -> Tensor<2> {
        let stem = layers::conv_bn_relu(&self.conv1, &self.bn1, x);
        let last = self
            .blocks()
            .fold(layers::max_pool(&self.maxpool, stem), |x, block| {
                block.forward(x)
            });
        last.mean_dims(&[2, 3]).flatten(1, 3)
    }
}
