//! A configuration trained as a recorded run: the checks before the first split, `run.json`'s
//! record of the invocation, the splits, and the record's final status. `train` runs one
//! configuration so; `sweep` one per grid point.

use anyhow::{Context, Result, bail};

use crate::config::Config;
use crate::runs::{Invocation, RunDir, Stage};
use crate::train::{self, Existing};

/// Trains `splits` of `config` under `existing`, recording the invocation (`argv`, the
/// command line) in the run folder's `run.json`; `observer` hears the steps, epochs and
/// stages as they finish. Returns each split's stages with their best validation accuracy
/// (none without validation). Every split is checked before the first
/// trains, so a long run cannot stop on a refusal after hours. `break_lock` first removes the
/// splits' locks left by holders elsewhere ([`RunDir::break_lock`]).
pub fn train(
    config: &Config,
    splits: &[u32],
    existing: Existing,
    break_lock: bool,
    argv: Vec<String>,
    observer: train::Observer,
) -> Result<Vec<(u32, Stage, Option<f64>)>> {
    let setup = config.training();
    setup.check()?;
    let runs = RunDir::new(&config.train.output);
    if break_lock {
        for &split in splits {
            runs.break_lock(split)?;
        }
    }
    for &split in splits {
        train::check_existing(&setup, split, existing)?;
        if existing == Existing::Resume {
            same_config_as_recorded(config, &runs, split)?;
        }
    }
    let invocation = Invocation::starting(
        argv,
        splits.to_vec(),
        config.to_toml()?,
        setup.config_digest.clone(),
        config.backend.name().into(),
        setup.devices.iter().map(|d| d.to_string()).collect(),
    );
    let recorded = runs.record(invocation)?;
    let result: Result<Vec<_>> = (|| {
        let mut results = Vec::new();
        for &split in splits {
            for (stage, best) in train::train_split(&setup, split, observer, existing)? {
                results.push((split, stage, best));
            }
        }
        Ok(results)
    })();
    let status = match &result {
        Ok(_) => "finished".to_string(),
        Err(_) if train::interrupted() => "interrupted".to_string(),
        Err(e) => format!("failed: {e:#}"),
    };
    // The run's own error says more than a failure to record it.
    let settled = runs.settle(&recorded, status);
    let results = result?;
    settled?;
    Ok(results)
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
