//! Test support: the parity fixtures written by `scripts/make_parity_fixtures.py`, their weight
//! generator, and PyTorch-named state dicts built from them.

pub mod slurm;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use rcfusion::model::ModelConfig;
use serde::Deserialize;

/// `[train]` keys, with the regime these tests' thresholds and expectations were set under
/// added where `train` does not set the key: the PyTorch reading of RMSprop, one start, model
/// selection on a held-out instance, the fusion stage's streams from the stage checkpoints, and
/// max-norm on every column of the GRU and the classifier. The crate's defaults are the paper's
/// run (docs/protocol.md), which is not what a two-minute synthetic test is tuned for.
pub fn in_tuned_regime(train: &str) -> String {
    let regime = [
        ("momentum", "0.9"),
        ("alpha", "0.99"),
        ("epsilon", "1e-5"),
        ("multi_start", "1"),
        ("validation", "\"instances\""),
        ("fusion_init", "\"stages\""),
        (
            "max_norm_axes",
            "{ gru_input = \"columns\", gru_recurrent = \"columns\", classifier = \"columns\" }",
        ),
    ];
    let mut keys = train.to_string();
    if !keys.is_empty() && !keys.ends_with('\n') {
        keys.push('\n');
    }
    for (key, value) in regime {
        let set = train
            .lines()
            .any(|line| line.split('=').next().is_some_and(|k| k.trim() == key));
        if !set {
            keys.push_str(&format!("{key} = {value}\n"));
        }
    }
    keys
}

/// The binary, on the default convolution plans: tuning would time plans against each other
/// and let the winners' rounding differ from one process to the next (tests/tune.rs tests it
/// with a cache of its own).
pub fn command() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_rcfusion"));
    command.env("RCFUSION_TUNE", "off");
    command
}

/// The binary with `args`, run to its end.
pub fn rcfusion(args: &[&str]) -> Output {
    command().args(args).output().expect("binary runs")
}

/// The stdout of a run that must have succeeded (both streams shown where it did not).
pub fn ok(out: Output) -> String {
    assert!(
        out.status.success(),
        "failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The stderr of a run that must have failed, and without a panic.
pub fn failure(out: Output) -> String {
    assert!(
        !out.status.success(),
        "should have failed: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!err.contains("panicked"), "{err}");
    err
}

/// A test input that is not on this machine: a failure in CI, where `.ci/run` installs every
/// one, and a named skip elsewhere (a developer's machine without the packages).
pub fn missing_input(what: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{what}; .ci/run installs it, so CI must have it"
    );
    eprintln!("skipping: {what}");
}

/// Sends SIGTERM to `child`.
pub fn sigterm(child: &std::process::Child) {
    let pid = child.id().to_string();
    let sent = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(sent.success(), "kill -TERM {pid}");
}

/// The CI venv's interpreter (`target/test-data/venv`, or `RCFUSION_PYTHON`) where it can
/// import `module`, or `None` (a failure in CI) where it cannot.
pub fn venv_python(module: &str) -> Option<PathBuf> {
    let path = std::env::var_os("RCFUSION_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR")).join("target/test-data/venv/bin/python")
        });
    let imports = path.is_file()
        && Command::new(&path)
            .args(["-c", &format!("import {module}")])
            .output()
            .is_ok_and(|o| o.status.success());
    if imports {
        return Some(path);
    }
    missing_input(&format!(
        "no Python with `{module}` at {} (run .ci/run to install it)",
        path.display()
    ));
    None
}

/// `rcfusion synth` of a small dataset of `categories` × `instances` × `frames` into `out`.
pub fn synth(out: &Path, categories: u32, instances: u32, frames: u32) {
    ok(rcfusion(&[
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--categories",
        &categories.to_string(),
        "--instances",
        &instances.to_string(),
        "--frames",
        &frames.to_string(),
    ]));
}

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

#[derive(Deserialize)]
pub struct Parity {
    pub cases: Vec<Case>,
}

#[derive(Deserialize)]
pub struct Case {
    pub name: String,
    pub model: ModelConfig,
    pub classes: Vec<String>,
    pub images: Images,
    pub weights: Weights,
    pub expected: Expected,
}

#[derive(Deserialize)]
pub struct Images {
    pub rgb: Vec<String>,
    pub normals: Vec<String>,
}

#[derive(Deserialize)]
pub struct Weights {
    pub seed: u64,
    pub tensors: Vec<TensorSpec>,
}

#[derive(Deserialize, Clone)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: f64,
    pub scale: f64,
}

#[derive(Deserialize)]
pub struct Expected {
    pub rgb_levels: Option<Vec<Vec<Vec<f64>>>>,
    pub depth_levels: Option<Vec<Vec<Vec<f64>>>>,
    pub states: Option<Vec<Vec<Vec<f64>>>>,
    pub logits: Vec<Vec<f64>>,
    pub probabilities: Vec<Vec<f64>>,
}

pub fn parity() -> Parity {
    let path = fixtures().join("parity/parity.json");
    let text = std::fs::read_to_string(&path).expect("parity fixture present");
    serde_json::from_str(&text).expect("parity fixture parses")
}

pub fn case(name: &str) -> Case {
    parity()
        .cases
        .into_iter()
        .find(|c| c.name == name)
        .unwrap_or_else(|| panic!("no parity case {name}"))
}

impl Case {
    pub fn image(&self, rel: &str) -> PathBuf {
        fixtures().join("parity").join(rel)
    }

    /// The case's state dict as (name, PyTorch shape, values), in manifest order.
    pub fn state_dict(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        self.weights
            .tensors
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let n = t.shape.iter().product();
                let values = generated(self.weights.seed, i as u64, n, t.offset, t.scale);
                (t.name.clone(), t.shape.clone(), values)
            })
            .collect()
    }

    /// Writes the state dict as a PyTorch-named `.safetensors` file.
    pub fn write_safetensors(&self, path: &Path) {
        write_safetensors(&self.state_dict(), path);
    }

    /// The case's weights as a native checkpoint, `name`.bpk under `dir`, made by `rcfusion
    /// import` from the state dict, `[model]` config and class list it writes beside it.
    pub fn write_native(&self, dir: &Path, name: &str) -> PathBuf {
        let weights = dir.join(format!("{name}.safetensors"));
        let config = dir.join(format!("{name}.toml"));
        let classes = dir.join(format!("{name}_classes.txt"));
        self.write_safetensors(&weights);
        self.write_config(&config);
        std::fs::write(&classes, self.classes.join("\n")).unwrap();
        let out = dir.join(format!("{name}.bpk"));
        let path = |p: &Path| p.to_str().unwrap().to_string();
        ok(rcfusion(&[
            "import",
            "--weights",
            &path(&weights),
            "--config",
            &path(&config),
            "--classes",
            &path(&classes),
            "--out",
            &path(&out),
        ]));
        out
    }

    /// Writes the `[model]` config that describes the case's state dict.
    pub fn write_config(&self, path: &Path) {
        let m = &self.model;
        let text = format!(
            "backend = \"flex\"\n[model]\nprojection_dim = {}\nmemory = {}\nimage_size = {}\n\
             fusion = \"{}\"\nlevels = \"{}\"\nmodality = \"{}\"\n",
            m.projection_dim,
            m.memory,
            m.image_size,
            toml::Value::try_from(m.fusion).unwrap().as_str().unwrap(),
            toml::Value::try_from(m.levels).unwrap().as_str().unwrap(),
            m.modality.name()
        );
        std::fs::write(path, text).unwrap();
    }
}

pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The fixture generator: offset + scale · (2u − 1) in f64, u with 24 bits, stored as f32.
pub fn generated(seed: u64, index: u64, n: usize, offset: f64, scale: f64) -> Vec<f32> {
    let key = (seed << 52) | (index << 32);
    (0..n as u64)
        .map(|i| {
            let u = (splitmix64(key + i) >> 40) as f64 / (1u64 << 24) as f64;
            (offset + scale * (2.0 * u - 1.0)) as f32
        })
        .collect()
}

pub fn write_safetensors(tensors: &[(String, Vec<usize>, Vec<f32>)], path: &Path) {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            let view =
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b)
                    .expect("consistent tensor");
            (name.clone(), view)
        })
        .collect();
    safetensors::serialize_to_file(views, None::<HashMap<String, String>>, path)
        .expect("write safetensors");
}

/// Largest absolute difference between two equally shaped nested arrays, flattened.
pub fn max_abs_diff(found: &[f32], expected: &[f64]) -> f64 {
    assert_eq!(found.len(), expected.len(), "length mismatch");
    found
        .iter()
        .zip(expected)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max)
}

/// Largest difference relative to the reference's own scale (for unnormalised activations).
pub fn max_rel_diff(found: &[f32], expected: &[f64]) -> f64 {
    let scale = expected.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    max_abs_diff(found, expected) / scale
}

pub fn flat2(v: &[Vec<f64>]) -> Vec<f64> {
    v.iter().flatten().copied().collect()
}

pub fn flat3(v: &[Vec<Vec<f64>>]) -> Vec<f64> {
    v.iter().flatten().flatten().copied().collect()
}
