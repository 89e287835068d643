//! `rcfusion export`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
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
    /// Print one JSON object: {"out", "format", "modality", "classes", "image_size", "bytes"}.
    #[arg(long)]
    json: bool,
}

pub fn exec(args: ExportArgs) -> Result<()> {
    let config = args.model.config()?;
    let (network, info) = args.model.open(config.as_ref(), BackendKind::Flex)?;
    export::write(&network, &info, args.format, &args.out)?;
    if args.json {
        let bytes = std::fs::metadata(&args.out)
            .with_context(|| format!("cannot read {}", args.out.display()))?
            .len();
        return super::print_json(&serde_json::json!({
            "out": args.out,
            "format": args.format.to_possible_value().map(|v| v.get_name().to_string()),
            "modality": info.network.model.modality.name(),
            "classes": info.classes.len(),
            "image_size": info.network.model.image_size,
            "bytes": bytes,
        }));
    }
    println!(
        "wrote {} ({} model, {} classes, {}² inputs)",
        args.out.display(),
        info.network.model.modality.name(),
        info.classes.len(),
        info.network.model.image_size
    );
    Ok(())
}
