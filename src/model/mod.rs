//! The network: ResNet-18 streams, projection blocks, fusion, checkpoints and PyTorch weight
//! import. Owns `[model]`.
//!
//! [`resnet`], [`projection`], [`gru`] and [`fusion`] read as the architecture; they are
//! written in the layer-level operations of [`layers`].

pub mod checkpoint;
pub mod config;
pub mod fusion;
pub mod gru;
pub mod import;
pub mod layers;
pub mod projection;
pub mod resnet;

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::backend;

pub use config::{Fusion, GateActivation, Levels, Modality, ModelConfig, RecurrentInit};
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

    /// The `[model]` settings with their inputs set to `modality`: the network of one stage.
    pub fn for_modality(model: &ModelConfig, modality: Modality, num_classes: usize) -> Self {
        Self::new(
            ModelConfig {
                modality,
                ..model.clone()
            },
            num_classes,
        )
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

impl NetworkConfig {
    /// The config without the paths of the weights it was started from: what a checkpoint
    /// records, and what two networks must share to be the same network.
    pub fn architecture(&self) -> NetworkConfig {
        let mut config = self.clone();
        config.model.rgb_weights = None;
        config.model.depth_weights = None;
        config.model.from_scratch = false;
        config
    }

    /// What differs between two configs in what the network is (`name: this → other`);
    /// fusion settings count only for the fusion network, weight paths never.
    pub fn differences(&self, other: &NetworkConfig) -> Vec<String> {
        let fields = |c: &NetworkConfig| {
            let mut v = serde_json::to_value(&c.model).unwrap_or_default();
            if let Some(map) = v.as_object_mut() {
                for key in ["rgb_weights", "depth_weights", "from_scratch"] {
                    map.remove(key);
                }
                if c.model.modality != Modality::Rgbd {
                    for key in [
                        "projection_dim",
                        "memory",
                        "fusion",
                        "levels",
                        "gru_dropout",
                        "gru_recurrent_dropout",
                        "gru_recurrent_activation",
                        "gru_recurrent_init",
                    ] {
                        map.remove(key);
                    }
                }
                map.insert("num_classes".into(), c.num_classes.into());
            }
            v
        };
        crate::diff::values(&fields(self), &fields(other), &[])
    }

    /// Multiply-adds ×2 of one forward pass for one pair (convolutions, projections, fusion and
    /// classifier; BN, pooling and activations are negligible and left out).
    pub fn forward_flops(&self) -> f64 {
        let m = &self.model;
        let s = m.image_size as f64;
        let conv = |c_in: f64, c_out: f64, k: f64, out: f64| 2.0 * c_in * c_out * k * k * out * out;
        let mut stream = conv(3.0, 64.0, 7.0, s / 2.0);
        for (stage, (c_in, c_out)) in [(64.0, 64.0), (64.0, 128.0), (128.0, 256.0), (256.0, 512.0)]
            .into_iter()
            .enumerate()
        {
            let out = s / resnet::LEVEL_STRIDES[1 + 2 * stage] as f64;
            stream += conv(c_in, c_out, 3.0, out) + 3.0 * conv(c_out, c_out, 3.0, out);
            if c_in != c_out {
                stream += conv(c_in, c_out, 1.0, out);
            }
        }
        let d = m.projection_dim as f64;
        let (mem, k) = (m.memory as f64, self.num_classes as f64);
        let levels = m.levels.used();
        let projections: f64 = levels
            .clone()
            .map(|l| {
                let h = m.image_size / resnet::LEVEL_STRIDES[l];
                let kernel = projection::spatial_kernel(h);
                let out = ((h - kernel) / kernel + 1) as f64;
                conv(resnet::LEVEL_CHANNELS[l] as f64, d, kernel as f64, out) + conv(d, d, 1.0, out)
            })
            .sum();
        let steps = levels.len() as f64;
        let fusion = match m.fusion {
            Fusion::Gru => steps * 2.0 * (2.0 * d * 3.0 * mem + mem * 3.0 * mem),
            Fusion::Fc => 2.0 * steps * 2.0 * d * mem,
        };
        match m.modality {
            Modality::Rgbd => 2.0 * (stream + projections) + fusion + 2.0 * mem * k,
            _ => stream + 2.0 * resnet::FEATURE_DIM as f64 * k,
        }
    }

    /// Multiply-adds ×2 of one training step for one pair: the backward pass costs about
    /// twice the forward, and frozen backbones take none.
    pub fn training_flops(&self, frozen_backbones: bool) -> f64 {
        let total = self.forward_flops();
        if !frozen_backbones {
            return 3.0 * total;
        }
        let stream = NetworkConfig::for_modality(&self.model, Modality::Rgb, self.num_classes);
        let backbones = 2.0 * stream.forward_flops();
        backbones + 3.0 * (total - backbones)
    }

    /// How many parameters the network has (0 where it cannot be built).
    pub fn num_params(&self) -> usize {
        use burn::module::Module;
        match self.init(&backend::device(backend::BackendKind::Flex)) {
            Ok(Network::Fusion(net)) => net.num_params(),
            Ok(Network::Single { net, .. }) => net.num_params(),
            Err(_) => 0,
        }
    }
}

/// `batch` random RGB and normal images, `[batch, 3, size, size]`, standard-normal: inputs to
/// time a network on.
pub fn random_inputs(batch: usize, size: usize, device: &Device) -> [Tensor<4>; 2] {
    [(); 2].map(|_| {
        Tensor::<4>::random(
            [batch, 3, size, size],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            device,
        )
    })
}

/// A built network of any configured variant.
// A process holds one or two networks, moved rarely: boxing the large variant buys nothing.
#[allow(clippy::large_enum_variant)]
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
    /// Draws every parameter not yet drawn, now, from the device's generator as it stands.
    /// burn initialises a parameter at its first use; a network seeded for its initialisation
    /// must draw before anything else draws from the same generator.
    pub fn initialise_now(&self) {
        struct Draw;
        impl burn::module::ModuleVisitor for Draw {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                // `val` draws a lazily initialised parameter.
                let _ = param.val();
            }
        }
        use burn::module::Module;
        match self {
            Network::Fusion(net) => net.visit(&mut Draw),
            Network::Single { net, .. } => net.visit(&mut Draw),
        }
    }

    /// Class scores `[B, K]`. `rgb` and `normals` are normalised `[B, 3, S, S]` batches; a
    /// single-modality network reads only its own.
    pub fn forward(&self, rgb: Tensor<4>, normals: Tensor<4>) -> Tensor<2> {
        self.outputs(rgb, normals).1
    }

    /// The representation the classifier reads (the fusion network's last GRU state, or a
    /// stream's pooled features) and the class scores.
    pub fn outputs(&self, rgb: Tensor<4>, normals: Tensor<4>) -> (Tensor<2>, Tensor<2>) {
        backend::on_worker_thread(|| match self {
            Network::Fusion(net) => {
                let trace = net.trace(rgb, normals);
                (trace.features, trace.logits)
            }
            Network::Single { net, modality } => match modality {
                Modality::Depth => net.outputs(normals),
                _ => net.outputs(rgb),
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The classifier's weights of a network initialised from `seed`, with another draw from
    /// the generator after the seed and before the weights are read.
    fn classifier_after(seed: u64, initialise: bool) -> Vec<f32> {
        let device = backend::device(backend::BackendKind::Flex);
        let config = ModelConfig {
            image_size: 32,
            projection_dim: 8,
            memory: 4,
            ..ModelConfig::default()
        };
        device.seed(seed);
        let network = NetworkConfig::for_modality(&config, Modality::Rgb, 3)
            .init(&device)
            .unwrap();
        if initialise {
            network.initialise_now();
        }
        // Whatever draws next (a dropout mask, another start's network).
        device.seed(1000);
        let _ = Tensor::<1>::random([16], burn::tensor::Distribution::Default, &device);
        let Network::Single { net, .. } = network else {
            unreachable!("an rgb config builds a single stream")
        };
        net.classifier
            .weight
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    }

    #[test]
    fn a_network_initialised_now_draws_from_its_own_seed_not_from_what_comes_after() {
        let device = backend::device(backend::BackendKind::Flex);
        let _draws = backend::seed_for_test(&device, 0);
        assert_eq!(classifier_after(1, true), classifier_after(1, true));
        assert_ne!(classifier_after(1, true), classifier_after(2, true));
        // Left to burn's lazy initialisation, the weights come from whatever seeded the
        // generator last: two starts would be the same start.
        assert_eq!(classifier_after(1, false), classifier_after(2, false));
        assert_ne!(classifier_after(1, false), classifier_after(1, true));
    }

    #[test]
    fn flop_count_matches_the_known_figures() {
        // ResNet-18 at 224²: 1.82 GMAC; RCFusion (D = 512, M = 50): about 10.9 GFLOP per pair.
        let rgb = NetworkConfig::for_modality(&ModelConfig::default(), Modality::Rgb, 1000);
        assert!(
            (rgb.forward_flops() / 2e9 - 1.82).abs() < 0.02,
            "{}",
            rgb.forward_flops()
        );
        let fusion = NetworkConfig::new(ModelConfig::default(), 51).forward_flops();
        assert!((10.5e9..11.2e9).contains(&fusion), "{fusion}");
    }
}
