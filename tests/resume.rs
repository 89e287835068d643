//! A training run killed mid-way and resumed ends where an uninterrupted run ends (with
//! multi-start and gradient clipping on), and a resume refuses a changed model.

use crate::common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn rcfusion() -> Command {
    common::command()
}

fn prepare(dir: &Path) -> String {
    let raw = dir.join("raw");
    let status = rcfusion()
        .args([
            "synth",
            "--out",
            raw.to_str().unwrap(),
            "--categories",
            "2",
            "--instances",
            "3",
            "--frames",
            "8",
        ])
        .status()
        .unwrap();
    assert!(status.success());
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        "seed = 5\n[model]\nimage_size = 64\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
         [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
         [data.augment]\nflip_horizontal = true\nflip_vertical = true\nrotate90 = true\nscale = [0.8, 1.25]\n\
         [train]\nstages = [\"rgb\"]\nepochs = 4\nbatch_size = 8\noutput = \"runs\"\n\
         multi_start = 2\nclip_grad_norm = 5.0\n",
    )
    .unwrap();
    let c = config.to_str().unwrap().to_string();
    assert!(
        rcfusion()
            .args(["preprocess", "--config", &c])
            .status()
            .unwrap()
            .success()
    );
    c
}

/// Waits until the first epoch of the rgb stage under `dir` has been committed.
fn wait_for_first_epoch(dir: &Path) -> std::path::PathBuf {
    let state = dir.join("runs/split_1/rgb/state.json");
    let start = Instant::now();
    while !state.is_file() {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no epoch finished"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    state
}

/// A finished command that must have succeeded; returns its stdout and stderr.
fn succeeded(out: std::process::Output) -> (String, String) {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    (String::from_utf8(out.stdout).unwrap(), err)
}

/// `rcfusion train --config c --resume`, which must succeed; returns its stderr.
fn resume(c: &str) -> String {
    succeeded(
        rcfusion()
            .args(["train", "--config", c, "--resume"])
            .output()
            .unwrap(),
    )
    .1
}

/// Everything in the metrics but the timing.
fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("runs/split_1/rgb/metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("pairs_per_s");
            v
        })
        .collect()
}

#[test]
fn resume_after_a_kill_reaches_the_uninterrupted_result() {
    let straight = tempfile::tempdir().unwrap();
    let c = prepare(straight.path());
    assert!(
        rcfusion()
            .args(["train", "--config", &c])
            .status()
            .unwrap()
            .success()
    );

    let killed = tempfile::tempdir().unwrap();
    let c2 = prepare(killed.path());
    let mut child = rcfusion().args(["train", "--config", &c2]).spawn().unwrap();
    let state = wait_for_first_epoch(killed.path());
    child.kill().unwrap();
    child.wait().unwrap();
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    assert_eq!(
        saved["finished"], false,
        "the run finished before it could be killed"
    );

    assert!(resume(&c2).contains("resuming after epoch"));
    assert_eq!(metrics(killed.path()), metrics(straight.path()));
    // The selected checkpoints compute the same thing (their files differ only in parameter ids).
    let answer = |d: &Path| {
        let manifest: Vec<serde_json::Value> = serde_json::from_str(
            &std::fs::read_to_string(d.join("processed/manifest.json")).unwrap(),
        )
        .unwrap();
        let image = d
            .join("processed")
            .join(manifest[0]["rgb"].as_str().unwrap());
        let ckpt = d.join("runs/split_1/rgb/best.bpk");
        let out = rcfusion()
            .args([
                "predict",
                "--checkpoint",
                ckpt.to_str().unwrap(),
                "--rgb",
                image.to_str().unwrap(),
                "--json",
            ])
            .output()
            .unwrap();
        succeeded(out).0
    };
    assert_eq!(answer(killed.path()), answer(straight.path()));

    // Multi-start tried two initialisations for one epoch each and went on with the better.
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(straight.path().join("runs/split_1/rgb/state.json")).unwrap(),
    )
    .unwrap();
    let starts: Vec<f64> = state["starts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(starts.len(), 2, "{state}");
    let first = metrics(straight.path())[0]["validation_accuracy"]
        .as_f64()
        .unwrap();
    assert_eq!(first, starts.iter().cloned().fold(f64::MIN, f64::max));

    // Resuming with other [model] settings is refused, naming what changed.
    let changed = std::fs::read_to_string(&c)
        .unwrap()
        .replace("memory = 4\n", "memory = 4\ndropout = 0.1\n");
    std::fs::write(&c, changed).unwrap();
    let out = rcfusion()
        .args(["train", "--config", &c, "--resume"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("dropout: 0.4 → 0.1") && err.contains("epoch_4.bpk"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn ctrl_c_stops_cleanly_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let c = prepare(dir.path());
    let child = rcfusion()
        .args(["train", "--config", &c])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let state = wait_for_first_epoch(dir.path());
    let sent = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "an interrupted run must not report success"
    );
    assert!(
        err.contains("interrupted") && err.contains("--resume") && !err.contains("panicked"),
        "{err}"
    );
    resume(&c);
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    assert_eq!(state["finished"], true);
}
