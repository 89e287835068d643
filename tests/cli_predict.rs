//! `rcfusion predict` and `rcfusion import` as a user runs them.

use crate::common;

use std::path::Path;
use std::process::Output;

use common::{max_abs_diff, rcfusion};

fn stdout_json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

fn probabilities(v: &serde_json::Value) -> Vec<f32> {
    v["probabilities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_f64().unwrap() as f32)
        .collect()
}

/// A case's state dict, `[model]` config and class list, written as a user would have them.
struct Imported {
    _dir: tempfile::TempDir,
    weights: String,
    config: String,
    classes: String,
}

impl Imported {
    fn new(case: &common::Case) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let path = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
        let (weights, config, classes) = (
            path("rcfusion.safetensors"),
            path("model.toml"),
            path("classes.txt"),
        );
        case.write_safetensors(Path::new(&weights));
        case.write_config(Path::new(&config));
        std::fs::write(&classes, case.classes.join("\n")).unwrap();
        Self {
            _dir: dir,
            weights,
            config,
            classes,
        }
    }

    /// `predict` on this state dict with the given images and extra flags.
    fn predict(&self, rgb: &str, normals: &str, extra: &[&str]) -> Output {
        let mut args = vec![
            "predict",
            "--checkpoint",
            &self.weights,
            "--config",
            &self.config,
            "--classes",
            &self.classes,
            "--rgb",
            rgb,
            "--normals",
            normals,
        ];
        args.extend_from_slice(extra);
        rcfusion(&args)
    }
}

#[test]
fn predict_json_gives_pytorch_probabilities_for_imported_weights_and_native_checkpoints() {
    let case = common::case("gru_all_224");
    let files = Imported::new(&case);
    let rgb = case.image(&case.images.rgb[1]);
    let normals = case.image(&case.images.normals[1]);
    let (rgb, normals) = (rgb.to_str().unwrap(), normals.to_str().unwrap());

    let imported = stdout_json(&files.predict(rgb, normals, &["--top-k", "3", "--json"]));
    let expected = &case.expected.probabilities[1];
    let found = probabilities(&imported);
    assert!(
        max_abs_diff(&found, expected) < 1e-4,
        "{found:?} vs {expected:?}"
    );
    let top = imported["top"].as_array().unwrap();
    assert_eq!(top.len(), 3);
    let best = (0..expected.len())
        .max_by(|&a, &b| expected[a].total_cmp(&expected[b]))
        .unwrap();
    assert_eq!(top[0]["label"], case.classes[best].as_str());

    // The same weights as a native checkpoint need nothing but the images.
    let out_dir = tempfile::tempdir().unwrap();
    let native = out_dir.path().join("rcfusion.bpk");
    let import = |flag: &str, out: &Path| {
        stdout_json(&rcfusion(&[
            "import",
            flag,
            &files.weights,
            "--config",
            &files.config,
            "--classes",
            &files.classes,
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]))
    };
    let said = import("--checkpoint", &native);
    assert_eq!(said["out"], native.to_str().unwrap());
    assert_eq!(said["classes"], case.classes.len());
    assert_eq!(said["modality"], "rgbd");
    // --weights, as import called it before, still works.
    let alias = out_dir.path().join("alias.bpk");
    assert_eq!(import("--weights", &alias)["out"], alias.to_str().unwrap());
    let from_native = stdout_json(&rcfusion(&[
        "predict",
        "--checkpoint",
        native.to_str().unwrap(),
        "--rgb",
        rgb,
        "--normals",
        normals,
        "--json",
    ]));
    assert_eq!(probabilities(&from_native), found);
}

#[test]
fn predict_without_config_for_a_state_dict_says_what_is_missing() {
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    case.write_safetensors(&weights);
    let out = rcfusion(&[
        "predict",
        "--checkpoint",
        weights.to_str().unwrap(),
        "--rgb",
        "x.png",
        "--normals",
        "y.png",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--config"), "{err}");
}

#[test]
fn missing_image_is_a_clear_error() {
    let files = Imported::new(&common::case("gru_all_64"));
    let out = files.predict("/nonexistent/rgb.png", "/nonexistent/n.png", &[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/rgb.png"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn corrupt_or_foreign_checkpoints_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("broken.bpk");
    std::fs::write(&corrupt, b"definitely not a burnpack").unwrap();
    let unknown = dir.path().join("weights.onnx");
    std::fs::write(&unknown, b"x").unwrap();
    let missing = dir.path().join("absent.bpk");
    for (path, needle) in [
        (&corrupt, "broken.bpk"),
        (&unknown, "unknown weight format"),
        (&missing, "absent.bpk"),
    ] {
        let out = rcfusion(&[
            "predict",
            "--checkpoint",
            path.to_str().unwrap(),
            "--config",
            common::fixtures()
                .join("parity/model_d8_m6.toml")
                .to_str()
                .unwrap(),
            "--classes",
            common::fixtures()
                .join("parity/classes.txt")
                .to_str()
                .unwrap(),
            "--rgb",
            "a.png",
            "--normals",
            "b.png",
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{needle}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
