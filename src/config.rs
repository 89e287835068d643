//! The TOML configuration: what a run uses, read strictly so that a typo is an error and not a
//! silently ignored setting.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// Which burn backend runs the tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// burn's fast pure-Rust CPU backend.
    #[default]
    Flex,
    /// The ndarray CPU backend (slower; kept because users ask for it by name).
    Ndarray,
    /// GPUs through wgpu (Vulkan, Metal, DirectX), or a software Vulkan driver.
    Wgpu,
}

/// How the per-level vectors of the two streams are fused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    /// The paper's recurrent fusion: the 9-step sequence through a GRU.
    #[default]
    Gru,
    /// "RCFusion - fc": the concatenated vectors through one fully connected layer.
    Fc,
}

/// Which levels of the streams feed the fusion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Levels {
    /// All nine levels (conv1 and the eight residual blocks).
    #[default]
    All,
    /// "RCFusion - res5": only the last residual block.
    Last,
}

/// Which inputs the network sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Modality {
    /// RCFusion over both streams.
    #[default]
    Rgbd,
    /// One ResNet-18 on the RGB image.
    Rgb,
    /// One ResNet-18 on the surface-normal image.
    Depth,
}

impl Modality {
    pub fn name(self) -> &'static str {
        match self {
            Modality::Rgbd => "rgbd",
            Modality::Rgb => "rgb",
            Modality::Depth => "depth",
        }
    }
}

/// `[model]`: the network's shape. Defaults follow the paper (Section IV.C).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// D: the length of each projected level vector.
    pub projection_dim: usize,
    /// M: the number of GRU units (or of the fc fusion layer).
    pub memory: usize,
    pub fusion: Fusion,
    pub levels: Levels,
    pub modality: Modality,
    /// Dropout probability on the fused state before the classifier (training only).
    pub dropout: f64,
    /// S: input images are S×S; a multiple of 32, at least 32.
    pub image_size: usize,
    /// torchvision ResNet-18 state dict for the RGB stream (optional).
    pub rgb_weights: Option<PathBuf>,
    /// torchvision ResNet-18 state dict for the depth stream (optional).
    pub depth_weights: Option<PathBuf>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            projection_dim: 512,
            memory: 50,
            fusion: Fusion::Gru,
            levels: Levels::All,
            modality: Modality::Rgbd,
            dropout: 0.4,
            image_size: 224,
            rgb_weights: None,
            depth_weights: None,
        }
    }
}

impl ModelConfig {
    /// Checks the values that serde cannot: sizes and probabilities.
    pub fn validate(&self) -> Result<()> {
        let s = self.image_size;
        if s < 32 || s % 32 != 0 {
            bail!("model.image_size must be a multiple of 32 and at least 32, got {s}");
        }
        if self.projection_dim == 0 {
            bail!("model.projection_dim must be at least 1");
        }
        if self.memory == 0 {
            bail!("model.memory must be at least 1");
        }
        if !(0.0..1.0).contains(&self.dropout) {
            bail!("model.dropout must be in [0, 1), got {}", self.dropout);
        }
        Ok(())
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub backend: BackendKind,
    pub seed: u64,
    pub model: ModelConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            backend: BackendKind::Flex,
            seed: 42,
            model: ModelConfig::default(),
        }
    }
}

impl Config {
    /// Parses TOML text; `origin` names the source in error messages. Relative weight paths are
    /// resolved against `base_dir` (the config file's folder).
    pub fn parse(text: &str, origin: &str, base_dir: &Path) -> Result<Self> {
        let mut config: Config =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        config
            .model
            .validate()
            .with_context(|| origin.to_string())?;
        for path in [
            &mut config.model.rgb_weights,
            &mut config.model.depth_weights,
        ]
        .into_iter()
        .flatten()
        {
            if path.is_relative() {
                *path = base_dir.join(&*path);
            }
        }
        Ok(config)
    }

    /// Reads a configuration file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::parse(&text, &path.display().to_string(), base)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_the_paper() {
        let c = Config::parse("", "inline", Path::new(".")).unwrap();
        assert_eq!(c.model.projection_dim, 512);
        assert_eq!(c.model.memory, 50);
        assert_eq!(c.model.image_size, 224);
        assert_eq!(c.backend, BackendKind::Flex);
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let err = Config::parse(
            "backend = \"flex\"\n[model]\nmemroy = 50\n",
            "x.toml",
            Path::new("."),
        )
        .unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("memroy"), "{msg}");
        assert!(msg.contains("line 3"), "{msg}");
        assert!(msg.contains("x.toml"), "{msg}");
    }

    #[test]
    fn wrong_type_is_named_with_its_line() {
        let err =
            Config::parse("[model]\n\nmemory = \"many\"\n", "x.toml", Path::new(".")).unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("memory"), "{msg}");
        assert!(msg.contains("line 3"), "{msg}");
    }

    #[test]
    fn image_size_must_be_a_multiple_of_32() {
        for bad in [0, 16, 100, 230] {
            let text = format!("[model]\nimage_size = {bad}\n");
            let err = Config::parse(&text, "x.toml", Path::new(".")).unwrap_err();
            assert!(format!("{err:#}").contains("multiple of 32"), "{bad}");
        }
        Config::parse("[model]\nimage_size = 64\n", "x", Path::new(".")).unwrap();
    }

    #[test]
    fn unknown_backend_is_an_error() {
        let err = Config::parse("backend = \"cuda\"\n", "x.toml", Path::new(".")).unwrap_err();
        assert!(format!("{err:#}").contains("backend"));
    }
}
