//! A deployed model sees its inputs as training did: a non-square pair is squared with the
//! checkpoint's own setting through `predict`, `serve` (HTTP and `--stdio`) and
//! `preprocess`; a camera's intrinsics given to `predict` or `serve` encode raw depth as
//! `preprocess` with those `[data]` intrinsics does; `scripts/rcfusion_preprocess.py` (numpy
//! from the CI venv) makes `preprocess`'s images to within one colour level.

use crate::common;
use crate::export::python;
use crate::serve::{Model, Server, b64, floats, images, max_diff, output};

use std::path::{Path, PathBuf};
use std::process::Command;

use common::ok;
use serde_json::{Value, json};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `serve --stdio` answering `lines`, one answer a line.
fn stdio(model: &Model, lines: &[Value]) -> Vec<Value> {
    let lines: Vec<String> = lines.iter().map(Value::to_string).collect();
    let out = ok(crate::serve::stdio(model, &lines));
    out.lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `preprocess` of the dataset `data` (a `[data]` section) at the parity model's 64² into
/// `dir/processed`; the processed set's samples.
fn preprocess(dir: &Path, data: &str) -> Vec<Value> {
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        format!("[model]\nimage_size = 64\n[data]\nprocessed = \"processed\"\n{data}"),
    )
    .unwrap();
    ok(common::rcfusion(&[
        "preprocess",
        "--config",
        s(&config),
        "--strict",
    ]));
    serde_json::from_str(&std::fs::read_to_string(dir.join("processed/manifest.json")).unwrap())
        .unwrap()
}

/// The processed images of the sample named `id`.
fn processed_pair(dir: &Path, samples: &[Value], id: &str) -> (PathBuf, PathBuf) {
    let sample = samples
        .iter()
        .find(|v| v["id"] == id)
        .unwrap_or_else(|| panic!("no sample {id}"));
    let at = |key: &str| dir.join("processed").join(sample[key].as_str().unwrap());
    (at("rgb"), at("normals"))
}

#[test]
fn a_non_square_pair_gets_the_same_answer_through_predict_serve_and_preprocess() {
    let model = Model::new("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let crops = dir.path().join("crops");
    std::fs::create_dir_all(&crops).unwrap();
    // A 120×80 pair whose content is not symmetric, so stretching and padding differ.
    let (rgb, normals) = (crops.join("a_rgb.png"), crops.join("a_normals.png"));
    image::RgbImage::from_fn(120, 80, |x, y| {
        image::Rgb([(x * 2) as u8, (y * 3) as u8, ((x * y) % 251) as u8])
    })
    .save(&rgb)
    .unwrap();
    image::RgbImage::from_fn(120, 80, |x, y| {
        image::Rgb([(128 + x / 2) as u8, (100 + y) as u8, (255 - x / 3) as u8])
    })
    .save(&normals)
    .unwrap();
    for copy in ["b_rgb.png", "b_normals.png"] {
        let from = if copy.contains("rgb") { &rgb } else { &normals };
        std::fs::copy(from, crops.join(copy)).unwrap();
    }
    std::fs::write(
        crops.join("list.csv"),
        "a_rgb.png,a_normals.png,mug,train\nb_rgb.png,b_normals.png,mug,test\n",
    )
    .unwrap();
    let samples = preprocess(
        dir.path(),
        "format = \"list\"\nlist = \"crops/list.csv\"\nlist_depth = \"encoded\"\nroot = \"crops\"\n",
    );
    let (square_rgb, square_normals) = processed_pair(dir.path(), &samples, "a_rgb");
    let trained_on = model.predict(&["--rgb", s(&square_rgb), "--normals", s(&square_normals)]);

    let predicted = model.predict(&["--rgb", s(&rgb), "--normals", s(&normals)]);
    assert!(
        max_diff(&predicted, &trained_on) < 1e-5,
        "{predicted:?} vs {trained_on:?}"
    );
    let server = Server::start(&model, &[]);
    let request = json!({"inputs": [
        images("rgb", vec![b64(&rgb)]),
        images("normals", vec![b64(&normals)]),
    ]});
    let (status, answer) = server.infer(&request);
    assert_eq!(status, 200, "{answer}");
    let served = floats(&output(&answer, "probabilities")["data"]);
    assert!(max_diff(&served, &trained_on) < 1e-5, "{served:?}");
    let answers = stdio(&model, &[json!({"id": 1, "rgb": rgb, "normals": normals})]);
    let lined = floats(&answers[0]["probabilities"]);
    assert!(max_diff(&lined, &trained_on) < 1e-5, "{answers:?}");
}

/// A synthetic Washington-layout set (non-square crops with holes in their depth, each with
/// its `_loc.txt`) under `dir/raw`.
fn synthetic(dir: &Path) {
    common::synth(&dir.join("raw"), 2, 2, 3);
}

/// The raw crop files of sample `id` of the synthetic set.
fn raw_crop(dir: &Path, id: &str) -> (PathBuf, PathBuf, PathBuf) {
    let category = id.rsplitn(4, '_').last().unwrap();
    let instance = id.rsplitn(3, '_').last().unwrap();
    let base = dir.join("raw").join(category).join(instance);
    (
        base.join(format!("{id}_crop.png")),
        base.join(format!("{id}_depthcrop.png")),
        base.join(format!("{id}_loc.txt")),
    )
}

#[test]
fn a_cameras_intrinsics_encode_raw_depth_as_preprocess_with_them_does() {
    let model = Model::new("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    synthetic(dir.path());
    let k = [525.0, 530.0, 300.0, 260.0];
    let samples = preprocess(
        dir.path(),
        &format!(
            "root = \"raw\"\nfx = {}\nfy = {}\ncx = {}\ncy = {}\n",
            k[0], k[1], k[2], k[3]
        ),
    );
    let id = samples[0]["id"].as_str().unwrap();
    let (square_rgb, square_normals) = processed_pair(dir.path(), &samples, id);
    let trained_on = model.predict(&["--rgb", s(&square_rgb), "--normals", s(&square_normals)]);
    let (rgb, depth, loc) = raw_crop(dir.path(), id);

    let with_k = model.predict(&[
        "--rgb",
        s(&rgb),
        "--depth",
        s(&depth),
        "--intrinsics",
        "525,530,300,260",
    ]);
    assert!(
        max_diff(&with_k, &trained_on) < 1e-5,
        "{with_k:?} vs {trained_on:?}"
    );
    let default_k = model.predict(&["--rgb", s(&rgb), "--depth", s(&depth)]);
    assert!(
        max_diff(&default_k, &trained_on) > 1e-4,
        "the intrinsics must matter"
    );

    let corner: Vec<i64> = std::fs::read_to_string(&loc)
        .unwrap()
        .trim()
        .split(',')
        .map(|v| v.trim().parse().unwrap())
        .collect();
    let server = Server::start(&model, &[]);
    let request = json!({
        "inputs": [
            images("rgb", vec![b64(&rgb)]),
            images("depth", vec![b64(&depth)]),
            {"name": "loc", "datatype": "INT32", "shape": [1, 2], "data": corner},
        ],
        "parameters": {"intrinsics": k},
    });
    let (status, answer) = server.infer(&request);
    assert_eq!(status, 200, "{answer}");
    let served = floats(&output(&answer, "probabilities")["data"]);
    assert!(max_diff(&served, &trained_on) < 1e-5, "{served:?}");
    let answers = stdio(
        &model,
        &[
            json!({"id": 1, "rgb": rgb, "depth": depth, "intrinsics": k}),
            json!({"id": 2, "rgb": rgb, "depth": depth, "intrinsics": [0, 1, 2, 3]}),
        ],
    );
    let lined = floats(&answers[0]["probabilities"]);
    assert!(max_diff(&lined, &trained_on) < 1e-5, "{answers:?}");
    assert!(
        answers[1]["error"]
            .as_str()
            .unwrap()
            .contains("focal lengths positive"),
        "{answers:?}"
    );
    let err = common::failure(common::rcfusion(&[
        "predict",
        "--checkpoint",
        &model.checkpoint,
        "--rgb",
        s(&rgb),
        "--depth",
        s(&depth),
        "--intrinsics",
        "525,530",
    ]));
    assert!(err.contains("fx,fy,cx,cy"), "{err}");
}

/// Every channel of two images of the same size differs by at most this.
fn largest_difference(a: &Path, b: &Path) -> u8 {
    let (a, b) = (
        image::open(a).unwrap().to_rgb8(),
        image::open(b).unwrap().to_rgb8(),
    );
    assert_eq!(a.dimensions(), b.dimensions());
    a.as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap()
}

#[test]
fn the_python_preprocessing_makes_preprocess_images_to_one_colour_level() {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    synthetic(dir.path());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/rcfusion_preprocess.py");
    for (square, intrinsics) in [("pad", None), ("stretch", Some("525,530,300,260"))] {
        let out = dir.path().join(square);
        let mut data = format!("root = \"raw\"\nsquare = \"{square}\"\n");
        if let Some(k) = intrinsics {
            let k: Vec<&str> = k.split(',').collect();
            data += &format!(
                "fx = {}\nfy = {}\ncx = {}\ncy = {}\n",
                k[0], k[1], k[2], k[3]
            );
        }
        // Each variant in its own folder: `preprocess` refuses to remake a set over other
        // settings.
        std::fs::create_dir_all(&out).unwrap();
        std::os::unix::fs::symlink(dir.path().join("raw"), out.join("raw")).unwrap();
        let samples = preprocess(&out, &data);
        let settings = out.join("processed/settings.json");
        for sample in &samples {
            let id = sample["id"].as_str().unwrap();
            let (rgb, depth, loc) = raw_crop(dir.path(), id);
            let (made_rgb, made_normals) = (out.join("py_rgb.png"), out.join("py_normals.png"));
            let mut args = vec![
                s(&script).to_string(),
                "--rgb".into(),
                s(&rgb).into(),
                "--depth".into(),
                s(&depth).into(),
                "--loc".into(),
                s(&loc).into(),
                "--settings".into(),
                s(&settings).into(),
                "--out-rgb".into(),
                s(&made_rgb).into(),
                "--out-normals".into(),
                s(&made_normals).into(),
            ];
            if let Some(k) = intrinsics {
                // Given on the command line too, as a deployment would.
                args.extend(["--intrinsics".into(), k.into()]);
            }
            let run = Command::new(&python).args(&args).output().unwrap();
            assert!(
                run.status.success(),
                "{}",
                String::from_utf8_lossy(&run.stderr)
            );
            let (want_rgb, want_normals) = processed_pair(&out, &samples, id);
            let off = largest_difference(&made_rgb, &want_rgb);
            assert!(off <= 1, "{id} {square}: RGB differs by {off} levels");
            let off = largest_difference(&made_normals, &want_normals);
            assert!(off <= 1, "{id} {square}: normals differ by {off} levels");
        }
    }
}
