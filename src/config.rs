//! The TOML configuration file: the top-level keys (`backend`, `devices`, `seed`) and the
//! sections each module owns — `[model]` (`model::ModelConfig`), `[data]`
//! (`data::DataConfig`), `[train]` (`train::TrainConfig`) — read strictly, so that a typo is
//! an error and not a silently ignored setting.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::backend::{self, BackendKind, DeviceSpec};
use crate::data::DataConfig;
use crate::eval;
use crate::model::ModelConfig;
use crate::train::{self, TrainConfig};

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub backend: BackendKind,
    /// Training devices, data-parallel: each takes an even share of every batch, and the
    /// gradients are summed on the first, which keeps the model and the optimizer and runs
    /// validation. Empty: the `backend`'s default device alone.
    pub devices: Vec<DeviceSpec>,
    pub seed: u64,
    pub model: ModelConfig,
    pub data: DataConfig,
    pub train: TrainConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            backend: BackendKind::Flex,
            devices: Vec::new(),
            seed: 42,
            model: ModelConfig::default(),
            data: DataConfig::default(),
            train: TrainConfig::default(),
        }
    }
}

impl Config {
    /// Parses TOML text; `origin` names the source in error messages. Relative weight paths are
    /// resolved against `base_dir` (the config file's folder).
    pub fn parse(text: &str, origin: &str, base_dir: &Path) -> Result<Self> {
        let mut config: Config =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        config.validate().with_context(|| origin.to_string())?;
        let (model, data) = (&mut config.model, &mut config.data);
        let optional = [
            &mut model.rgb_weights,
            &mut model.depth_weights,
            &mut data.splits,
            &mut data.list,
        ];
        let required = [
            &mut data.root,
            &mut data.processed,
            &mut config.train.output,
        ];
        for path in optional.into_iter().flatten().chain(required) {
            if path.is_relative() {
                *path = base_dir.join(&*path);
            }
        }
        Ok(config)
    }

    /// Checks every section's values, and the devices against the backend.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        self.data.validate()?;
        self.train.validate()?;
        backend::check_devices(self.backend, &self.devices)
    }

    /// The training devices: `devices`, or the backend's default device.
    pub fn training_devices(&self) -> Vec<DeviceSpec> {
        backend::training_specs(self.backend, &self.devices)
    }

    /// What `eval` reads of this configuration.
    pub fn evaluation(&self) -> eval::Setup<'_> {
        eval::Setup {
            processed: &self.data.processed,
            output: &self.train.output,
            backend: self.backend,
            seed: self.seed,
            batch_size: self.train.batch_size,
        }
    }

    /// What `train` reads of this configuration.
    pub fn training(&self) -> train::Setup<'_> {
        // `train` records the text itself, and says why where it cannot be written.
        let text = self.to_toml().ok();
        train::Setup {
            model: &self.model,
            data: &self.data,
            train: &self.train,
            devices: self.training_devices(),
            seed: self.seed,
            config_digest: text.as_deref().map_or_else(|| "unknown".into(), digest),
            config_text: text.unwrap_or_default(),
        }
    }

    /// Reads a configuration file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::parse(&text, &path.display().to_string(), base)
    }

    /// The configuration as TOML text, every key written out (as `run.json` records it).
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).context("cannot write the configuration as TOML")
    }

    /// The keys whose values differ between `self` and `recorded`, as `key: recorded → now`,
    /// among those that change what training computes. Where files are (the dataset, the run
    /// folder, the weights' paths) and which stages a command trains or how often it saves
    /// step checkpoints do not change a stage's result, and are left out.
    pub fn result_differences(&self, recorded: &Config) -> Vec<String> {
        const NOT_RESULTS: [&str; 11] = [
            "data.expected_classes",
            "data.root",
            "data.processed",
            "data.splits",
            "data.list",
            "model.rgb_weights",
            "model.depth_weights",
            "train.output",
            "train.stages",
            "train.checkpoint_every_steps",
            "train.tensorboard",
        ];
        crate::diff::records(recorded, self, &NOT_RESULTS)
    }
}

/// The start of the SHA-256 of a configuration's TOML text (16 hexadecimal digits), as the
/// checkpoints and `run.json` name it.
pub fn digest(toml_text: &str) -> String {
    use sha2::{Digest, Sha256};
    format!("{:x}", Sha256::digest(toml_text.as_bytes()))[..16].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Adapter;

    #[test]
    fn a_recorded_config_reads_back_and_only_result_keys_differ() {
        let c = Config::parse(
            "seed = 3\n[data]\nroot = \"raw\"\nsquare = \"stretch\"\n[data.augment]\nflip_horizontal = true\n[train]\nepochs = 4\n",
            "inline",
            Path::new("/base"),
        )
        .unwrap();
        let recorded: Config = toml::from_str(&c.to_toml().unwrap()).unwrap();
        assert_eq!(recorded, c);
        assert!(c.result_differences(&recorded).is_empty());
        let mut changed = recorded.clone();
        changed.train.epochs = 5;
        changed.train.output = "elsewhere".into();
        changed.train.checkpoint_every_steps = Some(7);
        changed.data.augment = None;
        assert_eq!(
            changed.result_differences(&recorded),
            vec![
                "data.augment.flip_horizontal: true → (unset)".to_string(),
                "data.augment.flip_vertical: false → (unset)".to_string(),
                "data.augment.rotate90: false → (unset)".to_string(),
                "data.augment.scale: [1.0,1.0] → (unset)".to_string(),
                "train.epochs: 4 → 5".to_string(),
            ]
        );
        assert_ne!(
            digest(&c.to_toml().unwrap()),
            digest(&changed.to_toml().unwrap())
        );
    }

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
    fn devices_are_read_checked_and_default_to_the_backend() {
        let c = Config::parse("", "x", Path::new(".")).unwrap();
        assert_eq!(
            c.training_devices(),
            vec![DeviceSpec::of(BackendKind::Flex)]
        );
        let text = "backend = \"wgpu\"\ndevices = [\"wgpu:0\", \"wgpu:integrated:1\", \"wgpu:cpu\", \"flex\"]\n";
        let c = Config::parse(text, "x", Path::new(".")).unwrap();
        let names: Vec<String> = c.training_devices().iter().map(|d| d.to_string()).collect();
        assert_eq!(names, ["wgpu:0", "wgpu:integrated:1", "wgpu:cpu", "flex"]);
        assert_eq!(c.devices[0].adapter, Adapter::Discrete(0));
        for (text, expected) in [
            ("devices = [\"flex\", \"flex\"]", "listed twice"),
            (
                "devices = [\"ndarray\", \"flex\"]",
                "must be of backend flex",
            ),
            ("devices = [\"flex\", \"tpu\"]", "unknown device `tpu`"),
            (
                "devices = [\"flex\", \"wgpu:x\"]",
                "`x` is not an adapter index",
            ),
        ] {
            let err = Config::parse(text, "x.toml", Path::new(".")).unwrap_err();
            let msg = format!("{err:#}");
            assert!(
                msg.contains(expected) && msg.contains("x.toml"),
                "{text}: {msg}"
            );
        }
    }

    #[test]
    fn unknown_backend_is_an_error() {
        let err = Config::parse("backend = \"tpu\"\n", "x.toml", Path::new(".")).unwrap_err();
        let msg = format!("{err:#}");
        assert!(
            msg.contains("unknown backend `tpu`") && msg.contains("x.toml"),
            "{msg}"
        );
    }
}
