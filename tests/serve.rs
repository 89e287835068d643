//! `rcfusion serve` driven as a robot's client would: the real binary over real TCP with an
//! HTTP client, and `--stdio` through pipes.

use crate::common;

use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use base64::Engine;
use base64::engine::general_purpose::STANDARD as BASE64;
use serde_json::{Value, json};

use common::{ok, rcfusion};

/// A parity case's weights as a native checkpoint, with its images and a raw depth crop.
pub struct Model {
    dir: tempfile::TempDir,
    pub checkpoint: String,
    rgb: Vec<PathBuf>,
    normals: Vec<PathBuf>,
    classes: Vec<String>,
}

impl Model {
    pub fn new(case: &str) -> Self {
        let case = common::case(case);
        let dir = tempfile::tempdir().unwrap();
        let checkpoint = case.write_native(dir.path(), "rcfusion");
        let path = |p: &Path| p.to_str().unwrap().to_string();
        let size = case.model.image_size as u32;
        // A raw 16-bit depth crop of a dome, beside the RGB crops of the same size.
        let depth = image::ImageBuffer::from_fn(size, size, |x, y| {
            let (dx, dy) = (x as f64 - size as f64 / 2.0, y as f64 - size as f64 / 2.0);
            image::Luma([(900.0 + (dx * dx + dy * dy).sqrt() * 4.0) as u16])
        });
        depth.save(dir.path().join("depth.png")).unwrap();
        Self {
            checkpoint: path(&checkpoint),
            rgb: case.images.rgb.iter().map(|r| case.image(r)).collect(),
            normals: case.images.normals.iter().map(|n| case.image(n)).collect(),
            classes: case.classes.clone(),
            dir,
        }
    }

    fn depth(&self) -> PathBuf {
        self.dir.path().join("depth.png")
    }

    /// `predict --json`'s probabilities for a pair given as predict's flags.
    pub fn predict(&self, flags: &[&str]) -> Vec<f64> {
        let mut args = vec!["predict", "--checkpoint", &self.checkpoint, "--json"];
        args.extend_from_slice(flags);
        let out: Value = serde_json::from_str(&ok(rcfusion(&args))).unwrap();
        floats(&out["probabilities"])
    }
}

pub fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

pub fn b64(path: &Path) -> String {
    BASE64.encode(std::fs::read(path).unwrap())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A running `rcfusion serve`; killed when dropped.
pub struct Server {
    child: Child,
    address: SocketAddr,
    /// The server's stderr, line by line.
    log: Arc<Mutex<Vec<String>>>,
}

impl Server {
    /// Starts on a free port and waits until it is ready.
    pub fn start(model: &Model, extra: &[&str]) -> Self {
        Self::start_with(model, extra, &[])
    }

    /// [`Server::start`] with `env` set for the server.
    fn start_with(model: &Model, extra: &[&str], env: &[(&str, &str)]) -> Self {
        let mut command = common::command();
        command
            .args(["serve", "--checkpoint", &model.checkpoint])
            .args(["--listen", "127.0.0.1:0"])
            .args(extra)
            .envs(env.iter().copied())
            .stderr(Stdio::piped());
        let mut child = command.spawn().unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let stderr = BufReader::new(child.stderr.take().unwrap());
        let lines = log.clone();
        std::thread::spawn(move || {
            for line in stderr.lines().map_while(Result::ok) {
                lines.lock().unwrap().push(line);
            }
        });
        let deadline = Instant::now() + Duration::from_secs(60);
        let first = loop {
            if let Some(line) = log.lock().unwrap().first() {
                break line.clone();
            }
            assert!(Instant::now() < deadline, "the server printed nothing");
            std::thread::sleep(Duration::from_millis(10));
        };
        let address = first
            .strip_prefix("listening on http://")
            .and_then(|rest| rest.split_whitespace().next())
            .unwrap_or_else(|| panic!("unexpected first line {first:?}"))
            .parse()
            .unwrap();
        let server = Self {
            child,
            address,
            log,
        };
        let deadline = Instant::now() + Duration::from_secs(120);
        while server.get("/v2/health/ready").0 != 200 {
            assert!(Instant::now() < deadline, "server never became ready");
            std::thread::sleep(Duration::from_millis(20));
        }
        server
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.address)
    }

    fn get(&self, path: &str) -> (u16, String) {
        let mut response = agent().get(self.url(path)).call().unwrap();
        let status = response.status().as_u16();
        (status, response.body_mut().read_to_string().unwrap())
    }

    fn post(&self, path: &str, body: &str) -> (u16, Value) {
        let mut response = agent()
            .post(self.url(path))
            .header("content-type", "application/json")
            .send(body)
            .unwrap();
        let status = response.status().as_u16();
        let text = response
            .body_mut()
            .with_config()
            .limit(64 << 20)
            .read_to_string()
            .unwrap();
        let body = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}: {text}"));
        (status, body)
    }

    pub fn infer(&self, request: &Value) -> (u16, Value) {
        self.post("/v2/models/rcfusion/infer", &request.to_string())
    }

    /// The value of one metric line, by its exact name and labels.
    fn metric(&self, series: &str) -> f64 {
        let (_, text) = self.get("/metrics");
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
            .map_or(0.0, |v| v.trim().parse().unwrap())
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into()
}

pub fn images(name: &str, data: Vec<String>) -> Value {
    json!({"name": name, "datatype": "BYTES", "shape": [data.len()], "data": data})
}

/// An infer request for pairs of RGB and normal images.
fn normals_request(pairs: &[(&Path, &Path)], top_k: usize) -> Value {
    json!({
        "inputs": [
            images("rgb", pairs.iter().map(|(r, _)| b64(r)).collect()),
            images("normals", pairs.iter().map(|(_, n)| b64(n)).collect()),
        ],
        "parameters": {"top_k": top_k},
    })
}

pub fn output<'a>(answer: &'a Value, name: &str) -> &'a Value {
    answer["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["name"] == name)
        .unwrap_or_else(|| panic!("no output {name} in {answer}"))
}

pub fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn a_request_matches_predict_json_for_normals_and_raw_depth() {
    let model = Model::new("gru_all_64");
    let server = Server::start(&model, &[]);
    assert_eq!(server.get("/v2/health/live").0, 200);

    let (status, metadata) = server.get("/v2/models/rcfusion");
    assert_eq!(status, 200);
    let metadata: Value = serde_json::from_str(&metadata).unwrap();
    assert_eq!(metadata["name"], "rcfusion");
    assert_eq!(metadata["classes"], json!(model.classes));
    assert_eq!(
        metadata["preprocessing"]["depth_encoding"],
        "surface_normals"
    );
    assert_eq!(metadata["outputs"][0]["shape"], json!([-1, 5]));

    let (rgb, normals) = (&model.rgb[1], &model.normals[1]);
    let expected = model.predict(&["--rgb", s(rgb), "--normals", s(normals)]);
    let (status, answer) = server.infer(&normals_request(&[(rgb, normals)], 3));
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["model_name"], "rcfusion");
    let probabilities = output(&answer, "probabilities");
    assert_eq!(probabilities["shape"], json!([1, 5]));
    let found = floats(&probabilities["data"]);
    assert!(
        max_diff(&found, &expected) < 1e-5,
        "{found:?} vs {expected:?}"
    );
    let best = (0..5)
        .max_by(|&a, &b| expected[a].total_cmp(&expected[b]))
        .unwrap();
    assert_eq!(
        output(&answer, "label")["data"],
        json!([model.classes[best]])
    );
    assert_eq!(output(&answer, "top_k_labels")["shape"], json!([1, 3]));

    // Raw depth at a given corner, encoded as predict --depth --loc encodes it.
    let depth = model.depth();
    let expected = model.predict(&["--rgb", s(rgb), "--depth", s(&depth), "--loc", "200,120"]);
    let request = json!({
        "id": "raw-1",
        "inputs": [
            images("rgb", vec![b64(rgb)]),
            images("depth", vec![b64(&depth)]),
            {"name": "loc", "datatype": "INT32", "shape": [1, 2], "data": [200, 120]},
        ],
    });
    let (status, answer) = server.infer(&request);
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["id"], "raw-1");
    let found = floats(&output(&answer, "probabilities")["data"]);
    assert!(
        max_diff(&found, &expected) < 1e-5,
        "{found:?} vs {expected:?}"
    );
    // The corner matters: without it the answer differs.
    let at_origin = model.predict(&["--rgb", s(rgb), "--depth", s(&depth), "--loc", "1,1"]);
    assert!(max_diff(&at_origin, &expected) > 1e-4);

    // The request log: a line per request, inference with its pairs and times.
    let log = server.log.lock().unwrap().clone();
    assert!(
        log.iter()
            .any(|l| l.starts_with("GET /v2/models/{name} 200: ") && l.ends_with(" ms in all")),
        "{log:#?}"
    );
    let inferred: Vec<&String> = log
        .iter()
        .filter(|l| l.starts_with("POST /v2/models/{name}/infer 200: 1 pair, queue "))
        .collect();
    assert_eq!(inferred.len(), 2, "{log:#?}");
    assert!(
        inferred.iter().all(|l| l.contains(" ms, inference ")),
        "{inferred:?}"
    );
}

#[test]
fn the_request_log_is_a_json_object_per_request_with_its_pairs_and_times() {
    let model = Model::new("gru_all_64");
    let server = Server::start(&model, &["--log-format", "json"]);
    let pairs = [
        (model.rgb[0].as_path(), model.normals[0].as_path()),
        (model.rgb[1].as_path(), model.normals[1].as_path()),
    ];
    let (status, _) = server.infer(&normals_request(&pairs, 1));
    assert_eq!(status, 200);
    let (status, _) = server.post("/v2/models/rcfusion/infer", "{not json");
    assert_eq!(status, 400);
    let deadline = Instant::now() + Duration::from_secs(10);
    let lines: Vec<Value> = loop {
        let lines: Vec<Value> = server
            .log
            .lock()
            .unwrap()
            .iter()
            .filter_map(|l| serde_json::from_str(l).ok())
            .filter(|v: &Value| v["route"] == "/v2/models/{name}/infer")
            .collect();
        if lines.len() == 2 || Instant::now() > deadline {
            break lines;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(lines.len(), 2, "{lines:?}");
    let (answered, refused) = (&lines[0], &lines[1]);
    assert_eq!(answered["method"], "POST");
    assert_eq!(answered["status"], 200);
    assert_eq!(answered["pairs"], 2);
    assert!(answered["queue_wait_ms"].as_f64().unwrap() >= 0.0);
    let inference = answered["inference_ms"].as_f64().unwrap();
    let total = answered["total_ms"].as_f64().unwrap();
    assert!(inference > 0.0 && total >= inference, "{answered}");
    assert!(answered["time"].as_str().unwrap().ends_with('Z'));
    assert_eq!(refused["status"], 400);
    assert!(
        refused["pairs"].is_null() && refused["inference_ms"].is_null(),
        "{refused}"
    );
}

/// With tuning on, the server times its plans while it warms up (at batch 1 and at
/// `--max-batch`) and never while answering: a request of another batch size runs on the
/// default plans instead of waiting for its own to be timed.
#[test]
fn the_server_tunes_while_warming_up_and_not_while_answering() {
    let model = Model::new("gru_all_64");
    let cache = tempfile::tempdir().unwrap();
    let env = [
        ("RCFUSION_TUNE", "on"),
        ("RCFUSION_CACHE_DIR", s(cache.path())),
    ];
    let server = Server::start_with(&model, &["--max-batch", "4"], &env);
    let batches = || {
        let file = std::fs::read(cache.path().join("conv-plans.json")).unwrap();
        let file: Value = serde_json::from_slice(&file).unwrap();
        let mut batches: Vec<u64> = file["entries"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["shape"]["batch"].as_u64().unwrap())
            .collect();
        batches.sort();
        batches.dedup();
        batches
    };
    assert_eq!(batches(), [1, 4]);
    let n = model.rgb.len();
    let pairs: Vec<(&Path, &Path)> = (0..3)
        .map(|i| (model.rgb[i % n].as_path(), model.normals[i % n].as_path()))
        .collect();
    let (status, answer) = server.infer(&normals_request(&pairs, 1));
    assert_eq!(status, 200, "{answer}");
    assert_eq!(output(&answer, "label")["shape"], json!([3]), "{answer}");
    assert_eq!(batches(), [1, 4], "a batch of 3 was timed while answering");
}

/// The server runs with its heap marked for transparent huge pages where the kernel gives them
/// only to memory marked for them (the caller's other glibc tunables kept), and as started
/// where the caller chose otherwise.
#[test]
fn the_server_asks_for_huge_pages_where_the_kernel_waits_to_be_asked() {
    let model = Model::new("gru_all_64");
    let mode =
        std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled").unwrap_or_default();
    // Whether the kernel may back the heap with huge pages: `THPeligible` in the heap's smaps.
    let heap_eligible = |tunables: &str| {
        let server = Server::start_with(&model, &[], &[("GLIBC_TUNABLES", tunables)]);
        let smaps = std::fs::read_to_string(format!("/proc/{}/smaps", server.child.id())).unwrap();
        let heap = smaps.split_once("[heap]").expect("the server has a heap").1;
        let eligible = heap.lines().find_map(|l| l.strip_prefix("THPeligible:"));
        eligible.map(|e| e.trim() == "1")
    };
    let asked = mode.contains("[madvise]") || mode.contains("[always]");
    assert_eq!(
        heap_eligible("glibc.malloc.arena_max=2"),
        Some(asked),
        "{mode:?}"
    );
    let always = mode.contains("[always]");
    assert_eq!(
        heap_eligible("glibc.malloc.hugetlb=0"),
        Some(always),
        "{mode:?}"
    );
}

#[test]
fn a_model_that_cannot_be_loaded_ends_the_server_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("model.bpk");
    std::fs::write(&bad, b"not a checkpoint").unwrap();
    for extra in [&["--listen", "127.0.0.1:0"][..], &["--stdio"][..]] {
        let mut args = vec!["serve", "--checkpoint", s(&bad)];
        args.extend_from_slice(extra);
        let err = common::failure(rcfusion(&args));
        assert!(err.contains("cannot load the model"), "{err}");
        assert!(err.contains("model.bpk"), "{err}");
    }
}

#[test]
fn concurrent_requests_get_their_own_answers_and_run_in_batches() {
    let model = Model::new("gru_all_64");
    // Four distinct pairs; each client sends one of them with its own top_k.
    let pairs: Vec<(PathBuf, PathBuf)> = (0..2)
        .flat_map(|i| (0..2).map(move |j| (i, j)))
        .map(|(i, j)| (model.rgb[i].clone(), model.normals[j].clone()))
        .collect();
    let expected: Vec<Vec<f64>> = pairs
        .iter()
        .map(|(r, n)| model.predict(&["--rgb", s(r), "--normals", s(n)]))
        .collect();
    let server = Server::start(&model, &["--max-batch", "8", "--max-wait-ms", "200"]);
    let answers: Vec<(usize, usize, u16, Value)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..32)
            .map(|c| {
                let (server, pairs) = (&server, &pairs);
                scope.spawn(move || {
                    let which = c % pairs.len();
                    let top_k = 1 + c % 5;
                    let (r, n) = &pairs[which];
                    let (status, answer) = server.infer(&normals_request(&[(r, n)], top_k));
                    (which, top_k, status, answer)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (which, top_k, status, answer) in answers {
        assert_eq!(status, 200, "{answer}");
        let found = floats(&output(&answer, "probabilities")["data"]);
        assert!(
            max_diff(&found, &expected[which]) < 1e-5,
            "pair {which}: {found:?}"
        );
        assert_eq!(output(&answer, "top_k_labels")["shape"], json!([1, top_k]));
    }
    let batches = server.metric("rcfusion_batch_size_count");
    let singles = server.metric("rcfusion_batch_size_bucket{le=\"1.0\"}");
    assert!(
        batches >= 4.0,
        "32 pairs at most 8 a batch: {batches} batches"
    );
    assert!(batches > singles, "no batch had more than one pair");
    assert_eq!(server.metric("rcfusion_pairs_total"), 32.0);
    assert_eq!(
        server.metric("rcfusion_requests_total{route=\"/v2/models/{name}/infer\",status=\"200\"}"),
        32.0
    );
}

/// A PNG whose header declares `width`×`height` (a bomb when huge), with a tiny body.
fn declared_png(width: u32, height: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
        out.extend((data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend(kind);
        out.extend(data);
        let crc = crc32(&out[start..]);
        out.extend(crc.to_be_bytes());
    }
    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in bytes {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = (crc >> 1) ^ (0xEDB8_8320 & (!(crc & 1)).wrapping_add(1));
            }
        }
        !crc
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut header = Vec::new();
    header.extend(width.to_be_bytes());
    header.extend(height.to_be_bytes());
    header.extend([8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &header);
    chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut out, b"IEND", &[]);
    out
}

fn png_bytes(img: image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

#[test]
fn every_bad_request_gets_its_status_and_message_and_the_server_goes_on() {
    let model = Model::new("gru_all_64");
    let server = Server::start(&model, &["--max-body-mib", "1", "--queue", "8"]);
    let (rgb, normals) = (b64(&model.rgb[0]), b64(&model.normals[0]));
    let good = normals_request(&[(&model.rgb[0], &model.normals[0])], 2);
    let eight_bit = BASE64.encode(png_bytes(image::DynamicImage::ImageLuma8(
        image::GrayImage::new(64, 64),
    )));
    let small = BASE64.encode(png_bytes(image::DynamicImage::ImageRgb8(
        image::RgbImage::new(32, 32),
    )));
    let truncated = BASE64.encode(&std::fs::read(&model.rgb[0]).unwrap()[..200]);
    let bomb = BASE64.encode(declared_png(100_000, 100_000));
    let with = |inputs: Value| json!({"inputs": inputs});
    let cases: Vec<(&str, String, u16, &str)> = vec![
        ("not JSON", "{inputs".into(), 400, "not an inference request"),
        (
            "missing depth",
            with(json!([images("rgb", vec![rgb.clone()])])).to_string(),
            400,
            "needs `depth` (raw 16-bit) or `normals`",
        ),
        (
            "missing rgb",
            with(json!([images("normals", vec![normals.clone()])])).to_string(),
            400,
            "needs `rgb`",
        ),
        (
            "unknown input",
            with(json!([images("colour", vec![rgb.clone()])])).to_string(),
            400,
            "unknown input \"colour\"",
        ),
        (
            "bad base64",
            with(json!([images("rgb", vec!["not*base64".into()]), images("normals", vec![normals.clone()])])).to_string(),
            400,
            "input \"rgb\" [0] is not base64",
        ),
        (
            "not a PNG",
            with(json!([images("rgb", vec![BASE64.encode(b"hello, world")]), images("normals", vec![normals.clone()])])).to_string(),
            400,
            "input \"rgb\" [0] is not an image",
        ),
        (
            "truncated PNG",
            with(json!([images("rgb", vec![truncated]), images("normals", vec![normals.clone()])])).to_string(),
            400,
            "input \"rgb\" [0] is not a readable image",
        ),
        (
            "PNG bomb",
            with(json!([images("rgb", vec![bomb]), images("normals", vec![normals.clone()])])).to_string(),
            400,
            "Image size exceeds limit",
        ),
        (
            "8-bit depth",
            with(json!([images("rgb", vec![rgb.clone()]), images("depth", vec![eight_bit])])).to_string(),
            400,
            "input \"depth\" [0] is 8-bit; expected 16-bit millimetres",
        ),
        (
            "mismatched sizes",
            with(json!([images("rgb", vec![rgb.clone()]), images("normals", vec![small])])).to_string(),
            400,
            "RGB crop is 64×64 but depth image is 32×32",
        ),
        (
            "N disagrees",
            with(json!([images("rgb", vec![rgb.clone(), rgb.clone()]), images("normals", vec![normals.clone()])])).to_string(),
            400,
            "inputs disagree on N",
        ),
        (
            "shape disagrees with data",
            with(json!([{"name": "rgb", "datatype": "BYTES", "shape": [2], "data": [rgb]}, images("normals", vec![normals.clone()])])).to_string(),
            400,
            "has shape [2] but 1 data elements",
        ),
        (
            "wrong datatype",
            with(json!([{"name": "rgb", "datatype": "FP32", "shape": [1], "data": [rgb]}, images("normals", vec![normals.clone()])])).to_string(),
            400,
            "expected BYTES",
        ),
        (
            "top_k out of range",
            json!({"inputs": good["inputs"], "parameters": {"top_k": 9}}).to_string(),
            400,
            "top_k is 9; the model has 5 classes",
        ),
        (
            "more pairs than the queue holds",
            normals_request(&vec![(model.rgb[0].as_path(), model.normals[0].as_path()); 9], 1).to_string(),
            413,
            "9 pairs in one request exceed the queue's 8",
        ),
        (
            "body over the limit",
            json!({"inputs": [images("rgb", vec!["A".repeat(2 << 20)])]}).to_string(),
            413,
            "the body is larger than the 1 MiB limit",
        ),
    ];
    for (what, body, status, message) in cases {
        let (found, answer) = server.post("/v2/models/rcfusion/infer", &body);
        assert_eq!(found, status, "{what}: {answer}");
        let error = answer["error"]
            .as_str()
            .unwrap_or_else(|| panic!("{what}: {answer}"));
        assert!(
            error.contains(message),
            "{what}: {error:?} lacks {message:?}"
        );
        let (after, answer) = server.infer(&good);
        assert_eq!(after, 200, "after {what}: {answer}");
    }
    let (status, answer) = server.post("/v2/models/other/infer", &good.to_string());
    assert_eq!(status, 404);
    assert!(
        answer["error"]
            .as_str()
            .unwrap()
            .contains("no model \"other\"")
    );
}

#[test]
fn a_full_queue_answers_503_at_once() {
    // At 224² one forward pass takes long enough for the queue of two pairs to fill.
    let model = Model::new("gru_all_224");
    let server = Server::start(
        &model,
        &["--queue", "2", "--max-batch", "1", "--max-wait-ms", "0"],
    );
    let request = normals_request(&[(&model.rgb[0], &model.normals[0])], 1);
    let statuses: Vec<(u16, Value)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..24)
            .map(|_| scope.spawn(|| server.infer(&request)))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let full: Vec<&Value> = statuses
        .iter()
        .filter(|(s, _)| *s == 503)
        .map(|(_, a)| a)
        .collect();
    assert!(
        !full.is_empty(),
        "24 requests at once into a queue of 2: none refused"
    );
    for answer in &full {
        assert!(
            answer["error"].as_str().unwrap().contains("queue is full"),
            "{answer}"
        );
    }
    assert!(statuses.iter().all(|(s, _)| *s == 200 || *s == 503));
    assert!(statuses.iter().any(|(s, _)| *s == 200));
    assert_eq!(
        server.infer(&request).0,
        200,
        "served again once the queue drained"
    );
}

#[test]
fn sigterm_answers_the_requests_in_flight_and_exits_0() {
    let model = Model::new("gru_all_64");
    // A batch waits up to 3 s to fill, so the requests are surely waiting when SIGTERM comes.
    let mut server = Server::start(&model, &["--max-batch", "64", "--max-wait-ms", "3000"]);
    let request = normals_request(&[(&model.rgb[0], &model.normals[0])], 1);
    let expected = model.predict(&["--rgb", s(&model.rgb[0]), "--normals", s(&model.normals[0])]);
    let answers = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..6)
            .map(|_| scope.spawn(|| server.infer(&request)))
            .collect();
        let deadline = Instant::now() + Duration::from_secs(30);
        while server.metric("rcfusion_queue_depth") < 6.0 {
            assert!(Instant::now() < deadline, "requests never queued");
            std::thread::sleep(Duration::from_millis(10));
        }
        common::sigterm(&server.child);
        handles
            .into_iter()
            .map(|h| h.join().unwrap())
            .collect::<Vec<_>>()
    });
    for (status, answer) in answers {
        assert_eq!(status, 200, "{answer}");
        let found = floats(&output(&answer, "probabilities")["data"]);
        assert!(max_diff(&found, &expected) < 1e-5);
    }
    let status = server.child.wait().unwrap();
    assert!(status.success(), "exit {status:?}");
    let log = server.log.lock().unwrap().clone();
    assert!(
        log.iter()
            .any(|l| l.contains("every accepted request was answered")),
        "{log:?}"
    );
}

/// `serve --stdio` of `model` given `lines`, run to its end.
pub fn stdio(model: &Model, lines: &[String]) -> std::process::Output {
    let mut child = common::command()
        .args(["serve", "--stdio", "--checkpoint", &model.checkpoint])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    for line in lines {
        writeln!(stdin, "{line}").unwrap();
    }
    drop(stdin);
    child.wait_with_output().unwrap()
}

#[test]
fn stdio_answers_in_order_and_reports_bad_lines_without_stopping() {
    let model = Model::new("gru_all_64");
    let (rgb, normals, depth) = (&model.rgb[0], &model.normals[1], model.depth());
    let by_path = model.predict(&["--rgb", s(rgb), "--normals", s(normals)]);
    let raw = model.predict(&["--rgb", s(rgb), "--depth", s(&depth), "--loc", "30,40"]);
    let lines = [
        json!({"id": 1, "rgb": rgb, "normals": normals}).to_string(),
        "this is not JSON".to_string(),
        json!({"id": "two", "rgb_png": b64(rgb), "normals_png": b64(normals), "top_k": 2})
            .to_string(),
        json!({"id": 3, "rgb": "missing.png", "normals": normals}).to_string(),
        json!({"id": 4, "rgb": rgb, "depth": depth, "loc": [30, 40]}).to_string(),
        json!({"id": 5, "rgb": rgb, "normals": normals, "colour": "red"}).to_string(),
        json!({"id": 6, "rgb_png": "***", "normals": normals}).to_string(),
        json!({"id": 7, "rgb": rgb, "normals": normals}).to_string(),
    ];
    let out = stdio(&model, &lines);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let answers: Vec<Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(answers.len(), lines.len(), "{answers:?}");
    let ids: Vec<Value> = answers.iter().map(|a| a["id"].clone()).collect();
    assert_eq!(
        ids,
        vec![
            json!(1),
            Value::Null,
            json!("two"),
            json!(3),
            json!(4),
            json!(5),
            json!(6),
            json!(7)
        ]
    );
    for i in [0, 2, 7] {
        assert!(
            max_diff(&floats(&answers[i]["probabilities"]), &by_path) < 1e-5,
            "{}",
            answers[i]
        );
    }
    assert_eq!(answers[2]["top"].as_array().unwrap().len(), 2);
    assert!(max_diff(&floats(&answers[4]["probabilities"]), &raw) < 1e-5);
    let error = |i: usize| {
        answers[i]["error"]
            .as_str()
            .unwrap_or_else(|| panic!("{}", answers[i]))
            .to_string()
    };
    assert!(error(1).contains("line 2: not a request"), "{}", error(1));
    assert!(
        error(3).contains("cannot read rgb missing.png"),
        "{}",
        error(3)
    );
    assert!(
        error(5).contains("line 6: not a request: unknown field `colour`"),
        "{}",
        error(5)
    );
    assert!(error(6).contains("rgb_png is not base64"), "{}", error(6));
}

#[test]
fn a_body_that_stops_arriving_is_answered_408_and_its_connection_closed() {
    let model = Model::new("gru_all_64");
    let server = Server::start(&model, &["--body-timeout-s", "1"]);
    let mut stream = std::net::TcpStream::connect(server.address).unwrap();
    stream
        .write_all(
            b"POST /v2/models/rcfusion/infer HTTP/1.1\r\nHost: localhost\r\n\
              Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{\"inputs\": [",
        )
        .unwrap();
    let sent = Instant::now();
    stream
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    // The answer, then the end of the stream: the server closed the connection.
    let mut answer = String::new();
    std::io::Read::read_to_string(&mut stream, &mut answer).unwrap();
    let waited = sent.elapsed();
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("--body-timeout-s"), "{answer}");
    assert!(
        waited >= Duration::from_millis(900) && waited < Duration::from_secs(15),
        "{waited:?}"
    );
    // The server goes on serving.
    assert_eq!(server.get("/v2/health/ready").0, 200);
    let err = common::failure(rcfusion(&[
        "serve",
        "--checkpoint",
        &model.checkpoint,
        "--body-timeout-s",
        "0",
    ]));
    assert!(err.contains("--body-timeout-s must be"), "{err}");
}

#[test]
fn a_frame_with_boxes_is_answered_per_box_as_predict_answers_it_from_pngs_raw_json_or_binary() {
    let model = Model::new("gru_all_64");
    let server = Server::start(&model, &[]);
    let dir = model.dir.path();
    let (frame_rgb, frame_depth) = crate::cli_predict::write_frame(dir);
    // Inside; over the left and bottom edges.
    let boxes = [[30, 20, 50, 40], [-10, 90, 40, 50]];
    let boxes_file = dir.join("boxes.json");
    std::fs::write(&boxes_file, json!(boxes).to_string()).unwrap();
    let predicted = crate::cli_predict::predict_frame(
        &model.checkpoint,
        (&frame_rgb, &frame_depth),
        &boxes_file,
        &[],
    );
    let expected: Vec<Vec<f64>> = String::from_utf8(predicted.stdout)
        .unwrap()
        .lines()
        .map(|l| floats(&serde_json::from_str::<Value>(l).unwrap()["probabilities"]))
        .collect();
    assert_eq!(expected.len(), 2);

    let rgb = image::open(&frame_rgb).unwrap().to_rgb8();
    let depth = image::open(&frame_depth).unwrap().to_luma16();
    let (w, h) = rgb.dimensions();
    let intrinsics = json!({"intrinsics": [300.0, 310.0, 80.0, 60.0]});
    let boxes_input = json!({"name": "boxes", "datatype": "INT32", "shape": [2, 4], "data": boxes});
    let pngs = json!({"inputs": [
        images("rgb", vec![b64(&frame_rgb)]),
        images("depth", vec![b64(&frame_depth)]),
        boxes_input,
    ], "parameters": intrinsics});
    let raw = json!({"inputs": [
        {"name": "rgb", "datatype": "UINT8", "shape": [h, w, 3], "data": rgb.as_raw()},
        {"name": "depth", "datatype": "UINT16", "shape": [h, w], "data": depth.as_raw()},
        boxes_input,
    ], "parameters": intrinsics});
    let mut answers = vec![server.infer(&pngs), server.infer(&raw)];

    // The binary extension: the header's length, then the colour, depth and box bytes.
    let mm: Vec<u8> = depth
        .as_raw()
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let box_bytes: Vec<u8> = boxes
        .iter()
        .flatten()
        .flat_map(|v: &i32| v.to_le_bytes())
        .collect();
    let header = json!({"inputs": [
        {"name": "rgb", "datatype": "UINT8", "shape": [h, w, 3], "parameters": {"binary_data_size": rgb.as_raw().len()}},
        {"name": "depth", "datatype": "UINT16", "shape": [h, w], "parameters": {"binary_data_size": mm.len()}},
        {"name": "boxes", "datatype": "INT32", "shape": [2, 4], "parameters": {"binary_data_size": box_bytes.len()}},
    ], "parameters": intrinsics})
    .to_string();
    let mut body = header.clone().into_bytes();
    body.extend_from_slice(rgb.as_raw());
    body.extend_from_slice(&mm);
    body.extend_from_slice(&box_bytes);
    let mut response = agent()
        .post(server.url("/v2/models/rcfusion/infer"))
        .header("content-type", "application/octet-stream")
        .header("inference-header-content-length", header.len().to_string())
        .send(&body[..])
        .unwrap();
    let status = response.status().as_u16();
    let text = response.body_mut().read_to_string().unwrap();
    answers.push((status, serde_json::from_str(&text).unwrap()));

    for (form, (status, answer)) in ["PNGs", "raw JSON", "binary"].iter().zip(&answers) {
        assert_eq!(*status, 200, "{form}: {answer}");
        let found = floats(&output(answer, "probabilities")["data"]);
        assert_eq!(found.len(), 2 * model.classes.len(), "{form}");
        for (row, want) in found.chunks(model.classes.len()).zip(&expected) {
            // predict prints full f32 precision; compare as f32.
            let row: Vec<f64> = row.iter().map(|&v| v as f32 as f64).collect();
            let want: Vec<f64> = want.iter().map(|&v| v as f32 as f64).collect();
            assert!(max_diff(&row, &want) < 1e-5, "{form}: {row:?} vs {want:?}");
        }
        assert_eq!(
            output(answer, "region")["data"],
            json!([30, 20, 50, 40, 0, 90, 30, 30])
        );
        assert_eq!(output(answer, "clipped")["data"], json!([false, true]));
    }

    // A box outside the frame refuses the request, naming it; so does a short binary part.
    let outside = json!({"inputs": [
        images("rgb", vec![b64(&frame_rgb)]),
        images("depth", vec![b64(&frame_depth)]),
        {"name": "boxes", "datatype": "INT32", "shape": [1, 4], "data": [200, 0, 10, 10]},
    ]});
    let (status, answer) = server.infer(&outside);
    assert_eq!(status, 400);
    let error = answer["error"].as_str().unwrap();
    assert!(
        error.contains("input \"boxes\" [0]") && error.contains("outside the 160×120 frame"),
        "{error}"
    );
    let mut response = agent()
        .post(server.url("/v2/models/rcfusion/infer"))
        .header("inference-header-content-length", header.len().to_string())
        .send(&body[..body.len() - 5])
        .unwrap();
    assert_eq!(response.status().as_u16(), 400);
    let text = response.body_mut().read_to_string().unwrap();
    assert!(
        text.contains("input \\\"boxes\\\" claims 32 bytes"),
        "{text}"
    );
}
