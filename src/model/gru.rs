//! The GRU of the paper's equations (2)–(5). burn's `Gru` (and PyTorch's `nn.GRU`) apply the
//! reset gate after the recurrent matmul and interpolate the other way round, so this one is
//! written out: the reset gate scales the previous state before `W_hn`, and
//! h' = (1 − z) ⊙ h + z ⊙ n.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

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
}

impl PaperGru {
    pub fn new(d_input: usize, units: usize, device: &Device) -> Self {
        let linear = |d_in| {
            LinearConfig::new(d_in, 3 * units)
                .with_initializer(XAVIER)
                .init(device)
        };
        Self {
            input: linear(d_input),
            hidden: linear(units),
            units,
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
            let rz = sigmoid(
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
