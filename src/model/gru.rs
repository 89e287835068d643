//! The GRU of the paper's equations (2)–(5). burn's `Gru` (and PyTorch's `nn.GRU`) apply the
//! reset gate after the recurrent matmul and interpolate the other way round, so this one is
//! written out: the reset gate scales the previous state before `W_hn`, and
//! h' = (1 − z) ⊙ h + z ⊙ n.
//!
//! The authors' Keras GRU differs in three ways, two of them settings here: its gates use Keras'
//! hard sigmoid (`gru_recurrent_activation`) and its recurrent weights start orthogonal
//! (`gru_recurrent_init`). The third, h' = z ⊙ h + (1 − z) ⊙ n, is this GRU with the update
//! gate's weights and biases negated, since σ(−x) = 1 − σ(x) and hard_sigmoid(−x) =
//! 1 − hard_sigmoid(x): the same family of functions, drawn from the same symmetric
//! initialisation, so it needs no setting.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Distribution, Tensor, TensorData};

use super::config::{GateActivation, ModelConfig, RecurrentInit};
use super::projection::XAVIER;

/// Weights are stored as two fused linear maps whose columns are the r, z, n blocks, so a
/// PyTorch-style `weight_ih` [3M, In] / `weight_hh` [3M, M] maps onto them directly.
#[derive(Module, Debug)]
pub struct PaperGru {
    /// W_i{r,z,n} and b_i{r,z,n}: `[In, 3M]`.
    pub input: Linear,
    /// W_h{r,z,n} and b_h{r,z,n}: `[M, 3M]`.
    pub hidden: Linear,
    pub units: usize,
    /// The gates r and z through Keras' hard sigmoid instead of the logistic one.
    pub hard_sigmoid_gates: bool,
}

/// Keras 2's `hard_sigmoid`: clip(0.2 x + 0.5, 0, 1). (ONNX's `HardSigmoid` with its default
/// alpha 0.2 and beta 0.5 is the same function.)
pub fn hard_sigmoid<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.mul_scalar(0.2).add_scalar(0.5).clamp(0.0, 1.0)
}

impl PaperGru {
    /// A GRU from `d_input`-vectors to `config.memory` units, with the gate activation and
    /// recurrent initialisation `config` names.
    pub fn new(d_input: usize, config: &ModelConfig, device: &Device) -> Self {
        let units = config.memory;
        let linear = |d_in| {
            LinearConfig::new(d_in, 3 * units)
                .with_initializer(XAVIER)
                .init(device)
        };
        let input = linear(d_input);
        let mut hidden = linear(units);
        if config.gru_recurrent_init == RecurrentInit::Orthogonal {
            hidden.weight = Param::from_tensor(orthogonal_rows(units, 3 * units, device));
        }
        Self {
            input,
            hidden,
            units,
            hard_sigmoid_gates: config.gru_recurrent_activation == GateActivation::HardSigmoid,
        }
    }

    fn gate(&self, x: Tensor<2>) -> Tensor<2> {
        if self.hard_sigmoid_gates {
            hard_sigmoid(x)
        } else {
            sigmoid(x)
        }
    }

    /// `[B, T, In]` → all states `[B, T, M]`, starting from h_0 = 0.
    pub fn forward(&self, sequence: Tensor<3>) -> Tensor<3> {
        self.forward_masked(sequence, None, None)
    }

    /// [`PaperGru::forward`] with dropout as Keras' GRU applies it: `input_mask` `[B, In]`
    /// multiplies every step's input and `recurrent_mask` `[B, M]` the state every step's
    /// gates read, the same masks at each step (the update itself keeps the unmasked state).
    pub fn forward_masked(
        &self,
        sequence: Tensor<3>,
        input_mask: Option<Tensor<2>>,
        recurrent_mask: Option<Tensor<2>>,
    ) -> Tensor<3> {
        let [batch, steps, _] = sequence.dims();
        let m = self.units;
        let sequence = match input_mask {
            Some(mask) => sequence * mask.unsqueeze_dim::<3>(1),
            None => sequence,
        };
        // The input contributions of every step in one matmul.
        let gates_in = self.input.forward(sequence);
        let w = self.hidden.weight.val();
        let w_rz = w.clone().slice([0..m, 0..2 * m]);
        let w_n = w.slice([0..m, 2 * m..3 * m]);
        let (b_rz, b_n) = match &self.hidden.bias {
            Some(b) => {
                let b = b.val().unsqueeze::<2>();
                (
                    Some(b.clone().slice([0..1, 0..2 * m])),
                    Some(b.slice([0..1, 2 * m..3 * m])),
                )
            }
            None => (None, None),
        };
        let add_bias = |x: Tensor<2>, b: &Option<Tensor<2>>| match b {
            Some(b) => x + b.clone(),
            None => x,
        };

        let mut h = Tensor::<2>::zeros([batch, m], &gates_in.device());
        let mut states = Vec::with_capacity(steps);
        for t in 0..steps {
            let g: Tensor<2> = gates_in
                .clone()
                .slice([0..batch, t..t + 1, 0..3 * m])
                .flatten(1, 2);
            let read = match &recurrent_mask {
                Some(mask) => h.clone() * mask.clone(),
                None => h.clone(),
            };
            let rz = self.gate(
                g.clone().slice([0..batch, 0..2 * m])
                    + add_bias(read.clone().matmul(w_rz.clone()), &b_rz),
            );
            let r = rz.clone().slice([0..batch, 0..m]);
            let z = rz.slice([0..batch, m..2 * m]);
            let n = (g.slice([0..batch, 2 * m..3 * m])
                + add_bias((r * read).matmul(w_n.clone()), &b_n))
            .tanh();
            h = h.clone() + z * (n - h);
            states.push(h.clone());
        }
        Tensor::stack(states, 1)
    }
}

/// A `rows` × `cols` matrix (rows ≤ cols) with orthonormal rows, drawn uniformly: Gram-Schmidt
/// over Gaussian rows from the device's generator, which spans the same distribution as Keras'
/// `Orthogonal` initializer (the SVD of a Gaussian matrix). Computed in f64 on the host: it runs
/// once, on a matrix of M × 3M.
fn orthogonal_rows(rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    assert!(
        rows <= cols,
        "{rows} orthonormal rows need at least as many columns"
    );
    let gaussian = Tensor::<2>::random([rows, cols], Distribution::Normal(0.0, 1.0), device);
    let drawn = gaussian
        .into_data()
        .convert::<f64>()
        .try_into_vec::<f64>()
        .expect("a float tensor reads back as f64");
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(rows);
    for row in drawn.chunks(cols) {
        let mut v = row.to_vec();
        // Modified Gram-Schmidt, twice: one pass leaves rounding of the order of the
        // condition number in the overlaps.
        for _ in 0..2 {
            for u in &q {
                let dot: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(u).for_each(|(a, b)| *a -= dot * b);
            }
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        v.iter_mut().for_each(|a| *a /= norm);
        q.push(v);
    }
    let flat: Vec<f32> = q.concat().into_iter().map(|a| a as f32).collect();
    Tensor::from_data(TensorData::new(flat, [rows, cols]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{self, BackendKind};

    #[test]
    fn orthogonal_recurrent_weights_have_orthonormal_rows_and_differ_by_seed() {
        let device = backend::device(BackendKind::Flex);
        let config = ModelConfig {
            memory: 6,
            gru_recurrent_init: RecurrentInit::Orthogonal,
            ..ModelConfig::default()
        };
        let draw = |seed| {
            let _draws = backend::seed_for_test(&device, seed);
            let gru = PaperGru::new(4, &config, &device);
            gru.hidden
                .weight
                .val()
                .into_data()
                .try_into_vec::<f32>()
                .unwrap()
        };
        let w = draw(1);
        for i in 0..6 {
            for j in 0..6 {
                let dot: f32 = (0..18).map(|k| w[i * 18 + k] * w[j * 18 + k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-5, "rows {i}·{j} = {dot}");
            }
        }
        assert_ne!(w, draw(2), "two seeds drew the same matrix");
    }

    #[test]
    fn the_hard_sigmoid_is_keras_clip_of_a_fifth_x_plus_a_half() {
        let device = backend::device(BackendKind::Flex);
        let x = Tensor::<1>::from_floats([-3.0, -2.5, -1.0, 0.0, 1.0, 2.5, 4.0], &device);
        let y = hard_sigmoid(x).into_data().try_into_vec::<f32>().unwrap();
        assert_eq!(y, vec![0.0, 0.0, 0.3, 0.5, 0.7, 1.0, 1.0]);
    }
}
