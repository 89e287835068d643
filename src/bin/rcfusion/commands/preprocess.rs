//! `rcfusion preprocess`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use rcfusion::config::Config;
use rcfusion::data::preprocess;

#[derive(Args)]
pub struct PreprocessArgs {
    /// TOML config with a [data] section.
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Print one JSON object: {"samples", "classes", "skipped", "splits", "processed",
    /// "written", "found", "selected", "every_nth"}.
    #[arg(long)]
    json: bool,
    /// Fail if anything is skipped.
    #[arg(long)]
    strict: bool,
    /// Remake a processed set that was made with other settings (refused without).
    #[arg(long)]
    overwrite: bool,
}

pub fn exec(args: PreprocessArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let options = preprocess::Options {
        strict: args.strict,
        progress: !args.json,
        overwrite: args.overwrite,
    };
    let summary = preprocess::run(&config.data, config.model.image_size, options)?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!("{summary}");
    }
    Ok(())
}
