//! `rcfusion eval`: test accuracy of every trained stage on each split, and mean ± std over the
//! splits — the paper's Table I — with the per-class figures, confusions, training curves and
//! feature embeddings beside it.

pub mod charts;
pub mod embedding;
mod html;

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use crate::atomic;
use crate::backend::{self, BackendKind};
use crate::data::processed::{ProcessedSet, Subset, Validation};
use crate::inference::{Inference, infer};
use crate::model::checkpoint;
use crate::progress::Job;
use crate::runs::{RunDir, Stage, read_metrics, recorded_validation};

/// Column names of the table, per stage.
fn column(stage: Stage) -> &'static str {
    stage.modality().name()
}

/// The table heading of a column.
fn heading(column: &str) -> &'static str {
    match column {
        "rgb" => "RGB",
        "depth" => "Depth",
        _ => "RGB-D",
    }
}

/// What `evaluate` draws beside the table.
#[derive(Debug, Clone)]
pub struct Figures {
    /// Write the per-class, confusion, curve and embedding figures.
    pub enabled: bool,
    /// Test samples embedded by t-SNE per stage (a class-stratified sample); 0 skips it.
    pub tsne_points: usize,
}

impl Default for Figures {
    fn default() -> Self {
        Self {
            enabled: true,
            tsne_points: 2000,
        }
    }
}

/// `matrix[true][predicted]` counts.
pub fn confusion(set: &ProcessedSet, inference: &Inference) -> Vec<Vec<usize>> {
    let k = set.classes.len();
    let mut matrix = vec![vec![0usize; k]; k];
    for (&i, &p) in inference.indices.iter().zip(&inference.predicted) {
        matrix[set.samples[i].label][p] += 1;
    }
    matrix
}

/// Each class's accuracy; `None` for a class with no test samples.
pub fn per_class(matrix: &[Vec<usize>]) -> Vec<Option<f64>> {
    matrix
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let total: usize = row.iter().sum();
            (total > 0).then(|| row[i] as f64 / total as f64)
        })
        .collect()
}

/// For each class, the other class its samples were most often taken for, and the fraction of
/// its samples that went there (`None` when none were misclassified). Ties go to the lower index.
pub fn most_confused(matrix: &[Vec<usize>]) -> Vec<Option<(usize, f64)>> {
    matrix
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let total: usize = row.iter().sum();
            row.iter()
                .enumerate()
                .filter(|&(j, &c)| j != i && c > 0)
                .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(&a.0)))
                .map(|(j, &c)| (j, c as f64 / total as f64))
        })
        .collect()
}

/// The paper's Table III: per class, the class it is most confused with in each column.
pub fn confused_table(classes: &[String], columns: &[(&str, &[Vec<usize>])]) -> String {
    let mut s = format!(
        "| class | {} |\n|---|{}\n",
        columns
            .iter()
            .map(|(c, _)| heading(c))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(columns.len())
    );
    let confused: Vec<Vec<Option<(usize, f64)>>> =
        columns.iter().map(|(_, m)| most_confused(m)).collect();
    for (i, class) in classes.iter().enumerate() {
        let cells: Vec<String> = confused
            .iter()
            .map(|c| match c[i] {
                Some((j, f)) => format!("{} ({:.1}%)", classes[j], 100.0 * f),
                None => "–".into(),
            })
            .collect();
        let _ = writeln!(s, "| {class} | {} |", cells.join(" | "));
    }
    s
}

/// One stage's test results on one split, as written to the split's `report.json`.
#[derive(Debug, Clone, Serialize)]
struct StageReport {
    accuracy: f64,
    per_class: Vec<Option<f64>>,
    confusion: Vec<Vec<usize>>,
}

/// One split's test accuracies; a stage that was not trained is absent.
#[derive(Debug, Clone, Serialize)]
pub struct SplitResult {
    pub split: u32,
    #[serde(flatten)]
    pub accuracy: BTreeMap<&'static str, f64>,
}

/// What `EvalReport::std` is: the paper does not say which one its Table I gives.
pub const STD_DEFINITION: &str = "population";

/// The mean, the population and the sample standard deviation of `values` (not empty).
pub fn spread(values: &[f64]) -> (f64, f64, Option<f64>) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let squares = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>();
    let sample = (values.len() > 1).then(|| (squares / (n - 1.0)).sqrt());
    (mean, (squares / n).sqrt(), sample)
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub splits: Vec<SplitResult>,
    pub mean: BTreeMap<&'static str, f64>,
    /// The population standard deviation over the splits (dividing by n): [`STD_DEFINITION`].
    pub std: BTreeMap<&'static str, f64>,
    /// Which standard deviation `std` is.
    pub std_definition: &'static str,
    /// The sample standard deviation (dividing by n − 1); none from a single split.
    pub sample_std: BTreeMap<&'static str, Option<f64>>,
    /// How the evaluated checkpoints were selected, as their training states record it: each
    /// `[train] validation` setting that occurs (`none`: the last epoch, no model selection).
    pub validation: BTreeSet<&'static str>,
    /// Every checkpoint read, and how it was made.
    pub checkpoints: Vec<CheckpointRead>,
}

/// A checkpoint `eval` read, with the commit and configuration digest it carries (none for
/// one not made by `train`, or made before checkpoints carried them); the digest finds the
/// configuration in the run folder's `run.json`.
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointRead {
    pub split: u32,
    pub stage: &'static str,
    pub path: String,
    pub commit: Option<String>,
    pub config_digest: Option<String>,
}

/// What `eval` reads of the configuration.
#[derive(Debug, Clone)]
pub struct Setup<'a> {
    /// The processed set (`[data] processed`).
    pub processed: &'a Path,
    /// The run folder (`[train] output`).
    pub output: &'a Path,
    pub backend: BackendKind,
    /// The seed the subsets and the t-SNE sample are drawn with.
    pub seed: u64,
    /// Pairs per forward pass.
    pub batch_size: usize,
}

/// Evaluates every stage checkpoint found for `splits`: writes `eval.json` and `eval.md` to the
/// run folder, and with `figures` each split's `report/` (report.json, training curves, t-SNE)
/// and the run's `report/` (per-class accuracy, confusion matrices and Table III over the
/// evaluated splits, and `index.html`, all of it on one page).
pub fn evaluate(setup: &Setup, splits: &[u32], figures: &Figures) -> Result<EvalReport> {
    let set = ProcessedSet::open(setup.processed)?;
    let device = backend::open(backend::DeviceSpec::of(setup.backend))?;
    let runs = RunDir::new(setup.output);
    let mut validation = BTreeSet::new();
    let k = set.classes.len();
    let mut results = Vec::new();
    let mut summed: BTreeMap<&'static str, Vec<Vec<usize>>> = BTreeMap::new();
    let mut checkpoints = Vec::new();
    for &split in splits {
        let test = set.subset(split, Subset::Test, setup.seed)?;
        let mut accuracy_by_stage = BTreeMap::new();
        let mut stage_reports = BTreeMap::new();
        let report_dir = runs.split_report_dir(split);
        for stage in Stage::ALL {
            let path = runs.best_checkpoint(split, stage);
            if !path.is_file() {
                continue;
            }
            let (network, info) = checkpoint::load(&path, &device)?;
            if info.network.model.image_size != set.settings.image_size {
                bail!(
                    "{} takes {}² inputs, the processed set holds {}²",
                    path.display(),
                    info.network.model.image_size,
                    set.settings.image_size
                );
            }
            let holds = info.network.model.modality;
            if holds != stage.modality() {
                bail!(
                    "{} is a `{}` checkpoint, not the {} stage's `{}`: a checkpoint of another network was put in its place",
                    path.display(),
                    holds.name(),
                    stage.name(),
                    stage.modality().name()
                );
            }
            if info.classes != set.classes {
                let differ = match info
                    .classes
                    .iter()
                    .zip(&set.classes)
                    .position(|(a, b)| a != b)
                {
                    Some(i) if info.classes.len() == set.classes.len() => format!(
                        "the same number of classes, but class {i} is {:?} there and {:?} here",
                        info.classes[i], set.classes[i]
                    ),
                    _ => format!(
                        "{} classes, the processed set has {}",
                        info.classes.len(),
                        set.classes.len()
                    ),
                };
                bail!(
                    "{} was trained on other classes ({differ}): retrain or point [data] processed at its set",
                    path.display()
                );
            }
            checkpoints.push(CheckpointRead {
                split,
                stage: stage.name(),
                path: path.display().to_string(),
                commit: info.provenance.as_ref().map(|p| p.commit.clone()),
                config_digest: info.provenance.as_ref().map(|p| p.config_digest.clone()),
            });
            let embed = figures.enabled && figures.tsne_points > 0;
            let job = Job::new(
                format!("eval split {split} {}", stage.name()),
                test.len() as u64,
                "pairs",
            );
            let inference = infer(&network, &set, &test, setup.batch_size, &device, embed, job)?;
            let acc = inference.accuracy(&set);
            accuracy_by_stage.insert(column(stage), acc);
            if let Some(v) = recorded_validation(&runs.state(split, stage))? {
                validation.insert(v.name());
            }
            if !figures.enabled {
                continue;
            }
            let matrix = confusion(&set, &inference);
            let total = summed
                .entry(column(stage))
                .or_insert_with(|| vec![vec![0; k]; k]);
            for (t, row) in total.iter_mut().zip(&matrix) {
                for (a, b) in t.iter_mut().zip(row) {
                    *a += b;
                }
            }
            if embed {
                std::fs::create_dir_all(&report_dir)
                    .with_context(|| format!("cannot create {}", report_dir.display()))?;
                let labels: Vec<usize> = inference
                    .indices
                    .iter()
                    .map(|&i| set.samples[i].label)
                    .collect();
                let job = Job::spinner(format!("t-SNE split {split} {}", stage.name()));
                let embedded = embedding::tsne(
                    &inference.features,
                    &labels,
                    figures.tsne_points,
                    setup.seed,
                );
                job.finish();
                if let Some(e) = embedded {
                    let labels: Vec<usize> = e.rows.iter().map(|&r| labels[r]).collect();
                    charts::embedding(
                        &report_dir.join(format!("tsne_{}.svg", column(stage))),
                        &format!(
                            "t-SNE of the {} test features, split {split}",
                            heading(column(stage))
                        ),
                        &set.classes,
                        &e.points,
                        &labels,
                    )?;
                }
            }
            stage_reports.insert(
                column(stage),
                StageReport {
                    accuracy: acc,
                    per_class: per_class(&matrix),
                    confusion: matrix,
                },
            );
        }
        if accuracy_by_stage.is_empty() {
            bail!(
                "split {split}: no trained stage under {}",
                setup.output.display()
            );
        }
        if figures.enabled {
            write_split_report(&runs, split, &set.classes, &stage_reports, &report_dir)?;
        }
        results.push(SplitResult {
            split,
            accuracy: accuracy_by_stage,
        });
    }
    let mut mean = BTreeMap::new();
    let mut std = BTreeMap::new();
    let mut sample_std = BTreeMap::new();
    for stage in Stage::ALL {
        let values: Vec<f64> = results
            .iter()
            .filter_map(|r| r.accuracy.get(column(stage)).copied())
            .collect();
        if values.is_empty() {
            continue;
        }
        let (m, population, sample) = spread(&values);
        mean.insert(column(stage), m);
        std.insert(column(stage), population);
        sample_std.insert(column(stage), sample);
    }
    let report = EvalReport {
        splits: results,
        mean,
        std,
        std_definition: STD_DEFINITION,
        sample_std,
        validation,
        checkpoints,
    };
    let out = runs.root();
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    atomic::write(
        &out.join("eval.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    atomic::write(&out.join("eval.md"), table(&report).as_bytes())?;
    if figures.enabled {
        write_run_report(&runs.report_dir(), &set.classes, &summed, splits)?;
        html::write(&html::Page {
            runs: &runs,
            report: &report,
            classes: &set.classes,
            summed: &summed,
            splits,
        })?;
    }
    Ok(report)
}

/// The split's `report.json` and training curves.
fn write_split_report(
    runs: &RunDir,
    split: u32,
    classes: &[String],
    stages: &BTreeMap<&'static str, StageReport>,
    dir: &Path,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    #[derive(Serialize)]
    struct SplitReport<'a> {
        split: u32,
        classes: &'a [String],
        stages: &'a BTreeMap<&'static str, StageReport>,
    }
    atomic::write(
        &dir.join("report.json"),
        serde_json::to_string(&SplitReport {
            split,
            classes,
            stages,
        })?
        .as_bytes(),
    )?;
    let mut curves = Vec::new();
    for stage in Stage::ALL {
        if let Some(history) = read_metrics(&runs.metrics(split, stage))? {
            curves.push((heading(column(stage)), history));
        }
    }
    if !curves.is_empty() {
        charts::training_curves(
            &dir.join("curves.svg"),
            &format!("training, split {split}"),
            &curves,
        )?;
    }
    Ok(())
}

/// Per-class accuracy, confusion matrices and Table III over the evaluated splits.
fn write_run_report(
    dir: &Path,
    classes: &[String],
    summed: &BTreeMap<&'static str, Vec<Vec<usize>>>,
    splits: &[u32],
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let over = match splits {
        [one] => format!("split {one}"),
        _ => format!("{} splits", splits.len()),
    };
    let columns: Vec<(&str, &[Vec<usize>])> = Stage::ALL
        .iter()
        .filter_map(|&s| summed.get(column(s)).map(|m| (column(s), m.as_slice())))
        .collect();
    let series: Vec<(&str, Vec<Option<f64>>)> = columns
        .iter()
        .map(|(c, m)| (heading(c), per_class(m)))
        .collect();
    charts::per_class_accuracy(
        &dir.join("per_class.svg"),
        &format!("per-class test accuracy, {over}"),
        classes,
        &series,
    )?;
    for (c, m) in &columns {
        charts::confusion_matrix(
            &dir.join(format!("confusion_{c}.svg")),
            &format!("{} confusion, {over}", heading(c)),
            classes,
            m,
        )?;
    }
    atomic::write(
        &dir.join("confused.md"),
        format!(
            "Most confused class per class ({over}; share of the class's test samples)\n\n{}",
            confused_table(classes, &columns)
        )
        .as_bytes(),
    )
}

/// The report as a Markdown table, accuracies in percent.
pub fn table(report: &EvalReport) -> String {
    let columns: Vec<&str> = Stage::ALL
        .iter()
        .map(|&s| column(s))
        .filter(|c| report.mean.contains_key(c))
        .collect();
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
    let _ = writeln!(
        s,
        "| mean ± std (population, ÷ n) | {} |",
        cells.join(" | ")
    );
    let cells: Vec<String> = columns
        .iter()
        .map(|c| match report.sample_std[c] {
            Some(v) => format!("{:.1}", 100.0 * v),
            None => "–".into(),
        })
        .collect();
    let _ = writeln!(s, "| sample std (÷ n − 1) | {} |", cells.join(" | "));
    if report.validation.contains(Validation::None.name()) {
        let _ = writeln!(
            s,
            "\nTrained with validation = \"none\": each stage kept its last epoch; no model selection was done."
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_class_accuracy_and_most_confused_read_the_matrix_by_rows() {
        // Class 0: 6 right, 3 taken for 2, 1 for 1. Class 1: all right. Class 2: no samples.
        let matrix = vec![vec![6, 1, 3], vec![0, 4, 0], vec![0, 0, 0]];
        assert_eq!(per_class(&matrix), vec![Some(0.6), Some(1.0), None]);
        assert_eq!(most_confused(&matrix), vec![Some((2, 0.3)), None, None]);
        // Ties go to the lower class index.
        assert_eq!(
            most_confused(&[vec![0, 2, 2], vec![0; 3], vec![0; 3]])[0],
            Some((1, 0.5))
        );
        let classes: Vec<String> = ["mug", "bowl", "cap"].map(String::from).to_vec();
        let table = confused_table(&classes, &[("rgb", &matrix), ("rgbd", &matrix)]);
        assert!(table.starts_with("| class | RGB | RGB-D |"), "{table}");
        assert!(
            table.contains("| mug | cap (30.0%) | cap (30.0%) |"),
            "{table}"
        );
        assert!(table.contains("| bowl | – | – |"), "{table}");
    }

    #[test]
    fn the_spread_gives_the_population_and_the_sample_deviation() {
        // 2, 4, 4, 4, 5, 5, 7, 9: mean 5, squares 32, population √(32/8) = 2, sample √(32/7).
        let (mean, population, sample) = spread(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert_eq!((mean, population), (5.0, 2.0));
        assert!((sample.unwrap() - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
        assert_eq!(spread(&[0.9]), (0.9, 0.0, None));
    }
}
