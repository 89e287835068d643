//! The processed set `preprocess` writes and everything else reads: its layout (image pairs
//! under `images/`, `manifest.json`, `classes.txt`, `splits.json`, `stats.json`,
//! `settings.json`, `report.json`), written and read here alone, and the subsets of a trial it
//! is cut into.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::config::{DataConfig, Square};
use super::dataset::{Skip, Trial, read_classes};
use super::depth::{DepthEncoding, Intrinsics};
use crate::atomic;

const MANIFEST: &str = "manifest.json";
const CLASSES: &str = "classes.txt";
const SPLITS: &str = "splits.json";
const STATS: &str = "stats.json";
const SETTINGS: &str = "settings.json";
const REPORT: &str = "report.json";

/// Everything that decides the bytes of an output image; a change reprocesses everything.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub image_size: usize,
    pub depth_encoding: DepthEncoding,
    pub intrinsics: Intrinsics,
    pub use_mask: bool,
    pub square: Square,
}

impl Settings {
    pub fn new(data: &DataConfig, image_size: usize) -> Self {
        Self {
            image_size,
            depth_encoding: data.depth_encoding,
            intrinsics: data.intrinsics(),
            use_mask: data.use_mask,
            square: data.square,
        }
    }

    /// What differs from `now`, as `key: self → now`.
    pub fn differences(&self, now: &Settings) -> Vec<String> {
        crate::diff::records(self, now, &[])
    }
}

/// One training-ready pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub id: String,
    pub category: String,
    pub instance: String,
    pub video: Option<u32>,
    pub frame: Option<u32>,
    /// Paths relative to the processed folder.
    pub rgb: String,
    pub normals: String,
    pub label: usize,
}

/// Per-channel mean and standard deviation of pixel values in [0, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelStats {
    pub rgb_mean: [f64; 3],
    pub rgb_std: [f64; 3],
    pub normals_mean: [f64; 3],
    pub normals_std: [f64; 3],
}

/// The statistics of one trial's training images.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialStats {
    pub trial: u32,
    pub training_samples: usize,
    #[serde(flatten)]
    pub stats: ChannelStats,
}

/// A sample's two images, relative to the processed folder.
pub fn image_paths(category: &str, id: &str) -> [String; 2] {
    [
        format!("images/{category}/{id}_rgb.png"),
        format!("images/{category}/{id}_normals.png"),
    ]
}

/// Whether `dir` holds a processed set (its manifest).
pub fn exists(dir: &Path) -> bool {
    dir.join(MANIFEST).is_file()
}

/// Where the report of skipped samples is.
pub fn report_path(dir: &Path) -> PathBuf {
    dir.join(REPORT)
}

/// The settings the set in `dir` was made with, where it has readable ones.
pub fn written_settings(dir: &Path) -> Option<Settings> {
    let text = std::fs::read_to_string(dir.join(SETTINGS)).ok()?;
    serde_json::from_str(&text).ok()
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    atomic::write(path, serde_json::to_string_pretty(value)?.as_bytes())
}

/// Writes the settings the images that follow are made with: first, so that a run that stops
/// part-way leaves images no later run takes for another settings' own.
pub fn write_settings(dir: &Path, settings: &Settings) -> Result<()> {
    write_json(&dir.join(SETTINGS), settings)
}

/// Writes the report of everything skipped.
pub fn write_report(dir: &Path, skips: &[Skip]) -> Result<()> {
    write_json(&report_path(dir), &skips)
}

/// What a finished run writes beside the images.
pub struct Contents<'a> {
    pub samples: &'a [Sample],
    pub classes: &'a [String],
    pub trials: &'a [Trial],
    pub stats: &'a [TrialStats],
}

/// Writes the manifest, the class list, the trials and the statistics, each atomically.
pub fn write_contents(dir: &Path, contents: &Contents) -> Result<()> {
    write_json(&dir.join(MANIFEST), &contents.samples)?;
    atomic::write(
        &dir.join(CLASSES),
        format!("{}\n", contents.classes.join("\n")).as_bytes(),
    )?;
    write_json(&dir.join(SPLITS), &contents.trials)?;
    write_json(&dir.join(STATS), &contents.stats)
}

/// Which part of a trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subset {
    /// Training instances minus the validation carve-out.
    Train,
    /// Carved out of the training instances, never out of the test ones.
    Validation,
    /// The trial's held-out instances.
    Test,
}

/// How the validation subset is carved out of a trial's training instances (`[train]
/// validation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Validation {
    /// Per category, one whole training instance where the category has at least three, else
    /// a tenth of its training frames.
    #[default]
    Instances,
    /// Per category, a tenth of its training frames (seen instances, unseen frames).
    Frames,
    /// None: every training instance trains, and the last epoch is kept (no model selection).
    None,
}

impl Validation {
    pub fn name(self) -> &'static str {
        match self {
            Validation::Instances => "instances",
            Validation::Frames => "frames",
            Validation::None => "none",
        }
    }
}

/// A processed set as `preprocess` wrote it.
pub struct ProcessedSet {
    pub dir: PathBuf,
    pub samples: Vec<Sample>,
    pub classes: Vec<String>,
    pub trials: Vec<Trial>,
    pub settings: Settings,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!(
            "cannot read {} (run `rcfusion preprocess` first)",
            path.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))
}

impl ProcessedSet {
    pub fn open(dir: &Path) -> Result<Self> {
        let classes = read_classes(&dir.join(CLASSES))?;
        let samples: Vec<Sample> = read_json(&dir.join(MANIFEST))?;
        if let Some(bad) = samples.iter().find(|s| s.label >= classes.len()) {
            bail!(
                "{}: sample {} has label {} but there are {} classes",
                dir.display(),
                bad.id,
                bad.label,
                classes.len()
            );
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            samples,
            classes,
            trials: read_json(&dir.join(SPLITS))?,
            settings: read_json(&dir.join(SETTINGS))?,
        })
    }

    fn trial(&self, number: u32) -> Result<&Trial> {
        self.trials
            .iter()
            .find(|t| t.trial == number)
            .ok_or_else(|| {
                anyhow!(
                    "{} has no trial {number} ({} trials)",
                    self.dir.display(),
                    self.trials.len()
                )
            })
    }

    /// Sample indices of `subset` in trial `trial`, with validation carved out of the training
    /// instances one instance per category ([`Validation::Instances`]).
    pub fn subset(&self, trial: u32, subset: Subset, seed: u64) -> Result<Vec<usize>> {
        self.subset_with(trial, subset, seed, Validation::Instances)
    }

    /// Sample indices of `subset` in trial `trial`, with validation carved out as `mode` says;
    /// the choice is seeded.
    pub fn subset_with(
        &self,
        trial: u32,
        subset: Subset,
        seed: u64,
        mode: Validation,
    ) -> Result<Vec<usize>> {
        let held: BTreeSet<&str> = self
            .trial(trial)?
            .test_instances
            .iter()
            .map(String::as_str)
            .collect();
        if subset == Subset::Test {
            return Ok((0..self.samples.len())
                .filter(|&i| held.contains(self.samples[i].instance.as_str()))
                .collect());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((trial as u64) << 32));
        let mut by_category: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        for (i, s) in self.samples.iter().enumerate() {
            if !held.contains(s.instance.as_str()) {
                by_category.entry(s.category.as_str()).or_default().push(i);
            }
        }
        let mut validation = BTreeSet::new();
        for indices in by_category.values() {
            let instances: Vec<&str> = indices
                .iter()
                .map(|&i| self.samples[i].instance.as_str())
                .collect::<BTreeSet<_>>()
                .into_iter()
                .collect();
            if mode == Validation::None {
                continue;
            }
            if mode == Validation::Instances && instances.len() >= 3 {
                let pick = instances[rng.random_range(0..instances.len())];
                validation.extend(
                    indices
                        .iter()
                        .filter(|&&i| self.samples[i].instance == pick),
                );
            } else {
                let mut shuffled = indices.clone();
                shuffled.shuffle(&mut rng);
                validation.extend(shuffled.into_iter().take(indices.len().div_ceil(10)));
            }
        }
        let keep_validation = subset == Subset::Validation;
        Ok(by_category
            .into_values()
            .flatten()
            .filter(|i| validation.contains(i) == keep_validation)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect())
    }
}
