//! Loading PyTorch state dicts (`.pth` or `.safetensors`) by key remapping at load time.
//!
//! Every load is checked completely: a tensor the module expects but the file lacks, a tensor
//! the file has but the module does not use, and a tensor of the wrong shape are all collected
//! and reported together, in PyTorch's names and layouts. Nothing is left at random init.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::store::{
    ApplyError, ApplyResult, ModuleSnapshot, ModuleStore, PyTorchToBurnAdapter, PytorchStore,
    SafetensorsStore,
};

use super::fusion::RcFusion;
use super::resnet::ResNet18;

/// torchvision's ImageNet ResNet-18, which the paper starts both streams from.
pub const TORCHVISION_RESNET18: &str = "resnet18-f37072fd.pth";

/// torchvision's `downsample` Sequential indices onto our named fields.
const TORCHVISION: &[(&str, &str)] = &[
    (r"downsample\.0\.", "downsample.conv."),
    (r"downsample\.1\.", "downsample.bn."),
];

/// The fusion state dict's GRU names onto the fused linear maps of `PaperGru`.
const FUSION_GRU: &[(&str, &str)] = &[
    (r"^gru\.weight_ih$", "gru.input.weight"),
    (r"^gru\.bias_ih$", "gru.input.bias"),
    (r"^gru\.weight_hh$", "gru.hidden.weight"),
    (r"^gru\.bias_hh$", "gru.hidden.bias"),
];

/// Wrappers that training scripts put in front of every key.
const WRAPPER_PREFIXES: &str = r"^(module\.|backbone\.)+";

/// The on-disk formats a PyTorch state dict comes in.
enum Source {
    Pytorch(PytorchStore),
    Safetensors(SafetensorsStore),
}

impl Source {
    fn open(path: &Path, remaps: &[(&str, &str)]) -> Result<Self> {
        if !path.is_file() {
            bail!("weight file {} does not exist", path.display());
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        Ok(match ext.as_str() {
            "pth" | "pt" | "bin" | "ckpt" => {
                let mut store = PytorchStore::from_file(path)
                    .allow_partial(true)
                    .validate(false)
                    .map_indices_contiguous(false);
                for (from, to) in remaps {
                    store = store.with_key_remapping(*from, *to);
                }
                Source::Pytorch(store)
            }
            "safetensors" => {
                let mut store = SafetensorsStore::from_file(path)
                    .with_from_adapter(PyTorchToBurnAdapter)
                    .allow_partial(true)
                    .validate(false)
                    .map_indices_contiguous(false);
                for (from, to) in remaps {
                    store = store.with_key_remapping(*from, *to);
                }
                Source::Safetensors(store)
            }
            _ => bail!(
                "{}: unknown weight format (expected .pth, .pt, .bin or .safetensors)",
                path.display()
            ),
        })
    }

    /// Shapes of every tensor in the file, by (remapped) name.
    fn shapes(&mut self) -> Result<BTreeMap<String, Vec<usize>>> {
        let all = match self {
            Source::Pytorch(s) => s.get_all_tensors().map_err(|e| anyhow::anyhow!("{e}"))?,
            Source::Safetensors(s) => s.get_all_tensors().map_err(|e| anyhow::anyhow!("{e}"))?,
        };
        Ok(all
            .iter()
            .map(|(k, t)| (k.clone(), t.shape.to_vec()))
            .collect())
    }

    fn apply<M: ModuleSnapshot>(&mut self, module: &mut M) -> Result<ApplyResult> {
        match self {
            Source::Pytorch(s) => module.load_from(s).map_err(|e| anyhow::anyhow!("{e}")),
            Source::Safetensors(s) => module.load_from(s).map_err(|e| anyhow::anyhow!("{e}")),
        }
    }
}

/// Our parameter path in PyTorch's vocabulary, for messages.
pub fn pytorch_name(path: &str) -> String {
    let mut name = path
        .replace("downsample.conv.", "downsample.0.")
        .replace("downsample.bn.", "downsample.1.")
        .replace("gru.input.weight", "gru.weight_ih")
        .replace("gru.input.bias", "gru.bias_ih")
        .replace("gru.hidden.weight", "gru.weight_hh")
        .replace("gru.hidden.bias", "gru.bias_hh");
    for (burn, torch) in [(".gamma", ".weight"), (".beta", ".bias")] {
        if let Some(stem) = name.strip_suffix(burn) {
            name = format!("{stem}{torch}");
        }
    }
    name
}

/// Linear weights are `[in, out]` here and `[out, in]` in PyTorch; the only rank-2 parameters
/// of these networks are linear weights.
fn pytorch_shape(shape: &[usize]) -> Vec<usize> {
    if shape.len() == 2 {
        vec![shape[1], shape[0]]
    } else {
        shape.to_vec()
    }
}

/// What a successful load did.
#[derive(Debug, Clone)]
pub struct LoadReport {
    /// Number of tensors written into the module.
    pub applied: usize,
    /// File tensors deliberately not used (`fc.*`, `num_batches_tracked`).
    pub ignored: Vec<String>,
}

/// Loads `path` into `module`, failing with a full list of problems unless every parameter of
/// the module was written and every tensor of the file was used or explicitly ignorable.
fn load_checked<M: ModuleSnapshot>(
    module: &mut M,
    path: &Path,
    remaps: &[(&str, &str)],
    ignorable: impl Fn(&str) -> bool,
) -> Result<LoadReport> {
    let mut source = Source::open(path, remaps)?;
    let file_shapes = source
        .shapes()
        .with_context(|| format!("cannot read weights from {}", path.display()))?;
    let expected: BTreeMap<String, Vec<usize>> = module
        .collect(None, None, false)
        .into_iter()
        .map(|t| (t.name.clone(), t.shape.to_vec()))
        .collect();
    let result = source
        .apply(module)
        .with_context(|| format!("cannot load weights from {}", path.display()))?;

    let mut problems = Vec::new();
    // A class list of the wrong length shows as a classifier of another shape: say it plainly.
    if let (Some(file), Some(ours)) = (
        file_shapes.get("classifier.weight"),
        expected.get("classifier.weight"),
    ) && let ([file_k, _], [_, our_k]) = (file.as_slice(), ours.as_slice())
        && file_k != our_k
    {
        problems.push(format!(
            "the state dict's classifier has {file_k} classes, but the class list has {our_k} names"
        ));
    }
    for error in &result.errors {
        problems.push(match error {
            ApplyError::ShapeMismatch {
                path,
                expected,
                found,
            } => format!(
                "wrong shape: {} expected {:?}, found {:?}",
                pytorch_name(path),
                pytorch_shape(expected),
                pytorch_shape(found)
            ),
            other => other.to_string(),
        });
    }
    for (missing, _) in &result.missing {
        let shape = expected.get(missing).map(|s| pytorch_shape(s));
        problems.push(format!(
            "missing: {} (expected shape {:?})",
            pytorch_name(missing),
            shape.unwrap_or_default()
        ));
    }
    let mut ignored = Vec::new();
    for unused in &result.unused {
        if ignorable(unused) {
            ignored.push(unused.clone());
        } else {
            let shape = file_shapes.get(unused).cloned().unwrap_or_default();
            problems.push(format!("unexpected: {unused} {shape:?}"));
        }
    }
    if !problems.is_empty() {
        bail!(
            "{} does not fit the model ({} problem{}):\n  {}",
            path.display(),
            problems.len(),
            if problems.len() == 1 { "" } else { "s" },
            problems.join("\n  ")
        );
    }
    Ok(LoadReport {
        applied: result.applied.len(),
        ignored,
    })
}

fn is_batch_counter(name: &str) -> bool {
    name.ends_with("num_batches_tracked")
}

/// Loads a torchvision ResNet-18 state dict (`resnet18-f37072fd.pth` or the same keys in
/// `.safetensors`, optionally under `backbone.` or `module.`) into one stream. `fc.*` and
/// `num_batches_tracked` are ignored.
pub fn load_backbone(stream: &mut ResNet18, path: &Path) -> Result<LoadReport> {
    verify_named_hash(path)?;
    let mut remaps = vec![(WRAPPER_PREFIXES, "")];
    remaps.extend_from_slice(TORCHVISION);
    load_checked(stream, path, &remaps, |name| {
        name.starts_with("fc.") || is_batch_counter(name)
    })
}

/// The start of a SHA-256 that a torchvision-style file name carries (`resnet18-f37072fd.pth`:
/// `f37072fd`), where it has one.
pub fn named_hash(path: &Path) -> Option<String> {
    let stem = path.file_stem()?.to_str()?;
    let (_, hash) = stem.rsplit_once('-')?;
    let hex = hash.len() >= 6 && hash.bytes().all(|b| b.is_ascii_hexdigit());
    hex.then(|| hash.to_ascii_lowercase())
}

/// The file's SHA-256, in lowercase hex.
pub fn sha256(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let mut file =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher)
        .with_context(|| format!("cannot read {}", path.display()))?;
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Refuses a file whose name carries the start of a SHA-256 that its contents do not have: a
/// partial or wrong download.
pub fn verify_named_hash(path: &Path) -> Result<()> {
    let Some(named) = named_hash(path) else {
        return Ok(());
    };
    let actual = sha256(path)?;
    if !actual.starts_with(&named) {
        bail!(
            "{}: its name says its SHA-256 starts with {named}, but the file's SHA-256 is {actual}: a partial or wrong download; download it again",
            path.display()
        );
    }
    Ok(())
}

/// Loads a whole RCFusion state dict with the names documented in docs/network.md (`rgb.*`,
/// `depth.*`, `proj_rgb.{l}.*`, `proj_depth.{l}.*`, `gru.*`, `classifier.*`, and `fc.*` for
/// the fc-fusion variant).
pub fn load_fusion(model: &mut RcFusion, path: &Path) -> Result<LoadReport> {
    let mut remaps = vec![(r"^module\.", "")];
    remaps.extend_from_slice(TORCHVISION);
    remaps.extend_from_slice(FUSION_GRU);
    load_checked(model, path, &remaps, |name| {
        is_batch_counter(name) || name.starts_with("rgb.fc.") || name.starts_with("depth.fc.")
    })
}

/// Loads a single-modality state dict: `backbone.*` (torchvision names) and `classifier.*`.
pub fn load_single(model: &mut super::SingleStream, path: &Path) -> Result<LoadReport> {
    let mut remaps = vec![(r"^module\.", "")];
    remaps.extend_from_slice(TORCHVISION);
    load_checked(model, path, &remaps, is_batch_counter)
}
