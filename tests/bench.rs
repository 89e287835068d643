//! `rcfusion bench` runs the real paths and reports in the documented JSON shape.

use crate::common;

fn bench(mode: &str) -> serde_json::Value {
    bench_with(
        concat!(env!("CARGO_MANIFEST_DIR"), "/configs/synthetic.toml"),
        mode,
    )
}

fn bench_with(config: &str, mode: &str) -> serde_json::Value {
    bench_json(config, mode, &["--steps", "1"])
}

/// `bench --json` at batch 2 with `args`, which must succeed.
fn bench_json(config: &str, mode: &str, args: &[&str]) -> serde_json::Value {
    let out = common::command()
        .args([
            "bench", "--config", config, "--mode", mode, "--batch", "2", "--json",
        ])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn bench_reports_every_mode_as_json() {
    for mode in [
        "infer",
        "train",
        "train-frozen",
        "preprocess",
        "load",
        "serve",
    ] {
        let v = bench(mode);
        assert_eq!(v["mode"], mode);
        assert_eq!(v["backend"], "flex");
        assert_eq!(v["batch"], 2);
        assert!(v["pairs_per_s"].as_f64().unwrap() > 0.0, "{v}");
        assert!(v["peak_rss_mb"].as_f64().unwrap() > 0.0, "{v}");
        assert_eq!(
            v["gflops"].is_number(),
            !["preprocess", "load"].contains(&mode),
            "{v}"
        );
        assert_eq!(v["serve"].is_object(), mode == "serve", "{v}");
        // The spread of the steps, in the order they ran, and the page faults they took.
        let rates: Vec<f64> = v["step_rates"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_f64().unwrap())
            .collect();
        assert!(!rates.is_empty(), "{v}");
        let lowest = rates.iter().copied().fold(f64::INFINITY, f64::min);
        let highest = rates.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(v["min_pairs_per_s"].as_f64(), Some(lowest), "{v}");
        assert_eq!(v["max_pairs_per_s"].as_f64(), Some(highest), "{v}");
        assert!(v["spread_percent"].as_f64().unwrap() >= 0.0, "{v}");
        if mode != "serve" {
            let faults = &v["page_faults"];
            assert!(faults["minor"].is_u64() && faults["major"].is_u64(), "{v}");
        }
        assert!(v.get("tuned").is_none(), "{v}");
        assert!(v.get("convolutions").is_none(), "{v}");
        assert!(v.get("streams_ms").is_none(), "{v}");
    }
}

/// `--profile` lists every convolution the timed steps ran, by pass, shape and plan.
#[test]
fn bench_profile_counts_every_convolution_of_the_timed_steps() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/synthetic.toml");
    let steps = 2;
    let profile = |mode: &str| {
        let v = bench_json(config, mode, &["--steps", &steps.to_string(), "--profile"]);
        let convolutions = v["convolutions"].as_array().unwrap().clone();
        let micros: Vec<u64> = convolutions
            .iter()
            .map(|c| c["micros"].as_u64().unwrap())
            .collect();
        assert!(
            micros.windows(2).all(|w| w[0] >= w[1]),
            "longest first: {v}"
        );
        assert!(micros.iter().all(|&m| m > 0), "{v}");
        (convolutions, v)
    };
    let calls = |convolutions: &[serde_json::Value], pass: &str| -> u64 {
        convolutions
            .iter()
            .filter(|c| c["pass"] == pass)
            .map(|c| c["calls"].as_u64().unwrap())
            .sum()
    };
    // An inference pass: per stream ResNet-18's 20 convolutions and the nine projection
    // blocks' two each, the two streams side by side.
    let (infer, report) = profile("infer");
    assert_eq!(calls(&infer, "forward"), steps * 2 * (20 + 2 * 9));
    assert!(
        infer
            .iter()
            .all(|c| c["streams"] == 2 && c["plan"]["algorithm"].is_string())
    );
    // When each stream of each timed pass ended: within its step, which also reads the
    // logits back.
    let ends = report["streams_ms"].as_array().unwrap();
    assert_eq!(ends.len() as u64, steps, "{report}");
    for (pass, rate) in ends.iter().zip(report["step_rates"].as_array().unwrap()) {
        let step_ms = 2.0 * 1e3 / rate.as_f64().unwrap();
        let [rgb, depth] = [0, 1].map(|s| pass[s].as_f64().unwrap());
        assert!(rgb > 0.0 && depth > 0.0, "{report}");
        assert!(rgb.max(depth) <= step_ms * (1.0 + 1e-9), "{report}");
    }
    // A training step, the streams one after the other: only the backbones' convolutions,
    // since its projection blocks take their matrix form, each forward, back to its input
    // (but not to the images) and to its weight.
    let (train, report) = profile("train");
    assert_eq!(calls(&train, "forward"), steps * 2 * 20);
    assert_eq!(calls(&train, "input-grad"), steps * 2 * 19);
    assert_eq!(calls(&train, "weight-grad"), steps * 2 * 20);
    assert!(train.iter().all(|c| c["streams"] == 1));
    assert!(report.get("streams_ms").is_none(), "{report}");
    // Modes that run no convolution refuse it.
    let out = common::command()
        .args(["bench", "--config", config, "--mode", "load", "--profile"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--profile") && stderr.contains("load"),
        "{stderr}"
    );
}

/// `serve` mode drives a real server with its clients and reports the figures it is judged
/// by beside the direct forward passes.
#[test]
fn bench_serve_reports_latencies_and_the_direct_passes() {
    let v = bench("serve");
    let s = &v["serve"];
    assert_eq!(s["clients"], 2);
    for key in [
        "forward_pairs_per_s",
        "throughput_ratio",
        "latency_p50_ms",
        "latency_p99_ms",
        "mean_batch",
        "idle_request_ms",
        "forward_1_ms",
    ] {
        assert!(s[key].as_f64().unwrap() > 0.0, "{key}: {v}");
    }
    let (p50, p99) = (
        s["latency_p50_ms"].as_f64().unwrap(),
        s["latency_p99_ms"].as_f64().unwrap(),
    );
    assert!(p50 <= p99, "{v}");
    let mean_batch = s["mean_batch"].as_f64().unwrap();
    assert!(
        (1.0..=2.0).contains(&mean_batch),
        "two clients, batches of at most two: {v}"
    );
}

/// The train modes time the fusion network whatever `[model] modality` says, and count its
/// FLOPs: the throughput in GFLOP/s is positive and the same kind of figure as for `rgbd`.
#[test]
fn train_modes_count_the_fusion_network_for_a_single_modality_config() {
    let dir = tempfile::tempdir().unwrap();
    let synthetic = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/synthetic.toml"
    ))
    .unwrap();
    let config = dir.path().join("rgb.toml");
    std::fs::write(
        &config,
        synthetic.replace("[model]\n", "[model]\nmodality = \"rgb\"\n"),
    )
    .unwrap();
    for mode in ["train", "train-frozen"] {
        let v = bench_with(config.to_str().unwrap(), mode);
        let gflops = v["gflops"].as_f64().unwrap();
        assert!(gflops > 0.0, "{mode}: {v}");
    }
}
