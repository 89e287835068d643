//! The layer-level operations the network is written in: `conv → bn (→ + residual) → relu`,
//! batch norm and max pool over burn's own layers. Each goes through
//! [`KernelOps`] where the layer's settings allow it (on
//! flex: this crate's kernels, with the batch norm and activation fused into the convolution
//! in evaluation mode), and otherwise through [`composed`], the reference composition of burn's
//! layers that the fused form must equal.

use burn::module::RunningState;
use burn::nn::conv::Conv2d;
use burn::nn::pool::MaxPool2d;
use burn::nn::{BatchNorm, PaddingConfig2d};
use burn::tensor::{Device, Tensor, activation};

use crate::backend::extension::{ConvOptions, KernelOps, Residual};
use burn::backend::Dispatch;

/// `conv → bn`.
pub fn conv_bn(conv: &Conv2d, bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    conv_bn_with(conv, bn, x, None, false)
}

/// `conv → bn → relu`.
pub fn conv_bn_relu(conv: &Conv2d, bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    conv_bn_with(conv, bn, x, None, true)
}

/// `conv → bn → + residual → relu`: the end of a residual block.
pub fn conv_bn_add_relu(
    conv: &Conv2d,
    bn: &BatchNorm,
    x: Tensor<4>,
    residual: Tensor<4>,
) -> Tensor<4> {
    conv_bn_with(conv, bn, x, Some(residual), true)
}

/// The reference composition: `bn(conv(x))`, plus `residual` where given, then ReLU where
/// `relu`, one layer at a time.
pub fn composed(
    conv: &Conv2d,
    bn: &BatchNorm,
    x: Tensor<4>,
    residual: Option<Tensor<4>>,
    relu: bool,
) -> Tensor<4> {
    let y = batch_norm(bn, conv2d(conv, x));
    let y = match residual {
        Some(r) => y + r,
        None => y,
    };
    if relu { activation::relu(y) } else { y }
}

/// The options of a convolution [`KernelOps`] computes: no bias, explicit padding (all of
/// ResNet's).
fn kernel_options(conv: &Conv2d) -> Option<ConvOptions<2>> {
    let padding = match conv.padding {
        PaddingConfig2d::Valid => [(0, 0), (0, 0)],
        PaddingConfig2d::Explicit(top, left, bottom, right) => [(top, bottom), (left, right)],
        PaddingConfig2d::Same => return None,
    };
    let options = ConvOptions::new_with_padding(conv.stride, padding, conv.dilation, conv.groups);
    conv.bias.is_none().then_some(options)
}

/// `conv.forward(x)`, through [`KernelOps`] where it applies.
fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(options) = kernel_options(conv) else {
        return conv.forward(x);
    };
    let y = <Dispatch as KernelOps>::conv2d_unbiased(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        options,
    );
    Tensor::from_dispatch(y)
}

/// `pool.forward(x)`, through [`KernelOps`] where it applies (no dilation, floor mode,
/// explicit symmetric padding: ResNet's stem pool).
pub fn max_pool(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    let padding = match pool.padding {
        PaddingConfig2d::Valid => [0, 0],
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            [top, left]
        }
        _ => return pool.forward(x),
    };
    if pool.dilation != [1, 1] || pool.ceil_mode {
        return pool.forward(x);
    }
    let y = <Dispatch as KernelOps>::max_pool2d_plain(
        x.into_dispatch(),
        pool.kernel_size,
        pool.stride,
        padding,
    );
    Tensor::from_dispatch(y)
}

/// Whether `bn` normalises with the batch's statistics (burn's rule: an autodiff device and
/// the layer in training) rather than its running ones.
pub fn uses_batch_statistics(bn: &BatchNorm, device: &Device) -> bool {
    device.is_autodiff() && bn.training.is_enabled()
}

/// [`composed`]; with running statistics, one fused operation.
fn conv_bn_with(
    conv: &Conv2d,
    bn: &BatchNorm,
    x: Tensor<4>,
    residual: Option<Tensor<4>>,
    relu: bool,
) -> Tensor<4> {
    let device = x.device();
    let options = kernel_options(conv).filter(|_| !uses_batch_statistics(bn, &device));
    let Some(options) = options else {
        return composed(conv, bn, x, residual, relu);
    };
    let y = <Dispatch as KernelOps>::conv2d_batch_norm(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        options,
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.running_mean.value().to_device(&device).into_dispatch(),
        bn.running_var.value().to_device(&device).into_dispatch(),
        bn.epsilon,
        Residual::from(residual.map(Tensor::into_dispatch)),
        relu,
    );
    Tensor::from_dispatch(y)
}

/// `bn.forward(x)` through [`KernelOps`], with burn's semantics: batch statistics (and a
/// running-statistics update) on an autodiff device with the layer in training, the running
/// statistics otherwise.
pub fn batch_norm<const D: usize>(bn: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    let (gamma, beta) = (
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
    );
    if !uses_batch_statistics(bn, &device) {
        let mean = bn.running_mean.value().to_device(&device).into_dispatch();
        let variance = bn.running_var.value().to_device(&device).into_dispatch();
        let y = <Dispatch as KernelOps>::batch_norm_given(
            x.into_dispatch(),
            gamma,
            beta,
            mean,
            variance,
            bn.epsilon,
        );
        return Tensor::from_dispatch(y);
    }
    let (y, mean, variance) =
        <Dispatch as KernelOps>::batch_norm_batch(x.into_dispatch(), gamma, beta, bn.epsilon);
    let update = |running: &RunningState<Tensor<1>>, batch: Tensor<1>| {
        let old = running.value_sync().to_device(&device);
        let new = old
            .mul_scalar(1.0 - bn.momentum)
            .add(batch.detach().mul_scalar(bn.momentum));
        running.update(new.detach());
    };
    update(&bn.running_mean, Tensor::from_dispatch(mean));
    update(&bn.running_var, Tensor::from_dispatch(variance));
    Tensor::from_dispatch(y)
}

#[cfg(test)]
pub(crate) mod tests {
    use burn::module::Module;
    use burn::optim::GradientsParams;
    use burn::tensor::{Device, Distribution, Tensor};

    use crate::model::resnet::ResNet18;

    pub(crate) fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec().unwrap()
    }

    /// `|a − b| / |b|` over the whole tensor.
    pub(crate) fn relative_error(a: &[f32], b: &[f32]) -> f32 {
        let norm = |v: &mut dyn Iterator<Item = f32>| v.map(|x| x * x).sum::<f32>().sqrt();
        let diff = norm(&mut a.iter().zip(b).map(|(a, b)| a - b));
        diff / norm(&mut b.iter().copied()).max(f32::MIN_POSITIVE)
    }

    /// A training step's forward, backward and batch-norm statistics on flex (this crate's kernels)
    /// against ndarray (burn's own operations), from the same weights: every level, the input
    /// gradient and the gradients of convolutions of each kind (7×7 stride 2, 3×3, 3×3 stride 2,
    /// 1×1 stride 2) and of batch-norm parameters, then the same with frozen layers.
    #[test]
    fn flex_kernels_train_like_burns_operations() {
        // A fixed draw, with a batch large enough that the deepest batch norms normalise over
        // 32 values each (8 images of 2×2): well conditioned, so the backends part only by
        // rounding, and any disagreement is a failure.
        train_step_matches_on_one_draw();
    }

    /// The same with every 3×3 stride-1 convolution's forward and input gradient run as
    /// Winograd, in each form, at the same bounds.
    #[test]
    fn winograd_kernels_train_like_burns_operations() {
        use crate::kernels::plan::{Form, Pass};
        use crate::kernels::tune::{self, Policy};
        for form in Form::ALL {
            let before = [Pass::Forward, Pass::InputGrad].map(tune::winograd_runs);
            tune::with_policy(Policy::Winograd(form), train_step_matches_on_one_draw);
            let after = [Pass::Forward, Pass::InputGrad].map(tune::winograd_runs);
            assert!(after[0] > before[0], "no forward ran as Winograd {form}");
            assert!(
                after[1] > before[1],
                "no input gradient ran as Winograd {form}"
            );
        }
    }

    fn train_step_matches_on_one_draw() {
        let flex = Device::flex().autodiff();
        #[allow(deprecated)]
        let ndarray = Device::ndarray().autodiff();
        let _draws = crate::backend::seed_for_test(&flex, 20_261_215);
        let model = ResNet18::new(&flex);
        let x = Tensor::<4>::random([8, 3, 64, 64], Distribution::Normal(0.0, 1.0), &flex);
        // A fixed random weighting of every level, so each one's gradient matters.
        let levels = model.levels(x.clone());
        let weights: Vec<Tensor<4>> = levels
            .iter()
            .map(|l| Tensor::random(l.dims(), Distribution::Normal(0.0, 1.0), &flex))
            .collect();

        let run = |model: &ResNet18, device: &Device| {
            let x = x.clone().to_device(device).detach().require_grad();
            let levels = model.levels(x.clone());
            let loss = levels
                .iter()
                .zip(&weights)
                .map(|(l, w)| (l.clone() * w.clone().to_device(device)).sum())
                .reduce(|a, b| a + b)
                .unwrap();
            let grads = loss.backward();
            let dx = x.grad(&grads).unwrap();
            (levels, dx, GradientsParams::from_grads(grads, model))
        };
        let on_ndarray = model.clone().fork(&ndarray);
        let (levels, dx, grads) = run(&model, &flex);
        let (levels_nd, dx_nd, grads_nd) = run(&on_ndarray, &ndarray);

        for (i, (a, b)) in levels.into_iter().zip(levels_nd).enumerate() {
            let e = relative_error(&values(a), &values(b));
            assert!(e < 1e-4, "level {i}: relative error {e}");
        }
        let e = relative_error(&values(dx), &values(dx_nd));
        assert!(e < 1e-3, "input gradient: relative error {e}");
        let downsample = model.layer2[0].downsample.as_ref().unwrap();
        for (name, id) in [
            ("conv1", model.conv1.weight.id),
            ("layer1.0.conv2", model.layer1[0].conv2.weight.id),
            ("layer2.0.conv1", model.layer2[0].conv1.weight.id),
            ("layer2.0.downsample", downsample.conv.weight.id),
            ("layer4.1.conv2", model.layer4[1].conv2.weight.id),
        ] {
            let a = values(grads.get::<4>(id).unwrap());
            let b = values(grads_nd.get::<4>(id).unwrap());
            let e = relative_error(&a, &b);
            assert!(e < 1e-3, "{name}: relative error {e}");
        }
        for (name, id) in [
            ("bn1.gamma", model.bn1.gamma.id),
            ("bn1.beta", model.bn1.beta.id),
            ("layer3.1.bn2.gamma", model.layer3[1].bn2.gamma.id),
            ("layer2.0.downsample.bn.beta", downsample.bn.beta.id),
        ] {
            let a = values(grads.get::<1>(id).unwrap());
            let b = values(grads_nd.get::<1>(id).unwrap());
            let e = relative_error(&a, &b);
            assert!(e < 1e-3, "{name}: relative error {e}");
        }
        for (a, b) in [
            (&model.bn1.running_mean, &on_ndarray.bn1.running_mean),
            (
                &model.layer4[1].bn2.running_var,
                &on_ndarray.layer4[1].bn2.running_var,
            ),
        ] {
            let e = relative_error(&values(a.value()), &values(b.value()));
            assert!(e < 1e-5, "running statistics: relative error {e}");
        }

        // Frozen: running statistics, no parameter gradients; the input still has one.
        let frozen = model.clone().freeze();
        let (_, dx, _) = run(&frozen, &flex);
        let (_, dx_nd, _) = run(&frozen.fork(&ndarray), &ndarray);
        let e = relative_error(&values(dx), &values(dx_nd));
        assert!(e < 1e-3, "frozen input gradient: relative error {e}");
    }
}
