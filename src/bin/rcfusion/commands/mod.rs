//! One file per subcommand: its arguments and the library call that carries it out.

pub mod bench;
pub mod check;
pub mod demo;
pub mod eval;
pub mod export;
pub mod import;
pub mod predict;
pub mod preprocess;
pub mod synth;
pub mod train;

use rcfusion::config::Config;
use rcfusion::predict::StateDictSettings;

/// What a `--config` says about a PyTorch state dict: its `[model]` and `[data]` sections.
fn state_dict_settings(config: &Config) -> StateDictSettings<'_> {
    StateDictSettings {
        model: &config.model,
        data: &config.data,
    }
}
