//! Faults a long run meets: SIGKILL at each point of `train` (during a step, while a
//! checkpoint is written, between stages, between splits) and a disk that fills up. After
//! each, `--resume` finds complete checkpoints only and ends where an uninterrupted run ends.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::{failure, ok, rcfusion};

const SPLITS: &str = "1-2";
const STAGES: [&str; 2] = ["rgb", "depth"];

/// A processed synthetic set and a config training two stages on it, under `dir`.
fn prepare(dir: &Path, output: &Path) -> PathBuf {
    common::synth(&dir.join("raw"), 2, 3, 6);
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        format!(
            "seed = 3\n[model]\nimage_size = 64\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
             [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
             [data.augment]\nflip_horizontal = true\nscale = [0.8, 1.25]\n\
             [train]\nstages = [\"rgb\", \"depth\"]\nepochs = 3\nbatch_size = 8\nmulti_start = 1\nvalidation = \"instances\"\noutput = {:?}\n",
            output.to_str().unwrap()
        ),
    )
    .unwrap();
    ok(rcfusion(&[
        "preprocess",
        "--config",
        config.to_str().unwrap(),
    ]));
    config
}

fn train(config: &Path, resume: bool) -> Command {
    let mut command = common::command();
    command.args([
        "train",
        "--config",
        config.to_str().unwrap(),
        "--splits",
        SPLITS,
    ]);
    if resume {
        command.arg("--resume");
    }
    command
}

/// Every epoch's metrics of every split and stage, without the timing.
fn metrics(runs: &Path) -> Vec<serde_json::Value> {
    let mut all = Vec::new();
    for split in 1..=2 {
        for stage in STAGES {
            let path = runs.join(format!("split_{split}/{stage}/metrics.jsonl"));
            let text = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            for line in text.lines() {
                let mut v: serde_json::Value = serde_json::from_str(line).unwrap();
                v.as_object_mut().unwrap().remove("pairs_per_s");
                all.push(v);
            }
        }
    }
    all
}

/// The uninterrupted run's metrics, made once for every test here.
fn straight() -> &'static [serde_json::Value] {
    static RUN: OnceLock<Vec<serde_json::Value>> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        let config = prepare(dir.path(), &runs);
        let out = train(&config, false).output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        metrics(&runs)
    })
}

fn state(runs: &Path, split: u32, stage: &str) -> Option<serde_json::Value> {
    let text =
        std::fs::read_to_string(runs.join(format!("split_{split}/{stage}/state.json"))).ok()?;
    serde_json::from_str(&text).ok()
}

fn finished(runs: &Path, split: u32, stage: &str) -> bool {
    state(runs, split, stage).is_some_and(|s| s["finished"] == true)
}

/// Files under `dir` still under a temporary name.
fn temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                pending.push(path);
            } else if path.extension().is_some_and(|e| e == "tmp") {
                found.push(path);
            }
        }
    }
    found
}

/// Runs `command` until `now` says so, then SIGKILLs it; false when it ended first.
fn kill_when(mut command: Command, mut now: impl FnMut() -> bool) -> bool {
    let mut child: Child = command
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            assert!(status.success(), "training failed before the kill");
            return false;
        }
        if now() {
            child.kill().unwrap();
            child.wait().unwrap();
            return true;
        }
        assert!(Instant::now() < deadline, "the kill point never came");
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// `train --resume` runs to its end with the uninterrupted run's metrics and leaves no
/// temporary file.
fn resumes_to_the_uninterrupted_end(config: &Path, runs: &Path) {
    let out = train(config, true).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(metrics(runs), straight());
    assert!(temporaries(runs).is_empty(), "{:?}", temporaries(runs));
}

/// A fresh run killed where `now` says; then `--resume` must end as the uninterrupted run.
fn killed_then_resumed(mut now: impl FnMut(&Path) -> bool, check: impl Fn(&Path)) {
    // The reference run first, so that it is there to compare with.
    straight();
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    let config = prepare(dir.path(), &runs);
    assert!(
        kill_when(train(&config, false), || now(&runs)),
        "finished before the kill point"
    );
    check(&runs);
    resumes_to_the_uninterrupted_end(&config, &runs);
}

#[test]
fn killed_during_a_step() {
    let mut first_epoch: Option<Instant> = None;
    killed_then_resumed(
        move |runs| {
            // The second epoch of the first stage is under way a moment after the first ended.
            state(runs, 1, "rgb").is_some()
                && first_epoch.get_or_insert_with(Instant::now).elapsed()
                    > Duration::from_millis(150)
        },
        |runs| {
            assert!(
                !finished(runs, 1, "rgb"),
                "the stage finished before the kill"
            )
        },
    );
}

#[test]
fn killed_while_a_checkpoint_is_written() {
    // The reference run first, so that it is there to compare with.
    straight();
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    let config = prepare(dir.path(), &runs);
    // Kill as soon as a temporary file shows, until one kill catches it still there.
    let mut caught = false;
    for attempt in 0..6 {
        let killed = kill_when(train(&config, attempt > 0), || {
            !temporaries(&runs).is_empty()
        });
        if !killed {
            break;
        }
        if !temporaries(&runs).is_empty() {
            caught = true;
            break;
        }
    }
    assert!(caught, "no kill landed while a file was being written");
    resumes_to_the_uninterrupted_end(&config, &runs);
}

#[test]
fn killed_between_stages() {
    killed_then_resumed(
        |runs| finished(runs, 1, "rgb"),
        |runs| assert!(!finished(runs, 1, "depth")),
    );
}

#[test]
fn killed_between_splits() {
    killed_then_resumed(
        |runs| finished(runs, 1, "depth"),
        |runs| assert!(!finished(runs, 2, "rgb")),
    );
}

/// A tmpfs of `size` at `path`, unmounted when dropped; None where this machine does not let
/// the test mount one (a failure under CI=true).
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(path: &Path, size: &str) -> Option<Self> {
        std::fs::create_dir_all(path).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(path)
            .output();
        let why = match out {
            Ok(o) if o.status.success() => return Some(Self(path.to_path_buf())),
            Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
            Err(e) => format!("cannot run mount: {e}"),
        };
        // Named skip on a developer's machine; a failure in CI, which runs as root.
        common::missing_input(&format!(
            "cannot mount a tmpfs here ({why}): the disk-full case is not tested"
        ));
        None
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Fills the file system holding `dir` with one file; returns it.
fn fill(dir: &Path) -> PathBuf {
    use std::io::Write;
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let block = vec![0u8; 1 << 16];
    while f.write_all(&block).is_ok() {}
    let _ = f.flush();
    path
}

#[test]
fn a_full_disk_stops_training_with_the_path_and_the_cause_and_the_run_resumes() {
    // The reference run first, so that it is there to compare with.
    straight();
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    let Some(_disk) = Tmpfs::mount(&runs, "1g") else {
        return;
    };
    let config = prepare(dir.path(), &runs);
    let child = train(&config, false)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Once the first epoch is committed, nothing more fits.
    let deadline = Instant::now() + Duration::from_secs(300);
    while state(&runs, 1, "rgb").is_none() {
        assert!(Instant::now() < deadline, "no epoch finished");
        std::thread::sleep(Duration::from_millis(2));
    }
    let filler = fill(&runs);
    let out = child.wait_with_output().unwrap();
    let err = failure(out);
    assert!(err.contains("No space left on device"), "{err}");
    assert!(
        err.contains(runs.join("split_1").to_str().unwrap()),
        "{err}"
    );
    // What the first epoch committed is whole: its checkpoint answers.
    let saved = state(&runs, 1, "rgb").expect("state.json still reads");
    let weights = runs
        .join("split_1/rgb")
        .join(saved["weights"].as_str().unwrap());
    let image = std::fs::read_dir(dir.path().join("processed/images"))
        .unwrap()
        .flatten()
        .find_map(|d| {
            std::fs::read_dir(d.path())
                .unwrap()
                .flatten()
                .map(|f| f.path())
                .find(|p| p.to_str().unwrap().ends_with("_rgb.png"))
        })
        .unwrap();
    ok(rcfusion(&[
        "predict",
        "--checkpoint",
        weights.to_str().unwrap(),
        "--rgb",
        image.to_str().unwrap(),
        "--json",
    ]));
    std::fs::remove_file(filler).unwrap();
    resumes_to_the_uninterrupted_end(&config, &runs);
}

/// `preprocess` of a small synthetic set under `dir` into `dir/processed`, which must fail;
/// returns its stderr.
fn preprocess_into(dir: &Path) -> String {
    common::synth(&dir.join("raw"), 2, 3, 6);
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        "[data]\nroot = \"raw\"\nprocessed = \"processed\"\n",
    )
    .unwrap();
    failure(rcfusion(&[
        "preprocess",
        "--config",
        config.to_str().unwrap(),
    ]))
}

#[test]
fn a_full_disk_stops_preprocess_with_the_path_and_leaves_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let processed = dir.path().join("processed");
    // Room for about two thirds of the 4.7 MB of images and for every small file: a run
    // that took a failed write for a bad sample would skip the rest and finish "successfully".
    let Some(_disk) = Tmpfs::mount(&processed, "3m") else {
        return;
    };
    let err = preprocess_into(dir.path());
    assert!(err.contains("No space left on device"), "{err}");
    assert!(err.contains(processed.to_str().unwrap()), "{err}");
    assert!(
        temporaries(&processed).is_empty(),
        "{:?}",
        temporaries(&processed)
    );
}

#[test]
fn a_read_only_output_stops_preprocess_with_the_path_and_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    let processed = dir.path().join("processed");
    let Some(_disk) = Tmpfs::mount(&processed, "64m") else {
        return;
    };
    // Root writes through permission bits; a read-only mount stops it.
    let remounted = Command::new("mount")
        .args(["-o", "remount,ro"])
        .arg(&processed)
        .status()
        .unwrap();
    assert!(remounted.success(), "cannot remount the tmpfs read-only");
    let err = preprocess_into(dir.path());
    assert!(err.contains("Read-only file system"), "{err}");
    assert!(err.contains(processed.to_str().unwrap()), "{err}");
}
