//! The run folder (`[train] output`): where `train` writes each split's stages and `eval`,
//! `predict` and the demo read them. One place names every file in it.
//!
//! ```text
//! <output>/split_<N>/<stage>/{best.bpk, epoch_<E>.bpk, epoch_<E>.optim.bpk, state.json,
//!                             metrics.jsonl, metrics.csv}
//! <output>/split_<N>/report/  per-split figures
//! <output>/report/            figures over the evaluated splits
//! <output>/eval.{json,md}     the table
//! ```

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::atomic;
use crate::model::Modality;

/// One training stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Rgb,
    Depth,
    Fusion,
}

impl Stage {
    pub const ALL: [Stage; 3] = [Stage::Rgb, Stage::Depth, Stage::Fusion];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Rgb => "rgb",
            Stage::Depth => "depth",
            Stage::Fusion => "fusion",
        }
    }

    /// The inputs the stage's network reads.
    pub fn modality(self) -> Modality {
        match self {
            Stage::Rgb => Modality::Rgb,
            Stage::Depth => Modality::Depth,
            Stage::Fusion => Modality::Rgbd,
        }
    }
}

/// A run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    pub fn new(output: &Path) -> Self {
        Self {
            root: output.to_path_buf(),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn split_dir(&self, split: u32) -> PathBuf {
        self.root.join(format!("split_{split}"))
    }

    /// Where a stage of a split keeps its checkpoints, state and metrics.
    pub fn stage_dir(&self, split: u32, stage: Stage) -> PathBuf {
        self.split_dir(split).join(stage.name())
    }

    /// The checkpoint selected on validation.
    pub fn best_checkpoint(&self, split: u32, stage: Stage) -> PathBuf {
        self.stage_dir(split, stage).join("best.bpk")
    }

    /// Where the stage stands (`state.json`).
    pub fn state(&self, split: u32, stage: Stage) -> PathBuf {
        self.stage_dir(split, stage).join("state.json")
    }

    /// The stage's per-epoch figures (`metrics.jsonl`).
    pub fn metrics(&self, split: u32, stage: Stage) -> PathBuf {
        self.stage_dir(split, stage).join("metrics.jsonl")
    }

    /// A split's figures.
    pub fn split_report_dir(&self, split: u32) -> PathBuf {
        self.split_dir(split).join("report")
    }

    /// The figures over all evaluated splits.
    pub fn report_dir(&self) -> PathBuf {
        self.root.join("report")
    }
}

/// One epoch's figures, as written to `metrics.jsonl` and `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub learning_rate: f64,
    pub train_loss: f64,
    pub train_accuracy: f64,
    pub validation_accuracy: f64,
    pub pairs_per_s: f64,
}

/// `metrics.jsonl` and `metrics.csv` in a stage folder from the epochs so far.
pub fn write_metrics(stage_dir: &Path, history: &[EpochMetrics]) -> Result<()> {
    let mut jsonl = String::new();
    let mut csv = String::from(
        "epoch,learning_rate,train_loss,train_accuracy,validation_accuracy,pairs_per_s\n",
    );
    for m in history {
        jsonl.push_str(&serde_json::to_string(m)?);
        jsonl.push('\n');
        csv.push_str(&format!(
            "{},{},{},{},{},{}\n",
            m.epoch,
            m.learning_rate,
            m.train_loss,
            m.train_accuracy,
            m.validation_accuracy,
            m.pairs_per_s
        ));
    }
    atomic::write(&stage_dir.join("metrics.jsonl"), jsonl.as_bytes())?;
    atomic::write(&stage_dir.join("metrics.csv"), csv.as_bytes())
}

/// A stage's `metrics.jsonl`, or `None` when it has none.
pub fn read_metrics(path: &Path) -> Result<Option<Vec<EpochMetrics>>> {
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not an epoch record", path.display(), n + 1))
        })
        .collect::<Result<Vec<_>>>()
        .map(Some)
}
