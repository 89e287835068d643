//! `rcfusion check`.

use anyhow::{Result, bail};
use clap::Args;
use rcfusion::check;
use rcfusion::runs::parse_splits;

use super::ConfigArgs;

#[derive(Args)]
pub struct CheckArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Splits the run will train (3, 1-10 or 1,4,7): checked against the dataset's trials,
    /// and the disk and epoch estimates sized for them. Default: every trial, split 1.
    #[arg(long, alias = "split")]
    splits: Option<String>,
    /// Print one JSON object: {"ok", "checks": [{"name", "status", "message"}]}.
    #[arg(long)]
    json: bool,
    /// Skip the timed training step (the epoch estimate).
    #[arg(long)]
    no_timing: bool,
}

pub fn exec(args: CheckArgs) -> Result<()> {
    let config = args.config.load()?;
    let options = check::Options {
        timing: !args.no_timing,
        splits: args.splits.as_deref().map(parse_splits).transpose()?,
    };
    let report = check::run(&config, options);
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{report}");
    }
    if !report.ok {
        bail!("{}: the run cannot start", args.config.config.display());
    }
    Ok(())
}
