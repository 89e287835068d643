//! `rcfusion completions`.

use anyhow::Result;
use clap::{Args, CommandFactory};
use clap_complete::Shell;

#[derive(Args)]
pub struct CompletionsArgs {
    /// The shell to complete for.
    #[arg(value_enum)]
    shell: Shell,
}

pub fn exec<C: CommandFactory>(args: CompletionsArgs) -> Result<()> {
    let mut command = C::command();
    clap_complete::generate(args.shell, &mut command, "rcfusion", &mut std::io::stdout());
    Ok(())
}
