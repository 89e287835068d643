//! The native checkpoint: one burnpack file holding the weights, the network config and the
//! class names, so that a checkpoint is all `predict` needs.

use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};
use burn::store::burn_pack::Reader;
use burn::store::{ApplyResult, BurnpackStore, ModuleSnapshot, bridge};
use burn::tensor::Device;

use super::{Network, NetworkConfig};
use crate::atomic;
use crate::data::processed::Settings;

const CONFIG_KEY: &str = "rcfusion.network";
const CLASSES_KEY: &str = "rcfusion.classes";
const PREPROCESSING_KEY: &str = "rcfusion.preprocessing";
const PROVENANCE_KEY: &str = "rcfusion.provenance";
/// SHA-256 of the weights ([`weights_digest`]): a checkpoint whose bytes changed after it was
/// written is refused instead of answering with other weights.
const DIGEST_KEY: &str = "rcfusion.weights_sha256";

/// SHA-256 over every tensor of `module`, in name order: its name, shape and bytes.
fn weights_digest<M: ModuleSnapshot>(module: &M) -> Result<String> {
    use sha2::{Digest, Sha256};
    let mut tensors = module.collect(None, None, true);
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    let mut hasher = Sha256::new();
    for tensor in tensors {
        let name = tensor.name.clone();
        let data =
            bridge::into_data(tensor).map_err(|e| anyhow!("cannot read tensor {name}: {e:?}"))?;
        hasher.update(name.as_bytes());
        hasher.update([0]);
        for d in data.shape().iter() {
            hasher.update((*d as u64).to_le_bytes());
        }
        hasher.update(data.as_bytes());
    }
    Ok(format!("{:x}", hasher.finalize()))
}

/// What travels with the weights.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointInfo {
    pub network: NetworkConfig,
    /// Class names in class-index order.
    pub classes: Vec<String>,
    /// How raw depth crops become the network's input, where known (`predict --depth` uses it).
    pub preprocessing: Option<Settings>,
    /// How the weights were made, where `train` made them.
    pub provenance: Option<Provenance>,
}

/// What a trained checkpoint says of the run that made it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Provenance {
    /// The commit the tool was built from.
    pub commit: String,
    /// The digest of the configuration, as `run.json` records it beside the configuration.
    pub config_digest: String,
}

/// Bytes a stage holds on disk at most while it trains: its best checkpoint, the last epoch's
/// and two step checkpoints (a new one is written before the one before goes), each but the
/// best with its optimizer state of `optimizer_copies` floats a parameter.
pub fn stage_bytes(network: &NetworkConfig, optimizer_copies: usize) -> u64 {
    (network.num_params() * 4 * (4 + 3 * optimizer_copies)) as u64
}

/// A native checkpoint is a burnpack file (`.bpk`).
pub fn is_native(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("bpk"))
}

/// Writes `network` and `info` to `path` atomically (temporary name, then rename).
pub fn save(network: &Network, info: &CheckpointInfo, path: &Path) -> Result<()> {
    if info.classes.len() != info.network.num_classes {
        bail!(
            "{} class names for a {}-class network",
            info.classes.len(),
            info.network.num_classes
        );
    }
    // Weight paths were consumed at init; the checkpoint holds the weights themselves.
    let config_json = serde_json::to_string(&info.network.architecture())?;
    let classes_json = serde_json::to_string(&info.classes)?;
    let preprocessing_json = info
        .preprocessing
        .as_ref()
        .map(serde_json::to_string)
        .transpose()?;
    let provenance_json = info
        .provenance
        .as_ref()
        .map(serde_json::to_string)
        .transpose()?;
    let digest = match network {
        Network::Fusion(net) => weights_digest(net),
        Network::Single { net, .. } => weights_digest(net),
    }?;
    atomic::write_with(path, |tmp| {
        let mut store = BurnpackStore::from_file(tmp)
            .auto_extension(false)
            .overwrite(true)
            .metadata(CONFIG_KEY, config_json)
            .metadata(CLASSES_KEY, classes_json)
            .metadata(DIGEST_KEY, digest.clone());
        if let Some(json) = preprocessing_json {
            store = store.metadata(PREPROCESSING_KEY, json);
        }
        if let Some(json) = provenance_json {
            store = store.metadata(PROVENANCE_KEY, json);
        }
        match network {
            Network::Fusion(net) => net.save_into(&mut store),
            Network::Single { net, .. } => net.save_into(&mut store),
        }
        .map_err(|e| anyhow!("cannot write checkpoint {}: {e}", tmp.display()))
    })
}

/// Reads the config and class names of a checkpoint without loading its weights.
pub fn read_info(path: &Path) -> Result<CheckpointInfo> {
    let reader = Reader::from_file_exact(path).map_err(|e| {
        anyhow!(
            "{} is not a readable rcfusion checkpoint: {e}",
            path.display()
        )
    })?;
    let meta = reader.metadata();
    let field = |key: &str| {
        meta.get(key).ok_or_else(|| {
            anyhow!(
                "{} is a burnpack file but not an rcfusion checkpoint (no `{key}` entry)",
                path.display()
            )
        })
    };
    let network: NetworkConfig = serde_json::from_str(field(CONFIG_KEY)?)
        .with_context(|| format!("{}: unreadable network config", path.display()))?;
    let classes: Vec<String> = serde_json::from_str(field(CLASSES_KEY)?)
        .with_context(|| format!("{}: unreadable class list", path.display()))?;
    if classes.len() != network.num_classes {
        bail!(
            "{}: {} class names for a {}-class network",
            path.display(),
            classes.len(),
            network.num_classes
        );
    }
    let preprocessing = meta
        .get(PREPROCESSING_KEY)
        .map(|json| serde_json::from_str(json))
        .transpose()
        .with_context(|| format!("{}: unreadable preprocessing settings", path.display()))?;
    let provenance = meta
        .get(PROVENANCE_KEY)
        .map(|json| serde_json::from_str(json))
        .transpose()
        .with_context(|| format!("{}: unreadable provenance", path.display()))?;
    Ok(CheckpointInfo {
        network,
        classes,
        preprocessing,
        provenance,
    })
}

/// Fills every weight of `module` from the checkpoint at `path` (parameter identities too, so
/// saved optimizer state still applies).
pub fn fill<M: ModuleSnapshot>(module: &mut M, path: &Path) -> Result<()> {
    let mut store = BurnpackStore::from_file(path)
        .auto_extension(false)
        .allow_partial(true)
        .validate(false);
    let result: ApplyResult = module
        .load_from(&mut store)
        .map_err(|e| anyhow!("cannot read weights from {}: {e}", path.display()))?;
    let mut problems: Vec<String> = result.errors.iter().map(|e| e.to_string()).collect();
    problems.extend(result.missing.iter().map(|(p, _)| format!("missing: {p}")));
    problems.extend(result.unused.iter().map(|p| format!("unexpected: {p}")));
    if !problems.is_empty() {
        bail!(
            "the weights in {} do not fit the network:\n  {}",
            path.display(),
            problems.join("\n  ")
        );
    }
    let reader = Reader::from_file_exact(path)
        .map_err(|e| anyhow!("{} is not a readable checkpoint: {e}", path.display()))?;
    // Checkpoints written before the digest was kept have none to check.
    if let Some(expected) = reader.metadata().get(DIGEST_KEY)
        && weights_digest(module)? != *expected
    {
        bail!(
            "{} is corrupt: its weights changed after it was written (SHA-256 mismatch); use another checkpoint or retrain",
            path.display()
        );
    }
    Ok(())
}

/// Loads a checkpoint: builds the network its config describes and fills every weight.
pub fn load(path: &Path, device: &Device) -> Result<(Network, CheckpointInfo)> {
    let info = read_info(path)?;
    let mut network = info.network.init(device)?;
    match &mut network {
        Network::Fusion(net) => fill(net, path)?,
        Network::Single { net, .. } => fill(net, path)?,
    }
    Ok((network, info))
}
