//! One file per subcommand: its arguments and the library call that carries it out.

pub mod bench;
pub mod check;
pub mod demo;
pub mod eval;
pub mod export;
pub mod import;
pub mod predict;
pub mod preprocess;
pub mod serve;
pub mod sweep;
pub mod synth;
pub mod train;

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use rcfusion::backend::BackendKind;
use rcfusion::config::Config;
use rcfusion::model::Network;
use rcfusion::model::checkpoint::CheckpointInfo;
use rcfusion::predict::{StateDictSettings, open_network};
use rcfusion::train::Existing;

/// What a `--config` says about a PyTorch state dict: its `[model]` and `[data]` sections.
fn state_dict_settings(config: &Config) -> StateDictSettings<'_> {
    StateDictSettings {
        model: &config.model,
        data: &config.data,
    }
}

/// What a training command (`train`, `sweep`) does with what an earlier run left behind.
#[derive(Args)]
pub struct ExistingArgs {
    /// Continue from the last checkpoint (an epoch's, or a step checkpoint inside one);
    /// finished stages and grid points are kept. Refused where the config changed in a key
    /// that changes the result.
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Train again from the start, replacing the checkpoints, state and metrics there.
    /// Without --resume or --overwrite, a stage that holds any is refused.
    #[arg(long)]
    overwrite: bool,
    /// Remove the splits' `train.lock` files first, saying whose they were: for a holder on
    /// another host sharing the folder that is known to be gone (a node that died), whose life
    /// cannot be checked from here. A holder on this host that still runs keeps its lock.
    #[arg(long)]
    pub break_lock: bool,
}

impl ExistingArgs {
    pub fn existing(&self) -> Existing {
        Existing::from_flags(self.resume, self.overwrite)
    }
}

/// The trained model a command reads (`predict`, `export`).
#[derive(Args)]
pub struct ModelArgs {
    /// Native checkpoint (.bpk), or a PyTorch state dict (.pth, .safetensors).
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// TOML config: its [model] and [data] sections describe a PyTorch state dict (for
    /// predict, its backend is used too).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Class names, one per line in class-index order (for a PyTorch state dict).
    #[arg(long, value_name = "FILE")]
    classes: Option<PathBuf>,
}

impl ModelArgs {
    /// The config, where one was given.
    fn config(&self) -> Result<Option<Config>> {
        self.config.as_deref().map(Config::load).transpose()
    }

    /// The network and what it is, on `backend`'s device.
    fn open(
        &self,
        config: Option<&Config>,
        backend: BackendKind,
    ) -> Result<(Network, CheckpointInfo)> {
        open_network(
            &self.checkpoint,
            config.map(state_dict_settings),
            self.classes.as_deref(),
            &rcfusion::backend::open(rcfusion::backend::DeviceSpec::of(backend))?,
        )
    }
}
