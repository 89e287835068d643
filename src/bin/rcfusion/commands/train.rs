//! `rcfusion train`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use rcfusion::config::Config;
use rcfusion::recorded;
use rcfusion::runs::parse_splits;
use rcfusion::train;

use super::ExistingArgs;

#[derive(Args)]
pub struct TrainArgs {
    /// TOML config ([model], [data], [train]).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Splits to train: 3, 1-10 or 1,4,7.
    #[arg(long, alias = "split", default_value = "1")]
    splits: String,
    #[command(flatten)]
    existing: ExistingArgs,
}

pub fn exec(args: TrainArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    config
        .training()
        .check()
        .with_context(|| format!("config {}", args.config.display()))?;
    let splits = parse_splits(&args.splits)?;
    train::install_interrupt_handler()?;
    recorded::train(
        &config,
        &splits,
        args.existing.existing(),
        args.existing.break_lock,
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
