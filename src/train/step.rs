//! One training step and what it needs from a network: forward, loss, backward (shared over
//! several devices when the config lists them), global gradient clipping, RMSprop and the
//! max-norm constraint.

use anyhow::{Result, bail};
use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::Linear;
use burn::nn::loss::{CrossEntropyLoss, CrossEntropyLossConfig};
use burn::optim::{GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};

use super::config::{MaxNormAxes, NormAxes};
use super::rmsprop::RmsProp;
use super::{Setup, TrainConfig};
use crate::backend;
use crate::data::loader::Batch;
use crate::inference::int_values;
use crate::kernels::tune;
use crate::model::{Modality, Network, NetworkConfig, RcFusion, SingleStream, random_inputs};

/// Rescales `weight` `[inputs, outputs]` so that its norm over `axes` is at most `max`.
/// Keras' `MaxNorm` multiplies by clip(n, 0, max) / (n + 1e-7), which also shrinks a weight
/// under the bound by up to 1e-7 / n; this leaves such a weight as it is.
pub fn max_norm(weight: Param<Tensor<2>>, max: f64, axes: NormAxes) -> Param<Tensor<2>> {
    if axes == NormAxes::None {
        return weight;
    }
    weight.map(|w| {
        let w = w.detach();
        let squares = w.clone().powf_scalar(2.0);
        let norms = match axes {
            NormAxes::Rows => squares.sum_dim(1),
            NormAxes::Whole => squares.sum().unsqueeze::<2>(),
            _ => squares.sum_dim(0),
        }
        .sqrt();
        let scale = norms
            .add_scalar(1e-7)
            .recip()
            .mul_scalar(max)
            .clamp_max(1.0);
        (w * scale).detach().require_grad()
    })
}

fn constrain_linear(mut l: Linear, max: f64, axes: NormAxes) -> Linear {
    l.weight = max_norm(l.weight, max, axes);
    l
}

/// What the training loop needs from a network.
pub trait Trainable: Module + Sized {
    fn logits(&self, batch: &Batch) -> Tensor<2>;
    /// Applies the max-norm constraint `max` over `axes` (after a step).
    fn constrain(self, max: f64, axes: &MaxNormAxes) -> Self;
    /// Keeps the streams fixed (`freeze_backbones`).
    fn freeze_backbones(self) -> Self;
    fn into_network(self, modality: Modality) -> Network;
    fn from_network(network: Network) -> Result<Self>;
    /// Removes the projection blocks' gradients, so that the step leaves them as they are
    /// (`freeze_projections_at_decay`); a network without projection blocks has none.
    fn hold_projections(&self, _grads: &mut GradientsParams) {}
}

/// Removes from `grads` every gradient of `module`'s parameters.
fn remove_grads<M: Module>(module: &M, grads: &mut GradientsParams) {
    struct Remove<'a>(&'a mut GradientsParams);
    impl ModuleVisitor for Remove<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.remove::<D>(param.id);
        }
    }
    module.visit(&mut Remove(grads));
}

impl Trainable for RcFusion {
    fn logits(&self, batch: &Batch) -> Tensor<2> {
        self.forward(batch.rgb.clone(), batch.normals.clone())
    }

    fn constrain(mut self, max: f64, axes: &MaxNormAxes) -> Self {
        if let Some(mut gru) = self.gru.take() {
            gru.input = constrain_linear(gru.input, max, axes.gru_input);
            gru.hidden = constrain_linear(gru.hidden, max, axes.gru_recurrent);
            self.gru = Some(gru);
        }
        self.classifier = constrain_linear(self.classifier, max, axes.classifier);
        self
    }

    fn freeze_backbones(mut self) -> Self {
        self.rgb = self.rgb.freeze();
        self.depth = self.depth.freeze();
        self
    }

    fn into_network(self, _: Modality) -> Network {
        Network::Fusion(self)
    }

    fn from_network(network: Network) -> Result<Self> {
        match network {
            Network::Fusion(net) => Ok(net),
            Network::Single { .. } => bail!("expected a fusion network, got a single stream"),
        }
    }

    fn hold_projections(&self, grads: &mut GradientsParams) {
        for block in self.proj_rgb.iter().chain(&self.proj_depth) {
            remove_grads(block, grads);
        }
    }
}

impl Trainable for SingleStream {
    fn logits(&self, batch: &Batch) -> Tensor<2> {
        // A depth stage puts the normals in the `rgb` slot (`stage::for_stage`).
        self.forward(batch.rgb.clone())
    }

    fn constrain(mut self, max: f64, axes: &MaxNormAxes) -> Self {
        self.classifier = constrain_linear(self.classifier, max, axes.classifier);
        self
    }

    /// A single-modality stage always fine-tunes its stream: that stream is what the fusion
    /// stage then keeps fixed, as in the authors' code.
    fn freeze_backbones(self) -> Self {
        self
    }

    fn into_network(self, modality: Modality) -> Network {
        Network::Single {
            net: self,
            modality,
        }
    }

    fn from_network(network: Network) -> Result<Self> {
        match network {
            Network::Single { net, .. } => Ok(net),
            Network::Fusion(_) => bail!("expected a single stream, got a fusion network"),
        }
    }
}

/// Scales `grads` so that their global L2 norm over `module`'s parameters is at most `max`;
/// returns the norm before scaling.
fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max: f64) -> Result<f64> {
    struct SquaredNorm<'a> {
        grads: &'a GradientsParams,
        total: Option<Tensor<1>>,
    }
    impl ModuleVisitor for SquaredNorm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                let s = g.powf_scalar(2.0).sum();
                self.total = Some(match self.total.take() {
                    Some(t) => t + s,
                    None => s,
                });
            }
        }
    }
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        factor: f64,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, g.mul_scalar(self.factor));
            }
        }
    }
    let mut squared = SquaredNorm { grads, total: None };
    module.visit(&mut squared);
    let Some(total) = squared.total else {
        return Ok(0.0);
    };
    let norm = (total.into_scalar::<f32>() as f64).sqrt();
    if !norm.is_finite() {
        bail!("the gradient norm became {norm}");
    }
    if norm > max {
        module.visit(&mut Scale {
            grads,
            factor: max / norm,
        });
    }
    Ok(norm)
}

/// One optimisation step — forward, loss, backward, clipping, RMSprop, max-norm — shared by
/// training, `bench` and the backend checks. Over several devices it is data-parallel: each
/// takes an even share of the batch on its own thread, and their gradients are summed on the
/// first, which holds the model and the optimizer (burn-train's "optimizer on the main device").
pub struct Stepper {
    pub(super) optim: ModuleOptimizer,
    loss: CrossEntropyLoss,
    /// Autodiff devices, the model's own first.
    devices: Vec<Device>,
    max_norm: Option<f64>,
    max_norm_axes: MaxNormAxes,
    clip_grad_norm: Option<f64>,
    /// Leave the projection blocks as they are (their learning rate at 0).
    pub hold_projections: bool,
}

/// Training steps of the fusion network on one batch of `batch` random pairs: the step `train`
/// takes (`frozen`: backbones frozen) over `setup`'s devices, one a call, for `bench` and
/// `check` to time.
pub fn synthetic_steps(
    setup: &Setup,
    classes: usize,
    frozen: bool,
    batch: usize,
) -> Result<impl FnMut() -> Result<()> + use<>> {
    let devices = backend::autodiff_devices(&setup.devices);
    let device = devices[0].clone();
    let network = NetworkConfig::for_modality(setup.model, Modality::Rgbd, classes);
    let Network::Fusion(mut model) = network.init(&device)? else {
        unreachable!("an rgbd config builds a fusion network")
    };
    if frozen {
        model = model.freeze_backbones();
    }
    let [rgb, normals] = random_inputs(batch, setup.model.image_size, &device);
    let labels: Vec<i64> = (0..batch as i64).map(|i| i % classes as i64).collect();
    let batch_data = Batch {
        rgb,
        normals,
        labels: Tensor::from_data(TensorData::new(labels, [batch]), &device),
        indices: (0..batch).collect(),
    };
    let mut stepper = Stepper::new(setup.train, devices);
    let learning_rate = setup.train.learning_rate;
    // A step takes the model and gives back the updated one.
    let mut model = Some(model);
    Ok(move || {
        let current = model.take().expect("each step gives the model back");
        let (updated, _, _) = stepper.step(current, &batch_data, learning_rate)?;
        model = Some(updated);
        Ok(())
    })
}

/// One device's part of a step: its gradients (on the main device), its share of the batch
/// loss, and how many of its samples were right.
type ShardOutcome = (GradientsParams, f64, usize);

impl Stepper {
    /// `devices`: the autodiff devices a batch is shared over, the model's own first.
    pub fn new(t: &TrainConfig, devices: Vec<Device>) -> Self {
        assert!(!devices.is_empty(), "a stepper needs a device");
        let optim = ModuleOptimizer::from(RmsProp {
            alpha: t.alpha,
            epsilon: t.epsilon,
            momentum: t.momentum,
            weight_decay: t.weight_decay,
        });
        Self {
            optim,
            loss: CrossEntropyLossConfig::new().init(&devices[0]),
            devices,
            max_norm: t.max_norm,
            max_norm_axes: t.max_norm_axes,
            clip_grad_norm: t.clip_grad_norm,
            hold_projections: false,
        }
    }

    /// Returns the stepped model, the batch loss and how many of the batch were right. A NaN
    /// or infinite loss is an error, and the step is not taken.
    pub fn step<M: Trainable>(
        &mut self,
        model: M,
        batch: &Batch,
        lr: f64,
    ) -> Result<(M, f64, usize)> {
        let (mut grads, value, correct) = self.gradients(&model, batch)?;
        if self.hold_projections {
            model.hold_projections(&mut grads);
        }
        if let Some(max) = self.clip_grad_norm {
            clip_global_norm(&model, &mut grads, max)?;
        }
        let mut model = self.optim.step(lr, model, grads);
        if let Some(m) = self.max_norm {
            model = model.constrain(m, &self.max_norm_axes);
        }
        Ok((model, value, correct))
    }

    /// The gradients of the batch's mean loss, on the model's device, with that loss and the
    /// count of right answers.
    fn gradients<M: Trainable>(&self, model: &M, batch: &Batch) -> Result<ShardOutcome> {
        let shards = shard(batch, &self.devices);
        if let [(_, only)] = &shards[..] {
            return shard_gradients(&self.loss, model, only, 1.0);
        }
        let total = batch.indices.len() as f64;
        let main = &self.devices[0];
        // The first share runs on the model itself; the others on replicas forked to their
        // device (the BN running statistics are shared, and burn averages their updates).
        let replicas: Vec<(M, Batch)> = shards
            .into_iter()
            .enumerate()
            .map(|(i, (device, part))| {
                let replica = if i == 0 {
                    model.clone()
                } else {
                    model.clone().fork(&device)
                };
                (replica, part)
            })
            .collect();
        let outcomes: Vec<Result<ShardOutcome>> = std::thread::scope(|scope| {
            let workers: Vec<_> = replicas
                .into_iter()
                .map(|(replica, part)| {
                    let loss = self.loss.clone();
                    // Under the caller's convolution policy and profile.
                    scope.spawn(tune::carried(move || {
                        let weight = part.indices.len() as f64 / total;
                        let (grads, value, right) =
                            shard_gradients(&loss, &replica, &part, weight)?;
                        Ok((grads.to_device(main, &replica), value, right))
                    }))
                })
                .collect();
            workers
                .into_iter()
                .map(|w| {
                    w.join()
                        .unwrap_or_else(|_| bail!("a training thread panicked"))
                })
                .collect()
        });
        let mut summed = GradientsAccumulator::<M>::new();
        let (mut loss, mut correct) = (0.0, 0);
        for outcome in outcomes {
            let (grads, part_loss, right) = outcome?;
            summed.accumulate(model, grads);
            loss += part_loss;
            correct += right;
        }
        // Each share's loss was checked to be finite in `shard_gradients`.
        Ok((summed.grads(), loss, correct))
    }
}

/// Forward and backward of one share of a batch, its mean loss weighted by `weight` (its
/// fraction of the batch), so that the shares' gradients add up to the whole batch's.
fn shard_gradients<M: Trainable>(
    loss: &CrossEntropyLoss,
    model: &M,
    part: &Batch,
    weight: f64,
) -> Result<ShardOutcome> {
    let logits = model.logits(part);
    let predicted = int_values(logits.clone().argmax(1).flatten(0, 1))?;
    let labels = int_values(part.labels.clone())?;
    let correct = predicted
        .iter()
        .zip(&labels)
        .filter(|(p, l)| p == l)
        .count();
    let loss = loss.forward(logits, part.labels.clone()).mul_scalar(weight);
    let value = loss.clone().into_scalar::<f32>() as f64;
    if !value.is_finite() {
        bail!("the loss became {}", value / weight);
    }
    Ok((
        GradientsParams::from_grads(loss.backward(), model),
        value,
        correct,
    ))
}

/// `batch` in even, consecutive shares, one per device (fewer when the batch is smaller than
/// the device count), each moved to its device.
fn shard(batch: &Batch, devices: &[Device]) -> Vec<(Device, Batch)> {
    let n = batch.indices.len();
    let k = devices.len().min(n).max(1);
    if k == 1 {
        return vec![(devices[0].clone(), batch.clone())];
    }
    let mut start = 0;
    devices[..k]
        .iter()
        .enumerate()
        .map(|(i, device)| {
            let len = n / k + usize::from(i < n % k);
            let part = |t: &Tensor<4>| t.clone().narrow(0, start, len).to_device(device);
            let share = Batch {
                rgb: part(&batch.rgb),
                normals: part(&batch.normals),
                labels: batch.labels.clone().narrow(0, start, len).to_device(device),
                indices: batch.indices[start..start + len].to_vec(),
            };
            start += len;
            (device.clone(), share)
        })
        .collect()
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::backend;

    /// A small RGB model on a flex autodiff device, and the guard of the device's generator
    /// (hold it while drawing).
    pub(crate) fn rgb_stream() -> (
        crate::model::ModelConfig,
        SingleStream,
        Device,
        std::sync::MutexGuard<'static, ()>,
    ) {
        let device = backend::device(crate::backend::BackendKind::Flex).autodiff();
        let draws = backend::seed_for_test(&device, 3);
        let cfg = crate::model::ModelConfig {
            modality: Modality::Rgb,
            image_size: 32,
            ..Default::default()
        };
        let model = SingleStream::new(&cfg, 3, &device);
        (cfg, model, device, draws)
    }

    #[test]
    fn frozen_backbones_stay_put_while_the_heads_learn() {
        let device = backend::device(crate::backend::BackendKind::Flex).autodiff();
        let _draws = backend::seed_for_test(&device, 5);
        let cfg = crate::model::ModelConfig {
            projection_dim: 4,
            memory: 3,
            image_size: 32,
            ..Default::default()
        };
        let model = RcFusion::new(&cfg, 2, &device).freeze_backbones();
        let input = || {
            Tensor::<4>::random(
                [2, 3, 32, 32],
                burn::tensor::Distribution::Normal(0.0, 1.0),
                &device,
            )
        };
        let batch = Batch {
            rgb: input(),
            normals: input(),
            labels: Tensor::from_data(burn::tensor::TensorData::new(vec![0i64, 1], [2]), &device),
            indices: vec![0, 1],
        };
        let values = |t: Tensor<4>| -> Vec<f32> { t.into_data().try_to_vec().unwrap() };
        let backbone = values(model.rgb.conv1.weight.val());
        let head = values(model.proj_rgb[0].spatial.weight.val());
        let mut stepper = Stepper::new(&TrainConfig::default(), vec![device.clone()]);
        let (model, loss, _) = stepper.step(model, &batch, 1e-2).unwrap();
        assert!(loss.is_finite());
        assert_eq!(
            values(model.rgb.conv1.weight.val()),
            backbone,
            "a frozen backbone moved"
        );
        assert_ne!(
            values(model.proj_rgb[0].spatial.weight.val()),
            head,
            "the projection did not learn"
        );
    }

    #[test]
    fn gradient_clipping_bounds_the_global_norm_and_keeps_the_direction() {
        let (_, model, device, _draws) = rgb_stream();
        let x = Tensor::<4>::random(
            [2, 3, 32, 32],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let loss = model.forward(x).powf_scalar(2.0).sum();
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let id = model.classifier.weight.id;
        let read = |g: &GradientsParams| -> Vec<f32> {
            g.get::<2>(id).unwrap().into_data().try_to_vec().unwrap()
        };
        let before = read(&grads);
        let norm = clip_global_norm(&model, &mut grads, f64::INFINITY).unwrap();
        assert!(norm > 0.0);
        assert_eq!(
            clip_global_norm(&model, &mut grads, norm / 4.0).unwrap(),
            norm
        );
        let clipped = clip_global_norm(&model, &mut grads, f64::INFINITY).unwrap();
        assert!(
            (clipped - norm / 4.0).abs() < 1e-3 * norm,
            "{clipped} vs {norm}"
        );
        let after = read(&grads);
        for (a, b) in after.iter().zip(&before) {
            assert!((a - b / 4.0).abs() <= 1e-5 * b.abs().max(1.0), "{a} vs {b}");
        }
    }

    #[test]
    fn the_max_norm_constraint_caps_its_axes_and_keeps_weights_trainable() {
        let device = backend::device(crate::backend::BackendKind::Flex).autodiff();
        // Rows [3, 0.1] and [4, 0.2]: column norms 5 and 0.22, row norms 3.0017 and 4.005,
        // whole 5.005.
        let cases = [
            // Column 0 scaled to 2; column 1 within the bound.
            (NormAxes::Columns, [1.2f32, 0.1, 1.6, 0.2]),
            // Each row scaled to norm 2.
            (NormAxes::Rows, [1.99889, 0.06663, 1.997505, 0.099875]),
            // The whole matrix scaled by 2 / 5.004997.
            (NormAxes::Whole, [1.198801, 0.039960, 1.598402, 0.079920]),
            (NormAxes::None, [3.0, 0.1, 4.0, 0.2]),
        ];
        for (axes, expected) in cases {
            let weight =
                Tensor::<2>::from_data([[3.0f32, 0.1], [4.0, 0.2]], &device).require_grad();
            let constrained = max_norm(Param::from_tensor(weight), 2.0, axes).val();
            assert!(constrained.is_require_grad(), "{axes:?}");
            let v: Vec<f32> = constrained.into_data().try_to_vec().unwrap();
            for (a, b) in v.iter().zip(expected) {
                assert!((a - b).abs() < 1e-5, "{axes:?}: {v:?}");
            }
        }
    }

    #[test]
    fn a_step_shared_over_two_devices_adds_up_what_each_share_gives() {
        let flex = backend::device(crate::backend::BackendKind::Flex).autodiff();
        let ndarray = backend::device(crate::backend::BackendKind::Ndarray).autodiff();
        let cfg = crate::model::ModelConfig {
            projection_dim: 4,
            memory: 3,
            image_size: 64,
            dropout: 0.0,
            ..Default::default()
        };
        let _draws = backend::seed_for_test(&flex, 7);
        let model = RcFusion::new(&cfg, 2, &flex);
        let input = || {
            Tensor::<4>::random(
                [5, 3, 64, 64],
                burn::tensor::Distribution::Normal(0.0, 1.0),
                &flex,
            )
        };
        let labels = vec![0i64, 1, 1, 0, 1];
        let batch = Batch {
            rgb: input(),
            normals: input(),
            labels: Tensor::from_data(burn::tensor::TensorData::new(labels, [5]), &flex),
            indices: (0..5).collect(),
        };
        let t = TrainConfig::default();
        let shared = Stepper::new(&t, vec![flex.clone(), ndarray.clone()]);
        let (grads, loss, correct) = shared.gradients(&model, &batch).unwrap();

        // The same shares (3 and 2 samples), each on flex alone, weighted by its size.
        let parts = shard(&batch, &[flex.clone(), flex.clone()]);
        assert_eq!(parts[0].1.indices, [0, 1, 2]);
        assert_eq!(parts[1].1.indices, [3, 4]);
        let single = Stepper::new(&t, vec![flex.clone()]);
        let (g1, l1, c1) = shard_gradients(&single.loss, &model, &parts[0].1, 0.6).unwrap();
        let (g2, l2, c2) = shard_gradients(&single.loss, &model, &parts[1].1, 0.4).unwrap();
        assert!((loss - (l1 + l2)).abs() < 1e-5, "{loss} vs {l1} + {l2}");
        assert_eq!(correct, c1 + c2);
        let values =
            |t: Tensor<4>| -> Vec<f32> { t.into_data().convert::<f32>().try_to_vec().unwrap() };
        for (name, id) in [
            ("rgb conv1", model.rgb.conv1.weight.id),
            ("depth layer4", model.depth.layer4[1].conv2.weight.id),
            ("projection", model.proj_rgb[8].spatial.weight.id),
        ] {
            let got = values(grads.get::<4>(id).unwrap());
            assert_eq!(grads.get::<4>(id).unwrap().device(), flex, "{name}");
            let a = values(g1.get::<4>(id).unwrap());
            let b = values(g2.get::<4>(id).unwrap());
            // Relative to the whole tensor: batch norm over a few samples amplifies rounding
            // (which varies with how rayon splits the sums) in single elements.
            let sum: Vec<f32> = a.iter().zip(&b).map(|(a, b)| a + b).collect();
            let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            let diff: Vec<f32> = got.iter().zip(&sum).map(|(g, s)| g - s).collect();
            assert!(norm(&sum) > 0.0, "{name}: no gradient");
            let error = norm(&diff) / norm(&sum);
            assert!(error < 1e-3, "{name}: relative error {error}");
        }

        // A whole step leaves the model on the main device, trained and usable.
        let mut shared = shared;
        let before = values(model.proj_rgb[0].spatial.weight.val());
        let (model, _, _) = shared.step(model, &batch, 1e-2).unwrap();
        let weight = model.proj_rgb[0].spatial.weight.val();
        assert_eq!(weight.device(), flex);
        assert_ne!(values(weight), before);
        let plain = backend::device(crate::backend::BackendKind::Flex);
        let logits = model.valid().forward(
            batch.rgb.clone().to_device(&plain),
            batch.normals.clone().to_device(&plain),
        );
        let out: Vec<f32> = logits.into_data().try_to_vec().unwrap();
        assert!(out.iter().all(|v| v.is_finite()));
    }
}
