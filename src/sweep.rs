//! `rcfusion sweep`: the paper's grid search ("D and M … through a grid search", Section IV.C).
//! Every point of a grid over `[model]` and `[train]` keys trains the fusion network with
//! `validation = "instances"` (model selection on training instances held out; the test
//! instances are never read) in its own run folder under `<train.output>/sweep/`, and the
//! points are ranked by their validation accuracy, mean ± std over the splits given.
//!
//! A point is a recorded run of its own ([`crate::recorded`]): `--resume` keeps a finished
//! point and continues an interrupted one, `--overwrite` trains them again, and without either
//! a point that holds a run is refused, every point checked before the first trains.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Serialize;

use crate::config::Config;
use crate::data::processed::Validation;
use crate::eval::{self, charts};
use crate::runs::Stage;
use crate::train::{self, Existing, FusionInit};
use crate::{atomic, progress, recorded};

/// One axis of the grid: a dotted `[model]` or `[train]` key and the values it takes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Axis {
    pub key: String,
    pub values: Vec<toml::Value>,
}

/// The keys a sweep sets itself at every point.
const SET_BY_SWEEP: [&str; 3] = ["train.validation", "train.stages", "train.output"];

impl Axis {
    /// Reads `section.key=v1,v2,…`; each value is a TOML literal (`128`, `0.5`, `true`,
    /// `"gru"`), or a bare word taken as a string (`gru`).
    pub fn parse(text: &str) -> Result<Self> {
        let Some((key, values)) = text.split_once('=') else {
            bail!(
                "--grid {text}: write it as key=value,value (for example model.memory=25,50,100)"
            );
        };
        let key = key.trim();
        if !(key.starts_with("model.") || key.starts_with("train.")) || key.ends_with('.') {
            bail!(
                "--grid {text}: a grid axis is a [model] or [train] key, as model.<key> or train.<key>"
            );
        }
        if SET_BY_SWEEP.contains(&key) {
            bail!(
                "--grid {text}: {key} is set by sweep itself at every point, and cannot be an axis"
            );
        }
        let values: Vec<toml::Value> = values
            .split(',')
            .map(|v| literal(v.trim()))
            .collect::<Result<_>>()
            .with_context(|| format!("--grid {text}"))?;
        for (i, v) in values.iter().enumerate() {
            if values[..i].contains(v) {
                bail!("--grid {text}: {} is listed twice", show(v));
            }
        }
        Ok(Self {
            key: key.to_string(),
            values,
        })
    }
}

fn literal(text: &str) -> Result<toml::Value> {
    if text.is_empty() {
        bail!("an empty value");
    }
    #[derive(serde::Deserialize)]
    struct One {
        v: toml::Value,
    }
    Ok(toml::from_str::<One>(&format!("v = {text}"))
        .map(|one| one.v)
        .unwrap_or_else(|_| toml::Value::String(text.to_string())))
}

/// A value as the grid's names and tables show it: strings bare.
fn show(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// One point of the grid: a value for every axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub settings: Vec<(String, toml::Value)>,
}

impl Point {
    /// `key=value,key=value`: the point's folder under `sweep/`.
    pub fn name(&self) -> String {
        self.settings
            .iter()
            .map(|(k, v)| format!("{k}={}", show(v)))
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// Every point of the grid, the first axis varying slowest.
pub fn points(axes: &[Axis]) -> Vec<Point> {
    let mut points = vec![Point {
        settings: Vec::new(),
    }];
    for axis in axes {
        points = points
            .into_iter()
            .flat_map(|p| {
                axis.values.iter().map(move |v| {
                    let mut settings = p.settings.clone();
                    settings.push((axis.key.clone(), v.clone()));
                    Point { settings }
                })
            })
            .collect();
    }
    points
}

/// Where a sweep of `base` keeps its points.
pub fn root(base: &Config) -> PathBuf {
    base.train.output.join("sweep")
}

/// `base` at `point`: the point's values, `validation = "instances"`, the fusion stage (with
/// the single-stream stages before it where `fusion_init = "stages"` needs their
/// checkpoints), in the point's own folder. A key no section has, or a value its key does not
/// take, is refused naming the axis.
pub fn point_config(base: &Config, point: &Point) -> Result<Config> {
    let mut tree = toml::Value::try_from(base).context("cannot write the configuration as TOML")?;
    for (key, value) in &point.settings {
        set(&mut tree, key, value.clone());
    }
    let mut config: Config = tree.try_into().map_err(|e: toml::de::Error| {
        anyhow::anyhow!("grid point {}: {}", point.name(), e.message().trim_end())
    })?;
    config
        .validate()
        .with_context(|| format!("grid point {}", point.name()))?;
    config.train.validation = Validation::Instances;
    config.train.stages = match config.train.fusion_init {
        FusionInit::Imagenet => vec![Stage::Fusion],
        FusionInit::Stages => Stage::ALL.to_vec(),
    };
    config.train.output = root(base).join(point.name());
    Ok(config)
}

/// Sets the dotted `key` in `tree`, making the tables on the way.
fn set(tree: &mut toml::Value, key: &str, value: toml::Value) {
    let mut node = tree;
    let mut parts = key.split('.').peekable();
    while let Some(part) = parts.next() {
        let table = match node {
            toml::Value::Table(t) => t,
            other => {
                *other = toml::Value::Table(Default::default());
                other.as_table_mut().expect("just made a table")
            }
        };
        if parts.peek().is_none() {
            table.insert(part.to_string(), value);
            return;
        }
        node = table
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()));
    }
}

/// What to sweep and how.
pub struct Options {
    pub axes: Vec<Axis>,
    pub splits: Vec<u32>,
    pub existing: Existing,
    /// Remove the points' split locks left by holders elsewhere first (`--break-lock`).
    pub break_lock: bool,
    /// Train only this point (1-based, in [`points`]' order): one task of an array job.
    pub only_point: Option<usize>,
    /// The command line, as each point's `run.json` records it.
    pub argv: Vec<String>,
}

/// A trained point: its values and the fusion network's best validation accuracy per split.
#[derive(Debug, Clone, Serialize)]
pub struct PointResult {
    pub point: String,
    pub settings: BTreeMap<String, serde_json::Value>,
    pub folder: PathBuf,
    pub validation: Vec<f64>,
    pub mean: f64,
    /// Population standard deviation over the splits; `sample_std` divides by n − 1.
    pub std: f64,
    pub sample_std: Option<f64>,
}

/// `sweep.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub grid: Vec<Axis>,
    pub splits: Vec<u32>,
    /// How each point was scored: the validation accuracy of its fusion network, selected on
    /// held-out training instances.
    pub validation: &'static str,
    pub std_definition: &'static str,
    pub points: Vec<PointResult>,
    /// The point with the highest mean.
    pub best: String,
}

/// Runs the sweep: checks every point, trains them (or the one `only_point` names), and,
/// once all are trained, writes `sweep.json`, `sweep.md` and `sweep.svg` under [`root`].
/// Returns the report, or none after a single point.
pub fn run(base: &Config, options: &Options) -> Result<Option<Report>> {
    let points = points(&options.axes);
    if points.len() < 2 {
        bail!(
            "a grid of one point is a plain `rcfusion train`: give at least one --grid with two values"
        );
    }
    if let Some(n) = options.only_point
        && !(1..=points.len()).contains(&n)
    {
        bail!("--point {n}: the grid has points 1 to {}", points.len());
    }
    let configs: Vec<Config> = points
        .iter()
        .map(|p| point_config(base, p))
        .collect::<Result<_>>()?;
    for config in &configs {
        let setup = config.training();
        for &split in &options.splits {
            train::check_existing(&setup, split, options.existing)?;
            train::check_pretrained(&setup, split, Stage::Fusion)?;
        }
    }
    let mut results = Vec::new();
    for (i, (point, config)) in points.iter().zip(&configs).enumerate() {
        if options.only_point.is_some_and(|n| n != i + 1) {
            continue;
        }
        progress::say(format_args!(
            "grid point {} of {}: {}",
            i + 1,
            points.len(),
            point.name()
        ));
        let trained = recorded::train(
            config,
            &options.splits,
            options.existing,
            options.break_lock,
            options.argv.clone(),
            &train::say,
        )?;
        let validation: Vec<f64> = trained
            .into_iter()
            .filter(|&(_, stage, _)| stage == Stage::Fusion)
            .map(|(split, _, best)| {
                best.with_context(|| {
                    format!(
                        "grid point {}: split {split} has no validation accuracy",
                        point.name()
                    )
                })
            })
            .collect::<Result<_>>()?;
        let (mean, std, sample_std) = eval::spread(&validation);
        progress::say(format_args!(
            "grid point {}: validation accuracy {:.1} ± {:.1}%",
            point.name(),
            100.0 * mean,
            100.0 * std
        ));
        results.push(PointResult {
            point: point.name(),
            settings: point
                .settings
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or_default()))
                .collect(),
            folder: config.train.output.clone(),
            validation,
            mean,
            std,
            sample_std,
        });
    }
    if options.only_point.is_some() {
        return Ok(None);
    }
    let best = results
        .iter()
        .max_by(|a, b| a.mean.total_cmp(&b.mean))
        .expect("a grid of two points or more")
        .point
        .clone();
    let report = Report {
        grid: options.axes.clone(),
        splits: options.splits.clone(),
        validation: Validation::Instances.name(),
        std_definition: eval::STD_DEFINITION,
        points: results,
        best,
    };
    write_report(&root(base), &report)?;
    Ok(Some(report))
}

fn write_report(dir: &Path, report: &Report) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let json = serde_json::to_vec_pretty(report)?;
    atomic::write(&dir.join("sweep.json"), &json)?;
    atomic::write(&dir.join("sweep.md"), markdown(report).as_bytes())?;
    heat_map(&dir.join("sweep.svg"), report)
}

fn markdown(report: &Report) -> String {
    let keys: Vec<&str> = report.grid.iter().map(|a| a.key.as_str()).collect();
    let splits: Vec<String> = report.splits.iter().map(|s| format!("split {s}")).collect();
    let mut s = format!(
        "# Grid search\n\nValidation accuracy (%) of the fusion network at each point, selected on one training instance per category held out of training (`validation = \"instances\"`); the test instances are not read. Mean ± {} standard deviation over the splits.\n\n| {} | {} | mean ± std |\n|{}\n",
        report.std_definition,
        keys.join(" | "),
        splits.join(" | "),
        "---|".repeat(keys.len() + splits.len() + 1)
    );
    for p in &report.points {
        let values: Vec<String> = keys
            .iter()
            .map(|k| p.settings[*k].to_string().trim_matches('"').to_string())
            .collect();
        let splits: Vec<String> = p
            .validation
            .iter()
            .map(|v| format!("{:.1}", 100.0 * v))
            .collect();
        let mark = if p.point == report.best {
            " **best**"
        } else {
            ""
        };
        let _ = writeln!(
            s,
            "| {} | {} | {:.1} ± {:.1}{mark} |",
            values.join(" | "),
            splits.join(" | "),
            100.0 * p.mean,
            100.0 * p.std
        );
    }
    let _ = writeln!(s, "\nBest: {}.", report.best);
    s
}

/// The mean validation accuracy over the first two axes (rows: the first, columns: the
/// second); with more axes each cell is the best over the others.
fn heat_map(path: &Path, report: &Report) -> Result<()> {
    let rows = &report.grid[0];
    let columns = report.grid.get(1);
    let column_values: Vec<Option<&toml::Value>> = match columns {
        Some(axis) => axis.values.iter().map(Some).collect(),
        None => vec![None],
    };
    let cell = |row: &toml::Value, column: Option<&toml::Value>| -> Option<f64> {
        let matches = |p: &PointResult, axis: &Axis, v: &toml::Value| {
            p.settings[&axis.key] == serde_json::to_value(v).unwrap_or_default()
        };
        report
            .points
            .iter()
            .filter(|p| matches(p, rows, row))
            .filter(|p| match (columns, column) {
                (Some(axis), Some(v)) => matches(p, axis, v),
                _ => true,
            })
            .map(|p| p.mean)
            .max_by(f64::total_cmp)
    };
    let means: Vec<Vec<Option<f64>>> = rows
        .values
        .iter()
        .map(|r| column_values.iter().map(|c| cell(r, *c)).collect())
        .collect();
    let known = means.iter().flatten().flatten();
    let low = known.clone().copied().fold(f64::INFINITY, f64::min);
    let high = known.copied().fold(f64::NEG_INFINITY, f64::max);
    let shade: Vec<Vec<f64>> = means
        .iter()
        .map(|row| {
            row.iter()
                .map(|m| {
                    m.map_or(0.0, |m| {
                        if high > low {
                            (m - low) / (high - low)
                        } else {
                            1.0
                        }
                    })
                })
                .collect()
        })
        .collect();
    let text: Vec<Vec<String>> = means
        .iter()
        .map(|row| {
            row.iter()
                .map(|m| m.map_or("–".into(), |m| format!("{:.1}", 100.0 * m)))
                .collect()
        })
        .collect();
    let row_labels: Vec<String> = rows.values.iter().map(show).collect();
    let column_labels: Vec<String> = match columns {
        Some(axis) => axis.values.iter().map(show).collect(),
        None => vec![String::new()],
    };
    let others = if report.grid.len() > 2 {
        ", best over the other axes"
    } else {
        ""
    };
    let caption = match columns {
        Some(axis) => format!("rows: {}, columns: {}{others}", rows.key, axis.key),
        None => format!("rows: {}", rows.key),
    };
    charts::heat_map(
        path,
        "Validation accuracy (%), mean over the splits",
        &row_labels,
        &column_labels,
        &shade,
        &text,
        &caption,
    )
}

/// `queue_after_array`, the shell function of `scripts/slurm/train_splits.sbatch` that queues
/// the job to run after an array, with the array's resources: one text serves both scripts.
fn queue_after_array() -> &'static str {
    const TEMPLATE: &str = include_str!("../scripts/slurm/train_splits.sbatch");
    let start = TEMPLATE
        .find("# >>> queue_after_array")
        .expect("the train template holds queue_after_array");
    let end = TEMPLATE[start..]
        .find("# <<< queue_after_array")
        .expect("queue_after_array ends")
        + start;
    &TEMPLATE[start..end]
}

/// The Slurm array job of a sweep: one grid point per task (`sweep --point N --resume`), then
/// one job, once every task has succeeded, that writes the report (`sweep --resume`, which
/// trains nothing more), queued as the train template queues its eval. `args` are the sweep's
/// own arguments (config, grid, splits), shell quoted into the script. Returns the script's
/// path under [`root`].
pub fn write_slurm(
    base: &Config,
    points: usize,
    rcfusion: &Path,
    args: &[String],
) -> Result<PathBuf> {
    let quoted: Vec<String> = args.iter().map(|a| shell_quote(a)).collect();
    let args = quoted.join(" ");
    let binary = shell_quote(&rcfusion.display().to_string());
    let path = root(base).join("sweep.sbatch");
    let script = format!(
        r#"#!/bin/bash
# rcfusion sweep as a Slurm array job: grid point N is task N, trained with --resume, so a
# killed task is taken up by resubmitting it (sbatch --array=N {path}); the first task queues
# the report, which runs once every task has finished well. Submit with: sbatch {path}
# The resources given to sbatch on its command line override the lines below, and the report
# job asks for the same unless EVAL_PARTITION, EVAL_ACCOUNT, EVAL_QOS, EVAL_CPUS, EVAL_MEM or
# EVAL_TIME say otherwise. The tool uses every core it is given.
#SBATCH --job-name=rcfusion-sweep
#SBATCH --array=1-{points}
#SBATCH --cpus-per-task=16
#SBATCH --mem=24G
#SBATCH --time=3-00:00:00
#SBATCH --output=slurm-%x-%A_%a.out

set -euo pipefail
RCFUSION=${{RCFUSION:-{binary}}}

if [ -z "${{SLURM_ARRAY_TASK_ID:-}}" ]; then
    echo "submit with sbatch: this script is one task of an array job" >&2
    exit 2
fi

{queue}
if [ "$SLURM_ARRAY_TASK_ID" = "$SLURM_ARRAY_TASK_MIN" ]; then
    queue_after_array rcfusion-sweep-report "$(printf '%q ' "$RCFUSION" sweep {args} --resume)"
fi

exec "$RCFUSION" sweep {args} --point "$SLURM_ARRAY_TASK_ID" --resume
"#,
        path = path.display(),
        queue = queue_after_array(),
    );
    std::fs::create_dir_all(root(base))
        .with_context(|| format!("cannot create {}", root(base).display()))?;
    atomic::write(&path, script.as_bytes())?;
    Ok(path)
}

/// `text` as one word to the shell.
fn shell_quote(text: &str) -> String {
    if !text.is_empty()
        && text
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=,:+@".contains(c))
    {
        text.to_string()
    } else {
        format!("'{}'", text.replace('\'', r"'\''"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_grid_reads_its_values_as_toml_and_crosses_its_axes() {
        let d = Axis::parse("model.projection_dim=128,256").unwrap();
        let f = Axis::parse("model.fusion=gru,\"fc\"").unwrap();
        assert_eq!(
            d.values,
            vec![toml::Value::Integer(128), toml::Value::Integer(256)]
        );
        assert_eq!(f.values[0], toml::Value::String("gru".into()));
        let names: Vec<String> = points(&[d, f]).iter().map(Point::name).collect();
        assert_eq!(
            names,
            [
                "model.projection_dim=128,model.fusion=gru",
                "model.projection_dim=128,model.fusion=fc",
                "model.projection_dim=256,model.fusion=gru",
                "model.projection_dim=256,model.fusion=fc",
            ]
        );
        for bad in [
            "memory=25,50",
            "data.root=a,b",
            "model.memory",
            "model.memory=25,,50",
            "model.memory=25,25",
            "train.output=a,b",
        ] {
            assert!(Axis::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_point_config_sets_its_keys_and_refuses_unknown_keys_and_values() {
        let base = Config::default();
        let grid = |text: &str| points(&[Axis::parse(text).unwrap()]);
        let c = point_config(
            &base,
            &grid("train.max_norm_axes.classifier=columns,rows")[1],
        )
        .unwrap();
        assert_eq!(c.train.max_norm_axes.classifier, train::NormAxes::Rows);
        assert_eq!(c.train.validation, Validation::Instances);
        assert_eq!(c.train.stages, vec![Stage::Fusion]);
        assert!(
            c.train
                .output
                .ends_with("sweep/train.max_norm_axes.classifier=rows")
        );
        let err = point_config(&base, &grid("model.memroy=25,50")[0]).unwrap_err();
        assert!(
            format!("{err:#}").contains("unknown field `memroy`"),
            "{err:#}"
        );
        let err = point_config(&base, &grid("model.memory=0,50")[0]).unwrap_err();
        assert!(
            format!("{err:#}").contains("model.memory must be at least 1"),
            "{err:#}"
        );
        let err = point_config(&base, &grid("model.fusion=gru,lstm")[1]).unwrap_err();
        assert!(format!("{err:#}").contains("lstm"), "{err:#}");
    }

    #[test]
    fn shell_quoting_keeps_each_argument_one_word() {
        assert_eq!(shell_quote("model.memory=25,50"), "model.memory=25,50");
        assert_eq!(shell_quote("my runs/a'b"), r"'my runs/a'\''b'");
    }
}
