//! `rcfusion demo`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use rcfusion::backend::BackendKind;

#[derive(Args)]
pub struct DemoArgs {
    /// Folder for the generated dataset and everything derived from it.
    #[arg(long, value_name = "DIR", default_value = "runs/demo")]
    out: PathBuf,
    /// Backend, in place of the built-in config's flex: flex, ndarray or wgpu (cuda in a
    /// build with the cuda feature).
    #[arg(long, value_enum)]
    backend: Option<BackendKind>,
}

pub fn exec(args: DemoArgs) -> Result<()> {
    rcfusion::demo::run(&args.out, args.backend)
}
