//! `rcfusion train`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use rcfusion::config::Config;
use rcfusion::runs::parse_splits;
use rcfusion::train;

#[derive(Args)]
pub struct TrainArgs {
    /// TOML config ([model], [data], [train]).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Splits to train: 3, 1-10 or 1,4,7.
    #[arg(long, alias = "split", default_value = "1")]
    splits: String,
    /// Continue an interrupted run from its last finished epoch (finished stages are kept).
    #[arg(long)]
    resume: bool,
}

pub fn exec(args: TrainArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    config
        .training()
        .check()
        .with_context(|| format!("config {}", args.config.display()))?;
    train::install_interrupt_handler()?;
    for split in parse_splits(&args.splits)? {
        for (stage, best) in train::train_split(&config.training(), split, true, args.resume)? {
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
