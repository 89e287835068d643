//! `rcfusion export` against real runtimes: the ONNX model passes `onnx.checker` (full check)
//! and ONNX Runtime's probabilities equal `rcfusion predict --json`'s, and the safetensors
//! state dict holds docs/network.md's names in PyTorch's layout and imports back bit for bit. The
//! networks are the parity fixtures' (GRU, fc and res5-only fusion, RGB-only; 224² and 64²).
//!
//! ONNX Runtime and `onnx` come from PyPI into `target/test-data/venv` (`.ci/run` installs
//! them; `RCFUSION_PYTHON` names another interpreter). In CI a missing runtime is a failure.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use burn::store::ModuleSnapshot;
use common::{Case, ok, rcfusion};
use rcfusion::backend::{self, BackendKind};
use rcfusion::model::Network;
use rcfusion::predict::import_network;

/// The interpreter with `onnxruntime`, `onnx` and numpy, or `None` (a failure in CI) where there is
/// none.
pub fn python() -> Option<PathBuf> {
    common::venv_python("onnxruntime, onnx")
}

/// A parity case by name; `depth_64` is `rgb_64`'s network read as a depth-only model (the
/// same tensors, its stream fed the normals).
fn variant(name: &str) -> Case {
    if name == "depth_64" {
        let mut case = common::case("rgb_64");
        case.model.modality = rcfusion::model::Modality::Depth;
        return case;
    }
    common::case(name)
}

/// `rcfusion export` of `checkpoint` as `format` to `out`; what it printed.
fn export(checkpoint: &Path, format: &str, out: &Path) -> String {
    ok(rcfusion(&[
        "export",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--format",
        format,
        "--out",
        out.to_str().unwrap(),
    ]))
}

/// Images as the ONNX model takes them: `[N, 3, S, S]` pixel values in [0, 1], little-endian
/// f32, written to `path`.
fn pixels(images: &[PathBuf], path: &Path) {
    let mut bytes = Vec::new();
    for image in images {
        let img = image::open(image).unwrap().to_rgb8();
        for c in 0..3 {
            for p in img.pixels() {
                bytes.extend_from_slice(&(p.0[c] as f32 / 255.0).to_le_bytes());
            }
        }
    }
    std::fs::write(path, bytes).unwrap();
}

fn probabilities(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_f64().unwrap() as f32)
        .collect()
}

#[test]
fn onnx_runtime_reproduces_predict_on_every_variant() {
    let Some(python) = python() else { return };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/onnx_run.py");
    for name in [
        "gru_all_224",
        "gru_all_64",
        "fc_all_64",
        "gru_last_64",
        "rgb_64",
        "depth_64",
        // The authors' variant: residual levels, and the GRU as ONNX's with HardSigmoid gates.
        "authors_64",
    ] {
        let case = variant(name);
        let dir = tempfile::tempdir().unwrap();
        let checkpoint = case.write_native(dir.path(), "model");
        let onnx = dir.path().join("model.onnx");
        let said = export(&checkpoint, "onnx", &onnx);
        assert!(said.contains("wrote"), "{said}");
        // --json says the same of the file, which it writes again.
        let said: serde_json::Value = serde_json::from_str(&ok(rcfusion(&[
            "export",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--format",
            "onnx",
            "--out",
            onnx.to_str().unwrap(),
            "--json",
        ])))
        .unwrap();
        assert_eq!(said["format"], "onnx");
        assert_eq!(said["out"], onnx.to_str().unwrap());
        assert_eq!(said["classes"], case.classes.len());
        assert_eq!(said["bytes"], std::fs::metadata(&onnx).unwrap().len());

        // predict's answers, pair by pair.
        let pairs: Vec<(PathBuf, PathBuf)> = (0..2)
            .map(|i| {
                (
                    case.image(&case.images.rgb[i]),
                    case.image(&case.images.normals[i]),
                )
            })
            .collect();
        let expected: Vec<Vec<f32>> = pairs
            .iter()
            .map(|(rgb, normals)| {
                let out = ok(rcfusion(&[
                    "predict",
                    "--checkpoint",
                    checkpoint.to_str().unwrap(),
                    "--rgb",
                    rgb.to_str().unwrap(),
                    "--normals",
                    normals.to_str().unwrap(),
                    "--json",
                ]));
                let v: serde_json::Value = serde_json::from_str(&out).unwrap();
                probabilities(&v["probabilities"])
            })
            .collect();

        // Batch 1 and batch 3 through ONNX Runtime.
        for order in [vec![0usize], vec![0, 1, 0]] {
            let s = case.model.image_size;
            let rgb: Vec<PathBuf> = order.iter().map(|&i| pairs[i].0.clone()).collect();
            let normals: Vec<PathBuf> = order.iter().map(|&i| pairs[i].1.clone()).collect();
            let (rgb_file, depth_file) = (dir.path().join("rgb.f32"), dir.path().join("depth.f32"));
            pixels(&rgb, &rgb_file);
            pixels(&normals, &depth_file);
            let shape = format!("{},3,{s},{s}", order.len());
            let mut args = vec![
                script.to_str().unwrap().to_string(),
                onnx.to_str().unwrap().to_string(),
                "--shape".into(),
                shape,
            ];
            let inputs: Vec<(&str, &Path)> = match case.model.modality.name() {
                "rgb" => vec![("rgb", &rgb_file)],
                "depth" => vec![("depth", &depth_file)],
                _ => vec![("rgb", &rgb_file), ("depth", &depth_file)],
            };
            for (input, file) in &inputs {
                args.push("--input".into());
                args.push(format!("{input}={}", file.display()));
            }
            let out = Command::new(&python).args(&args).output().unwrap();
            let report: serde_json::Value = serde_json::from_str(&ok(out)).unwrap();
            let expected_inputs: Vec<&str> = inputs.iter().map(|(n, _)| *n).collect();
            assert_eq!(
                report["inputs"],
                serde_json::json!(expected_inputs),
                "{name}"
            );
            assert_eq!(
                report["outputs"],
                serde_json::json!(["logits", "probabilities"])
            );
            let classes: Vec<String> =
                serde_json::from_str(report["metadata"]["rcfusion.classes"].as_str().unwrap())
                    .unwrap();
            assert_eq!(classes, case.classes);
            assert!(report["metadata"]["rcfusion.preprocessing"].is_string());
            for (row, &pair) in report["probabilities"]
                .as_array()
                .unwrap()
                .iter()
                .zip(&order)
            {
                let got = probabilities(row);
                let e = got
                    .iter()
                    .zip(&expected[pair])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                assert!(e <= 1e-4, "{name}, batch {}: differs by {e}", order.len());
            }
        }
    }
}

/// Every tensor of a network under its burn path, as bytes.
fn tensors(network: &Network) -> BTreeMap<String, Vec<u8>> {
    let collected = match network {
        Network::Fusion(net) => net.collect(None, None, false),
        Network::Single { net, .. } => net.collect(None, None, false),
    };
    collected
        .into_iter()
        .map(|t| {
            let name = t.name.clone();
            let data = burn::store::bridge::into_data(t).unwrap();
            (name, data.as_bytes().to_vec())
        })
        .collect()
}

#[test]
fn safetensors_holds_the_readme_names_and_imports_back_bit_for_bit() {
    let device = backend::device(BackendKind::Flex);
    for name in [
        "gru_all_64",
        "fc_all_64",
        "gru_last_64",
        "rgb_64",
        "depth_64",
        "authors_64",
    ] {
        let case = variant(name);
        let dir = tempfile::tempdir().unwrap();
        let checkpoint = case.write_native(dir.path(), "model");
        let out = dir.path().join("exported.safetensors");
        export(&checkpoint, "safetensors", &out);

        // The file is the fixture's PyTorch state dict, plus the step counters PyTorch keeps.
        let bytes = std::fs::read(&out).unwrap();
        let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut names: Vec<String> = file.names().into_iter().map(String::from).collect();
        names.sort();
        let mut want: Vec<String> = case.state_dict().into_iter().map(|(n, _, _)| n).collect();
        let counters: Vec<String> = want
            .iter()
            .filter_map(|n| n.strip_suffix(".running_var"))
            .map(|l| format!("{l}.num_batches_tracked"))
            .collect();
        want.extend(counters);
        want.sort();
        assert_eq!(names, want, "{name}");
        for (tensor, shape, values) in case.state_dict() {
            let view = file.tensor(&tensor).unwrap();
            assert_eq!(view.shape(), shape.as_slice(), "{name} {tensor}");
            let expected: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            assert_eq!(view.data(), expected.as_slice(), "{name} {tensor}");
        }
        let (_, metadata) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let metadata = metadata.metadata().clone().unwrap();
        assert_eq!(
            serde_json::from_str::<Vec<String>>(&metadata["rcfusion.classes"]).unwrap(),
            case.classes
        );
        assert!(metadata["rcfusion.model"].contains("\"projection_dim\":8"));

        // Imported again, the network is the one exported, bit for bit.
        let (original, _) = rcfusion::model::checkpoint::load(&checkpoint, &device).unwrap();
        let (back, _) = import_network(&out, &case.model, case.classes.clone(), &device).unwrap();
        assert_eq!(tensors(&back), tensors(&original), "{name}");
    }
}
