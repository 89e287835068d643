//! A checkpoint that is truncated, corrupted, of another network or of another class list is
//! refused by `eval` and `predict`, saying which, and never answers.

use crate::common;

use std::path::{Path, PathBuf};

use common::{failure, ok, rcfusion};
use rcfusion::backend::{self, BackendKind};
use rcfusion::model::checkpoint;

/// A synthetic set with a one-epoch rgb stage trained on it.
fn trained(dir: &Path) -> PathBuf {
    common::synth(&dir.join("raw"), 2, 3, 4);
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        "seed = 2\n[model]\nimage_size = 64\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
         [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
         [train]\nstages = [\"rgb\"]\nepochs = 1\nbatch_size = 8\nmulti_start = 1\nvalidation = \"instances\"\noutput = \"runs\"\n",
    )
    .unwrap();
    let c = config.to_str().unwrap();
    ok(rcfusion(&["preprocess", "--config", c]));
    ok(rcfusion(&["train", "--config", c]));
    config
}

fn any_rgb_image(processed: &Path) -> PathBuf {
    let manifest: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(processed.join("manifest.json")).unwrap())
            .unwrap();
    processed.join(manifest[0]["rgb"].as_str().unwrap())
}

#[test]
fn damaged_and_foreign_checkpoints_are_refused_by_eval_and_predict() {
    let dir = tempfile::tempdir().unwrap();
    let config = trained(dir.path());
    let c = config.to_str().unwrap();
    let best = dir.path().join("runs/split_1/rgb/best.bpk");
    let image = any_rgb_image(&dir.path().join("processed"));
    let good = std::fs::read(&best).unwrap();
    let eval = || rcfusion(&["eval", "--config", c, "--splits", "1", "--json"]);
    let predict = || {
        rcfusion(&[
            "predict",
            "--checkpoint",
            best.to_str().unwrap(),
            "--rgb",
            image.to_str().unwrap(),
            "--json",
        ])
    };
    ok(eval());
    ok(predict());
    let reports = [
        dir.path().join("runs/eval.json"),
        dir.path().join("runs/eval.md"),
    ];

    let device = backend::device(BackendKind::Flex);
    let (network, info) = checkpoint::load(&best, &device).unwrap();
    let renamed = dir.path().join("renamed.bpk");
    let mut other_names = info.clone();
    other_names.classes.reverse();
    checkpoint::save(&network, &other_names, &renamed).unwrap();
    // A fusion network's checkpoint where the rgb stage's should be.
    let fusion =
        std::fs::read(common::case("gru_all_64").write_native(dir.path(), "fusion")).unwrap();
    // The same metadata over other bytes in the weights.
    let mut flipped = good.clone();
    for i in [good.len() / 2, 3 * good.len() / 4, good.len() - 64] {
        flipped[i] ^= 0x5a;
    }
    let cases: Vec<(&str, Vec<u8>, &str, &str)> = vec![
        (
            "truncated",
            good[..good.len() / 2].to_vec(),
            "not a readable rcfusion checkpoint",
            "not a readable rcfusion checkpoint",
        ),
        ("flipped bytes", flipped, "is corrupt", "is corrupt"),
        (
            "empty",
            Vec::new(),
            "not a readable rcfusion checkpoint",
            "not a readable rcfusion checkpoint",
        ),
        (
            "another network",
            fusion,
            "is a `rgbd` checkpoint, not the rgb stage's `rgb`",
            "",
        ),
        (
            "another class list",
            std::fs::read(&renamed).unwrap(),
            "was trained on other classes (the same number of classes, but class 0",
            "",
        ),
    ];
    for (what, bytes, eval_says, predict_says) in cases {
        for r in &reports {
            let _ = std::fs::remove_file(r);
        }
        std::fs::write(&best, &bytes).unwrap();
        let out = eval();
        assert!(
            out.stdout.is_empty(),
            "{what}: eval answered {}",
            String::from_utf8_lossy(&out.stdout)
        );
        let err = failure(out);
        assert!(err.contains(eval_says), "{what}: {err}");
        assert!(err.contains("best.bpk"), "{what}: {err}");
        assert!(
            reports.iter().all(|r| !r.exists()),
            "{what}: eval wrote a report"
        );
        if !predict_says.is_empty() {
            let out = predict();
            assert!(out.stdout.is_empty(), "{what}: predict answered");
            let err = failure(out);
            assert!(
                err.contains(predict_says) && err.contains("best.bpk"),
                "{what}: {err}"
            );
        }
    }
    std::fs::write(&best, &good).unwrap();
    ok(eval());
}
