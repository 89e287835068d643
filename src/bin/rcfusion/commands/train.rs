//! `rcfusion train`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use rcfusion::config::Config;
use rcfusion::recorded;
use rcfusion::runs::parse_splits;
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
    /// Remove the splits' `train.lock` files first, saying whose they were: for a holder on
    /// another host sharing the folder that is known to be gone (a node that died), whose life
    /// cannot be checked from here. A holder on this host that still runs keeps its lock.
    #[arg(long)]
    break_lock: bool,
}

pub fn exec(args: TrainArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    config
        .training()
        .check()
        .with_context(|| format!("config {}", args.config.display()))?;
    let existing = Existing::from_flags(args.resume, args.overwrite);
    let splits = parse_splits(&args.splits)?;
    train::install_interrupt_handler()?;
    recorded::train(
        &config,
        &splits,
        existing,
        args.break_lock,
        std::env::args().collect(),
        |split, stage, best| match best {
            Some(best) => println!(
                "split {split} {}: best validation accuracy {:.1}%",
                stage.name(),
                100.0 * best
            ),
            None => println!(
                "split {split} {}: trained without validation; the last epoch is kept",
                stage.name()
            ),
        },
    )
}
