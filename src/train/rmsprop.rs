//! RMSprop as burn's `RmsPropConfig` computes it (not centred; weight decay as L2 on the
//! gradient; ε added after the square root; heavy-ball momentum), in one pass over each
//! parameter on the CPU backends. burn's version chains about a dozen whole-tensor operations per
//! parameter, each reading and writing the whole tensor, which over the hundred million
//! projection weights is a large share of a frozen-backbone step. Other devices (wgpu) run the
//! same update as tensor operations, so that the data stays on the GPU.

use burn::optim::{LearningRate, Optimizer, RecordState, StateSink, StateSource, join_path};
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

/// The update's constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RmsProp {
    pub alpha: f32,
    pub epsilon: f32,
    pub momentum: f32,
    /// L2 penalty added to the gradient (0: none).
    pub weight_decay: f32,
}

/// One parameter's running averages.
#[derive(Clone)]
pub struct RmsPropState<const D: usize> {
    /// Running average of the squared (decayed) gradient.
    pub square_avg: Tensor<D>,
    /// The momentum buffer (absent without momentum).
    pub momentum: Option<Tensor<D>>,
}

/// Saved under the names burn's own RMSprop state uses (`square_avg.square_avg`,
/// `momentum.buf`), so that runs saved with it resume. (burn's derive for this trait names
/// paths inside burn-optim, so it cannot be used here.)
impl<const D: usize> RecordState for RmsPropState<D> {
    fn state_flatten(&self, prefix: &str, out: &mut StateSink) {
        let square_avg = self.square_avg.to_data();
        out.push_tensor(&join_path(prefix, "square_avg"), "square_avg", square_avg);
        if let Some(buf) = &self.momentum {
            out.push_tensor(&join_path(prefix, "momentum"), "buf", buf.to_data());
        }
    }

    /// burn loads optimizer state on its default device (wgpu where it is built in, which would
    /// start a GPU driver, or fail without one) and moves it to each parameter's device at the
    /// next step; host memory serves every backend for that.
    fn state_unflatten(prefix: &str, src: &mut StateSource, _: &Device) -> Option<Self> {
        let device = &Device::flex();
        let square_avg = src.take_tensor(&join_path(prefix, "square_avg"), "square_avg")?;
        let momentum = src.take_tensor(&join_path(prefix, "momentum"), "buf");
        Some(Self {
            square_avg: Tensor::from_data(square_avg, device),
            momentum: momentum.map(|m| Tensor::from_data(m, device)),
        })
    }
}

/// Parameters at least this long take the host loop on a CPU backend; below it the tensor
/// operations are as cheap and keep the code path the GPU takes exercised.
const HOST_MIN: usize = 4096;
/// Elements per rayon task.
const CHUNK: usize = 1 << 14;

impl Optimizer for RmsProp {
    type State<const D: usize> = RmsPropState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let saved = state
            .iter()
            .flat_map(|s| [Some(&s.square_avg), s.momentum.as_ref()]);
        let f32s = [Some(&tensor), Some(&grad)]
            .into_iter()
            .chain(saved)
            .flatten()
            .all(|t| t.dtype() == DType::F32);
        if f32s && tensor.shape().num_elements() >= HOST_MIN && on_host(&tensor.device()) {
            self.step_host(lr, tensor, grad, state)
        } else {
            self.step_tensors(lr, tensor, grad, state)
        }
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.square_avg = state.square_avg.to_device(device);
        state.momentum = state.momentum.map(|m| m.to_device(device));
        state
    }
}

/// Whether `device` keeps tensors in host memory, where reading them back costs nothing.
fn on_host(device: &Device) -> bool {
    #[allow(deprecated)] // ndarray is deprecated upstream but our users ask for it
    let cpu = [Device::flex(), Device::ndarray()];
    cpu.contains(device)
}

impl RmsProp {
    /// The update as tensor operations (any device).
    fn step_tensors<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<RmsPropState<D>>,
    ) -> (Tensor<D>, Option<RmsPropState<D>>) {
        let grad = if self.weight_decay > 0.0 {
            grad + tensor.clone().mul_scalar(self.weight_decay)
        } else {
            grad
        };
        let fresh = grad.clone().square().mul_scalar(1.0 - self.alpha);
        let square_avg = match state.as_ref() {
            Some(s) => s.square_avg.clone().mul_scalar(self.alpha) + fresh,
            None => fresh,
        };
        let update = grad / square_avg.clone().sqrt().add_scalar(self.epsilon);
        let (update, momentum) = if self.momentum > 0.0 {
            let buf = match state.and_then(|s| s.momentum) {
                Some(buf) => buf.mul_scalar(self.momentum) + update,
                None => update,
            };
            (buf.clone(), Some(buf))
        } else {
            (update, None)
        };
        (
            tensor - update.mul_scalar(lr),
            Some(RmsPropState {
                square_avg,
                momentum,
            }),
        )
    }

    /// The update in one pass over host memory, for f32 tensors of a CPU backend. Their
    /// buffers are taken over, not copied, where nothing else holds them.
    fn step_host<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<RmsPropState<D>>,
    ) -> (Tensor<D>, Option<RmsPropState<D>>) {
        let (shape, device) = (tensor.shape(), tensor.device());
        let host = |t: Tensor<D>| -> Vec<f32> {
            t.into_data()
                .try_into_vec()
                .expect("an f32 tensor of a CPU backend reads back as f32")
        };
        let mut values = host(tensor);
        let grad = host(grad);
        let n = values.len();
        let with_momentum = self.momentum > 0.0;
        let (mut square_avg, buf) = match state {
            Some(s) => (host(s.square_avg), s.momentum.map(host)),
            None => (vec![0.0; n], None),
        };
        let mut buf = match buf {
            Some(b) if with_momentum => b,
            _ => vec![0.0; if with_momentum { n } else { 0 }],
        };
        let (alpha, eps, momentum, decay, lr) = (
            self.alpha,
            self.epsilon,
            self.momentum,
            self.weight_decay,
            lr as f32,
        );
        // Zipped slices (no bounds checks) and a `move` closure over copies of the settings, so
        // the loop vectorises: settings read through references are reloaded after every store.
        let update = move |p: &mut f32, g: f32, s: &mut f32, b: Option<&mut f32>| {
            let g = g + decay * *p;
            *s = alpha * *s + (1.0 - alpha) * g * g;
            let u = g / (s.sqrt() + eps);
            let u = match b {
                Some(b) => {
                    *b = momentum * *b + u;
                    *b
                }
                None => u,
            };
            *p -= lr * u;
        };
        let parts = values
            .par_chunks_mut(CHUNK)
            .zip(grad.par_chunks(CHUNK))
            .zip(square_avg.par_chunks_mut(CHUNK));
        if with_momentum {
            parts
                .zip(buf.par_chunks_mut(CHUNK))
                .for_each(|(((p, g), s), b)| {
                    for (((p, g), s), b) in p.iter_mut().zip(g).zip(s.iter_mut()).zip(b.iter_mut())
                    {
                        update(p, *g, s, Some(b));
                    }
                });
        } else {
            parts.for_each(|((p, g), s)| {
                for ((p, g), s) in p.iter_mut().zip(g).zip(s.iter_mut()) {
                    update(p, *g, s, None);
                }
            });
        }
        let tensor = |v: Vec<f32>| Tensor::from_data(TensorData::new(v, shape.clone()), &device);
        (
            tensor(values),
            Some(RmsPropState {
                square_avg: tensor(square_avg),
                momentum: with_momentum.then(|| tensor(buf)),
            }),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::decay::WeightDecayConfig;
    use burn::optim::{GradientsParams, ModuleOptimizer, RmsPropConfig};

    use crate::model::layers::tests::values;

    /// Fixed values, not from the device's generator, which other tests draw from concurrently.
    fn wave(n: usize, rate: f32, phase: f32) -> Vec<f32> {
        (0..n)
            .map(|i| (i as f32 * rate + phase).sin() * 0.5)
            .collect()
    }

    /// A layer whose weight (96×64) takes the host loop and whose bias (64) the tensor operations.
    fn layer(device: &Device) -> Linear {
        let mut layer: Linear = LinearConfig::new(96, 64).init(device);
        let weight = TensorData::new(wave(96 * 64, 0.11, 0.0), [96, 64]);
        let bias = TensorData::new(wave(64, 0.3, 1.0), [64]);
        layer.weight = Param::from_tensor(Tensor::from_data(weight, device));
        layer.bias = Some(Param::from_tensor(Tensor::from_data(bias, device)));
        layer
    }

    /// Step number `step` of `optim` on `layer`, with gradients that depend on the step only.
    fn step(optim: &mut ModuleOptimizer, layer: Linear, step: usize, device: &Device) -> Linear {
        let x = Tensor::<2>::from_data(
            TensorData::new(wave(5 * 96, 0.37, step as f32), [5, 96]),
            device,
        );
        let loss = layer
            .forward(x)
            .powf_scalar(2.0)
            .mean()
            .mul_scalar(step as f64 + 1.0);
        let grads = GradientsParams::from_grads(loss.backward(), &layer);
        optim.step(1e-2, layer, grads)
    }

    fn ours(momentum: f32, weight_decay: f32) -> ModuleOptimizer {
        ModuleOptimizer::from(RmsProp {
            alpha: 0.99,
            epsilon: 1e-5,
            momentum,
            weight_decay,
        })
    }

    fn burns(momentum: f32, decay: f32) -> ModuleOptimizer {
        RmsPropConfig::new()
            .with_alpha(0.99)
            .with_epsilon(1e-5)
            .with_momentum(momentum)
            .with_weight_decay((decay > 0.0).then(|| WeightDecayConfig::new(decay)))
            .init()
    }

    fn assert_close(a: &Linear, b: &Linear) {
        let pairs = [
            (values(a.weight.val()), values(b.weight.val())),
            (
                values(a.bias.clone().unwrap().val()),
                values(b.bias.clone().unwrap().val()),
            ),
        ];
        for (x, y) in pairs {
            for (p, q) in x.iter().zip(&y) {
                assert!((p - q).abs() <= 1e-5 * q.abs().max(1.0), "{p} vs {q}");
            }
        }
    }

    #[test]
    fn the_one_pass_update_is_burns_rmsprop() {
        let device = Device::flex().autodiff();
        // A large weight decay, so that getting it wrong shows.
        for (momentum, decay) in [(0.9, 0.05), (0.0, 0.0)] {
            let (mut a, mut b) = (ours(momentum, decay), burns(momentum, decay));
            let (mut x, mut y) = (layer(&device), layer(&device));
            let start = values(x.weight.val());
            for i in 0..3 {
                x = step(&mut a, x, i, &device);
                y = step(&mut b, y, i, &device);
            }
            assert_ne!(values(x.weight.val()), start, "the weights did not move");
            assert_close(&x, &y);
        }
    }

    #[test]
    fn its_state_survives_a_save_and_load_and_reads_burns_own() {
        let device = Device::flex().autodiff();
        let dir = tempfile::tempdir().unwrap();
        for (name, mut first) in [("ours", ours(0.9, 0.0)), ("burn's", burns(0.9, 0.0))] {
            let trained = step(&mut first, layer(&device), 0, &device);
            let path = dir.path().join("optim.bpk");
            first.save(&path).unwrap();
            let mut restored = ours(0.9, 0.0).load(&path).unwrap();
            let mut fresh = ours(0.9, 0.0);
            let went_on = step(&mut first, trained.clone(), 1, &device);
            let resumed = step(&mut restored, trained.clone(), 1, &device);
            assert_close(&resumed, &went_on);
            // Without the state, the step differs: the comparison above has teeth.
            let forgot = step(&mut fresh, trained, 1, &device);
            assert_ne!(
                values(forgot.weight.val()),
                values(went_on.weight.val()),
                "{name}"
            );
        }
    }
}
