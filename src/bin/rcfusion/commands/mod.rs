//! One file per subcommand: its arguments and the library call that carries it out.

pub mod bench;
pub mod check;
pub mod completions;
pub mod demo;
pub mod eval;
pub mod export;
pub mod import;
pub mod predict;
pub mod preprocess;
#[cfg(feature = "ros2")]
pub mod ros2;
pub mod serve;
pub mod sweep;
pub mod synth;
pub mod train;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use rcfusion::backend::{self, BackendKind};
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

/// The config a command runs, and the backend that overrides the config's.
#[derive(Args)]
pub struct ConfigArgs {
    /// TOML config ([model], [data], [train]; docs/training.md lists every key).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Backend, overriding the config's `backend`: flex, ndarray or wgpu (cuda in a build
    /// with the cuda feature).
    #[arg(long, value_enum)]
    backend: Option<BackendKind>,
}

impl ConfigArgs {
    /// The config, with `--backend` in place of its backend.
    pub fn load(&self) -> Result<Config> {
        let mut config = Config::load(&self.config)?;
        if let Some(kind) = self.backend {
            config.backend = kind;
            backend::check_devices(kind, &config.devices).with_context(|| {
                format!(
                    "--backend {}: {}'s `devices` are for another backend; remove them or pass devices of this one",
                    kind.name(),
                    self.config.display()
                )
            })?;
        }
        Ok(config)
    }

    /// `--backend` as given, for a command line that runs this one again (`sweep --slurm`).
    pub fn backend_args(&self) -> Vec<String> {
        self.backend
            .map(|kind| vec!["--backend".to_string(), kind.name().to_string()])
            .unwrap_or_default()
    }
}

/// Prints `value` as one line of JSON on stdout.
pub fn print_json(value: &impl serde::Serialize) -> Result<()> {
    println!("{}", serde_json::to_string(value)?);
    Ok(())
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

    /// How `serve` and `ros2` open the model: on their inference thread (a device and its
    /// network stay on the thread that made them), on `backend`, else the config's.
    fn opener(self, backend: Option<BackendKind>) -> Result<rcfusion::serve::Open> {
        let config = self.config()?;
        let kind = backend
            .or(config.as_ref().map(|c| c.backend))
            .unwrap_or_default();
        Ok(Box::new(move || {
            rcfusion::predict::Predictor::open(
                &self.checkpoint,
                config.as_ref().map(state_dict_settings),
                self.classes.as_deref(),
                rcfusion::backend::open(rcfusion::backend::DeviceSpec::of(kind))?,
            )
        }))
    }
}
