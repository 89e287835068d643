//! [`KernelOps`] on flex: burn's tensors handed to `crate::kernels` as slices, and back. Where a
//! kernel does not apply (another dtype, groups, dilation, asymmetric padding), flex's own
//! operation runs instead.

use std::sync::{Arc, Mutex, PoisonError};

use burn::backend::flex::FlexTensor;
use burn::backend::ops::{ConvOptions, ModuleOps};
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::{DType, Shape, TensorData};

use super::{KernelOps, Residual, conv2d_batch_norm_in_steps, max_pool2d_grad_by_indices};
use crate::kernels::conv::Packs;
use crate::kernels::conv::{self, Geometry, Weight};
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

/// The packs of the convolution weights that a plan has read packed, by the storage they lie
/// in, each beside a clone of a tensor over that storage. While the clone lives, the storage is
/// neither freed nor written in place (flex copies shared storage before it writes), so a
/// weight that starts where a kept one does, with its shape, holds the values its packs were
/// made from.
static KEPT_PACKS: Mutex<Vec<Kept>> = Mutex::new(Vec::new());

struct Kept {
    storage: FlexTensor,
    /// Each weight's first element (its address), shape and packs.
    weights: Vec<(usize, Shape, Arc<Packs>)>,
}

/// The packs kept for `weight` (contiguous f32), made empty at its first call. The storage
/// that only this list still holds is dropped from it first, with its packs: nothing can read
/// it again (a training step replaces its weights, and a dropped model its own).
fn kept_packs(weight: &FlexTensor) -> Arc<Packs> {
    let mut kept = KEPT_PACKS.lock().unwrap_or_else(PoisonError::into_inner);
    kept.retain(|k| !k.storage.is_unique());
    let storage = weight.bytes().as_ptr();
    let at = match kept
        .iter()
        .position(|k| k.storage.bytes().as_ptr() == storage)
    {
        Some(at) => at,
        None => {
            kept.push(Kept {
                storage: weight.clone(),
                weights: Vec::new(),
            });
            kept.len() - 1
        }
    };
    let weights = &mut kept[at].weights;
    let (first, shape) = (slice(weight).as_ptr() as usize, weight.shape());
    if let Some((.., packs)) = weights.iter().find(|(f, s, _)| *f == first && *s == shape) {
        return packs.clone();
    }
    let packs = Arc::new(Packs::default());
    weights.push((first, shape, packs.clone()));
    packs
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
        let kept = || kept_packs(&weight);
        let weight = Weight {
            values: slice(&weight),
            kept: Some(&kept),
        };
        flex_tensor(conv::forward(slice(&x), weight, &g, None), g.output_shape())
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
        let kept = || kept_packs(&weight);
        let weight = Weight {
            values: slice(&weight),
            kept: Some(&kept),
        };
        let y = conv::forward(slice(&x), weight, &g, Some(epilogue));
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

#[cfg(test)]
mod tests {
    use super::*;

    fn weight(first: f32) -> FlexTensor {
        let values = (0..3 * 5 * 2 * 2).map(|i| first + i as f32).collect();
        flex_tensor(values, [3, 5, 2, 2])
    }

    fn is_kept(first: *const f32) -> bool {
        let kept = KEPT_PACKS.lock().unwrap_or_else(PoisonError::into_inner);
        kept.iter()
            .any(|k| k.weights.iter().any(|w| w.0 == first as usize))
    }

    #[test]
    fn a_weight_keeps_its_packs_only_while_it_lives_unchanged() {
        let w = weight(0.0);
        let packs = kept_packs(&w);
        // The same storage, as the next call's clone of the parameter holds it.
        assert!(Arc::ptr_eq(&packs, &kept_packs(&w.clone())));
        // The same storage seen with another shape is another weight.
        let reshaped = FlexTensor::from_arc(
            w.data_arc(),
            burn::backend::flex::Layout::contiguous([15, 2, 2, 1].into()),
            w.dtype(),
        );
        assert!(!Arc::ptr_eq(&packs, &kept_packs(&reshaped)));
        drop(reshaped);
        // A write copies the shared storage first, so the written weight has packs of its own
        // and the kept ones still hold what they were made from.
        let mut written = w.clone();
        written.storage_mut::<f32>()[0] = 7.0;
        assert_ne!(slice(&written).as_ptr(), slice(&w).as_ptr());
        assert_eq!(slice(&w)[0], 0.0);
        assert!(!Arc::ptr_eq(&packs, &kept_packs(&written)));
        // Once the weights are dropped, the next call lets their packs go.
        let (at, written_at) = (slice(&w).as_ptr(), slice(&written).as_ptr());
        drop((w, written));
        assert!(is_kept(at) && is_kept(written_at));
        let other = weight(1.0);
        kept_packs(&other);
        assert!(!is_kept(at) && !is_kept(written_at));
        assert!(is_kept(slice(&other).as_ptr()));
    }
}
