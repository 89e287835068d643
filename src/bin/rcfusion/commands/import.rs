//! `rcfusion import`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use rcfusion::backend::{self, BackendKind};
use rcfusion::config::Config;
use rcfusion::data::dataset::read_classes;
use rcfusion::model::checkpoint;
use rcfusion::predict::import_state_dict;

#[derive(Args)]
pub struct ImportArgs {
    /// PyTorch state dict (.pth, .pt or .safetensors).
    #[arg(long, visible_alias = "weights", value_name = "FILE")]
    checkpoint: PathBuf,
    /// TOML config whose [model] section describes the state dict.
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Class names, one per line in class-index order.
    #[arg(long, value_name = "FILE")]
    classes: PathBuf,
    /// Where to write the native checkpoint (.bpk).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Print one JSON object: {"out", "modality", "classes", "image_size"}.
    #[arg(long)]
    json: bool,
}

pub fn exec(args: ImportArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let classes = read_classes(&args.classes)?;
    let device = backend::device(BackendKind::Flex);
    let settings = super::state_dict_settings(&config);
    let (network, info) = import_state_dict(&args.checkpoint, settings, classes, &device)?;
    checkpoint::save(&network, &info, &args.out)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    if args.json {
        return super::print_json(&serde_json::json!({
            "out": args.out,
            "modality": info.network.model.modality.name(),
            "classes": info.classes.len(),
            "image_size": info.network.model.image_size,
        }));
    }
    println!(
        "wrote {} ({} model, {} classes)",
        args.out.display(),
        info.network.model.modality.name(),
        info.classes.len()
    );
    Ok(())
}
