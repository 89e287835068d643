//! `rcfusion check`.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use rcfusion::check;
use rcfusion::config::Config;

#[derive(Args)]
pub struct CheckArgs {
    /// TOML config ([model], [data], [train]).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Print one JSON object: {"ok", "checks": [{"name", "status", "message"}]}.
    #[arg(long)]
    json: bool,
    /// Skip the timed training step (the epoch estimate).
    #[arg(long)]
    no_timing: bool,
}

pub fn exec(args: CheckArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let options = check::Options {
        timing: !args.no_timing,
    };
    let report = check::run(&config, options);
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{report}");
    }
    if !report.ok {
        bail!("{}: the run cannot start", args.config.display());
    }
    Ok(())
}
