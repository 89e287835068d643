//! A network run over a subset of a processed set, with no augmentation: what validation
//! during training and `eval` both read.

use anyhow::Result;
use burn::tensor::{Device, Int, Tensor};

use crate::data::loader::{Loader, LoaderOptions};
use crate::data::processed::ProcessedSet;
use crate::model::Network;

/// An integer tensor's values, read back to the host.
pub fn int_values(t: Tensor<1, Int>) -> Result<Vec<i64>> {
    t.into_data()
        .convert::<i64>()
        .try_to_vec()
        .map_err(|e| anyhow::anyhow!("cannot read back predictions: {e:?}"))
}

/// What a network says about each sample of a subset, in the subset's order.
#[derive(Debug, Clone, Default)]
pub struct Inference {
    /// Sample indices into the processed set.
    pub indices: Vec<usize>,
    pub predicted: Vec<usize>,
    /// The representation the classifier reads, one row per sample (empty unless asked for).
    pub features: Vec<Vec<f32>>,
}

impl Inference {
    pub fn accuracy(&self, set: &ProcessedSet) -> f64 {
        let correct = self
            .indices
            .iter()
            .zip(&self.predicted)
            .filter(|&(&i, &p)| set.samples[i].label == p)
            .count();
        correct as f64 / self.indices.len().max(1) as f64
    }
}

/// Runs `network` over `indices` with no augmentation; `features` also keeps what the
/// classifier reads.
pub fn infer(
    network: &Network,
    set: &ProcessedSet,
    indices: &[usize],
    batch_size: usize,
    device: &Device,
    features: bool,
) -> Result<Inference> {
    let options = LoaderOptions {
        batch_size,
        shuffle: false,
        augment: None,
        seed: 0,
        prefetch: 2,
    };
    let mut out = Inference::default();
    for batch in Loader::new(set, indices, &options, 0, device) {
        let batch = batch?;
        let (feats, logits) = network.outputs(batch.rgb, batch.normals);
        let predicted = int_values(logits.argmax(1).flatten(0, 1))?;
        out.predicted.extend(predicted.iter().map(|&p| p as usize));
        if features {
            let width = feats.dims()[1];
            let values: Vec<f32> = feats
                .into_data()
                .convert::<f32>()
                .try_to_vec()
                .map_err(|e| anyhow::anyhow!("cannot read back features: {e:?}"))?;
            out.features
                .extend(values.chunks(width).map(|row| row.to_vec()));
        }
        out.indices.extend(batch.indices);
    }
    Ok(out)
}

/// Accuracy of `network` on `indices`, with no augmentation.
pub fn accuracy(
    network: &Network,
    set: &ProcessedSet,
    indices: &[usize],
    batch_size: usize,
    device: &Device,
) -> Result<f64> {
    Ok(infer(network, set, indices, batch_size, device, false)?.accuracy(set))
}
