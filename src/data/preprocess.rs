//! `rcfusion preprocess`: a dataset as distributed → the processed set: encoded, squared and
//! resized image pairs, a manifest, the class list, the splits, per-trial channel statistics and
//! a report of everything skipped.
//!
//! Each output file is written under a temporary name and renamed into place, so an interrupted
//! run leaves no half-written file, and a second run redoes only what is missing or older than
//! its inputs (all of it if the settings changed).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::{Context, Result, bail};
use image::{ImageFormat, RgbImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::config::DataConfig;
use super::dataset::{Dataset, RawSample, Skip};
use super::encode::{encode_pair, open_image};
use super::processed::{self, ChannelStats, Contents, Sample, Settings, TrialStats};
use super::reader;
use crate::{atomic, progress};

/// What `preprocess` prints with `--json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub samples: usize,
    pub classes: usize,
    pub skipped: usize,
    pub splits: usize,
    pub processed: String,
    /// Pairs written by this run (the rest were up to date).
    pub written: usize,
    /// Complete pairs found in the dataset, and how many of them `every_nth` selected
    /// (`samples` is what is left of those after the skips).
    pub found: usize,
    pub selected: usize,
    pub every_nth: usize,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} pairs in {} classes, {} trials, {} skipped ({} written now) -> {}\n\
             every_nth = {} selected {} of the {} complete pairs found",
            self.samples,
            self.classes,
            self.splits,
            self.skipped,
            self.written,
            self.processed,
            self.every_nth,
            self.selected,
            self.found
        )
    }
}

/// Σx and Σx² per channel for RGB then normals, and the pixel count.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Sums {
    sum: [f64; 6],
    sq: [f64; 6],
    pixels: f64,
}

impl Sums {
    fn of(rgb: &RgbImage, normals: &RgbImage) -> Self {
        let mut s = Sums::default();
        for (a, b) in rgb.pixels().zip(normals.pixels()) {
            for c in 0..3 {
                for (slot, v) in [(c, a.0[c]), (c + 3, b.0[c])] {
                    let v = v as f64 / 255.0;
                    s.sum[slot] += v;
                    s.sq[slot] += v * v;
                }
            }
            s.pixels += 1.0;
        }
        s
    }

    fn add(mut self, o: &Sums) -> Self {
        for i in 0..6 {
            self.sum[i] += o.sum[i];
            self.sq[i] += o.sq[i];
        }
        self.pixels += o.pixels;
        self
    }

    fn stats(&self) -> ChannelStats {
        let n = self.pixels.max(1.0);
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = (0..6)
            .map(|i| (self.sq[i] / n - mean[i] * mean[i]).max(0.0).sqrt())
            .collect();
        ChannelStats {
            rgb_mean: [mean[0], mean[1], mean[2]],
            rgb_std: [std[0], std[1], std[2]],
            normals_mean: [mean[3], mean[4], mean[5]],
            normals_std: [std[3], std[4], std[5]],
        }
    }
}

fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    atomic::write_with(path, |tmp| {
        img.save_with_format(tmp, ImageFormat::Png)
            .with_context(|| format!("cannot write {}", tmp.display()))
    })
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

/// The output images of `raw` are there and newer than every input.
fn up_to_date(raw: &RawSample, outputs: &[PathBuf; 2]) -> bool {
    let oldest_output = outputs.iter().map(|p| modified(p)).min().flatten();
    let newest_input = raw.inputs().into_iter().map(modified).max().flatten();
    matches!((oldest_output, newest_input), (Some(o), Some(i)) if o >= i)
}

/// What became of one sample.
enum Outcome {
    /// Its sums, and whether its images were written now (not reused).
    Kept(Sums, bool),
    /// Its inputs could not be encoded: a skip, reported with the reason.
    Skipped(anyhow::Error),
}

/// One sample through encoding and writing. A bad input is a skip; a failure to write the
/// outputs (a full disk, a read-only mount) is an error that stops the run, since every
/// sample after it would fail the same way and the processed set would be silently short.
fn process_one(raw: &RawSample, settings: &Settings, out: &Path, reuse: bool) -> Result<Outcome> {
    let rel = processed::image_paths(&raw.category, &raw.id);
    let outputs = [out.join(&rel[0]), out.join(&rel[1])];
    if reuse && up_to_date(raw, &outputs) {
        let read = |p: &Path| open_image(p, "processed image").map(|i| i.to_rgb8());
        if let (Ok(a), Ok(b)) = (read(&outputs[0]), read(&outputs[1])) {
            return Ok(Outcome::Kept(Sums::of(&a, &b), false));
        }
    }
    let (rgb, normals) = match encode_pair(raw, settings) {
        Ok(pair) => pair,
        Err(e) => return Ok(Outcome::Skipped(e)),
    };
    if let Some(dir) = outputs[0].parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    save_png(&rgb, &outputs[0])?;
    save_png(&normals, &outputs[1])?;
    Ok(Outcome::Kept(Sums::of(&rgb, &normals), true))
}

/// Category names in class-index order: numerically where every name is a number (OCID's
/// labels), alphabetically otherwise.
fn class_order(names: BTreeSet<String>) -> Vec<String> {
    let mut names: Vec<String> = names.into_iter().collect();
    if names.iter().all(|n| n.parse::<u64>().is_ok()) {
        names.sort_by_key(|n| n.parse::<u64>().unwrap_or(0));
    }
    names
}

/// Options of one run.
#[derive(Debug, Clone, Copy, Default)]
pub struct Options {
    /// Any skip fails the run (after the report is written).
    pub strict: bool,
    /// Draw a progress bar (only shown on a terminal).
    pub progress: bool,
    /// Rewrite a processed set made with other settings (else that is refused).
    pub overwrite: bool,
}

/// Runs the whole preprocessing of `data` at `image_size`.
pub fn run(data: &DataConfig, image_size: usize, options: Options) -> Result<Summary> {
    let Dataset {
        samples: raw,
        mut skips,
        trials,
        found,
    } = reader::read(data)?;

    let out = &data.processed;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    // A run killed part-way leaves its unfinished files under temporary names.
    atomic::remove_leftovers(out)?;
    let settings = Settings::new(data, image_size);
    let written = processed::written_settings(out);
    if let Some(before) = &written
        && *before != settings
        && !options.overwrite
    {
        bail!(
            "{} holds a processed set made with other settings ({}); pass --overwrite to remake it with these (what was trained on it no longer matches it then), or point [data] processed elsewhere",
            out.display(),
            before.differences(&settings).join(", ")
        );
    }
    let reuse = written.as_ref() == Some(&settings);
    processed::write_settings(out, &settings)?;

    let bar = progress::bar(
        raw.len() as u64,
        options.progress,
        "{bar:40} {pos}/{len} pairs  {per_sec}  eta {eta}",
    );
    // The first write failure ends the loop (rayon stops handing out samples).
    let outcomes: Result<Vec<Outcome>> = raw
        .par_iter()
        .map(|s| {
            let r = process_one(s, &settings, out, reuse);
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();

    let mut kept: Vec<(&RawSample, Sums)> = Vec::new();
    let mut written = 0;
    for (s, outcome) in raw.iter().zip(outcomes?) {
        match outcome {
            Outcome::Kept(sums, fresh) => {
                written += fresh as usize;
                kept.push((s, sums));
            }
            Outcome::Skipped(e) => skips.push(Skip {
                item: s.id.clone(),
                reason: format!("{e:#}"),
            }),
        }
    }
    if kept.is_empty() {
        processed::write_report(out, &skips)?;
        bail!(
            "no usable sample in {} (see {})",
            data.root.display(),
            processed::report_path(out).display()
        );
    }
    let classes = class_order(kept.iter().map(|(s, _)| s.category.clone()).collect());
    let label: BTreeMap<&str, usize> = classes
        .iter()
        .enumerate()
        .map(|(i, c)| (c.as_str(), i))
        .collect();
    let samples: Vec<Sample> = kept
        .iter()
        .map(|(s, _)| {
            let [rgb, normals] = processed::image_paths(&s.category, &s.id);
            Sample {
                id: s.id.clone(),
                category: s.category.clone(),
                instance: s.instance.clone(),
                video: s.video,
                frame: s.frame,
                rgb,
                normals,
                label: label[s.category.as_str()],
            }
        })
        .collect();
    let stats: Vec<TrialStats> = trials
        .iter()
        .map(|t| {
            let held: BTreeSet<&str> = t.test_instances.iter().map(String::as_str).collect();
            let train: Vec<&Sums> = kept
                .iter()
                .filter(|(s, _)| !held.contains(s.instance.as_str()))
                .map(|(_, sums)| sums)
                .collect();
            TrialStats {
                trial: t.trial,
                training_samples: train.len(),
                stats: train.iter().fold(Sums::default(), |a, b| a.add(b)).stats(),
            }
        })
        .collect();

    let contents = Contents {
        samples: &samples,
        classes: &classes,
        trials: &trials,
        stats: &stats,
    };
    processed::write_contents(out, &contents)?;
    processed::write_report(out, &skips)?;

    let summary = Summary {
        samples: samples.len(),
        classes: classes.len(),
        skipped: skips.len(),
        splits: trials.len(),
        processed: out.display().to_string(),
        written,
        found,
        selected: raw.len(),
        every_nth: data.every_nth,
    };
    if options.strict && !skips.is_empty() {
        bail!(
            "--strict: {} item(s) skipped, first: {}: {} (all in {})",
            skips.len(),
            skips[0].item,
            skips[0].reason,
            processed::report_path(out).display()
        );
    }
    Ok(summary)
}
