//! `rcfusion demo`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

#[derive(Args)]
pub struct DemoArgs {
    /// Folder for the generated dataset and everything derived from it.
    #[arg(long, value_name = "DIR", default_value = "runs/demo")]
    out: PathBuf,
}

pub fn exec(args: DemoArgs) -> Result<()> {
    rcfusion::demo::run(&args.out)
}
