//! Class probabilities for image pairs, from a native checkpoint or an imported PyTorch state
//! dict.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};
use serde::Serialize;

use crate::config::{Modality, ModelConfig};
use crate::data::image::input_from_file;
use crate::model::checkpoint::{self, CheckpointInfo};
use crate::model::{Network, NetworkConfig, import};

/// Reads a class list: one name per line, in class-index order.
pub fn read_classes(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read class list {}", path.display()))?;
    let classes: Vec<String> = text
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    if classes.is_empty() {
        bail!("class list {} holds no class names", path.display());
    }
    Ok(classes)
}

/// Builds a network from `model` and fills it from a PyTorch state dict, checking every name.
pub fn import_network(
    weights: &Path,
    model: &ModelConfig,
    classes: Vec<String>,
    device: &Device,
) -> Result<(Network, CheckpointInfo)> {
    let info = CheckpointInfo {
        network: NetworkConfig::new(model.clone(), classes.len()),
        classes,
    };
    let mut network = info.network.init(device)?;
    match &mut network {
        Network::Fusion(net) => import::load_fusion(net, weights)?,
        Network::Single { net, .. } => import::load_single(net, weights)?,
    };
    Ok((network, info))
}

/// One label and its probability.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Ranked {
    pub label: String,
    pub probability: f32,
}

/// The answer for one pair.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Prediction {
    /// The `top_k` most probable classes, most probable first.
    pub top: Vec<Ranked>,
    /// Every class's probability, in class-index order.
    pub probabilities: Vec<f32>,
}

/// A loaded network ready to answer.
pub struct Predictor {
    network: Network,
    info: CheckpointInfo,
    device: Device,
}

impl Predictor {
    /// Opens a native checkpoint (`.bpk`), or imports a `.pth`/`.safetensors` state dict, in
    /// which case `model` and `classes` must say what it is.
    pub fn open(
        weights: &Path,
        model: Option<&ModelConfig>,
        classes: Option<&Path>,
        device: Device,
    ) -> Result<Self> {
        let (network, info) = if checkpoint::is_native(weights) {
            checkpoint::load(weights, &device)?
        } else {
            let model = model.with_context(|| {
                format!(
                    "{} is a PyTorch state dict: pass --config with its [model] settings",
                    weights.display()
                )
            })?;
            let classes = classes.with_context(|| {
                format!(
                    "{} is a PyTorch state dict: pass --classes with one class name per line",
                    weights.display()
                )
            })?;
            import_network(weights, model, read_classes(classes)?, &device)?
        };
        Ok(Self {
            network,
            info,
            device,
        })
    }

    pub fn info(&self) -> &CheckpointInfo {
        &self.info
    }

    pub fn network(&self) -> &Network {
        &self.network
    }

    pub fn modality(&self) -> Modality {
        self.info.network.model.modality
    }

    /// Predicts one pair. A single-modality network needs only its own image.
    pub fn predict(
        &self,
        rgb: Option<&Path>,
        normals: Option<&Path>,
        top_k: usize,
    ) -> Result<Prediction> {
        let size = self.info.network.model.image_size;
        let modality = self.modality();
        let input = |path: Option<&Path>, needed: bool, flag: &str| -> Result<Tensor<4>> {
            match path {
                Some(p) => input_from_file(p, size, &self.device),
                None if needed => bail!("a {} model needs {flag}", modality.name()),
                None => Ok(Tensor::zeros([1, 3, size, size], &self.device)),
            }
        };
        let rgb = input(rgb, modality != Modality::Depth, "--rgb")?;
        let normals = input(normals, modality != Modality::Rgb, "--normals")?;
        let logits = self.network.forward(rgb, normals);
        let probabilities: Vec<f32> = softmax(logits, 1)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("cannot read probabilities: {e:?}"))?;
        Ok(rank(&self.info.classes, probabilities, top_k))
    }
}

/// Orders classes by probability (ties keep class-index order).
pub fn rank(classes: &[String], probabilities: Vec<f32>, top_k: usize) -> Prediction {
    let mut order: Vec<usize> = (0..probabilities.len()).collect();
    order.sort_by(|&a, &b| probabilities[b].total_cmp(&probabilities[a]));
    let top = order
        .into_iter()
        .take(top_k)
        .map(|i| Ranked {
            label: classes[i].clone(),
            probability: probabilities[i],
        })
        .collect();
    Prediction { top, probabilities }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranking_is_by_probability_and_keeps_all_probabilities() {
        let classes: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        let p = rank(&classes, vec![0.2, 0.5, 0.3], 2);
        assert_eq!(p.top[0].label, "b");
        assert_eq!(p.top[1].label, "c");
        assert_eq!(p.top.len(), 2);
        assert_eq!(p.probabilities, vec![0.2, 0.5, 0.3]);
    }

    #[test]
    fn empty_class_list_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("classes.txt");
        std::fs::write(&f, "\n\n").unwrap();
        assert!(format!("{:#}", read_classes(&f).unwrap_err()).contains("classes.txt"));
    }
}
