//! A network run over a subset of a processed set, with no augmentation: what validation
//! during training and `eval` both read.

use anyhow::Result;
use burn::tensor::{Device, Int, Tensor};

use crate::data::loader::{Loader, LoaderOptions};
use crate::data::processed::ProcessedSet;
use crate::model::Network;
use crate::progress::Job;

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
    /// The summed cross-entropy of the logits against the labels.
    pub loss_sum: f64,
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

    /// The mean cross-entropy, as training's loss measures it.
    pub fn loss(&self) -> f64 {
        self.loss_sum / self.indices.len().max(1) as f64
    }
}

/// The summed cross-entropy of `logits` rows (`classes` wide) against `labels`: log-sum-exp
/// minus the label's logit, in f64.
fn cross_entropy_sum(logits: &[f32], classes: usize, labels: impl Iterator<Item = usize>) -> f64 {
    logits
        .chunks(classes)
        .zip(labels)
        .map(|(row, label)| {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) as f64;
            let sum: f64 = row.iter().map(|&v| (v as f64 - max).exp()).sum();
            max + sum.ln() - row[label] as f64
        })
        .sum()
}

/// Runs `network` over `indices` with no augmentation; `features` also keeps what the
/// classifier reads. `job` shows the pairs done.
pub fn infer(
    network: &Network,
    set: &ProcessedSet,
    indices: &[usize],
    batch_size: usize,
    device: &Device,
    features: bool,
    job: Job,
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
        let classes = logits.dims()[1];
        let predicted = int_values(logits.clone().argmax(1).flatten(0, 1))?;
        let values: Vec<f32> = logits
            .into_data()
            .convert::<f32>()
            .try_to_vec()
            .map_err(|e| anyhow::anyhow!("cannot read back logits: {e:?}"))?;
        out.loss_sum += cross_entropy_sum(
            &values,
            classes,
            batch.indices.iter().map(|&i| set.samples[i].label),
        );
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
        job.inc(batch.indices.len() as u64);
        out.indices.extend(batch.indices);
    }
    job.finish();
    Ok(out)
}

/// What a validation pass measures.
#[derive(Debug, Clone, Copy)]
pub struct Validation {
    pub accuracy: f64,
    pub loss: f64,
}

/// Accuracy and loss of `network` on `indices`, with no augmentation; `label` names the
/// pass on its bar.
pub fn validate(
    network: &Network,
    set: &ProcessedSet,
    indices: &[usize],
    batch_size: usize,
    device: &Device,
    label: String,
) -> Result<Validation> {
    let job = Job::new(label, indices.len() as u64, "pairs").without_line();
    let inference = infer(network, set, indices, batch_size, device, false, job)?;
    Ok(Validation {
        accuracy: inference.accuracy(set),
        loss: inference.loss(),
    })
}

#[cfg(test)]
mod tests {
    use super::cross_entropy_sum;

    #[test]
    fn the_cross_entropy_is_the_log_sum_exp_less_the_label_logit() {
        // Row 1: uniform over 2 classes gives ln 2; row 2: [0, ln 3] with label 1 gives
        // ln(1 + 3) - ln 3.
        let logits = [1.0, 1.0, 0.0, 3f32.ln()];
        let sum = cross_entropy_sum(&logits, 2, [0, 1].into_iter());
        let expected = 2f64.ln() + (4f64.ln() - 3f64.ln());
        assert!((sum - expected).abs() < 1e-6, "{sum} vs {expected}");
    }
}
