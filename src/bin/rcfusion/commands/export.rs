//! `rcfusion export`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use rcfusion::backend::BackendKind;
use rcfusion::export::{self, Format};

#[derive(Args)]
pub struct ExportArgs {
    #[command(flatten)]
    model: super::ModelArgs,
    /// onnx: an ONNX model for ONNX Runtime or TensorRT; safetensors: a PyTorch state dict.
    #[arg(long, value_enum)]
    format: Format,
    /// The file to write.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

pub fn exec(args: ExportArgs) -> Result<()> {
    let config = args.model.config()?;
    let (network, info) = args.model.open(config.as_ref(), BackendKind::Flex)?;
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
