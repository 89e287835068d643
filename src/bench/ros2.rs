//! `bench --mode ros2`: the ROS 2 node driven over DDS by a Cyclone DDS peer
//! (`scripts/ros2_peer.py`, on Python's `cyclonedds`), at a camera's frame size with a
//! detector's regions, beside a direct forward pass of that many regions.

use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use serde::Serialize;
use serde_json::json;

use super::median;
use super::serve::{percentile, predictor, seconds};
use crate::config::Config;
use crate::predict::PreparedPair;
use crate::ros2::{self, Options, Topics};
use crate::serve::Open;

/// The peer, shipped inside the binary so that an installed `rcfusion` can run it.
const PEER: &str = include_str!("../../scripts/ros2_peer.py");

/// A VGA camera, as RealSense and Kinect drivers publish by default.
const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;
/// Frames per timed round.
const PER_ROUND: usize = 5;

/// Cyclone DDS on loopback alone (`lo` has no MULTICAST flag, so it is forced), where the
/// user has not configured it.
const LOOPBACK: &str = "<CycloneDDS><Domain id=\"any\"><General><Interfaces>\
<NetworkInterface name=\"lo\" multicast=\"true\"/></Interfaces><AllowMulticast>true\
</AllowMulticast></General></Domain></CycloneDDS>";

/// The node's figures, from the peer's side of DDS.
#[derive(Debug, Clone, Serialize)]
pub struct Ros2Figures {
    pub width: u32,
    pub height: u32,
    pub regions_per_frame: usize,
    /// Frames answered per second, one frame in flight.
    pub frames_per_s: f64,
    /// From publishing a frame's colour image to its detections' arrival.
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    /// A direct forward pass of `regions_per_frame` pairs (what each frame's job runs).
    pub forward_ms: f64,
}

/// The Python that runs the peer: `RCFUSION_PYTHON`, else `python3`; it must import
/// `cyclonedds`.
fn python() -> Result<String> {
    let python = std::env::var("RCFUSION_PYTHON").unwrap_or_else(|_| "python3".into());
    let imports = Command::new(&python)
        .args(["-c", "import cyclonedds"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !imports {
        bail!(
            "bench --mode ros2 drives the node with a Cyclone DDS peer: {python} cannot import cyclonedds (pip install cyclonedds, or point RCFUSION_PYTHON at a Python that has it)"
        );
    }
    Ok(python)
}

/// Regions/s of each round of `PER_ROUND` frames with `regions` regions each, and the
/// figures around them.
pub fn measure(
    config: &Config,
    regions: usize,
    steps: usize,
    classes: usize,
) -> Result<(Vec<f64>, Ros2Figures)> {
    let python = python()?;
    let forward = {
        let direct = predictor(config, classes)?;
        let blank = direct.input_spec().blank();
        let batch: Vec<&PreparedPair> = vec![&blank; regions];
        seconds(steps, || direct.probabilities(&batch).map(drop))?
    };

    let dir = super::tempfile_dir()?;
    let script = dir.join("ros2_peer.py");
    std::fs::write(&script, PEER).context("cannot write the peer script")?;
    let topics = Topics {
        rgb: "/rcfusion_bench/color/image_raw".into(),
        depth: "/rcfusion_bench/aligned_depth_to_color/image_raw".into(),
        camera_info: "/rcfusion_bench/color/camera_info".into(),
        regions: Some("/rcfusion_bench/regions".into()),
        detections: "/rcfusion_bench/detections".into(),
    };
    let domain = ros2::domain_from_env()?;
    let out = dir.join("peer.json");
    let args = dir.join("args.json");
    std::fs::write(
        &args,
        json!({
            "mode": "bench",
            "domain": domain,
            "topics": {
                "rgb": topics.rgb,
                "depth": topics.depth,
                "camera_info": topics.camera_info,
                "regions": topics.regions,
                "detections": topics.detections,
            },
            "width": WIDTH,
            "height": HEIGHT,
            "regions": regions,
            "warmup": 2,
            "rounds": steps.max(1),
            "per_round": PER_ROUND,
            "out": out,
        })
        .to_string(),
    )?;
    let options = Options {
        topics,
        node_name: "rcfusion_bench".into(),
        domain_id: domain,
        // The peer is on this machine: DDS stays on loopback.
        networks: vec![std::net::Ipv4Addr::LOCALHOST.into()],
        boxes: None,
        intrinsics: None,
        slop: std::time::Duration::from_millis(1),
        queue: 2,
        top_k: 5,
        max_batch: regions,
        stats_every: None,
        json: false,
    };
    let server_config = config.clone();
    let open: Open = Box::new(move || predictor(&server_config, classes));
    let stop = AtomicBool::new(false);
    let peer = std::thread::scope(|scope| -> Result<std::process::Output> {
        let node = scope.spawn(|| ros2::run(open, options, &stop));
        let peer = Command::new(&python)
            .arg(&script)
            .arg(&args)
            .env(
                "CYCLONEDDS_URI",
                std::env::var("CYCLONEDDS_URI").unwrap_or_else(|_| LOOPBACK.into()),
            )
            .output()
            .context("cannot run the Cyclone DDS peer");
        stop.store(true, Ordering::SeqCst);
        node.join().expect("the node thread panicked")?;
        peer
    })?;
    if !peer.status.success() {
        bail!(
            "the Cyclone DDS peer failed: {}",
            String::from_utf8_lossy(&peer.stderr).trim()
        );
    }
    let seen: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).context("the peer wrote no figures")?)?;
    let _ = std::fs::remove_dir_all(&dir);
    let numbers = |key: &str| -> Vec<f64> {
        seen[key]
            .as_array()
            .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect())
            .unwrap_or_default()
    };
    let rounds: Vec<f64> = numbers("rounds_s")
        .into_iter()
        .map(|s| (PER_ROUND * regions) as f64 / s)
        .collect();
    let mut latencies = numbers("latencies_s");
    if rounds.is_empty() || latencies.is_empty() {
        bail!("the peer timed no frames");
    }
    latencies.sort_by(f64::total_cmp);
    let figures = Ros2Figures {
        width: WIDTH,
        height: HEIGHT,
        regions_per_frame: regions,
        frames_per_s: median(&rounds) / regions as f64,
        latency_p50_ms: 1e3 * percentile(&latencies, 0.5),
        latency_p99_ms: 1e3 * percentile(&latencies, 0.99),
        forward_ms: 1e3 * median(&forward),
    };
    Ok((rounds, figures))
}
