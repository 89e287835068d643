//! The convolution plan cache as a user meets it: `bench --mode tune` fills it, the first run
//! of a command fills it within its budget, later runs reuse it, and a missing, corrupt, stale
//! or foreign cache falls back to the default plans with a warning, never an error.

use crate::common;

use std::path::Path;
use std::process::Output;

use rcfusion::kernels::machine::Machine;
use rcfusion::kernels::tune;

const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/synthetic.toml");

/// `bench --mode MODE` at batch 2 with tuning on and the cache in `cache`.
fn bench(mode: &str, cache: &Path, env: &[(&str, &str)]) -> Output {
    let mut command = common::command();
    command
        .env("RCFUSION_TUNE", "on")
        .env("RCFUSION_CACHE_DIR", cache)
        .args(["bench", "--config", CONFIG, "--mode", mode])
        .args(["--batch", "2", "--steps", "1", "--json"]);
    for (key, value) in env {
        command.env(key, value);
    }
    command.output().unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The cache file's entries.
fn entries(cache: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read(cache.join("conv-plans.json")).unwrap();
    let file: serde_json::Value = serde_json::from_slice(&text).unwrap();
    assert_eq!(file["format"], tune::FORMAT);
    file["entries"].as_array().unwrap().clone()
}

fn this_cpu(entries: &[serde_json::Value]) -> Vec<&serde_json::Value> {
    let cpu = &Machine::current().cpu;
    entries
        .iter()
        .filter(|e| e["cpu"] == cpu.as_str())
        .collect()
}

#[test]
fn bench_tune_fills_the_cache_and_later_runs_reuse_it() {
    let cache = tempfile::tempdir().unwrap();
    let out = bench("tune", cache.path(), &[]);
    let json = common::ok(out.clone());
    let report: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(report["mode"], "tune");
    assert!(report["pairs_per_s"].as_f64().unwrap() > 0.0, "{report}");
    let tuned = report["tuned"].as_array().unwrap();
    let passes: Vec<&str> = tuned.iter().map(|e| e["pass"].as_str().unwrap()).collect();
    for pass in ["forward", "input-grad", "weight-grad"] {
        assert!(passes.contains(&pass), "{pass} not tuned: {passes:?}");
    }
    // Every shape of the stem and the four stages, at the benchmarked batch: the training
    // step's alone on the pool, then the inference pass's forwards, timed as its two streams
    // run them, side by side.
    assert!(tuned.iter().all(|e| e["shape"]["batch"] == 2), "{report}");
    let alone = tuned.iter().filter(|e| e["streams"] == 1).count();
    assert!(alone >= 3 * 8, "{alone} tuned alone");
    let beside: Vec<_> = tuned.iter().filter(|e| e["streams"] == 2).collect();
    assert!(beside.len() >= 8, "{} tuned beside", beside.len());
    assert!(beside.iter().all(|e| e["pass"] == "forward"), "{report}");
    assert_eq!(alone + beside.len(), tuned.len(), "{report}");
    let err = stderr(&out);
    assert!(err.contains("tuning convolution plans for"), "{err}");

    let kept = entries(cache.path());
    assert_eq!(this_cpu(&kept).len(), kept.len());
    assert_eq!(kept.len(), tuned.len(), "{kept:?}");
    for e in &kept {
        assert_eq!(e["threads"], rayon::current_num_threads());
        assert!(e["micros"].as_u64().unwrap() > 0, "{e}");
        let algorithm = e["plan"]["algorithm"].as_str().unwrap();
        assert!(
            ["im2col", "winograd", "dots", "direct"].contains(&algorithm),
            "{e}"
        );
        if algorithm == "dots" || algorithm == "direct" {
            assert_eq!(e["pass"], "forward", "{e}");
        }
    }

    // A later run finds every shape it runs in the cache and times nothing.
    let out = bench("infer", cache.path(), &[]);
    common::ok(out.clone());
    let err = stderr(&out);
    assert!(!err.contains("tuning"), "{err}");
    assert!(!err.contains("warning"), "{err}");
    assert_eq!(entries(cache.path()), kept);
}

#[test]
fn the_first_run_tunes_within_its_budget() {
    // With the default budget the small synthetic network is tuned whole on its first run.
    let cache = tempfile::tempdir().unwrap();
    let out = bench("infer", cache.path(), &[]);
    common::ok(out.clone());
    let err = stderr(&out);
    assert!(err.contains("tuning convolution plans for"), "{err}");
    assert!(!err.contains("budget is spent"), "{err}");
    let first = entries(cache.path());
    assert!(!first.is_empty());
    assert!(first.iter().all(|e| e["pass"] == "forward"), "{first:?}");
    assert!(first.iter().all(|e| e["streams"] == 2), "{first:?}");

    // With no budget nothing is timed: the defaults run, and the user is told.
    let empty = tempfile::tempdir().unwrap();
    let out = bench("infer", empty.path(), &[("RCFUSION_TUNE_BUDGET_S", "0")]);
    common::ok(out.clone());
    let err = stderr(&out);
    assert!(err.contains("budget is spent"), "{err}");
    assert!(err.contains("rcfusion bench --mode tune"), "{err}");
    assert!(!empty.path().join("conv-plans.json").exists());
}

#[test]
fn tuning_off_runs_the_defaults_and_writes_nothing() {
    let cache = tempfile::tempdir().unwrap();
    let out = bench("infer", cache.path(), &[("RCFUSION_TUNE", "off")]);
    common::ok(out.clone());
    assert!(!stderr(&out).contains("tuning"), "{}", stderr(&out));
    assert!(!cache.path().join("conv-plans.json").exists());
    // An unknown setting is a warning, and tuning stays on.
    let out = bench("infer", cache.path(), &[("RCFUSION_TUNE", "fastest")]);
    common::ok(out.clone());
    let err = stderr(&out);
    assert!(
        err.contains("RCFUSION_TUNE=\"fastest\" is not one of"),
        "{err}"
    );
    assert!(err.contains("tuning convolution plans for"), "{err}");
}

/// A cache that cannot be used is a warning naming it; the run goes on, tunes, and leaves a
/// good cache behind.
#[test]
fn corrupt_stale_and_foreign_caches_fall_back_with_a_warning() {
    let foreign = serde_json::json!({
        "format": tune::FORMAT,
        "entries": [{
            "cpu": "Some Other CPU", "threads": 64, "pass": "forward", "streams": 1,
            "shape": {"batch": 2, "channels": 64, "height": 16, "width": 16, "out_channels": 64,
                      "kernel": [3, 3], "stride": [1, 1], "padding": [1, 1]},
            "plan": {"algorithm": "winograd", "form": "4x4", "tiles": 64, "channels": 64,
                     "product": "gemm"},
            "micros": 5, "default_micros": 9
        }]
    })
    .to_string();
    let stale = r#"{"format": 999, "entries": []}"#;
    for (contents, says) in [
        ("{\"format\": 1, \"entr", "is not a plan cache"),
        ("\u{0}\u{1}garbage", "is not a plan cache"),
        (stale, "in format 999 of another rcfusion version"),
        (
            foreign.as_str(),
            "was tuned on Some Other CPU with 64 threads",
        ),
    ] {
        let cache = tempfile::tempdir().unwrap();
        let file = cache.path().join("conv-plans.json");
        std::fs::write(&file, contents).unwrap();
        let out = bench("infer", cache.path(), &[]);
        common::ok(out.clone());
        let err = stderr(&out);
        assert!(err.contains("warning: the plan cache"), "{says}: {err}");
        assert!(err.contains(&file.display().to_string()), "{says}: {err}");
        assert!(err.contains(says), "{says}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        let kept = entries(cache.path());
        assert!(!this_cpu(&kept).is_empty(), "{says}: {kept:?}");
        // Another machine's plans are kept beside this one's.
        let others = kept.len() - this_cpu(&kept).len();
        assert_eq!(others, usize::from(contents == foreign), "{says}: {kept:?}");
    }
}

/// A cache folder that cannot be written is a warning; the run still succeeds.
#[test]
fn an_unwritable_cache_folder_is_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("not-a-folder");
    std::fs::write(&blocker, "a file where the cache folder should be").unwrap();
    let out = bench("infer", &blocker, &[]);
    common::ok(out.clone());
    let err = stderr(&out);
    assert!(err.contains("warning: cannot keep tuned plans in"), "{err}");
}
