//! Class probabilities for image pairs, from a native checkpoint or an imported PyTorch state
//! dict.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use burn::tensor::activation::softmax;
use rayon::prelude::*;
use serde::Serialize;

use image::RgbImage;

use crate::data::DataConfig;
use crate::data::dataset::read_classes;
use crate::data::depth::Intrinsics;
use crate::data::encode::{
    DepthPixels, crop_offset, encode_images, fit_encoded, fit_rgb, read_depth,
};
use crate::data::image::{batch, normalised_chw, read_rgb};
use crate::data::processed::Settings;
use crate::model::checkpoint::{self, CheckpointInfo};
use crate::model::{Modality, ModelConfig};
use crate::model::{Network, NetworkConfig, import};
use crate::progress::Job;

mod frame;
mod output;
mod pairs;

pub use frame::{Frame, PixelBox, Region, read_boxes};
pub use output::{print_boxes, print_many, print_one};
pub use pairs::{DepthInput, Pair, pairs_in_dir, pairs_in_list};

/// What a PyTorch state dict does not say itself: the `[model]` settings it was built with
/// and the `[data]` settings its inputs are prepared with.
#[derive(Debug, Clone, Copy)]
pub struct StateDictSettings<'a> {
    pub model: &'a ModelConfig,
    pub data: &'a DataConfig,
}

/// [`import_network`], with the preprocessing settings a checkpoint records.
pub fn import_state_dict(
    weights: &Path,
    settings: StateDictSettings,
    classes: Vec<String>,
    device: &Device,
) -> Result<(Network, CheckpointInfo)> {
    let (network, mut info) = import_network(weights, settings.model, classes, device)?;
    info.preprocessing = Some(Settings::new(settings.data, settings.model.image_size));
    Ok((network, info))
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
        preprocessing: None,
        provenance: None,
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

/// A pair's images, decoded: what files and request bodies both become.
pub struct DecodedPair {
    pub rgb: Option<RgbImage>,
    pub depth: Option<DepthPixels>,
}

impl DecodedPair {
    /// Reads a pair's files (a raw depth crop with its location).
    pub fn read(pair: &Pair) -> Result<Self> {
        let rgb = pair.rgb.as_deref().map(read_rgb).transpose()?;
        let depth = match &pair.depth {
            None => None,
            Some(DepthInput::Encoded(path)) => Some(DepthPixels::Encoded(read_rgb(path)?)),
            Some(DepthInput::Raw { depth, loc }) => Some(DepthPixels::Raw {
                depth: read_depth(depth)?,
                offset: crop_offset(loc.as_ref())?,
                mask: None,
            }),
        };
        Ok(Self { rgb, depth })
    }
}

/// A pair as the network reads it: both images normalised, CHW, at the model's input size.
pub struct PreparedPair {
    rgb: Vec<f32>,
    normals: Vec<f32>,
}

/// How decoded pairs become a model's input. Cheap to clone, so inputs can be prepared away
/// from the thread that runs the network.
#[derive(Debug, Clone)]
pub struct InputSpec {
    pub image_size: usize,
    pub modality: Modality,
    /// How a pair is squared and a raw depth crop encoded: the checkpoint's preprocessing,
    /// without a mask.
    pub preprocessing: Settings,
}

impl InputSpec {
    fn new(info: &CheckpointInfo) -> Self {
        let size = info.network.model.image_size;
        let preprocessing = match &info.preprocessing {
            Some(s) => Settings {
                use_mask: false,
                ..s.clone()
            },
            None => Settings::new(&DataConfig::default(), size),
        };
        let preprocessing = Settings {
            image_size: size,
            ..preprocessing
        };
        Self {
            image_size: size,
            modality: info.network.model.modality,
            preprocessing,
        }
    }

    /// The same, with raw depth back-projected through another camera's intrinsics (those
    /// of the full frame the crops were cut from).
    pub fn with_intrinsics(&self, intrinsics: Option<Intrinsics>) -> InputSpec {
        let mut spec = self.clone();
        if let Some(k) = intrinsics {
            spec.preprocessing.intrinsics = k;
        }
        spec
    }

    /// An all-zero input (for a warm-up pass).
    pub fn blank(&self) -> PreparedPair {
        let zeros = vec![0.0f32; 3 * self.image_size * self.image_size];
        PreparedPair {
            rgb: zeros.clone(),
            normals: zeros,
        }
    }

    /// Each box clipped to `frame` and cut from both images, its raw depth located at its
    /// corner, and prepared, in parallel: a box outside the frame, or one that cannot be
    /// prepared, gets its error.
    pub fn prepare_regions(
        &self,
        frame: &Frame,
        boxes: &[PixelBox],
    ) -> Vec<Result<(Region, PreparedPair)>> {
        boxes
            .par_iter()
            .map(|&b| {
                let region = frame.clip(b)?;
                Ok((region, self.prepare(frame.cut(region))?))
            })
            .collect()
    }

    /// Normalises a pair: a raw depth crop is encoded, and both images are squared (padded
    /// or stretched, as the checkpoint's `square` says) and resized, exactly as `preprocess`
    /// does. An image the network does not read may be absent and is left as zeros.
    pub fn prepare(&self, pair: DecodedPair) -> Result<PreparedPair> {
        let size = self.image_size;
        let modality = self.modality;
        if let Some(raw @ DepthPixels::Raw { .. }) = pair.depth {
            // Both crops are squared together, so the RGB crop is needed even by a depth model.
            let rgb = pair
                .rgb
                .context("raw depth needs its RGB crop (both crops are squared together)")?;
            let (rgb, normals) = encode_images(&rgb, raw, &self.preprocessing)?;
            return Ok(PreparedPair {
                rgb: normalised_chw(&rgb, size),
                normals: normalised_chw(&normals, size),
            });
        }
        if let (Some(rgb), Some(DepthPixels::Encoded(depth))) = (&pair.rgb, &pair.depth)
            && rgb.dimensions() != depth.dimensions()
        {
            bail!(
                "RGB crop is {}×{} but depth image is {}×{}: the two must show the same crop",
                rgb.width(),
                rgb.height(),
                depth.width(),
                depth.height()
            );
        }
        let zeros = || vec![0.0f32; 3 * size * size];
        let settings = &self.preprocessing;
        let rgb = match &pair.rgb {
            Some(img) => normalised_chw(&fit_rgb(img, settings), size),
            None if modality != Modality::Depth => {
                bail!("a {} model needs an RGB image", modality.name())
            }
            None => zeros(),
        };
        let normals = match &pair.depth {
            Some(DepthPixels::Encoded(img)) => normalised_chw(&fit_encoded(img, settings), size),
            _ if modality != Modality::Rgb => {
                bail!("a {} model needs a depth image", modality.name())
            }
            _ => zeros(),
        };
        Ok(PreparedPair { rgb, normals })
    }
}

/// A loaded network ready to answer.
pub struct Predictor {
    network: Network,
    info: CheckpointInfo,
    spec: InputSpec,
    device: Device,
}

/// A network and what it is, from a native checkpoint (`.bpk`) or a `.pth`/`.safetensors`
/// state dict, for which `state_dict` and `classes` must say what it is. A class list given
/// with a native checkpoint must agree with the one it carries.
pub fn open_network(
    weights: &Path,
    state_dict: Option<StateDictSettings>,
    classes: Option<&Path>,
    device: &Device,
) -> Result<(Network, CheckpointInfo)> {
    if checkpoint::is_native(weights) {
        let (network, info) = checkpoint::load(weights, device)?;
        if let Some(list) = classes {
            let given = read_classes(list)?;
            if given != info.classes {
                bail!(
                    "{} lists {} classes, but {} was trained on {} ({}): leave --classes out for a native checkpoint",
                    list.display(),
                    given.len(),
                    weights.display(),
                    info.classes.len(),
                    info.classes.join(", ")
                );
            }
        }
        return Ok((network, info));
    }
    let settings = state_dict.with_context(|| {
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
    import_state_dict(weights, settings, read_classes(classes)?, device)
}

impl Predictor {
    /// Opens a network as [`open_network`] does, to predict on `device`.
    pub fn open(
        weights: &Path,
        state_dict: Option<StateDictSettings>,
        classes: Option<&Path>,
        device: Device,
    ) -> Result<Self> {
        let (network, info) = open_network(weights, state_dict, classes, &device)?;
        Ok(Self::new(network, info, device))
    }

    /// A predictor for a network in hand, described by `info`.
    pub fn new(network: Network, info: CheckpointInfo, device: Device) -> Self {
        Self {
            spec: InputSpec::new(&info),
            network,
            info,
            device,
        }
    }

    /// Back-projects raw depth through another camera's intrinsics (none: the checkpoint's).
    pub fn with_intrinsics(mut self, intrinsics: Option<Intrinsics>) -> Self {
        self.spec = self.spec.with_intrinsics(intrinsics);
        self
    }

    pub fn modality(&self) -> Modality {
        self.spec.modality
    }

    /// What the network is: its settings, class names and preprocessing.
    pub fn info(&self) -> &CheckpointInfo {
        &self.info
    }

    pub fn input_spec(&self) -> &InputSpec {
        &self.spec
    }

    fn inputs(&self, pair: &Pair) -> Result<PreparedPair> {
        self.spec.prepare(DecodedPair::read(pair)?)
    }

    /// Predicts one pair. A single-modality network needs only its own image.
    pub fn predict(&self, pair: &Pair, top_k: usize) -> Result<Prediction> {
        self.predict_many(std::slice::from_ref(pair), top_k, 1, &Job::hidden())
            .pop()
            .expect("one answer per pair")
    }

    /// Predicts many pairs, `batch` at a time (images decoded in parallel); a pair that cannot
    /// be read gets its error and the others still get answers; `job` counts the pairs done.
    pub fn predict_many(
        &self,
        pairs: &[Pair],
        top_k: usize,
        batch: usize,
        job: &Job,
    ) -> Vec<Result<Prediction>> {
        let mut answers = Vec::with_capacity(pairs.len());
        for chunk in pairs.chunks(batch.max(1)) {
            let inputs = chunk.par_iter().map(|pair| self.inputs(pair)).collect();
            answers.extend(self.answer(inputs, top_k));
            job.inc(chunk.len() as u64);
        }
        answers
    }

    /// Predicts the regions of `frame` that `boxes` cover, `batch` at a time, as
    /// [`InputSpec::prepare_regions`] prepares them. A box outside the frame gets its error and
    /// the others still get answers.
    pub fn predict_regions(
        &self,
        frame: &Frame,
        boxes: &[PixelBox],
        top_k: usize,
        batch: usize,
        job: &Job,
    ) -> Vec<Result<(Region, Prediction)>> {
        let mut answers = Vec::with_capacity(boxes.len());
        for chunk in boxes.chunks(batch.max(1)) {
            let (regions, inputs): (Vec<_>, Vec<_>) = self
                .spec
                .prepare_regions(frame, chunk)
                .into_iter()
                .map(|r| match r {
                    Ok((region, pair)) => (Some(region), Ok(pair)),
                    Err(e) => (None, Err(e)),
                })
                .unzip();
            let predictions = self.answer(inputs, top_k);
            answers.extend(
                regions
                    .into_iter()
                    .zip(predictions)
                    .map(|(r, p)| p.map(|p| (r.expect("a prepared pair has its region"), p))),
            );
            job.inc(chunk.len() as u64);
        }
        answers
    }

    /// One forward pass over the inputs that could be prepared; each answer in order, or the
    /// reason it has none.
    fn answer(&self, inputs: Vec<Result<PreparedPair>>, top_k: usize) -> Vec<Result<Prediction>> {
        let ready: Vec<&PreparedPair> = inputs.iter().filter_map(|r| r.as_ref().ok()).collect();
        let mut rows = self.probabilities(&ready).map(Vec::into_iter);
        inputs
            .into_iter()
            .map(|input| {
                input.and_then(|_| match &mut rows {
                    Ok(rows) => Ok(rank(
                        &self.info.classes,
                        rows.next().expect("one row per readable pair"),
                        top_k,
                    )),
                    Err(e) => Err(anyhow::anyhow!("{e:#}")),
                })
            })
            .collect()
    }

    /// Class probabilities for normalised input pairs, one forward pass, one row per pair.
    pub fn probabilities(&self, pairs: &[&PreparedPair]) -> Result<Vec<Vec<f32>>> {
        if pairs.is_empty() {
            return Ok(Vec::new());
        }
        let size = self.info.network.model.image_size;
        let rgb: Vec<&[f32]> = pairs.iter().map(|p| p.rgb.as_slice()).collect();
        let normals: Vec<&[f32]> = pairs.iter().map(|p| p.normals.as_slice()).collect();
        let logits = self.network.forward(
            batch(&rgb, size, &self.device),
            batch(&normals, size, &self.device),
        );
        let values = softmax(logits, 1)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("cannot read probabilities: {e:?}"))?;
        Ok(values
            .chunks(self.info.classes.len())
            .map(<[f32]>::to_vec)
            .collect())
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
