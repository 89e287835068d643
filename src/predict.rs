//! Class probabilities for image pairs, from a native checkpoint or an imported PyTorch state
//! dict.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};
use serde::Serialize;

use crate::config::{Config, DataConfig, Modality, ModelConfig};
use crate::data::dataset::{DepthSource, Location, RawSample, read_classes};
use crate::data::image::{batch, input_from_file, normalised_chw};
use crate::data::preprocess::{Settings, encode_pair};
use crate::model::checkpoint::{self, CheckpointInfo};
use crate::model::{Network, NetworkConfig, import};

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
        preprocessing: None,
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
        config: Option<&Config>,
        classes: Option<&Path>,
        device: Device,
    ) -> Result<Self> {
        let (network, info) = if checkpoint::is_native(weights) {
            checkpoint::load(weights, &device)?
        } else {
            let config = config.with_context(|| {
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
            let (network, mut info) =
                import_network(weights, &config.model, read_classes(classes)?, &device)?;
            info.preprocessing = Some(Settings::new(&config.data, config.model.image_size));
            (network, info)
        };
        Ok(Self {
            network,
            info,
            device,
        })
    }

    pub fn modality(&self) -> Modality {
        self.info.network.model.modality
    }

    /// The input pair as `[1, 3, S, S]` tensors; a missing image the network does not read is
    /// left as zeros.
    fn inputs(
        &self,
        rgb: Option<&Path>,
        depth: Option<DepthInput>,
    ) -> Result<(Tensor<4>, Tensor<4>)> {
        let size = self.info.network.model.image_size;
        let modality = self.modality();
        let needs_rgb = modality != Modality::Depth;
        let needs_depth = modality != Modality::Rgb;
        let zeros = || Tensor::zeros([1, 3, size, size], &self.device);
        if let Some(DepthInput::Raw { depth, loc }) = depth {
            // Encoded exactly as `preprocess` does, with the checkpoint's settings.
            let rgb = rgb.context("--depth needs --rgb (both crops are squared together)")?;
            let settings = match &self.info.preprocessing {
                Some(s) => Settings {
                    use_mask: false,
                    ..s.clone()
                },
                None => Settings::new(&DataConfig::default(), size),
            };
            let raw = RawSample {
                id: String::new(),
                category: String::new(),
                instance: String::new(),
                video: None,
                frame: None,
                rgb: rgb.to_path_buf(),
                depth: DepthSource::Raw {
                    depth: depth.to_path_buf(),
                    mask: None,
                    loc,
                },
            };
            let (rgb_img, normals_img) = encode_pair(&raw, &settings)?;
            let tensor = |img| batch(&[normalised_chw(img, size)], size, &self.device);
            return Ok((tensor(&rgb_img), tensor(&normals_img)));
        }
        let rgb = match rgb {
            Some(p) => input_from_file(p, size, &self.device)?,
            None if needs_rgb => bail!("a {} model needs --rgb", modality.name()),
            None => zeros(),
        };
        let normals = match depth {
            Some(DepthInput::Encoded(p)) => input_from_file(p, size, &self.device)?,
            _ if needs_depth => bail!("a {} model needs --normals or --depth", modality.name()),
            _ => zeros(),
        };
        Ok((rgb, normals))
    }

    /// Predicts one pair. A single-modality network needs only its own image.
    pub fn predict(
        &self,
        rgb: Option<&Path>,
        depth: Option<DepthInput>,
        top_k: usize,
    ) -> Result<Prediction> {
        let (rgb, normals) = self.inputs(rgb, depth)?;
        let logits = self.network.forward(rgb, normals);
        let probabilities: Vec<f32> = softmax(logits, 1)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("cannot read probabilities: {e:?}"))?;
        Ok(rank(&self.info.classes, probabilities, top_k))
    }
}

/// The depth side of a pair.
pub enum DepthInput<'a> {
    /// An already encoded image (surface normals, or jet).
    Encoded(&'a Path),
    /// A raw 16-bit millimetre depth crop, and where the crop sits in the frame.
    Raw {
        depth: &'a Path,
        loc: Option<Location>,
    },
}

impl<'a> DepthInput<'a> {
    /// A raw depth crop located by `--loc x,y`, or by the `_loc.txt` beside a
    /// `_depthcrop.png` when there is one.
    pub fn raw(depth: &'a Path, loc: Option<&str>) -> Result<Self> {
        let loc = match loc {
            Some(text) => {
                let (x, y) = text
                    .split_once(',')
                    .and_then(|(x, y)| Some((x.trim().parse().ok()?, y.trim().parse().ok()?)))
                    .with_context(|| {
                        format!(
                            "--loc expects x,y (the crop's 1-based top-left corner), got {text:?}"
                        )
                    })?;
                Some(Location::Corner(x, y))
            }
            None => {
                let name = depth.file_name().and_then(|n| n.to_str()).unwrap_or("");
                name.strip_suffix("_depthcrop.png")
                    .map(|stem| depth.with_file_name(format!("{stem}_loc.txt")))
                    .filter(|p| p.is_file())
                    .map(Location::File)
            }
        };
        Ok(DepthInput::Raw { depth, loc })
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
}
