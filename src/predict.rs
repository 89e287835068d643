//! Class probabilities for image pairs, from a native checkpoint or an imported PyTorch state
//! dict.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use burn::tensor::activation::softmax;
use rayon::prelude::*;
use serde::Serialize;

use crate::config::{Config, DataConfig, Modality, ModelConfig};
use crate::data::dataset::{DepthSource, Location, RawSample, read_classes};
use crate::data::image::{batch, normalised_chw, read_rgb};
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
            let (network, info) = checkpoint::load(weights, &device)?;
            // The checkpoint carries its class names; a list given anyway must agree with it.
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
            (network, info)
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

    /// The pair as normalised CHW vectors at the model's input size; an image the network
    /// does not read may be absent and is left as zeros.
    fn inputs(&self, pair: &Pair) -> Result<(Vec<f32>, Vec<f32>)> {
        let size = self.info.network.model.image_size;
        let modality = self.modality();
        let zeros = || vec![0.0f32; 3 * size * size];
        if let Some(DepthInput::Raw { depth, loc }) = &pair.depth {
            // Encoded exactly as `preprocess` does, with the checkpoint's settings.
            let rgb = pair
                .rgb
                .as_deref()
                .context("raw depth needs its RGB crop (both crops are squared together)")?;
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
                    depth: depth.clone(),
                    mask: None,
                    loc: loc.clone(),
                },
            };
            let (rgb_img, normals_img) = encode_pair(&raw, &settings)?;
            return Ok((
                normalised_chw(&rgb_img, size),
                normalised_chw(&normals_img, size),
            ));
        }
        let rgb = match &pair.rgb {
            Some(p) => normalised_chw(&read_rgb(p)?, size),
            None if modality != Modality::Depth => {
                bail!("a {} model needs an RGB image", modality.name())
            }
            None => zeros(),
        };
        let normals = match &pair.depth {
            Some(DepthInput::Encoded(p)) => normalised_chw(&read_rgb(p)?, size),
            _ if modality != Modality::Rgb => {
                bail!("a {} model needs a depth image", modality.name())
            }
            _ => zeros(),
        };
        Ok((rgb, normals))
    }

    /// Predicts one pair. A single-modality network needs only its own image.
    pub fn predict(&self, pair: &Pair, top_k: usize) -> Result<Prediction> {
        self.predict_many(std::slice::from_ref(pair), top_k, 1)
            .pop()
            .expect("one answer per pair")
    }

    /// Predicts many pairs, `batch` at a time (images decoded in parallel); a pair that cannot
    /// be read gets its error and the others still get answers.
    pub fn predict_many(
        &self,
        pairs: &[Pair],
        top_k: usize,
        batch: usize,
    ) -> Vec<Result<Prediction>> {
        let mut answers = Vec::with_capacity(pairs.len());
        for chunk in pairs.chunks(batch.max(1)) {
            let inputs: Vec<Result<(Vec<f32>, Vec<f32>)>> =
                chunk.par_iter().map(|pair| self.inputs(pair)).collect();
            let ready: Vec<&(Vec<f32>, Vec<f32>)> =
                inputs.iter().filter_map(|r| r.as_ref().ok()).collect();
            let mut rows = self.probabilities(&ready).map(Vec::into_iter);
            for input in inputs {
                answers.push(input.and_then(|_| match &mut rows {
                    Ok(rows) => Ok(rank(
                        &self.info.classes,
                        rows.next().expect("one row per readable pair"),
                        top_k,
                    )),
                    Err(e) => Err(anyhow::anyhow!("{e:#}")),
                }));
            }
        }
        answers
    }

    /// Class probabilities for normalised input pairs, one forward pass, one row per pair.
    fn probabilities(&self, pairs: &[&(Vec<f32>, Vec<f32>)]) -> Result<Vec<Vec<f32>>> {
        if pairs.is_empty() {
            return Ok(Vec::new());
        }
        let size = self.info.network.model.image_size;
        let rgb: Vec<&[f32]> = pairs.iter().map(|(r, _)| r.as_slice()).collect();
        let normals: Vec<&[f32]> = pairs.iter().map(|(_, n)| n.as_slice()).collect();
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

/// One image pair to classify.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    pub rgb: Option<PathBuf>,
    pub depth: Option<DepthInput>,
}

impl Pair {
    /// The files of the pair, for messages and output.
    pub fn describe(&self) -> (Option<&Path>, Option<&Path>) {
        let depth = self.depth.as_ref().map(|d| match d {
            DepthInput::Encoded(p) => p.as_path(),
            DepthInput::Raw { depth, .. } => depth.as_path(),
        });
        (self.rgb.as_deref(), depth)
    }
}

/// The depth side of a pair.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthInput {
    /// An already encoded image (surface normals, or jet).
    Encoded(PathBuf),
    /// A raw 16-bit millimetre depth crop, and where the crop sits in the frame.
    Raw {
        depth: PathBuf,
        loc: Option<Location>,
    },
}

impl DepthInput {
    /// A raw depth crop located by `--loc x,y`, or by the `_loc.txt` beside a
    /// `_depthcrop.png` when there is one.
    pub fn raw(depth: &Path, loc: Option<&str>) -> Result<Self> {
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
        Ok(DepthInput::Raw {
            depth: depth.to_path_buf(),
            loc,
        })
    }

    /// A depth file whose kind is read from the file itself: single-channel 16-bit is raw
    /// depth (located as [`DepthInput::raw`] does), anything else an encoded image. A file
    /// whose header cannot be read is taken as encoded: reading it then names the problem.
    pub fn detect(path: &Path, loc: Option<&str>) -> Result<Self> {
        let color = image::ImageReader::open(path)
            .ok()
            .and_then(|r| r.with_guessed_format().ok())
            .and_then(|r| r.into_decoder().ok())
            .map(|d| image::ImageDecoder::color_type(&d));
        if color == Some(image::ColorType::L16) {
            Self::raw(path, loc)
        } else if loc.is_some() {
            bail!(
                "{} is an encoded depth image: a crop location applies only to raw 16-bit depth",
                path.display()
            )
        } else {
            Ok(DepthInput::Encoded(path.to_path_buf()))
        }
    }
}

/// The pairs in a folder (searched recursively, in path order): Washington RGB-D crops
/// (`X_crop.png` with `X_depthcrop.png` and its `X_loc.txt`), and `X_rgb.png` with
/// `X_normals.png` or `X_depth.png`. An RGB image with no depth partner is a pair without
/// depth (enough for an RGB model; an error for the others).
pub fn pairs_in_dir(dir: &Path) -> Result<Vec<Pair>> {
    if !dir.is_dir() {
        bail!("{} is not a folder", dir.display());
    }
    let mut files = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        for entry in
            std::fs::read_dir(&d).with_context(|| format!("cannot list {}", d.display()))?
        {
            let path = entry?.path();
            if path.is_dir() {
                pending.push(path);
            } else {
                files.push(path);
            }
        }
    }
    files.sort();
    let mut pairs = Vec::new();
    for rgb in files {
        let Some(name) = rgb.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let partners = if let Some(stem) = name.strip_suffix("_crop.png") {
            vec![format!("{stem}_depthcrop.png")]
        } else if let Some(stem) = name.strip_suffix("_rgb.png") {
            vec![format!("{stem}_normals.png"), format!("{stem}_depth.png")]
        } else {
            continue;
        };
        let depth = partners
            .iter()
            .map(|p| rgb.with_file_name(p))
            .find(|p| p.is_file())
            .map(|p| DepthInput::detect(&p, None))
            .transpose()?;
        pairs.push(Pair {
            rgb: Some(rgb),
            depth,
        });
    }
    if pairs.is_empty() {
        bail!(
            "{} holds no image pairs (expected X_crop.png + X_depthcrop.png, or X_rgb.png + X_normals.png / X_depth.png)",
            dir.display()
        );
    }
    Ok(pairs)
}

/// The pairs of a list file: one pair per line, `rgb,depth` (comma or tab separated; a third
/// field `x y` or `x;y` gives a raw crop's corner), paths relative to the list's folder; blank
/// lines, `#` comments and a header line starting with `rgb` are skipped. An empty depth field
/// is a pair without depth.
pub fn pairs_in_list(list: &Path) -> Result<Vec<Pair>> {
    let text =
        std::fs::read_to_string(list).with_context(|| format!("cannot read {}", list.display()))?;
    let base = list.parent().unwrap_or(Path::new("."));
    let mut pairs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || (n == 0 && line.starts_with("rgb")) {
            continue;
        }
        let at = || format!("{} line {}", list.display(), n + 1);
        let fields: Vec<&str> = line
            .split(if line.contains('\t') { '\t' } else { ',' })
            .map(str::trim)
            .collect();
        if fields.is_empty() || fields.len() > 3 || fields[0].is_empty() {
            bail!("{}: expected rgb,depth[,x y], got {line:?}", at());
        }
        let loc = fields.get(2).filter(|f| !f.is_empty()).map(|f| {
            f.split([' ', ';', ','])
                .filter(|s| !s.is_empty())
                .collect::<Vec<_>>()
                .join(",")
        });
        let depth = match fields.get(1).filter(|f| !f.is_empty()) {
            Some(d) => Some(DepthInput::detect(&base.join(d), loc.as_deref()).with_context(at)?),
            None => None,
        };
        pairs.push(Pair {
            rgb: Some(base.join(fields[0])),
            depth,
        });
    }
    if pairs.is_empty() {
        bail!("{} lists no image pairs", list.display());
    }
    Ok(pairs)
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
