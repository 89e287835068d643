//! The paper's projection block (Fig. 3): one per stream and level, turning a feature map into a
//! D-vector.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// Xavier (Glorot) uniform, the paper's initialisation for everything not pretrained.
pub const XAVIER: Initializer = Initializer::XavierUniform { gain: 1.0 };

/// conv k×k stride k → BN → ReLU → conv 1×1 → BN → ReLU → global max pool.
#[derive(Module, Debug)]
pub struct ProjectionBlock {
    pub spatial: Conv2d,
    pub spatial_bn: BatchNorm,
    pub point: Conv2d,
    pub point_bn: BatchNorm,
}

/// The spatial kernel for a level of height `height`: 7, or the whole map when it is smaller.
pub fn spatial_kernel(height: usize) -> usize {
    height.min(7)
}

impl ProjectionBlock {
    pub fn new(channels: usize, height: usize, dim: usize, device: &Device) -> Self {
        let k = spatial_kernel(height);
        Self {
            spatial: Conv2dConfig::new([channels, dim], [k, k])
                .with_stride([k, k])
                .with_bias(false)
                .with_initializer(XAVIER)
                .init(device),
            spatial_bn: BatchNormConfig::new(dim).init(device),
            point: Conv2dConfig::new([dim, dim], [1, 1])
                .with_bias(false)
                .with_initializer(XAVIER)
                .init(device),
            point_bn: BatchNormConfig::new(dim).init(device),
        }
    }

    /// `[B, C, H, W]` → `[B, D]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let x = relu(self.spatial_bn.forward(self.spatial.forward(x)));
        let x = relu(self.point_bn.forward(self.point.forward(x)));
        x.max_dims(&[2, 3]).flatten(1, 3)
    }
}
