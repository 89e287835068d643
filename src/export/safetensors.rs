//! The network as a PyTorch state dict in safetensors, with docs/network.md's names (`rgb.*`,
//! `depth.*`, `proj_rgb.{l}.*`, `gru.*`, `classifier.*`, `fc.*`, `backbone.*`) and PyTorch's
//! layouts, so that `scripts/rcfusion_torch.py` loads it with `load_state_dict` (strict) and
//! `rcfusion import` reads it back into the same network.

use std::collections::HashMap;

use anyhow::{Context, Result};
use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, bridge};
use burn::tensor::DType;
use safetensors::tensor::{Dtype, TensorView};

use crate::model::Network;

/// A tensor as the state dict holds it: name, shape, and little-endian bytes of `dtype`.
pub struct StateTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: Dtype,
    pub bytes: Vec<u8>,
}

/// Our module paths onto PyTorch's names: torchvision's `downsample` Sequential, and the GRU's
/// two fused linear maps.
const RENAMES: &[(&str, &str)] = &[
    (".downsample.conv.", ".downsample.0."),
    (".downsample.bn.", ".downsample.1."),
    ("gru.input.weight", "gru.weight_ih"),
    ("gru.input.bias", "gru.bias_ih"),
    ("gru.hidden.weight", "gru.weight_hh"),
    ("gru.hidden.bias", "gru.bias_hh"),
];

/// Every tensor of `network` under its PyTorch name, in PyTorch's layout (linear weights
/// `[out, in]`, batch-norm `weight`/`bias`), with each batch norm's `num_batches_tracked`.
pub fn state_dict(network: &Network) -> Result<Vec<StateTensor>> {
    let adapter = || Some(Box::new(BurnToPyTorchAdapter) as Box<_>);
    let collected = match network {
        Network::Fusion(net) => net.collect(None, adapter(), true),
        Network::Single { net, .. } => net.collect(None, adapter(), true),
    };
    let mut tensors = Vec::with_capacity(collected.len());
    for tensor in collected {
        let mut name = tensor.name.clone();
        for (ours, theirs) in RENAMES {
            name = name.replace(ours, theirs);
        }
        let data = bridge::into_data(tensor)
            .map_err(|e| anyhow::anyhow!("cannot read tensor {name}: {e:?}"))?;
        if data.dtype() != DType::F32 {
            anyhow::bail!(
                "{name} is {:?}; only f32 networks are exported",
                data.dtype()
            );
        }
        if let Some(layer) = name.strip_suffix(".running_var") {
            // PyTorch's BatchNorm2d carries a step counter; a strict load wants it.
            tensors.push(StateTensor {
                name: format!("{layer}.num_batches_tracked"),
                shape: Vec::new(),
                dtype: Dtype::I64,
                bytes: 0i64.to_le_bytes().to_vec(),
            });
        }
        tensors.push(StateTensor {
            name,
            shape: data.shape().to_vec(),
            dtype: Dtype::F32,
            bytes: data.as_bytes().to_vec(),
        });
    }
    Ok(tensors)
}

/// The safetensors file of `network`, with `metadata` in its header.
pub fn file_bytes(network: &Network, metadata: &[(String, String)]) -> Result<Vec<u8>> {
    let tensors = state_dict(network)?;
    let views = tensors
        .iter()
        .map(|t| {
            TensorView::new(t.dtype, t.shape.clone(), &t.bytes)
                .map(|view| (t.name.clone(), view))
                .with_context(|| format!("tensor {}", t.name))
        })
        .collect::<Result<Vec<_>>>()?;
    let metadata: HashMap<String, String> = metadata.iter().cloned().collect();
    safetensors::serialize(views, Some(metadata)).context("cannot encode the safetensors file")
}
