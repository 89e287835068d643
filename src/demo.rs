//! `rcfusion demo`: the whole pipeline on the built-in synthetic dataset — synth, preprocess,
//! the three stages on split 1, eval, and `predict` on a raw test pair — as a user would run it.

use std::path::Path;

use anyhow::{Context, Result};

use crate::backend::BackendKind;
use crate::config::Config;
use crate::data::dataset::DepthSource;
use crate::data::preprocess;
use crate::data::processed::{ProcessedSet, Subset};
use crate::data::reader;
use crate::data::synth::{SynthSpec, generate};
use crate::predict::{DepthInput, Pair, Predictor};
use crate::runs::{RunDir, Stage};
use crate::{backend, eval, train};

const SYNTHETIC_CONFIG: &str = include_str!("../configs/synthetic.toml");

/// Runs the demo in `out` (reusing what an earlier run left there) on `backend` (the built-in
/// config's where none is given) and prints the table.
pub fn run(out: &Path, backend: Option<BackendKind>) -> Result<()> {
    let mut config = Config::parse(SYNTHETIC_CONFIG, "configs/synthetic.toml", out)?;
    if let Some(kind) = backend {
        config.backend = kind;
    }
    config.data.root = out.join("dataset");
    config.data.processed = out.join("processed");
    config.train.output = out.join("runs");
    let spec = SynthSpec::default();
    if config.data.root.join("testinstance_ids.txt").is_file() {
        println!("synth: reusing {}", config.data.root.display());
    } else {
        let frames = generate(&config.data.root, &spec)?;
        println!("synth: {frames} frames -> {}", config.data.root.display());
    }
    let options = preprocess::Options {
        strict: true,
        progress: true,
        overwrite: false,
    };
    let summary = preprocess::run(&config.data, config.model.image_size, options)?;
    println!("preprocess: {summary}");
    train::install_interrupt_handler()?;
    train::train_split(&config.training(), 1, &train::say, train::Existing::Resume)?;
    let report = eval::evaluate(&config.evaluation(), &[1], &eval::Figures::default())?;
    predict_first_test_pair(&config)?;
    let runs = RunDir::new(&config.train.output);
    println!(
        "report: {} (figures in {} and {})",
        runs.report_dir().join("index.html").display(),
        runs.report_dir().display(),
        runs.split_report_dir(1).display()
    );
    println!("\ntest accuracy (%), split 1:\n{}", eval::table(&report));
    Ok(())
}

/// `predict` on the raw crops of the first test pair of split 1, as a user would call it.
fn predict_first_test_pair(config: &Config) -> Result<()> {
    let set = ProcessedSet::open(&config.data.processed)?;
    let first = *set
        .subset(1, Subset::Test, config.seed)?
        .first()
        .context("split 1 of the synthetic set has no test pair")?;
    let sample = &set.samples[first];
    let raw = reader::read(&config.data)?;
    let crops = raw
        .samples
        .iter()
        .find(|r| r.id == sample.id)
        .with_context(|| format!("test pair {} is not in the raw dataset", sample.id))?;
    let DepthSource::Raw { depth, .. } = &crops.depth else {
        anyhow::bail!("test pair {} has no raw depth crop", sample.id);
    };
    let checkpoint = RunDir::new(&config.train.output).best_checkpoint(1, Stage::Fusion);
    let predictor = Predictor::open(
        &checkpoint,
        None,
        None,
        backend::open(backend::DeviceSpec::of(config.backend))?,
    )?;
    let pair = Pair {
        rgb: Some(crops.rgb.clone()),
        depth: Some(DepthInput::raw(depth, None)?),
    };
    let answer = predictor.predict(&pair, 1)?;
    println!(
        "predict: rcfusion predict --checkpoint {} --rgb {} --depth {}\n  → {} ({:.1}%; the pair is a {})",
        checkpoint.display(),
        crops.rgb.display(),
        depth.display(),
        answer.top[0].label,
        100.0 * answer.top[0].probability,
        sample.category
    );
    Ok(())
}
