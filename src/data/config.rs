//! `[data]`: where the dataset is and how it becomes training-ready image pairs, with its
//! subsections `[data.augment]` and `[data.ocid]`.

use std::path::PathBuf;

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use super::augment::Augment;
use super::depth::{DepthEncoding, Intrinsics};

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

/// `[data.ocid]`: where the OCID crops keep what, relative to `root` (defaults: the authors'
/// distribution).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OcidLayout {
    pub train_list: PathBuf,
    pub test_list: PathBuf,
    pub train_root: PathBuf,
    pub test_root: PathBuf,
    pub rgb_dir: String,
    pub normals_dir: String,
}

impl Default for OcidLayout {
    fn default() -> Self {
        Self {
            train_list: "split_files_and_labels/arid20_clean_sync_instances.txt".into(),
            test_list: "split_files_and_labels/arid10_clean_sync_instances.txt".into(),
            train_root: "ARID20_crops".into(),
            test_root: "ARID10_crops".into(),
            rgb_dir: "squared_rgb".into(),
            normals_dir: "surfnorm++".into(),
        }
    }
}

/// What the depth column of a generic list holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ListDepth {
    /// 16-bit millimetres, encoded by `depth_encoding`.
    #[default]
    Raw,
    /// An already encoded 3-channel image.
    Encoded,
}

/// What the fourth column of a generic list holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ListGroup {
    /// `train` or `test`: one fixed split.
    #[default]
    Split,
    /// An instance id; trials come from the `splits` file (testinstance_ids format).
    Instance,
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
    /// Training-time augmentation (`[data.augment]`); none when the section is absent.
    pub augment: Option<Augment>,
    /// `format = "ocid"`: the layout under `root` (`[data.ocid]`).
    pub ocid: OcidLayout,
    /// `format = "list"`: the list file.
    pub list: Option<PathBuf>,
    /// `format = "list"`: raw 16-bit depth or already encoded images.
    pub list_depth: ListDepth,
    /// `format = "list"`: whether the fourth column is a split name or an instance id.
    pub list_group: ListGroup,
    /// The classes the dataset is published with, for `check` to compare (JHUIT-50's 50 in
    /// `configs/jhuit50.toml`; OCID's 49 and Washington's counts `check` knows by the format).
    pub expected_classes: Option<usize>,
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
            augment: None,
            ocid: OcidLayout::default(),
            list: None,
            list_depth: ListDepth::Raw,
            list_group: ListGroup::Split,
            expected_classes: None,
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

impl DataConfig {
    /// Checks the values that serde cannot.
    pub fn validate(&self) -> Result<()> {
        if self.every_nth == 0 {
            bail!("data.every_nth must be at least 1");
        }
        Ok(())
    }
}
