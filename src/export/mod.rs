//! `rcfusion export`: a trained network out to where robots and experiments run models — ONNX
//! (ONNX Runtime, TensorRT) or a PyTorch state dict in safetensors. Both carry the class names,
//! the `[model]` settings and the preprocessing settings the checkpoint holds.

pub mod onnx;
mod proto;
pub mod safetensors;

use std::path::Path;

use anyhow::{Context, Result};

use crate::atomic;
use crate::model::Network;
use crate::model::checkpoint::CheckpointInfo;

/// What `export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// An ONNX model (opset 17) with the preprocessing's normalisation inside.
    Onnx,
    /// A PyTorch state dict with docs/network.md's names, for `scripts/rcfusion_torch.py`.
    Safetensors,
}

/// The metadata both formats carry: `rcfusion.classes` (a JSON list in class-index order),
/// `rcfusion.model` (the `[model]` settings and class count) and `rcfusion.preprocessing`
/// (how `preprocess` made the training images), as JSON.
pub fn metadata(info: &CheckpointInfo) -> Result<Vec<(String, String)>> {
    let mut entries = vec![
        (
            "rcfusion.classes".into(),
            serde_json::to_string(&info.classes)?,
        ),
        (
            "rcfusion.model".into(),
            serde_json::to_string(&info.network.architecture())?,
        ),
    ];
    if let Some(p) = &info.preprocessing {
        entries.push(("rcfusion.preprocessing".into(), serde_json::to_string(p)?));
    }
    Ok(entries)
}

/// Writes `network` as `format` to `out` (under a temporary name, then renamed into place).
pub fn write(network: &Network, info: &CheckpointInfo, format: Format, out: &Path) -> Result<()> {
    let metadata = metadata(info)?;
    let bytes = match format {
        Format::Onnx => onnx::model_bytes(network, info.network.model.image_size, &metadata)?,
        Format::Safetensors => safetensors::file_bytes(network, &metadata)?,
    };
    atomic::write(out, &bytes).with_context(|| format!("cannot write {}", out.display()))
}
