//! [`KernelOps`] on flex: burn's tensors handed to `crate::kernels` as slices, and back. Where a
//! kernel does not apply (another dtype, groups, dilation, asymmetric padding), flex's own
//! operation runs instead.

use burn::backend::flex::FlexTensor;
use burn::backend::ops::{ConvOptions, ModuleOps};
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::{DType, TensorData};

use super::{KernelOps, Residual, conv2d_batch_norm_in_steps, max_pool2d_grad_by_indices};
use crate::kernels::conv::{self, Geometry};
use crate::kernels::{norm, pool};

/// The convolution kernel's geometry, where they apply: f32, one group, no dilation, the same
/// padding on both sides.
fn conv_geometry(
    x: &FlexTensor,
    weight: &FlexTensor,
    options: &ConvOptions<2>,
) -> Option<Geometry> {
    let supported = x.dtype() == DType::F32
        && weight.dtype() == DType::F32
        && options.groups == 1
        && options.dilation == [1, 1]
        && !options.is_asymmetric();
    if !supported {
        return None;
    }
    let [batch, channels, height, width] = x.shape().dims();
    let [out_channels, in_channels, kh, kw] = weight.shape().dims();
    let padding = options.padding_begin();
    let fits =
        in_channels == channels && height + 2 * padding[0] >= kh && width + 2 * padding[1] >= kw;
    fits.then_some(Geometry {
        batch,
        channels,
        height,
        width,
        out_channels,
        kernel: [kh, kw],
        stride: options.stride,
        padding,
    })
}

/// The tensor in row-major order, copied only where it is not already.
fn contiguous(t: FlexTensor) -> FlexTensor {
    t.to_contiguous()
}

fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("a contiguous f32 tensor")
}

fn flex_tensor<const D: usize>(values: Vec<f32>, shape: [usize; D]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// `[batch, channels, …]` as the norm kernels see it, where they apply (f32 throughout).
fn norm_layout(x: &FlexTensor, params: &[&FlexTensor]) -> Option<norm::Layout> {
    let shape = x.shape();
    let f32s = x.dtype() == DType::F32 && params.iter().all(|p| p.dtype() == DType::F32);
    (f32s && shape.num_dims() >= 2).then(|| norm::Layout {
        batch: shape[0],
        channels: shape[1],
        spatial: shape.num_elements() / (shape[0] * shape[1]).max(1),
    })
}

/// The pooling kernels' geometry, where they apply: f32, every window overlapping the input.
fn pool_geometry(
    x: &FlexTensor,
    kernel: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 2],
) -> Option<pool::PoolGeometry> {
    let [batch, channels, height, width] = x.shape().dims();
    let fits =
        (0..2).all(|a| padding[a] < kernel[a] && [height, width][a] + 2 * padding[a] >= kernel[a]);
    (x.dtype() == DType::F32 && fits).then_some(pool::PoolGeometry {
        batch,
        channels,
        height,
        width,
        kernel,
        stride,
        padding,
    })
}

impl KernelOps for Flex {
    fn conv2d_unbiased(x: FlexTensor, weight: FlexTensor, options: ConvOptions<2>) -> FlexTensor {
        let Some(g) = conv_geometry(&x, &weight, &options) else {
            return Self::conv2d(x, weight, None, options);
        };
        let (x, weight) = (contiguous(x), contiguous(weight));
        flex_tensor(
            conv::forward(slice(&x), slice(&weight), &g, None),
            g.output_shape(),
        )
    }

    fn conv2d_unbiased_x_grad(
        x: FlexTensor,
        weight: FlexTensor,
        dy: FlexTensor,
        options: ConvOptions<2>,
    ) -> FlexTensor {
        let g = conv_geometry(&x, &weight, &options).filter(|_| dy.dtype() == DType::F32);
        let Some(g) = g else {
            return Self::conv2d_x_backward(x, weight, dy, options);
        };
        let (weight, dy) = (contiguous(weight), contiguous(dy));
        let dx = conv::input_grad(slice(&dy), slice(&weight), &g);
        flex_tensor(dx, [g.batch, g.channels, g.height, g.width])
    }

    fn conv2d_unbiased_weight_grad(
        x: FlexTensor,
        weight: FlexTensor,
        dy: FlexTensor,
        options: ConvOptions<2>,
    ) -> FlexTensor {
        let g = conv_geometry(&x, &weight, &options).filter(|_| dy.dtype() == DType::F32);
        let Some(g) = g else {
            return Self::conv2d_weight_backward(x, weight, dy, options);
        };
        let (x, dy) = (contiguous(x), contiguous(dy));
        let dw = conv::weight_grad(slice(&x), slice(&dy), &g);
        flex_tensor(dw, [g.out_channels, g.channels, g.kernel[0], g.kernel[1]])
    }

    fn conv2d_batch_norm(
        x: FlexTensor,
        weight: FlexTensor,
        options: ConvOptions<2>,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
        residual: Residual<Self>,
        relu: bool,
    ) -> FlexTensor {
        let residual = residual.into_option();
        let geometry = conv_geometry(&x, &weight, &options);
        let params = [&gamma, &beta, &mean, &variance];
        let f32s = params
            .iter()
            .chain(&residual.as_ref())
            .all(|p| p.dtype() == DType::F32);
        let fits = residual
            .as_ref()
            .is_none_or(|r| geometry.is_some_and(|g| r.shape().dims::<4>() == g.output_shape()));
        let (Some(g), true) = (geometry, f32s && fits) else {
            return conv2d_batch_norm_in_steps::<Self>(
                x, weight, options, gamma, beta, mean, variance, epsilon, residual, relu,
            );
        };
        let [x, weight, gamma, beta, mean, variance] =
            [x, weight, gamma, beta, mean, variance].map(contiguous);
        let residual = residual.map(contiguous);
        let (scale, shift) = norm::affine(
            slice(&gamma),
            slice(&beta),
            slice(&mean),
            slice(&variance),
            epsilon,
        );
        let epilogue = conv::Epilogue {
            scale: &scale,
            shift: &shift,
            residual: residual.as_ref().map(slice),
            relu,
        };
        let y = conv::forward(slice(&x), slice(&weight), &g, Some(epilogue));
        flex_tensor(y, g.output_shape())
    }

    fn max_pool2d_plain(
        x: FlexTensor,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> FlexTensor {
        let Some(g) = pool_geometry(&x, kernel, stride, padding) else {
            return Self::max_pool2d(x, kernel, stride, padding, [1, 1], false);
        };
        let x = contiguous(x);
        flex_tensor(pool::forward(slice(&x), &g), g.output_shape())
    }

    fn max_pool2d_plain_grad(
        x: FlexTensor,
        dy: FlexTensor,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> FlexTensor {
        let g = pool_geometry(&x, kernel, stride, padding).filter(|_| dy.dtype() == DType::F32);
        let Some(g) = g else {
            return max_pool2d_grad_by_indices::<Self>(x, dy, kernel, stride, padding);
        };
        let shape = x.shape();
        let (x, dy) = (contiguous(x), contiguous(dy));
        FlexTensor::from_data(TensorData::new(
            pool::backward(slice(&x), slice(&dy), &g),
            shape,
        ))
    }

    fn batch_norm_given(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
    ) -> FlexTensor {
        let Some(l) = norm_layout(&x, &[&gamma, &beta, &mean, &variance]) else {
            return Self::batch_norm(x, gamma, beta, mean, variance, epsilon);
        };
        let shape = x.shape();
        let [x, gamma, beta, mean, variance] = [x, gamma, beta, mean, variance].map(contiguous);
        let (scale, shift) = norm::affine(
            slice(&gamma),
            slice(&beta),
            slice(&mean),
            slice(&variance),
            epsilon,
        );
        let y = norm::apply(slice(&x), &l, &scale, &shift);
        FlexTensor::from_data(TensorData::new(y, shape))
    }

    fn batch_norm_batch(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let Some(l) = norm_layout(&x, &[&gamma, &beta]) else {
            let r = Self::batch_norm_train(x, gamma, beta, epsilon);
            return (r.output, r.mean, r.variance);
        };
        let shape = x.shape();
        let [x, gamma, beta] = [x, gamma, beta].map(contiguous);
        let (mean, variance) = norm::statistics(slice(&x), &l);
        let (scale, shift) = norm::affine(slice(&gamma), slice(&beta), &mean, &variance, epsilon);
        let y = norm::apply(slice(&x), &l, &scale, &shift);
        (
            FlexTensor::from_data(TensorData::new(y, shape)),
            flex_tensor(mean, [l.channels]),
            flex_tensor(variance, [l.channels]),
        )
    }

    fn batch_norm_batch_grads(
        x: FlexTensor,
        gamma: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
        dy: FlexTensor,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let Some(l) = norm_layout(&x, &[&gamma, &mean, &variance, &dy]) else {
            let r = Self::batch_norm_train_backward(x, gamma, mean, variance, epsilon, dy);
            return (r.x_grad, r.gamma_grad, r.beta_grad);
        };
        let shape = x.shape();
        let [x, gamma, mean, variance, dy] = [x, gamma, mean, variance, dy].map(contiguous);
        let (dx, dgamma, dbeta) = norm::train_backward(
            slice(&x),
            slice(&dy),
            &l,
            slice(&gamma),
            slice(&mean),
            slice(&variance),
            epsilon,
        );
        (
            FlexTensor::from_data(TensorData::new(dx, shape)),
            flex_tensor(dgamma, [l.channels]),
            flex_tensor(dbeta, [l.channels]),
        )
    }
}
