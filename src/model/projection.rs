//! The paper's projection block (Fig. 3): one per stream and level, turning a feature map into a
//! D-vector.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::layers;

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

/// Up to how many rows a projection is computed weight-first (see `ProjectionBlock::forward`).
const FEW_ROWS: usize = 128;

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
    ///
    /// With running statistics (inference) the block is its two convolutions through
    /// [`layers`], each with its batch norm and ReLU fused in: the convolution's plan cuts the
    /// work over the threads, where for the matrix form below gemm packs a whole weight on the
    /// calling thread before its workers start, which holds a batch of one back. Training takes
    /// the matrix form, whose backward is the cheaper of the two (docs/performance.md, "The
    /// projection blocks").
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        if layers::uses_batch_statistics(&self.spatial_bn, &x.device()) {
            return self.forward_as_products(x);
        }
        let [b, ..] = x.dims();
        let [d, ..] = self.spatial.weight.dims();
        let x = layers::conv_bn_relu(&self.spatial, &self.spatial_bn, x);
        let x = layers::conv_bn(&self.point, &self.point_bn, x);
        let [.., oh, ow] = x.dims();
        // ReLU is monotone, so it commutes with the max pool (see below).
        relu(x.reshape([b, d, oh * ow]).max_dim(2).reshape([b, d]))
    }

    /// [`Self::forward`] as matrix products.
    ///
    /// The k×k stride-k convolution reads non-overlapping patches, so it is computed as one
    /// matrix product of the patches (a reshape and one permute of the map, no im2col) with the
    /// kernel, and the rest of the block stays in `[positions, D]` matrix form: batch norm over
    /// rows is batch norm over batch and space, the 1×1 convolution is a matrix product, and the
    /// global max pool a max over each sample's positions. The weights keep the convolution
    /// layout (`[D, C, k, k]`, `[D, D, 1, 1]`), so PyTorch state dicts map on unchanged.
    fn forward_as_products(&self, x: Tensor<4>) -> Tensor<2> {
        let [b, c, h, w] = x.dims();
        let [d, _, k, _] = self.spatial.weight.dims();
        let (oh, ow) = (h / k, w / k);
        // A stride-k window never reaches the last h mod k rows and w mod k columns.
        let x = if oh * k != h || ow * k != w {
            x.slice([0..b, 0..c, 0..oh * k, 0..ow * k])
        } else {
            x
        };
        let patches: Tensor<2> = x
            .reshape([b, c, oh, k, ow, k])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b * oh * ow, c * k * k]);
        let spatial = self.spatial.weight.val().reshape([d, c * k * k]);
        // With few rows (deep levels, small batches) the product is taken as `W · patchesᵀ`:
        // the matrix library then reads the weight in place instead of repacking all of it
        // (up to 51 MB a level) for a handful of rows.
        let rows = b * oh * ow;
        let projected = if rows <= FEW_ROWS {
            spatial.matmul(patches.transpose()).transpose()
        } else {
            patches.matmul(spatial.transpose())
        };
        let x = relu(layers::batch_norm(&self.spatial_bn, projected));
        let point = self.point.weight.val().reshape([d, d]).transpose();
        let x = layers::batch_norm(&self.point_bn, x.matmul(point));
        // ReLU is monotone, so it commutes with the max pool: applied after, it touches one
        // value per sample instead of every position (same values, same gradients).
        relu(x.reshape([b, oh * ow, d]).max_dim(1).reshape([b, d]))
    }
}

#[cfg(test)]
mod tests {
    use burn::module::{Param, RunningState};
    use burn::tensor::Distribution;

    use super::*;
    use crate::model::layers::tests::{relative_error, values};

    /// The inference form (two fused convolutions) gives what the matrix form gives, for a map
    /// the kernel divides, one it does not (its last rows and columns never read) and one
    /// smaller than 7 (the whole map one patch), with batch-norm statistics and scales away
    /// from 0 and 1 so that the fused epilogue's every term counts.
    #[test]
    fn the_fused_convolutions_equal_the_matrix_form() {
        let device = Device::flex();
        let _draws = crate::backend::seed_for_test(&device, 20_261_215);
        let random = |dims: [usize; 1], low: f64, high: f64| {
            Tensor::<1>::random(dims, Distribution::Uniform(low, high), &device)
        };
        for (channels, height) in [(8, 14), (8, 16), (16, 4)] {
            let dim = 24;
            let mut block = ProjectionBlock::new(channels, height, dim, &device);
            for bn in [&mut block.spatial_bn, &mut block.point_bn] {
                bn.gamma = Param::from_tensor(random([dim], 0.5, 1.5));
                bn.beta = Param::from_tensor(random([dim], -0.5, 0.5));
                bn.running_mean = RunningState::new(random([dim], -0.5, 0.5));
                bn.running_var = RunningState::new(random([dim], 0.5, 2.0));
            }
            let x = Tensor::<4>::random(
                [3, channels, height, height],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let fused = values(block.forward(x.clone()));
            let products = values(block.forward_as_products(x));
            assert_eq!(fused.len(), 3 * dim);
            let e = relative_error(&fused, &products);
            assert!(e < 1e-5, "{channels}×{height}²: relative error {e}");
        }
    }
}
