//! `rcfusion ros2` against a ROS 2 peer on Eclipse Cyclone DDS (the `cyclonedds` wheel in the
//! CI venv, `scripts/ros2_peer.py`): the detections of frames in every encoding equal
//! `predict` on the same frame and boxes, bad messages are skipped, a burst is dropped by the
//! queue bound, and SIGTERM exits 0. Discovery stays on loopback.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::cli_predict::{predict_frame, write_frame};
use crate::common::{self, max_abs_diff};

/// Cyclone DDS on loopback alone: `lo` has no MULTICAST flag, so it is forced (FACTS.md).
pub const CYCLONEDDS_URI: &str = "<CycloneDDS><Domain id=\"any\"><General><Interfaces>\
<NetworkInterface name=\"lo\" multicast=\"true\"/></Interfaces><AllowMulticast>true\
</AllowMulticast></General></Domain></CycloneDDS>";

pub fn peer_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/ros2_peer.py")
}

/// A running `rcfusion ros2`, its stderr collected; killed when dropped.
struct Node {
    child: Child,
    log: Arc<Mutex<Vec<String>>>,
}

impl Node {
    fn start(args: &[&str], domain: u16) -> Node {
        let mut child = common::command()
            .arg("ros2")
            .args(args)
            .env("ROS_DOMAIN_ID", domain.to_string())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let lines = log.clone();
        let stderr = BufReader::new(child.stderr.take().unwrap());
        std::thread::spawn(move || {
            for line in stderr.lines().map_while(Result::ok) {
                lines.lock().unwrap().push(line);
            }
        });
        let node = Node { child, log };
        let deadline = Instant::now() + Duration::from_secs(120);
        while !node.said("ros2: node /") {
            assert!(
                Instant::now() < deadline,
                "the node never started: {:?}",
                node.log()
            );
            assert!(
                node.log().iter().all(|l| !l.starts_with("error")),
                "{:?}",
                node.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        node
    }

    fn log(&self) -> Vec<String> {
        self.log.lock().unwrap().clone()
    }

    fn said(&self, text: &str) -> bool {
        self.log().iter().any(|l| l.contains(text))
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A domain of this test run's own (100 to 159; the bench test takes the one 60 above), so
/// that runs side by side do not meet.
fn domain() -> u16 {
    100 + (std::process::id() % 60) as u16
}

fn probabilities_by_class(prediction: &Value, classes: &[String]) -> Vec<f64> {
    let p = prediction["probabilities"].as_array().unwrap();
    assert_eq!(p.len(), classes.len());
    p.iter()
        .map(|v| v.as_f64().unwrap() as f32 as f64)
        .collect()
}

#[test]
fn detections_over_cyclone_dds_equal_predict_and_bad_messages_and_bursts_are_skipped() {
    let Some(python) = common::venv_python("cyclonedds") else {
        return common::missing_input("the cyclonedds wheel (CI venv)");
    };
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = case.write_native(dir.path(), "model");
    let checkpoint = checkpoint.to_str().unwrap();
    let classes = case.classes.clone();
    let (frame_rgb, frame_depth) = write_frame(dir.path());

    // The frame's pixels as the peer publishes them.
    let rgb = image::open(&frame_rgb).unwrap().to_rgb8();
    let depth = image::open(&frame_depth).unwrap().to_luma16();
    let (width, height) = rgb.dimensions();
    let rgb_raw = dir.path().join("frame.rgb");
    let depth_raw = dir.path().join("frame.depth");
    std::fs::write(&rgb_raw, rgb.as_raw()).unwrap();
    let mm: Vec<u8> = depth
        .as_raw()
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(&depth_raw, mm).unwrap();

    // Inside; over the left and bottom edges (clipped); outside the frame (skipped); inside.
    let boxes = [
        [30, 20, 50, 40],
        [-10, 90, 40, 50],
        [200, 0, 10, 10],
        [100, 60, 40, 40],
    ];
    let answered = [0usize, 1, 3];
    let intrinsics = [300.0, 310.0, 80.0, 60.0];
    let topics = json!({
        "rgb": "/camera/color/image_raw",
        "depth": "/camera/aligned_depth_to_color/image_raw",
        "camera_info": "/camera/color/camera_info",
        "regions": "/detector/detections",
        "detections": "/rcfusion/detections",
    });
    let domain = domain();
    let top_k = classes.len().to_string();
    let mut node = Node::start(
        &[
            "--checkpoint",
            checkpoint,
            "--regions-topic",
            "/detector/detections",
            "--top-k",
            &top_k,
            "--queue",
            "2",
            "--slop-ms",
            "5",
            "--stats",
            "1",
            "--json",
            "--dds-network",
            "127.0.0.1",
        ],
        domain,
    );

    let burst = 30;
    let out = dir.path().join("peer.json");
    let args = dir.path().join("peer_args.json");
    std::fs::write(
        &args,
        json!({
            "domain": domain,
            "topics": topics,
            "width": width,
            "height": height,
            "rgb": rgb_raw,
            "depth": depth_raw,
            "intrinsics": intrinsics,
            "boxes": boxes,
            "burst": burst,
            "out": out,
        })
        .to_string(),
    )
    .unwrap();
    let peer = Command::new(&python)
        .arg(peer_script())
        .arg(&args)
        .env("CYCLONEDDS_URI", CYCLONEDDS_URI)
        .output()
        .unwrap();
    assert!(
        peer.status.success(),
        "peer: {}\nnode: {:?}",
        String::from_utf8_lossy(&peer.stderr),
        node.log()
    );
    let seen: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();

    // SIGTERM: the node answers what it paired, prints its last stats line and exits 0.
    common::sigterm(&node.child);
    let mut stdout = String::new();
    std::io::Read::read_to_string(node.child.stdout.as_mut().unwrap(), &mut stdout).unwrap();
    let status = node.child.wait().unwrap();
    let log = node.log();
    assert!(status.success(), "exit {status:?}: {log:?}");
    let stats: Vec<Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let last = stats.last().expect("a stats line when stopping");

    // predict on the same frame and boxes, with the camera info's intrinsics.
    let boxes_file = dir.path().join("boxes.json");
    std::fs::write(&boxes_file, json!(boxes).to_string()).unwrap();
    let predicted = predict_frame(
        checkpoint,
        (&frame_rgb, &frame_depth),
        &boxes_file,
        &["--top-k", &top_k],
    );
    let expected: Vec<Value> = String::from_utf8(predicted.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();

    for (frame, what) in [
        ("1", "rgb8 and 16UC1"),
        ("2", "bgr8 and 32FC1 stamped 3 ms apart"),
        ("5", "a good frame after bad ones"),
    ] {
        let got = &seen["frames"][frame];
        assert!(
            got.is_object(),
            "no detections for frame {frame} ({what}): {log:?}"
        );
        assert_eq!(
            got["stamp"],
            json!([frame.parse::<i32>().unwrap(), 0]),
            "{what}"
        );
        assert_eq!(got["frame_id"], "camera_color_optical_frame");
        let detections = got["detections"].as_array().unwrap();
        assert_eq!(detections.len(), answered.len(), "{what}: {got}");
        for (d, &i) in detections.iter().zip(&answered) {
            // The region's box and id as the detector gave them, the frame's stamp.
            let [x, y, w, h] = boxes[i].map(f64::from);
            assert_eq!(d["bbox"], json!([x + w / 2.0, y + h / 2.0, w, h]), "{what}");
            assert_eq!(d["id"], format!("r{i}"));
            assert_eq!(d["stamp"], got["stamp"]);
            let results = d["results"].as_array().unwrap();
            assert_eq!(results.len(), classes.len(), "top-k is every class");
            let mut found = vec![f32::NAN; classes.len()];
            for r in results {
                let class = classes.iter().position(|c| c == &r[0]).unwrap();
                found[class] = r[1].as_f64().unwrap() as f32;
            }
            let want = probabilities_by_class(&expected[i], &classes);
            let diff = max_abs_diff(&found, &want);
            assert!(diff < 1e-5, "{what}, box {i}: {found:?} vs {want:?}");
            // Most probable first.
            let scores: Vec<f64> = results.iter().map(|r| r[1].as_f64().unwrap()).collect();
            assert!(scores.windows(2).all(|s| s[0] >= s[1]), "{scores:?}");
        }
    }
    // The region outside the frame, and both bad frames, were logged and skipped.
    let said = |text: &str| log.iter().any(|l| l.contains(text));
    assert!(
        said("region 3") && said("outside the 160×120 frame"),
        "{log:?}"
    );
    assert!(
        said("skipped frame 3.000000000") && said("bytes of data"),
        "{log:?}"
    );
    assert!(
        said("skipped frame 4.000000000") && said("\"mono8\""),
        "{log:?}"
    );
    assert_eq!(seen["bad_answered"], json!([]), "bad frames were answered");

    // The burst: far fewer answers than frames, the rest dropped by the bounds and counted.
    let burst_answers = seen["burst"].as_array().unwrap().len() as u64;
    assert!(
        (1..burst as u64 / 2).contains(&burst_answers),
        "{burst_answers} of {burst} burst frames answered"
    );
    let count = |key: &str| last[key].as_u64().unwrap();
    assert_eq!(count("frames_out"), 3 + burst_answers, "{last}");
    assert!(count("dropped") + count("unpaired") > 0, "{last}");
    assert_eq!(
        count("paired"),
        count("frames_out") + count("dropped") + 2,
        "every paired frame is answered, dropped or skipped as bad: {last}"
    );
    assert!(count("frames_in") >= 5, "{last}");
    // Each answered frame's line (--stats 1) closed its window, so the last line has none.
    assert!(last["latency_p50_ms"].is_null(), "{last}");
    // A stats line per frame answered (--stats 1), then the last one.
    assert_eq!(stats.len() as u64, count("frames_out") + 1, "{stdout}");
    assert!(stats[0]["latency_p99_ms"].as_f64().unwrap() > 0.0);
}

#[test]
fn bench_drives_the_node_over_dds_with_vga_frames_and_reports_frames_per_second() {
    let Some(python) = common::venv_python("cyclonedds") else {
        return common::missing_input("the cyclonedds wheel (CI venv)");
    };
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/synthetic.toml");
    let out = common::command()
        .args([
            "bench", "--config", config, "--mode", "ros2", "--batch", "2",
        ])
        .args(["--steps", "1", "--json"])
        .env("RCFUSION_PYTHON", &python)
        .env("ROS_DOMAIN_ID", (domain() + 60).to_string())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["mode"], "ros2");
    let r = &v["ros2"];
    assert_eq!(
        (r["width"].as_u64(), r["height"].as_u64()),
        (Some(640), Some(480))
    );
    assert_eq!(r["regions_per_frame"], 2);
    let (p50, p99) = (
        r["latency_p50_ms"].as_f64().unwrap(),
        r["latency_p99_ms"].as_f64().unwrap(),
    );
    assert!(0.0 < p50 && p50 <= p99, "{r}");
    let fps = r["frames_per_s"].as_f64().unwrap();
    assert!(fps > 0.0, "{r}");
    assert!(
        (v["pairs_per_s"].as_f64().unwrap() / fps - 2.0).abs() < 1e-9,
        "{v}"
    );
    assert!(r["forward_ms"].as_f64().unwrap() > 0.0);
    // Without the peer's Python, the mode says what it needs.
    let out = common::command()
        .args([
            "bench", "--config", config, "--mode", "ros2", "--steps", "1",
        ])
        .env("RCFUSION_PYTHON", "/nonexistent/python")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("cannot import cyclonedds"),
        "{err}"
    );
}
