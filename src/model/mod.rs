//! The network: ResNet-18 streams, projection blocks, fusion, and weight import/export.

pub mod checkpoint;
pub mod fusion;
pub mod gru;
pub mod import;
pub mod projection;
pub mod resnet;

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{Modality, ModelConfig};
pub use fusion::{FusionTrace, RcFusion, SingleStream};

/// What it takes to build a network: the `[model]` settings and the number of classes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkConfig {
    pub model: ModelConfig,
    pub num_classes: usize,
}

impl NetworkConfig {
    pub fn new(model: ModelConfig, num_classes: usize) -> Self {
        Self { model, num_classes }
    }

    /// Builds the network with fresh weights (Xavier for the non-pretrained parts).
    pub fn init(&self, device: &Device) -> Result<Network> {
        self.model.validate()?;
        if self.num_classes == 0 {
            bail!("a network needs at least one class");
        }
        let (m, k) = (&self.model, self.num_classes);
        Ok(match m.modality {
            Modality::Rgbd => Network::Fusion(RcFusion::new(m, k, device)),
            modality => Network::Single {
                net: SingleStream::new(m, k, device),
                modality,
            },
        })
    }

    /// Builds the network and starts each stream from its configured torchvision state dict
    /// (`rgb_weights`, `depth_weights`), where one is set.
    pub fn init_with_backbones(&self, device: &Device) -> Result<Network> {
        let mut network = self.init(device)?;
        let m = &self.model;
        let load = |stream: &mut resnet::ResNet18, path: &Option<std::path::PathBuf>, which| {
            if let Some(path) = path {
                import::load_backbone(stream, path)
                    .with_context(|| format!("cannot start the {which} stream from its weights"))?;
            }
            anyhow::Ok(())
        };
        match &mut network {
            Network::Fusion(net) => {
                load(&mut net.rgb, &m.rgb_weights, "RGB")?;
                load(&mut net.depth, &m.depth_weights, "depth")?;
            }
            Network::Single { net, modality } => {
                let (path, which) = match modality {
                    Modality::Depth => (&m.depth_weights, "depth"),
                    _ => (&m.rgb_weights, "RGB"),
                };
                load(&mut net.backbone, path, which)?;
            }
        }
        Ok(network)
    }
}

/// A built network of any configured variant.
#[derive(Debug)]
pub enum Network {
    Fusion(RcFusion),
    /// An RGB-only or depth-only model.
    Single {
        net: SingleStream,
        modality: Modality,
    },
}

impl Network {
    /// Class scores `[B, K]`. `rgb` and `normals` are normalised `[B, 3, S, S]` batches; a
    /// single-modality network reads only its own.
    pub fn forward(&self, rgb: Tensor<4>, normals: Tensor<4>) -> Tensor<2> {
        match self {
            Network::Fusion(net) => net.forward(rgb, normals),
            Network::Single { net, modality } => match modality {
                Modality::Depth => net.forward(normals),
                _ => net.forward(rgb),
            },
        }
    }
}
