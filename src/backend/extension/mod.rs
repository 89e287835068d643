//! The burn backend extension through which flex runs this crate's kernels (`crate::kernels`):
//! the convolutions, batch norms and max pool of the ResNet streams and the projection blocks'
//! batch norms. Laid out as burn's `examples/custom-*-kernel` are:
//!
//! - this file: the operations ([`KernelOps`]), each with a default body made of burn's own
//!   operations, which ndarray and the GPU backends (wgpu, CUDA) use;
//! - `flex.rs` — flex's forward, on the kernels;
//! - `autodiff.rs` — the backward passes on an autodiff device.
//!
//! The layers stay burn's `Conv2d`, `BatchNorm` and `MaxPool2d`, so weights, import and
//! checkpoints do not depend on which backend runs them; `model::layers` calls these
//! operations.
// ndarray is deprecated upstream but our users ask for it.
#![allow(deprecated)]

mod autodiff;
mod flex;

#[cfg(any(feature = "wgpu", feature = "cuda"))]
use burn::backend::Cube;
use burn::backend::tensor::FloatTensor;
use burn::backend::{
    Backend, ExtensionType, NdArray, TensorMetadata, backend_extension, get_or_init_device_settings,
};

pub use burn::backend::ops::ConvOptions;

/// A tensor added to a result before its activation, or none.
#[derive(ExtensionType)]
pub enum Residual<B: Backend> {
    Add(FloatTensor<B>),
    Nothing,
}

impl<B: Backend> Residual<B> {
    pub(crate) fn into_option(self) -> Option<FloatTensor<B>> {
        match self {
            Residual::Add(t) => Some(t),
            Residual::Nothing => None,
        }
    }
}

impl<B: Backend> From<Option<FloatTensor<B>>> for Residual<B> {
    fn from(t: Option<FloatTensor<B>>) -> Self {
        t.map_or(Residual::Nothing, Residual::Add)
    }
}

/// [`KernelOps::conv2d_batch_norm`] one step at a time.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv2d_batch_norm_in_steps<B: KernelOps>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    options: ConvOptions<2>,
    gamma: FloatTensor<B>,
    beta: FloatTensor<B>,
    mean: FloatTensor<B>,
    variance: FloatTensor<B>,
    epsilon: f64,
    residual: Option<FloatTensor<B>>,
    relu: bool,
) -> FloatTensor<B> {
    let y = B::conv2d_unbiased(x, weight, options);
    let y = B::batch_norm_given(y, gamma, beta, mean, variance, epsilon);
    let y = match residual {
        Some(r) => B::float_add(y, r),
        None => y,
    };
    if relu { B::relu(y) } else { y }
}

/// [`KernelOps::max_pool2d_plain_grad`] with burn's operations: pooling with indices, then
/// their backward.
pub(crate) fn max_pool2d_grad_by_indices<B: Backend>(
    x: FloatTensor<B>,
    dy: FloatTensor<B>,
    kernel: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 2],
) -> FloatTensor<B> {
    let int_dtype = get_or_init_device_settings::<B>(&x.device()).int_dtype;
    let (dilation, ceil) = ([1, 1], false);
    let pooled = B::max_pool2d_with_indices(
        x.clone(),
        kernel,
        stride,
        padding,
        dilation,
        ceil,
        int_dtype,
    );
    B::max_pool2d_with_indices_backward(
        x,
        kernel,
        stride,
        padding,
        dilation,
        ceil,
        dy,
        pooled.indices,
    )
    .x_grad
}

#[cfg_attr(
    any(feature = "wgpu", feature = "cuda"),
    backend_extension(Flex, NdArray, Cube, Autodiff)
)]
#[cfg_attr(
    not(any(feature = "wgpu", feature = "cuda")),
    backend_extension(Flex, NdArray, Autodiff)
)]
/// Operations flex computes with this crate's kernels; the default bodies are burn's own.
pub trait KernelOps: Backend {
    /// `conv2d(x, weight)` with no bias.
    fn conv2d_unbiased(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        Self::conv2d(x, weight, None, options)
    }

    /// The gradient with respect to `x`, given the output's gradient `dy`.
    fn conv2d_unbiased_x_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        Self::conv2d_x_backward(x, weight, dy, options)
    }

    /// The gradient with respect to `weight`.
    fn conv2d_unbiased_weight_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        Self::conv2d_weight_backward(x, weight, dy, options)
    }

    /// `conv2d_unbiased`, then `batch_norm_given`, plus `residual` where given, then ReLU
    /// where `relu`: on flex in one pass.
    #[allow(clippy::too_many_arguments)]
    fn conv2d_batch_norm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<2>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        #[extension_type] residual: Residual<Self>,
        relu: bool,
    ) -> FloatTensor<Self> {
        let residual = residual.into_option();
        conv2d_batch_norm_in_steps::<Self>(
            x, weight, options, gamma, beta, mean, variance, epsilon, residual, relu,
        )
    }

    /// Max pooling without dilation, in floor mode.
    fn max_pool2d_plain(
        x: FloatTensor<Self>,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> FloatTensor<Self> {
        Self::max_pool2d(x, kernel, stride, padding, [1, 1], false)
    }

    /// The gradient of [`KernelOps::max_pool2d_plain`] with respect to `x`.
    fn max_pool2d_plain_grad(
        x: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> FloatTensor<Self> {
        max_pool2d_grad_by_indices::<Self>(x, dy, kernel, stride, padding)
    }

    /// Batch norm with given statistics (evaluation mode, or a frozen layer).
    fn batch_norm_given(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        Self::batch_norm(x, gamma, beta, mean, variance, epsilon)
    }

    /// Batch norm with the batch's own statistics: the output, the mean and the biased
    /// variance.
    fn batch_norm_batch(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let r = Self::batch_norm_train(x, gamma, beta, epsilon);
        (r.output, r.mean, r.variance)
    }

    /// The gradients of [`KernelOps::batch_norm_batch`] for `x`, `gamma` and `beta`.
    fn batch_norm_batch_grads(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        dy: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let r = Self::batch_norm_train_backward(x, gamma, mean, variance, epsilon, dy);
        (r.x_grad, r.gamma_grad, r.beta_grad)
    }
}

impl KernelOps for NdArray {}
#[cfg(any(feature = "wgpu", feature = "cuda"))]
impl KernelOps for Cube {}
