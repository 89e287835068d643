//! What a user watches: TensorBoard's reader on the event files `train` writes (across a kill
//! and `--resume`), `eval`'s `report/index.html` drawn by a real Chromium, progress drawn on a
//! terminal and absent on a pipe, and the command line's shared vocabulary (`--splits`,
//! `--backend`, `--json`, `-q`, `completions`).

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{failure, ok, rcfusion};
use serde_json::Value;

/// A synthetic set of `categories` × 3 instances × `frames`, preprocessed at 32², and a config
/// training `stages` with the `[train]` keys `train`; the config's path.
fn prepare(dir: &Path, categories: u32, frames: u32, top: &str, train: &str) -> String {
    let raw = dir.join("raw");
    common::synth(&raw, categories, 3, frames);
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        format!(
            "seed = 11\n{top}[model]\nimage_size = 32\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
             [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
             [train]\noutput = \"runs\"\n{}",
            common::in_tuned_regime(train)
        ),
    )
    .unwrap();
    let c = config.to_str().unwrap().to_string();
    ok(rcfusion(&["preprocess", "--config", &c]));
    c
}

/// Every scalar and text summary TensorBoard's own reader finds in `dir`:
/// {"scalars": {tag: [[step, value], ...]}, "text": {tag: [text, ...]}, "files": n}.
const READ_BACK: &str = r#"
import json, os, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0, "tensors": 0})
acc.Reload()
tags = acc.Tags()
print(json.dumps({
    "scalars": {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in tags["scalars"]},
    "text": {t: [e.tensor_proto.string_val[0].decode() for e in acc.Tensors(t)] for t in tags["tensors"]},
    "files": sum("tfevents" in f for f in os.listdir(sys.argv[1])),
}))
"#;

/// One `-v` step line: (TensorBoard step, loss, learning rate).
fn step_line(line: &str) -> Option<(u64, f64, f64)> {
    let rest = line.strip_prefix("split 1 rgb epoch ")?;
    let (_, rest) = rest.split_once(" step ")?;
    let (step, rest) = rest.split_once(": loss ")?;
    let (loss, rest) = rest.split_once(", learning rate ")?;
    let (lr, _) = rest.split_once(", ")?;
    Some((step.parse().ok()?, loss.parse().ok()?, lr.parse().ok()?))
}

fn state(dir: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("runs/split_1/rgb/state.json")).ok()?)
        .ok()
}

/// The value TensorBoard holds for `value`: event files store 32-bit floats.
fn as_logged(value: f64) -> f32 {
    value as f32
}

#[test]
fn tensorboard_reads_back_every_step_and_epoch_the_run_reported_across_a_kill_and_resume() {
    let Some(python) = common::venv_python("tensorboard") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let c = prepare(
        dir.path(),
        2,
        8,
        "",
        "stages = [\"rgb\"]\nepochs = 3\nbatch_size = 4\ncheckpoint_every_steps = 1\n",
    );
    // The first run is killed inside its second epoch, after a step checkpoint.
    let first_log = dir.path().join("first.log");
    let mut first = common::command()
        .args(["train", "--config", &c, "-v"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&first_log).unwrap())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    while !state(dir.path()).is_some_and(|s| s["epochs_done"] == 1 && s["within"]["steps"] == 1) {
        assert!(Instant::now() < deadline, "the second epoch never started");
        assert!(first.try_wait().unwrap().is_none(), "train ended early");
        std::thread::sleep(Duration::from_millis(2));
    }
    first.kill().unwrap();
    first.wait().unwrap();
    let resumed = common::command()
        .args(["train", "--config", &c, "--resume", "-v", "--json"])
        .output()
        .unwrap();
    let json_lines = ok(resumed.clone());

    // What the two runs reported per step; the resumed run's report of a step replaces the
    // killed run's.
    let mut reported = BTreeMap::new();
    for text in [
        std::fs::read_to_string(&first_log).unwrap(),
        String::from_utf8_lossy(&resumed.stderr).into_owned(),
    ] {
        for (step, loss, lr) in text.lines().filter_map(step_line) {
            reported.insert(step, (loss, lr));
        }
    }
    let stage_dir = dir.path().join("runs/split_1/rgb");
    let metrics: Vec<Value> = std::fs::read_to_string(stage_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(metrics.len(), 3);
    let steps_per_epoch = reported.len() as u64 / 3;
    assert_eq!(reported.len() as u64, 3 * steps_per_epoch, "{reported:?}");
    assert_eq!(
        reported.keys().copied().collect::<Vec<_>>(),
        (1..=3 * steps_per_epoch).collect::<Vec<_>>()
    );

    let out = Command::new(&python)
        .args(["-c", READ_BACK, stage_dir.to_str().unwrap()])
        .output()
        .unwrap();
    let logged: Value = serde_json::from_str(&ok(out)).unwrap();
    assert_eq!(logged["files"], 2, "{logged}");
    let series = |tag: &str| -> Vec<(u64, f32)> {
        logged["scalars"][tag]
            .as_array()
            .unwrap_or_else(|| panic!("no {tag} in {logged}"))
            .iter()
            .map(|p| (p[0].as_u64().unwrap(), p[1].as_f64().unwrap() as f32))
            .collect()
    };
    // One continuous curve: each step once, the value the run reported for it.
    let expected_loss: Vec<(u64, f32)> = reported
        .iter()
        .map(|(&s, &(loss, _))| (s, as_logged(loss)))
        .collect();
    assert_eq!(series("train/loss"), expected_loss);
    let expected_lr: Vec<(u64, f32)> = reported
        .iter()
        .map(|(&s, &(_, lr))| (s, as_logged(lr)))
        .collect();
    assert_eq!(series("train/learning_rate"), expected_lr);
    assert_eq!(series("train/pairs_per_s").len(), reported.len());
    assert!(series("train/pairs_per_s").iter().all(|&(_, r)| r > 0.0));
    // Per epoch, metrics.jsonl's figures at the epoch's last step.
    for (tag, key) in [
        ("epoch/train_loss", "train_loss"),
        ("epoch/train_accuracy", "train_accuracy"),
        ("epoch/learning_rate", "learning_rate"),
        ("epoch/validation_accuracy", "validation_accuracy"),
        ("epoch/validation_loss", "validation_loss"),
    ] {
        let expected: Vec<(u64, f32)> = metrics
            .iter()
            .map(|m| {
                (
                    m["epoch"].as_u64().unwrap() * steps_per_epoch,
                    as_logged(m[key].as_f64().unwrap_or_else(|| panic!("{key} in {m}"))),
                )
            })
            .collect();
        assert_eq!(series(tag), expected, "{tag}");
    }
    // The resolved config, as text, in each file.
    let configs = logged["text"]["config/text_summary"].as_array().unwrap();
    assert_eq!(configs.len(), 2);
    assert!(
        configs.iter().all(|t| {
            let t = t.as_str().unwrap();
            t.contains("[train]") && t.contains("checkpoint_every_steps = 1")
        }),
        "{configs:?}"
    );

    // --json: the resumed run's epochs as metrics.jsonl has them, then the summary.
    let lines: Vec<Value> = json_lines
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let (summary, epochs) = lines.split_last().unwrap();
    assert_eq!(epochs.len(), 2, "{json_lines}");
    for (line, recorded) in epochs.iter().zip(&metrics[1..]) {
        assert_eq!(
            (line["split"].clone(), line["stage"].clone()),
            (1.into(), "rgb".into())
        );
        assert_eq!(line["epochs"], 3);
        for (key, value) in recorded.as_object().unwrap() {
            assert_eq!(&line[key], value, "{key}");
        }
    }
    let stage = &summary["summary"]["splits"][0];
    assert_eq!(stage["stage"], "rgb");
    assert_eq!(
        stage["best_validation"].as_f64(),
        metrics
            .iter()
            .filter_map(|m| m["validation_accuracy"].as_f64())
            .reduce(f64::max)
    );
    assert!(Path::new(stage["checkpoint"].as_str().unwrap()).is_file());

    // `tensorboard = false` writes none.
    let quiet = dir.path().join("c_off.toml");
    let text = std::fs::read_to_string(&c)
        .unwrap()
        .replace(
            "output = \"runs\"",
            "output = \"runs_off\"\ntensorboard = false",
        )
        .replace("epochs = 3", "epochs = 1");
    std::fs::write(&quiet, text).unwrap();
    ok(rcfusion(&[
        "train",
        "--config",
        quiet.to_str().unwrap(),
        "-q",
    ]));
    let off = dir.path().join("runs_off/split_1/rgb");
    assert!(off.join("best.bpk").is_file());
    assert!(!std::fs::read_dir(&off).unwrap().any(|e| {
        e.unwrap()
            .file_name()
            .to_string_lossy()
            .contains("tfevents")
    }));
}

/// The Debian package's browser, or `None` (a failure in CI) where it is not installed.
fn chromium() -> Option<PathBuf> {
    let found = ["/usr/bin/chromium", "/usr/bin/chromium-browser"]
        .into_iter()
        .map(PathBuf::from)
        .find(|p| p.is_file());
    if found.is_none() {
        common::missing_input("no chromium (.ci/run installs Debian's)");
    }
    found
}

/// `command` run under a pseudo-terminal (util-linux `script`), stdout and stderr together.
fn on_a_terminal(args: &[&str]) -> String {
    let binary = env!("CARGO_BIN_EXE_rcfusion");
    let line = std::iter::once(binary)
        .chain(args.iter().copied())
        .map(|a| format!("'{a}'"))
        .collect::<Vec<_>>()
        .join(" ");
    let out = Command::new("script")
        .args(["-q", "-e", "-c", &line, "/dev/null"])
        .env("RCFUSION_TUNE", "off")
        .env("TERM", "xterm-256color")
        .stdin(Stdio::null())
        .output()
        .expect("util-linux script runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Escape sequences and carriage returns: what a bar draws and a log must not hold.
fn drawn(text: &str) -> bool {
    text.contains('\r') || text.contains('\x1b')
}

#[test]
fn eval_finds_every_trained_split_writes_a_page_chromium_draws_and_shows_progress_on_a_terminal_only()
 {
    let Some(browser) = chromium() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // The config asks for ndarray; --backend flex overrides it, and run.json says so.
    let c = prepare(
        dir.path(),
        3,
        4,
        "backend = \"ndarray\"\n",
        "stages = [\"rgb\", \"depth\"]\nepochs = 2\nbatch_size = 8\n",
    );
    let trained = common::command()
        .args([
            "train",
            "--config",
            &c,
            "--splits",
            "1-2",
            "--backend",
            "flex",
            "-q",
        ])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&trained.stderr).into_owned();
    let results = ok(trained);
    // -q: no progress lines at all; the results still come.
    assert!(said.is_empty(), "{said}");
    assert!(
        results.contains("split 2 depth: best validation accuracy"),
        "{results}"
    );
    let record: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("runs/run.json")).unwrap())
            .unwrap();
    assert_eq!(
        record.as_array().unwrap().last().unwrap()["backend"],
        "flex",
        "{record}"
    );

    // On a pipe: the splits found and a plain line per job, nothing drawn.
    let eval = common::command()
        .args([
            "eval",
            "--config",
            &c,
            "--backend",
            "flex",
            "--tsne-points",
            "40",
        ])
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&eval.stderr).into_owned();
    let table = ok(eval);
    assert!(
        log.contains("evaluating splits 1, 2: every split with a trained stage in"),
        "{log}"
    );
    for job in [
        "eval split 1 rgb: ",
        "eval split 2 depth: ",
        "t-SNE split 2 rgb: ",
    ] {
        assert!(log.contains(job), "{job} in {log}");
    }
    assert!(!drawn(&log), "{log:?}");
    let page = dir.path().join("runs/report/index.html");
    assert!(table.contains(page.to_str().unwrap()), "{table}");

    // The page: every part, the figures inline, nothing outside it.
    let html = std::fs::read_to_string(&page).unwrap();
    for part in [
        "Test accuracy (Table I)",
        "mean ± std",
        "Per-class accuracy",
        "Most-confused pairs",
        "Training curves, split 2",
        "t-SNE of the Depth test features, split 1",
        "How the run was made",
        "--splits 1-2",
        "[train]",
    ] {
        assert!(html.contains(part), "{part} missing from the page");
    }
    // per-class, two confusion matrices, and per split the curves and two t-SNEs.
    assert_eq!(html.matches("<svg").count(), 1 + 2 + 2 * 3);
    let shot = dir.path().join("report.png");
    let drew = Command::new(&browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--enable-logging=stderr",
            "--v=0",
            "--window-size=1280,2400",
            &format!("--screenshot={}", shot.display()),
            &format!("file://{}", page.display()),
        ])
        .output()
        .unwrap();
    let console = String::from_utf8_lossy(&drew.stderr).into_owned();
    assert!(drew.status.success(), "{console}");
    // The browser reports script errors, blocked loads and policy violations as CONSOLE lines.
    let complaints: Vec<&str> = console.lines().filter(|l| l.contains(":CONSOLE")).collect();
    assert!(complaints.is_empty(), "{complaints:#?}");
    let image = image::open(&shot).unwrap().to_rgb8();
    assert_eq!(image.dimensions(), (1280, 2400));
    let inked = image
        .pixels()
        .filter(|p| p.0.iter().any(|&c| c < 200))
        .count();
    let colours: std::collections::HashSet<[u8; 3]> = image.pixels().map(|p| p.0).collect();
    let share = inked as f64 / (1280.0 * 2400.0);
    assert!(
        share > 0.02 && colours.len() > 50,
        "{share} inked, {} colours",
        colours.len()
    );
    if let Ok(keep) = std::env::var("RCFUSION_KEEP_REPORT") {
        std::fs::copy(&shot, keep).unwrap();
    }

    // On a terminal: bars drawn.
    let screen = on_a_terminal(&["eval", "--config", &c, "--splits", "1", "--no-figures"]);
    assert!(
        drawn(&screen) && screen.contains("eval split 1"),
        "{screen:?}"
    );
    // -q draws nothing on a terminal either; the table still comes.
    let screen = on_a_terminal(&[
        "eval",
        "--config",
        &c,
        "--splits",
        "1",
        "--no-figures",
        "-q",
    ]);
    assert!(!drawn(&screen.replace("\r\n", "\n")), "{screen:?}");
    assert!(screen.contains("| split |"), "{screen:?}");
}

#[test]
fn the_commands_share_one_vocabulary() {
    let dir = tempfile::tempdir().unwrap();
    // synth --json.
    let raw = dir.path().join("raw");
    let said: Value = serde_json::from_str(&ok(rcfusion(&[
        "synth",
        "--out",
        raw.to_str().unwrap(),
        "--categories",
        "2",
        "--instances",
        "3",
        "--frames",
        "2",
        "--json",
    ])))
    .unwrap();
    assert_eq!(said["out"], raw.to_str().unwrap());
    assert_eq!(said["frames"], 2 * 3 * 2);
    assert_eq!(
        (said["categories"].clone(), said["instances"].clone()),
        (2.into(), 3.into())
    );

    // check --splits against the dataset's trials, with --backend.
    let config = dir.path().join("c.toml");
    std::fs::write(
        &config,
        "[model]\nimage_size = 32\nfrom_scratch = true\n[data]\nroot = \"raw\"\nprocessed = \"processed\"\n[train]\noutput = \"runs\"\n",
    )
    .unwrap();
    let c = config.to_str().unwrap();
    let checks = |out: std::process::Output| -> Vec<Value> {
        let report: Value = serde_json::from_slice(&out.stdout).unwrap();
        report["checks"].as_array().unwrap().clone()
    };
    let named = |checks: &[Value], name: &str| -> Value {
        checks
            .iter()
            .find(|c| c["name"] == name)
            .unwrap_or_else(|| panic!("no {name} check in {checks:?}"))
            .clone()
    };
    let out = rcfusion(&[
        "check",
        "--config",
        c,
        "--splits",
        "1,12",
        "--no-timing",
        "--json",
        "--backend",
        "ndarray",
    ]);
    let listed = checks(out);
    let splits = named(&listed, "splits");
    assert_eq!(splits["status"], "fail");
    assert!(
        splits["message"]
            .as_str()
            .unwrap()
            .contains("split 12 not among the"),
        "{splits}"
    );
    let devices = named(&listed, "devices");
    assert!(
        devices["message"].as_str().unwrap().starts_with("ndarray"),
        "{devices}"
    );
    let out = rcfusion(&[
        "check",
        "--config",
        c,
        "--splits",
        "1",
        "--no-timing",
        "--json",
    ]);
    assert_eq!(named(&checks(out), "splits")["status"], "ok");

    // --backend with devices of another backend is refused, naming both.
    std::fs::write(
        dir.path().join("d.toml"),
        "devices = [\"flex\"]\n[train]\noutput = \"runs\"\n",
    )
    .unwrap();
    let err = failure(rcfusion(&[
        "check",
        "--config",
        dir.path().join("d.toml").to_str().unwrap(),
        "--backend",
        "ndarray",
    ]));
    assert!(
        err.contains("--backend ndarray") && err.contains("d.toml"),
        "{err}"
    );

    // eval without a trained split says so.
    let err = failure(rcfusion(&["eval", "--config", c]));
    assert!(err.contains("no split has a trained stage"), "{err}");

    // bench --num-classes sizes the classifier.
    let bench: Value = serde_json::from_str(&ok(rcfusion(&[
        "bench",
        "--config",
        c,
        "--mode",
        "infer",
        "--batch",
        "1",
        "--steps",
        "1",
        "--num-classes",
        "7",
        "--json",
        "--backend",
        "flex",
    ])))
    .unwrap();
    assert_eq!(bench["num_classes"], 7, "{bench}");
    let err = failure(rcfusion(&["bench", "--config", c, "--classes", "7"]));
    assert!(err.contains("--classes"), "{err}");

    // Completions for the three shells; bash's parses.
    for shell in ["bash", "zsh", "fish"] {
        let script = ok(rcfusion(&["completions", shell]));
        for word in ["rcfusion", "eval", "splits", "backend", "num-classes"] {
            assert!(script.contains(word), "{shell}: {word}");
        }
        if shell == "bash" {
            let path = dir.path().join("rcfusion.bash");
            std::fs::write(&path, &script).unwrap();
            let parsed = Command::new("bash").arg("-n").arg(&path).status().unwrap();
            assert!(parsed.success());
        }
    }
}
