//! What every reader produces: raw samples, the trials that split them, and what was skipped.

use std::path::{Component, Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// Where a sample's depth image comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthSource {
    /// 16-bit millimetres, with the crop's mask and location where the dataset has them.
    Raw {
        depth: PathBuf,
        mask: Option<PathBuf>,
        loc: Option<Location>,
    },
    /// An already encoded 3-channel image (such as the OCID crops' surface normals).
    Encoded(PathBuf),
}

/// Where a crop sits in the full frame (for back-projection).
#[derive(Debug, Clone, PartialEq)]
pub enum Location {
    /// A `_loc.txt` file holding `x,y`, the crop's 1-based top-left corner.
    File(PathBuf),
    /// The crop's 1-based top-left corner itself.
    Corner(f64, f64),
}

/// One RGB-D pair as distributed.
#[derive(Debug, Clone, PartialEq)]
pub struct RawSample {
    /// Unique and usable as a file name.
    pub id: String,
    pub category: String,
    /// The group a trial holds out: an object instance, or `<split>/<category>` for datasets
    /// with a fixed train/test split.
    pub instance: String,
    pub video: Option<u32>,
    pub frame: Option<u32>,
    pub rgb: PathBuf,
    pub depth: DepthSource,
}

impl RawSample {
    /// Every input file, for staleness checks.
    pub fn inputs(&self) -> Vec<&Path> {
        let mut files = vec![self.rgb.as_path()];
        match &self.depth {
            DepthSource::Raw { depth, mask, loc } => {
                files.push(depth);
                files.extend(mask.iter().map(PathBuf::as_path));
                if let Some(Location::File(p)) = loc {
                    files.push(p);
                }
            }
            DepthSource::Encoded(p) => files.push(p),
        }
        files
    }
}

/// Something a reader or the encoder passed over, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skip {
    /// The sample id, or the path of the file or folder concerned.
    pub item: String,
    pub reason: String,
}

/// One train/test trial: the instances (groups) it holds out for testing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trial {
    pub trial: u32,
    pub test_instances: Vec<String>,
}

/// A dataset as read from disk.
#[derive(Debug, Default)]
pub struct Dataset {
    pub samples: Vec<RawSample>,
    pub skips: Vec<Skip>,
    pub trials: Vec<Trial>,
    /// Complete pairs found before `every_nth` kept every n-th of them.
    pub found: usize,
}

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

/// `rel` joined to `root`, refusing anything that would leave it (`..` escapes, absolute paths
/// elsewhere).
pub fn inside(root: &Path, rel: &str) -> Result<PathBuf> {
    let rel_path = Path::new(rel);
    let rel_path = if rel_path.is_absolute() {
        match rel_path.strip_prefix(root) {
            Ok(r) => r,
            Err(_) => bail!("path {rel} is outside the dataset root {}", root.display()),
        }
    } else {
        rel_path
    };
    let mut depth = 0usize;
    for c in rel_path.components() {
        match c {
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
            Component::ParentDir if depth > 0 => depth -= 1,
            _ => bail!("path {rel} escapes the dataset root {}", root.display()),
        }
    }
    Ok(root.join(rel_path))
}

/// A file-name-safe id from a relative path: separators become `__`, the extension goes.
pub fn id_from_path(prefix: &str, rel: &str) -> String {
    let stem = Path::new(rel).with_extension("");
    let flat: String = stem
        .to_string_lossy()
        .chars()
        .map(|c| match c {
            '/' | '\\' => "__".to_string(),
            c if c.is_ascii_alphanumeric() || "-_.+".contains(c) => c.to_string(),
            _ => "_".to_string(),
        })
        .collect();
    format!("{prefix}{flat}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_must_stay_inside_the_root() {
        let root = Path::new("/data/set");
        assert_eq!(inside(root, "a/b.png").unwrap(), root.join("a/b.png"));
        assert_eq!(inside(root, "a/../b.png").unwrap(), root.join("a/../b.png"));
        assert_eq!(inside(root, "/data/set/a.png").unwrap(), root.join("a.png"));
        for bad in ["../x.png", "a/../../x.png", "/etc/passwd"] {
            let e = inside(root, bad).unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
    }

    #[test]
    fn empty_class_list_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("classes.txt");
        std::fs::write(&f, "\n\n").unwrap();
        assert!(format!("{:#}", read_classes(&f).unwrap_err()).contains("classes.txt"));
    }

    #[test]
    fn ids_are_file_name_safe() {
        assert_eq!(
            id_from_path("train__", "seq 1/rgb/img:3.png"),
            "train__seq_1__rgb__img_3"
        );
    }
}
