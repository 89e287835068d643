//! The TOML configuration: what a run uses, read strictly so that a typo is an error and not a
//! silently ignored setting.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use crate::data::depth::{DepthEncoding, Intrinsics};
use crate::data::lists::{ListDepth, ListGroup, OcidLayout};
use crate::data::loader::Augment;
use crate::train::TrainConfig;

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

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Flex => "flex",
            BackendKind::Ndarray => "ndarray",
            BackendKind::Wgpu => "wgpu",
        }
    }
}

/// Which wgpu adapter a device names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Adapter {
    /// The one wgpu picks (a high-power GPU where there is one).
    Default,
    /// The n-th discrete GPU.
    Discrete(usize),
    /// The n-th integrated GPU.
    Integrated(usize),
    /// A software (CPU) adapter.
    Cpu,
}

/// One entry of `devices`: `flex`, `ndarray`, `wgpu` (the default adapter), `wgpu:N` (the N-th
/// discrete GPU), `wgpu:integrated:N` or `wgpu:cpu`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct DeviceSpec {
    pub backend: BackendKind,
    /// Always `Default` for the CPU backends.
    pub adapter: Adapter,
}

impl DeviceSpec {
    /// The backend's default device.
    pub fn of(backend: BackendKind) -> Self {
        Self {
            backend,
            adapter: Adapter::Default,
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = String;

    fn try_from(text: String) -> std::result::Result<Self, String> {
        let index = |n: &str| {
            n.parse::<usize>()
                .map_err(|_| format!("device `{text}`: `{n}` is not an adapter index"))
        };
        let unknown = || {
            format!(
                "unknown device `{text}`: expected flex, ndarray, wgpu, wgpu:N, wgpu:integrated:N or wgpu:cpu"
            )
        };
        let parts: Vec<&str> = text.split(':').collect();
        let backend = [BackendKind::Flex, BackendKind::Ndarray, BackendKind::Wgpu]
            .into_iter()
            .find(|b| b.name() == parts[0])
            .ok_or_else(unknown)?;
        let adapter = match (backend, &parts[1..]) {
            (_, []) => Adapter::Default,
            (BackendKind::Wgpu, ["cpu"]) => Adapter::Cpu,
            (BackendKind::Wgpu, ["integrated", n]) => Adapter::Integrated(index(n)?),
            (BackendKind::Wgpu, [n]) => Adapter::Discrete(index(n)?),
            _ => return Err(unknown()),
        };
        Ok(Self { backend, adapter })
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = self.backend.name();
        match self.adapter {
            Adapter::Default => write!(f, "{name}"),
            Adapter::Discrete(n) => write!(f, "{name}:{n}"),
            Adapter::Integrated(n) => write!(f, "{name}:integrated:{n}"),
            Adapter::Cpu => write!(f, "{name}:cpu"),
        }
    }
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
        if s < 32 || !s.is_multiple_of(32) {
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

/// Which reader understands the dataset on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DataFormat {
    /// The Washington RGB-D Object Dataset layout (also what `rcfusion synth` writes).
    #[default]
    Wrgbd,
    /// The RCFusion authors' OCID crops (ARID20 for training, ARID10 for testing).
    Ocid,
    /// A CSV/TSV list: rgb path, depth path, label, split or instance.
    List,
}

/// How a crop that is not square becomes square.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Square {
    /// Keep the aspect ratio and pad, centred (black for RGB, the neutral normal for depth).
    #[default]
    Pad,
    /// Stretch to a square (the authors' code).
    Stretch,
}

/// `[data]`: where the dataset is and how it becomes training-ready image pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    pub format: DataFormat,
    /// The dataset as distributed.
    pub root: PathBuf,
    /// The trials file (`testinstance_ids.txt`); default: inside `root`.
    pub splits: Option<PathBuf>,
    /// Where `preprocess` writes the processed set.
    pub processed: PathBuf,
    /// Keep every n-th frame of each instance.
    pub every_nth: usize,
    pub depth_encoding: DepthEncoding,
    /// Intrinsics of the full frame (Kinect defaults).
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Paint depth outside the object mask with the neutral colour.
    pub use_mask: bool,
    pub square: Square,
    /// Training-time augmentation (`[data.augment]`).
    pub augment: Augment,
    /// `format = "ocid"`: the layout under `root` (`[data.ocid]`).
    pub ocid: OcidLayout,
    /// `format = "list"`: the list file.
    pub list: Option<PathBuf>,
    /// `format = "list"`: raw 16-bit depth or already encoded images.
    pub list_depth: ListDepth,
    /// `format = "list"`: whether the fourth column is a split name or an instance id.
    pub list_group: ListGroup,
}

impl Default for DataConfig {
    fn default() -> Self {
        let k = Intrinsics::default();
        Self {
            format: DataFormat::Wrgbd,
            root: PathBuf::from("data/wrgbd"),
            splits: None,
            processed: PathBuf::from("data/processed"),
            every_nth: 1,
            depth_encoding: DepthEncoding::SurfaceNormals,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            use_mask: false,
            square: Square::Pad,
            augment: Augment::default(),
            ocid: OcidLayout::default(),
            list: None,
            list_depth: ListDepth::Raw,
            list_group: ListGroup::Split,
        }
    }
}

impl DataConfig {
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// The trials file: `splits`, or `testinstance_ids.txt` in the root.
    pub fn splits_path(&self) -> PathBuf {
        self.splits
            .clone()
            .unwrap_or_else(|| self.root.join("testinstance_ids.txt"))
    }
}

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
        config
            .model
            .validate()
            .with_context(|| origin.to_string())?;
        config.check_devices().with_context(|| origin.to_string())?;
        if config.data.every_nth == 0 {
            bail!("{origin}: data.every_nth must be at least 1");
        }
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

    fn check_devices(&self) -> Result<()> {
        if let Some(first) = self.devices.first()
            && first.backend != self.backend
        {
            bail!(
                "devices: the first device ({first}) keeps the model, so it must be of backend {}",
                self.backend.name()
            );
        }
        for (i, d) in self.devices.iter().enumerate() {
            if self.devices[..i].contains(d) {
                bail!("devices: {d} is listed twice");
            }
        }
        Ok(())
    }

    /// The training devices: `devices`, or the backend's default device.
    pub fn training_devices(&self) -> Vec<DeviceSpec> {
        if self.devices.is_empty() {
            vec![DeviceSpec::of(self.backend)]
        } else {
            self.devices.clone()
        }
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
            ("devices = [\"flex\", \"cuda\"]", "unknown device `cuda`"),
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
        let err = Config::parse("backend = \"cuda\"\n", "x.toml", Path::new(".")).unwrap_err();
        assert!(format!("{err:#}").contains("backend"));
    }
}
