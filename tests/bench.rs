//! `rcfusion bench` runs the real paths and reports in the documented JSON shape.

use std::process::Command;

fn bench(mode: &str) -> serde_json::Value {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/synthetic.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_rcfusion"))
        .args([
            "bench", "--config", config, "--mode", mode, "--batch", "2", "--steps", "1", "--json",
        ])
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
    for mode in ["infer", "train", "train-frozen", "preprocess", "load"] {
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
    }
}
