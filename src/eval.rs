//! `rcfusion eval`: test accuracy of every trained stage on each split, and mean ± std over the
//! splits — the paper's Table I.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use anyhow::{Result, bail};
use serde::Serialize;

use crate::atomic;
use crate::backend;
use crate::config::Config;
use crate::data::loader::{ProcessedSet, Subset};
use crate::model::checkpoint;
use crate::train::{Stage, accuracy, best_checkpoint};

/// Column names of the table, per stage.
fn column(stage: Stage) -> &'static str {
    match stage {
        Stage::Rgb => "rgb",
        Stage::Depth => "depth",
        Stage::Fusion => "rgbd",
    }
}

/// One split's test accuracies; a stage that was not trained is absent.
#[derive(Debug, Clone, Serialize)]
pub struct SplitResult {
    pub split: u32,
    #[serde(flatten)]
    pub accuracy: BTreeMap<&'static str, f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub splits: Vec<SplitResult>,
    pub mean: BTreeMap<&'static str, f64>,
    pub std: BTreeMap<&'static str, f64>,
}

/// Parses `1-10`, `3` or `1,4,7`.
pub fn parse_splits(text: &str) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    for part in text.split(',') {
        let part = part.trim();
        let bad = || anyhow::anyhow!("cannot read split list {text:?} (expected 1-10, 3 or 1,4,7)");
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u32, u32) = (
                    a.trim().parse().map_err(|_| bad())?,
                    b.trim().parse().map_err(|_| bad())?,
                );
                if a == 0 || b < a {
                    return Err(bad());
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().ok().filter(|&n| n > 0).ok_or_else(bad)?),
        }
    }
    Ok(out)
}

/// Evaluates every stage checkpoint found for `splits`.
pub fn evaluate(config: &Config, splits: &[u32]) -> Result<EvalReport> {
    let set = ProcessedSet::open(&config.data.processed)?;
    let device = backend::device(config.backend);
    let mut results = Vec::new();
    for &split in splits {
        let test = set.subset(split, Subset::Test, config.seed)?;
        let mut accuracy_by_stage = BTreeMap::new();
        for stage in Stage::ALL {
            let path = best_checkpoint(&config.train.output, split, stage);
            if !path.is_file() {
                continue;
            }
            let (network, info) = checkpoint::load(&path, &device)?;
            if info.classes != set.classes {
                bail!(
                    "{} was trained on {} classes, the processed set has {}: retrain or point [data] processed at its set",
                    path.display(),
                    info.classes.len(),
                    set.classes.len()
                );
            }
            let acc = accuracy(&network, &set, &test, config.train.batch_size, &device)?;
            accuracy_by_stage.insert(column(stage), acc);
        }
        if accuracy_by_stage.is_empty() {
            bail!(
                "split {split}: no trained stage under {}",
                config.train.output.display()
            );
        }
        results.push(SplitResult {
            split,
            accuracy: accuracy_by_stage,
        });
    }
    let mut mean = BTreeMap::new();
    let mut std = BTreeMap::new();
    for stage in Stage::ALL {
        let values: Vec<f64> = results
            .iter()
            .filter_map(|r| r.accuracy.get(column(stage)).copied())
            .collect();
        if values.is_empty() {
            continue;
        }
        let m = values.iter().sum::<f64>() / values.len() as f64;
        let var = values.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / values.len() as f64;
        mean.insert(column(stage), m);
        std.insert(column(stage), var.sqrt());
    }
    let report = EvalReport {
        splits: results,
        mean,
        std,
    };
    let out = &config.train.output;
    std::fs::create_dir_all(out)?;
    atomic::write(
        &out.join("eval.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    atomic::write(&out.join("eval.md"), table(&report).as_bytes())?;
    Ok(report)
}

/// The report as a Markdown table, accuracies in percent.
pub fn table(report: &EvalReport) -> String {
    let columns: Vec<&str> = Stage::ALL
        .iter()
        .map(|&s| column(s))
        .filter(|c| report.mean.contains_key(c))
        .collect();
    let heading = |c: &str| match c {
        "rgb" => "RGB",
        "depth" => "Depth",
        _ => "RGB-D",
    };
    let mut s = format!(
        "| split | {} |\n|---|{}\n",
        columns
            .iter()
            .map(|c| heading(c))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(columns.len())
    );
    for r in &report.splits {
        let cells: Vec<String> = columns
            .iter()
            .map(|c| {
                r.accuracy
                    .get(c)
                    .map_or("–".into(), |a| format!("{:.1}", 100.0 * a))
            })
            .collect();
        let _ = writeln!(s, "| {} | {} |", r.split, cells.join(" | "));
    }
    let cells: Vec<String> = columns
        .iter()
        .map(|c| {
            format!(
                "{:.1} ± {:.1}",
                100.0 * report.mean[c],
                100.0 * report.std[c]
            )
        })
        .collect();
    let _ = writeln!(s, "| mean ± std | {} |", cells.join(" | "));
    s
}
