//! A training run killed mid-way — after an epoch, or between two step checkpoints inside one —
//! and resumed ends where an uninterrupted run ends; a resume refuses a changed config; a second
//! plain `train` refuses to replace a trained stage; every invocation is in `run.json`.

use crate::common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn rcfusion() -> Command {
    common::command()
}

/// A small synthetic set, preprocessed, and a config training its rgb stage with multi-start
/// and gradient clipping.
fn prepare(dir: &Path) -> String {
    prepare_with(
        dir,
        "epochs = 4\nbatch_size = 8\nmulti_start = 2\nclip_grad_norm = 5.0\n",
    )
}

/// [`prepare`] with other `[train]` keys (beside `stages` and `output`).
fn prepare_with(dir: &Path, train: &str) -> String {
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
        format!(
            "seed = 5\n[model]\nimage_size = 64\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
         [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
         [data.augment]\nflip_horizontal = true\nflip_vertical = true\nrotate90 = true\nscale = [0.8, 1.25]\n\
         [train]\nstages = [\"rgb\"]\noutput = \"runs\"\n{}",
            common::in_tuned_regime(train)
        ),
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
/// (The state is written between multi-start's starts and at step checkpoints too.)
fn wait_for_first_epoch(dir: &Path) -> std::path::PathBuf {
    let state = dir.join("runs/split_1/rgb/state.json");
    let epochs_done = || -> Option<u64> {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&state).ok()?).ok()?;
        v["epochs_done"].as_u64()
    };
    let start = Instant::now();
    while epochs_done().unwrap_or(0) == 0 {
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

    // Resuming with a config that changes the result is refused, naming the keys: against
    // the config run.json recorded, and without a record against the checkpoint's [model].
    let changed = std::fs::read_to_string(&c)
        .unwrap()
        .replace("memory = 4\n", "memory = 4\ndropout = 0.1\n")
        .replace("epochs = 4\n", "epochs = 5\n");
    std::fs::write(&c, changed).unwrap();
    let resumed = || {
        common::failure(
            rcfusion()
                .args(["train", "--config", &c, "--resume"])
                .output()
                .unwrap(),
        )
    };
    let err = resumed();
    assert!(
        err.contains("model.dropout: 0.0 → 0.1")
            && err.contains("train.epochs: 4 → 5")
            && err.contains("run.json"),
        "{err}"
    );
    std::fs::remove_file(straight.path().join("runs/run.json")).unwrap();
    let err = resumed();
    assert!(
        err.contains("dropout: 0.0 → 0.1") && err.contains("epoch_4.bpk"),
        "{err}"
    );
}

/// The invocations `run.json` of the run folder under `dir` records.
fn invocations(dir: &Path) -> Vec<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("runs/run.json")).unwrap()).unwrap()
}

/// The SHA-256 of the weights a checkpoint records (over every tensor's name, shape and bytes).
fn weights_digest(path: &Path) -> String {
    let reader = burn::store::burn_pack::Reader::from_file_exact(path).unwrap();
    reader.metadata()["rcfusion.weights_sha256"].clone()
}

#[test]
fn a_second_plain_train_keeps_the_trained_stage_and_overwrite_trains_it_again() {
    let dir = tempfile::tempdir().unwrap();
    let c = prepare_with(dir.path(), "epochs = 1\nbatch_size = 8\n");
    let train = |flags: &[&str]| {
        rcfusion()
            .args(["train", "--config", &c])
            .args(flags)
            .output()
            .unwrap()
    };
    succeeded(train(&[]));
    let stage = dir.path().join("runs/split_1/rgb");
    let best = std::fs::read(stage.join("best.bpk")).unwrap();

    let err = common::failure(train(&[]));
    assert!(
        err.contains(stage.to_str().unwrap())
            && err.contains("best.bpk")
            && err.contains("--resume")
            && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(stage.join("best.bpk")).unwrap(), best);
    assert_eq!(invocations(dir.path()).len(), 1, "a refusal starts no run");

    let (_, err) = succeeded(train(&["--overwrite"]));
    assert!(
        err.contains("--overwrite") && err.contains("replacing") && err.contains("best.bpk"),
        "{err}"
    );
    assert_ne!(std::fs::read(stage.join("best.bpk")).unwrap(), best);
    let err = common::failure(train(&["--resume", "--overwrite"]));
    assert!(err.contains("cannot be used with"), "{err}");

    // Each run is recorded: how it was made and how it ended.
    let runs = invocations(dir.path());
    assert_eq!(runs.len(), 2);
    let last = &runs[1];
    assert_eq!(last["status"], "finished");
    assert_eq!(last["commit"], rcfusion::COMMIT);
    if Path::new(env!("CARGO_MANIFEST_DIR")).join(".git").exists() {
        let commit = rcfusion::COMMIT;
        assert!(
            commit.len() == 40 && commit.bytes().all(|b| b.is_ascii_hexdigit()),
            "{commit}"
        );
    }
    assert_eq!(last["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(last["splits"], serde_json::json!([1]));
    let command: Vec<&str> = last["command"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(
        &command[1..],
        ["train", "--config", c.as_str(), "--overwrite"]
    );
    let config: rcfusion::config::Config =
        toml::from_str(last["config"].as_str().unwrap()).unwrap();
    assert_eq!((config.train.epochs, config.seed), (1, 5));
    assert!(!last["cpu"].as_str().unwrap().is_empty());
    assert!(last["threads"].as_u64().unwrap() >= 1);
    assert_eq!(last["backend"], "flex");
    assert!(last["started"].as_str().unwrap() <= last["ended"].as_str().unwrap());

    // The checkpoint names its commit and config, and eval.json says them.
    let report: serde_json::Value = serde_json::from_str(
        &succeeded(
            rcfusion()
                .args(["eval", "--config", &c, "--json", "--no-figures"])
                .output()
                .unwrap(),
        )
        .0,
    )
    .unwrap();
    let read = &report["checkpoints"][0];
    assert_eq!(read["stage"], "rgb");
    assert_eq!(read["commit"], rcfusion::COMMIT);
    assert_eq!(read["config_digest"], last["config_digest"]);
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("runs/eval.json")).unwrap())
            .unwrap();
    assert_eq!(written["checkpoints"], report["checkpoints"]);
}

/// The step checkpoint `state.json` names, where there is one.
fn step_point(state: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(state).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["within"].is_object().then(|| v["within"].clone())
}

/// Runs `train` (with `flags`) on `config` until `state` names a step checkpoint that `at`
/// accepts, then SIGKILLs it; returns that checkpoint.
fn kill_at(
    config: &str,
    flags: &[&str],
    state: &Path,
    at: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let mut child = rcfusion()
        .args(["train", "--config", config])
        .args(flags)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !step_point(state).is_some_and(|p| at(&p)) {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before the kill point"
        );
        assert!(start.elapsed() < Duration::from_secs(300), "no kill point");
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    step_point(state).expect("killed inside an epoch")
}

#[test]
fn kills_between_step_checkpoints_resume_to_the_uninterrupted_result() {
    // 28 training pairs in batches of 4: 7 steps an epoch, a step checkpoint every 2; the
    // first epoch tries two starts.
    let train = "epochs = 2\nbatch_size = 4\ncheckpoint_every_steps = 2\nmulti_start = 2\n";
    let straight = tempfile::tempdir().unwrap();
    let c = prepare_with(straight.path(), train);
    succeeded(rcfusion().args(["train", "--config", &c]).output().unwrap());

    let killed = tempfile::tempdir().unwrap();
    let c2 = prepare_with(killed.path(), train);
    let state = killed.path().join("runs/split_1/rgb/state.json");
    // Inside the second start, the first one done; then inside the second epoch.
    let point = kill_at(&c2, &[], &state, |p| p["start"] == 1);
    assert!(point["steps"].as_u64().unwrap() % 2 == 0, "{point}");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    assert_eq!(saved["starting"]["scores"].as_array().unwrap().len(), 1);
    let point = kill_at(&c2, &["--resume"], &state, |p| p["epoch"] == 1);
    let steps = point["steps"].as_u64().unwrap();
    assert!(steps % 2 == 0 && steps < 7, "{point}");

    let err = resume(&c2);
    assert!(err.contains("resuming epoch 2 after step"), "{err}");
    assert_eq!(metrics(killed.path()), metrics(straight.path()));
    let best = |d: &Path| weights_digest(&d.join("runs/split_1/rgb/best.bpk"));
    assert_eq!(best(killed.path()), best(straight.path()));
    let starts = |d: &Path| {
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(d.join("runs/split_1/rgb/state.json")).unwrap(),
        )
        .unwrap();
        v["starts"].clone()
    };
    assert_eq!(starts(killed.path()), starts(straight.path()));
    // The step checkpoints and the kept start are gone once their epoch is committed.
    let left: Vec<String> = std::fs::read_dir(killed.path().join("runs/split_1/rgb"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("step") || n.starts_with("start"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    // The killed runs are recorded as interrupted (found dead by the next), the last finished.
    let status: Vec<serde_json::Value> = invocations(killed.path())
        .iter()
        .map(|e| e["status"].clone())
        .collect();
    assert_eq!(status, ["interrupted", "interrupted", "finished"]);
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
    assert_eq!(invocations(dir.path())[0]["status"], "interrupted");
    resume(&c);
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    assert_eq!(state["finished"], true);
    assert_eq!(invocations(dir.path())[1]["status"], "finished");
}
