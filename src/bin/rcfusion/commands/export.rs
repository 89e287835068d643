//! `rcfusion export`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use rcfusion::backend::{self, BackendKind};
use rcfusion::config::Config;
use rcfusion::export::{self, Format};
use rcfusion::predict::open_network;

#[derive(Args)]
pub struct ExportArgs {
    /// Native checkpoint (.bpk), or a PyTorch state dict (.pth, .safetensors).
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// TOML config whose [model] (and [data]) sections describe a PyTorch state dict.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Class names, one per line in class-index order (for a PyTorch state dict).
    #[arg(long, value_name = "FILE")]
    classes: Option<PathBuf>,
    /// onnx: an ONNX model for ONNX Runtime or TensorRT; safetensors: a PyTorch state dict.
    #[arg(long, value_enum)]
    format: Format,
    /// The file to write.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

pub fn exec(args: ExportArgs) -> Result<()> {
    let config = args.config.as_deref().map(Config::load).transpose()?;
    let state_dict = config.as_ref().map(super::state_dict_settings);
    let device = backend::device(BackendKind::Flex);
    let (network, info) = open_network(
        &args.checkpoint,
        state_dict,
        args.classes.as_deref(),
        &device,
    )?;
    export::write(&network, &info, args.format, &args.out)?;
    println!(
        "wrote {} ({} model, {} classes, {}² inputs)",
        args.out.display(),
        info.network.model.modality.name(),
        info.classes.len(),
        info.network.model.image_size
    );
    Ok(())
}
