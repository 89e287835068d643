//! `rcfusion train`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use rcfusion::config::Config;
use rcfusion::runs::{Invocation, RunDir, parse_splits};
use rcfusion::train::{self, Existing};

#[derive(Args)]
pub struct TrainArgs {
    /// TOML config ([model], [data], [train]).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Splits to train: 3, 1-10 or 1,4,7.
    #[arg(long, alias = "split", default_value = "1")]
    splits: String,
    /// Continue a run from its last checkpoint (an epoch's, or a step checkpoint inside one);
    /// finished stages are kept. Refused where the config changed in a key that changes the
    /// result.
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Train the configured stages again from the start, replacing their checkpoints, state
    /// and metrics. Without --resume or --overwrite, a stage that holds any is refused.
    #[arg(long)]
    overwrite: bool,
}

pub fn exec(args: TrainArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let setup = config.training();
    setup
        .check()
        .with_context(|| format!("config {}", args.config.display()))?;
    let existing = match (args.resume, args.overwrite) {
        (true, _) => Existing::Resume,
        (_, true) => Existing::Overwrite,
        _ => Existing::Refuse,
    };
    let splits = parse_splits(&args.splits)?;
    let runs = RunDir::new(&config.train.output);
    for &split in &splits {
        train::check_existing(&setup, split, existing)?;
        if existing == Existing::Resume {
            same_config_as_recorded(&config, &runs, split)?;
        }
    }
    train::install_interrupt_handler()?;
    let invocation = Invocation::starting(
        std::env::args().collect(),
        splits.clone(),
        config.to_toml()?,
        setup.config_digest.clone(),
        config.backend.name().into(),
        setup.devices.iter().map(|d| d.to_string()).collect(),
    );
    let recorded = runs.record(invocation)?;
    let result = train_splits(&setup, &splits, existing);
    let status = match &result {
        Ok(()) => "finished".to_string(),
        Err(_) if train::interrupted() => "interrupted".to_string(),
        Err(e) => format!("failed: {e:#}"),
    };
    // The run's own error says more than a failure to record it.
    let settled = runs.settle(&recorded, status);
    result?;
    settled
}

fn train_splits(setup: &train::Setup, splits: &[u32], existing: Existing) -> Result<()> {
    for &split in splits {
        for (stage, best) in train::train_split(setup, split, true, existing)? {
            match best {
                Some(best) => println!(
                    "split {split} {}: best validation accuracy {:.1}%",
                    stage.name(),
                    100.0 * best
                ),
                None => println!(
                    "split {split} {}: trained without validation; the last epoch is kept",
                    stage.name()
                ),
            }
        }
    }
    Ok(())
}

/// Refuses to resume `split` with a config that changes the result from the one its latest
/// run recorded.
fn same_config_as_recorded(config: &Config, runs: &RunDir, split: u32) -> Result<()> {
    let Some(text) = runs.recorded_config(split)? else {
        return Ok(());
    };
    let record = runs.run_record();
    let recorded: Config = toml::from_str(&text)
        .with_context(|| format!("{}: the recorded config of split {split}", record.display()))?;
    let changed = config.result_differences(&recorded);
    if !changed.is_empty() {
        bail!(
            "cannot resume split {split}: the config differs from the one its run was started with ({}) in what changes the result:\n  {}\nrestore those keys, or pass --overwrite instead of --resume to train again from the start",
            record.display(),
            changed.join("\n  ")
        );
    }
    Ok(())
}
