//! `rcfusion sweep`: a 2 × 2 grid on the synthetic set writes its four points and the report,
//! a resume after a kill keeps the points that had finished, and a grid on an unknown key is
//! refused before anything trains.

use crate::common;

use std::path::Path;
use std::time::{Duration, Instant, SystemTime};

use common::{failure, ok, rcfusion};

const GRID: [&str; 4] = [
    "--grid",
    "model.projection_dim=8,16",
    "--grid",
    "model.memory=4,6",
];

/// A small synthetic set, preprocessed, and a config over it.
fn prepare(dir: &Path) -> String {
    let raw = dir.join("raw");
    common::synth(&raw, 2, 3, 4);
    let path = dir.join("c.toml");
    std::fs::write(
        &path,
        "seed = 2\n[model]\nimage_size = 32\nfrom_scratch = true\n\
         [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
         [train]\nepochs = 2\nbatch_size = 8\nmulti_start = 1\noutput = \"runs\"\n",
    )
    .unwrap();
    let c = path.to_str().unwrap().to_string();
    ok(rcfusion(&["preprocess", "--config", &c]));
    c
}

fn sweep(c: &str, extra: &[&str]) -> Vec<String> {
    let mut args = vec!["sweep".to_string(), "--config".into(), c.into()];
    args.extend(GRID.iter().chain(extra).map(|s| s.to_string()));
    args
}

fn point(dir: &Path, name: &str) -> std::path::PathBuf {
    dir.join("runs/sweep").join(name).join("split_1/fusion")
}

fn finished(state: &Path) -> bool {
    std::fs::read_to_string(state)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|v| v["finished"] == true)
}

fn modified(path: &Path) -> SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

#[test]
fn a_grid_trains_every_point_resumes_after_a_kill_and_refuses_unknown_keys() {
    let dir = tempfile::tempdir().unwrap();
    let c = prepare(dir.path());

    // An unknown key, or a value its key does not take: refused, nothing trained or written.
    let err = failure(rcfusion(&[
        "sweep",
        "--config",
        &c,
        "--grid",
        "model.memroy=4,6",
    ]));
    assert!(err.contains("unknown field `memroy`"), "{err}");
    let err = failure(rcfusion(&[
        "sweep",
        "--config",
        &c,
        "--grid",
        "model.memory=4,0",
    ]));
    assert!(err.contains("model.memory must be at least 1"), "{err}");
    assert!(!dir.path().join("runs").exists());

    // Killed once the first point has finished.
    let first = point(dir.path(), "model.projection_dim=8,model.memory=4");
    let args = sweep(&c, &[]);
    let mut child = common::command().args(&args).spawn().unwrap();
    let start = Instant::now();
    while !finished(&first.join("state.json")) {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no point finished"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let last = point(dir.path(), "model.projection_dim=16,model.memory=6");
    assert!(
        !finished(&last.join("state.json")),
        "the sweep ended before the kill"
    );
    assert!(!dir.path().join("runs/sweep/sweep.json").exists());
    let kept = (
        std::fs::read(first.join("best.bpk")).unwrap(),
        modified(&first.join("best.bpk")),
    );

    // Without --resume the points that hold a run are refused.
    let out = common::command().args(&args).output().unwrap();
    let err = failure(out);
    assert!(
        err.contains("--resume") && err.contains("model.projection_dim=8,model.memory=4"),
        "{err}"
    );

    let mut resumed = args.clone();
    resumed.extend(["--resume".to_string(), "--json".to_string()]);
    let out = ok(common::command().args(&resumed).output().unwrap());
    assert_eq!(
        (
            std::fs::read(first.join("best.bpk")).unwrap(),
            modified(&first.join("best.bpk"))
        ),
        kept,
        "the finished point was trained again"
    );
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    let points = report["points"].as_array().unwrap();
    assert_eq!(points.len(), 4, "{report}");
    for p in points {
        let v = p["validation"][0].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{p}");
        assert!(
            p["folder"]
                .as_str()
                .unwrap()
                .contains("runs/sweep/model.projection_dim=")
        );
    }
    assert_eq!(report["validation"], "instances");
    let best = points
        .iter()
        .max_by(|a, b| {
            a["mean"]
                .as_f64()
                .unwrap()
                .total_cmp(&b["mean"].as_f64().unwrap())
        })
        .unwrap();
    assert_eq!(report["best"], best["point"]);
    let sweep_dir = dir.path().join("runs/sweep");
    let table = std::fs::read_to_string(sweep_dir.join("sweep.md")).unwrap();
    assert_eq!(
        table.matches("\n| 16 | 6 |").count() + table.matches("\n| 8 | 4 |").count(),
        2,
        "{table}"
    );
    let svg = std::fs::read_to_string(sweep_dir.join("sweep.svg")).unwrap();
    assert!(
        svg.contains("<svg") && svg.contains("model.memory"),
        "{svg}"
    );

    // An array job: one task a point, then the report.
    let mut slurm = args.clone();
    slurm.push("--slurm".to_string());
    ok(common::command().args(&slurm).output().unwrap());
    let script = sweep_dir.join("sweep.sbatch");
    let text = std::fs::read_to_string(&script).unwrap();
    assert!(text.contains("#SBATCH --array=1-4"), "{text}");
    assert!(
        text.contains("--point \"$SLURM_ARRAY_TASK_ID\" --resume"),
        "{text}"
    );
    let syntax = std::process::Command::new("bash")
        .arg("-n")
        .arg(&script)
        .status()
        .unwrap();
    assert!(syntax.success());
}
