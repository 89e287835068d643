//! `rcfusion predict` and `rcfusion import` as a user runs them.

use crate::common;

use std::path::Path;
use std::process::Output;

use common::{max_abs_diff, rcfusion};

fn stdout_json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

fn probabilities(v: &serde_json::Value) -> Vec<f32> {
    v["probabilities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_f64().unwrap() as f32)
        .collect()
}

/// A case's state dict, `[model]` config and class list, written as a user would have them.
struct Imported {
    _dir: tempfile::TempDir,
    weights: String,
    config: String,
    classes: String,
}

impl Imported {
    fn new(case: &common::Case) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let path = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
        let (weights, config, classes) = (
            path("rcfusion.safetensors"),
            path("model.toml"),
            path("classes.txt"),
        );
        case.write_safetensors(Path::new(&weights));
        case.write_config(Path::new(&config));
        std::fs::write(&classes, case.classes.join("\n")).unwrap();
        Self {
            _dir: dir,
            weights,
            config,
            classes,
        }
    }

    /// `predict` on this state dict with the given images and extra flags.
    fn predict(&self, rgb: &str, normals: &str, extra: &[&str]) -> Output {
        let mut args = vec![
            "predict",
            "--checkpoint",
            &self.weights,
            "--config",
            &self.config,
            "--classes",
            &self.classes,
            "--rgb",
            rgb,
            "--normals",
            normals,
        ];
        args.extend_from_slice(extra);
        rcfusion(&args)
    }
}

#[test]
fn predict_json_gives_pytorch_probabilities_for_imported_weights_and_native_checkpoints() {
    let case = common::case("gru_all_224");
    let files = Imported::new(&case);
    let rgb = case.image(&case.images.rgb[1]);
    let normals = case.image(&case.images.normals[1]);
    let (rgb, normals) = (rgb.to_str().unwrap(), normals.to_str().unwrap());

    let imported = stdout_json(&files.predict(rgb, normals, &["--top-k", "3", "--json"]));
    let expected = &case.expected.probabilities[1];
    let found = probabilities(&imported);
    assert!(
        max_abs_diff(&found, expected) < 1e-4,
        "{found:?} vs {expected:?}"
    );
    let top = imported["top"].as_array().unwrap();
    assert_eq!(top.len(), 3);
    let best = (0..expected.len())
        .max_by(|&a, &b| expected[a].total_cmp(&expected[b]))
        .unwrap();
    assert_eq!(top[0]["label"], case.classes[best].as_str());

    // The same weights as a native checkpoint need nothing but the images.
    let out_dir = tempfile::tempdir().unwrap();
    let native = out_dir.path().join("rcfusion.bpk");
    let import = |flag: &str, out: &Path| {
        stdout_json(&rcfusion(&[
            "import",
            flag,
            &files.weights,
            "--config",
            &files.config,
            "--classes",
            &files.classes,
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]))
    };
    let said = import("--checkpoint", &native);
    assert_eq!(said["out"], native.to_str().unwrap());
    assert_eq!(said["classes"], case.classes.len());
    assert_eq!(said["modality"], "rgbd");
    // --weights, as import called it before, still works.
    let alias = out_dir.path().join("alias.bpk");
    assert_eq!(import("--weights", &alias)["out"], alias.to_str().unwrap());
    let from_native = stdout_json(&rcfusion(&[
        "predict",
        "--checkpoint",
        native.to_str().unwrap(),
        "--rgb",
        rgb,
        "--normals",
        normals,
        "--json",
    ]));
    assert_eq!(probabilities(&from_native), found);
}

#[test]
fn predict_without_config_for_a_state_dict_says_what_is_missing() {
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    case.write_safetensors(&weights);
    let out = rcfusion(&[
        "predict",
        "--checkpoint",
        weights.to_str().unwrap(),
        "--rgb",
        "x.png",
        "--normals",
        "y.png",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--config"), "{err}");
}

#[test]
fn missing_image_is_a_clear_error() {
    let files = Imported::new(&common::case("gru_all_64"));
    let out = files.predict("/nonexistent/rgb.png", "/nonexistent/n.png", &[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/rgb.png"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn corrupt_or_foreign_checkpoints_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("broken.bpk");
    std::fs::write(&corrupt, b"definitely not a burnpack").unwrap();
    let unknown = dir.path().join("weights.onnx");
    std::fs::write(&unknown, b"x").unwrap();
    let missing = dir.path().join("absent.bpk");
    for (path, needle) in [
        (&corrupt, "broken.bpk"),
        (&unknown, "unknown weight format"),
        (&missing, "absent.bpk"),
    ] {
        let out = rcfusion(&[
            "predict",
            "--checkpoint",
            path.to_str().unwrap(),
            "--config",
            common::fixtures()
                .join("parity/model_d8_m6.toml")
                .to_str()
                .unwrap(),
            "--classes",
            common::fixtures()
                .join("parity/classes.txt")
                .to_str()
                .unwrap(),
            "--rgb",
            "a.png",
            "--normals",
            "b.png",
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{needle}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// A synthetic 160×120 frame: a colour gradient with texture, and a tilted plane of depth with
/// a bump and a hole of missing depth.
pub fn write_frame(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let (w, h) = (160u32, 120u32);
    let rgb = image::RgbImage::from_fn(w, h, |x, y| {
        let t = ((x * 7 + y * 13) % 32) as u8;
        image::Rgb([(x + t as u32) as u8, (y * 2) as u8, (255 - x) as u8 ^ t])
    });
    let depth = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
        let (dx, dy) = (x as f64 - 60.0, y as f64 - 50.0);
        let bump = 120.0 * (-(dx * dx + dy * dy) / 300.0).exp();
        let hole = (100..110).contains(&x) && (70..80).contains(&y);
        let mm = 700.0 + 2.0 * x as f64 + 3.0 * y as f64 - bump;
        image::Luma([if hole { 0 } else { mm as u16 }])
    });
    let (rgb_path, depth_path) = (dir.join("frame_rgb.png"), dir.join("frame_depth.png"));
    rgb.save(&rgb_path).unwrap();
    depth.save(&depth_path).unwrap();
    (rgb_path, depth_path)
}

/// `predict --frame-rgb --frame-depth --boxes --json` with intrinsics 300,310,80,60.
pub fn predict_frame(
    checkpoint: &str,
    (rgb, depth): (&Path, &Path),
    boxes: &Path,
    extra: &[&str],
) -> Output {
    let path = |p: &Path| p.to_str().unwrap().to_string();
    let (rgb, depth, boxes) = (path(rgb), path(depth), path(boxes));
    let mut args = vec![
        "predict",
        "--checkpoint",
        checkpoint,
        "--frame-rgb",
        &rgb,
        "--frame-depth",
        &depth,
        "--boxes",
        &boxes,
        "--intrinsics",
        "300,310,80,60",
        "--json",
    ];
    args.extend_from_slice(extra);
    rcfusion(&args)
}

#[test]
fn each_box_of_a_frame_answers_as_its_crop_and_loc_do_even_at_the_edges() {
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = case.write_native(dir.path(), "model");
    let checkpoint = checkpoint.to_str().unwrap();
    let (frame_rgb, frame_depth) = write_frame(dir.path());
    // Inside; over the left and bottom edges; over the right and top edges; outside.
    let boxes = [
        [30, 20, 50, 40],
        [-10, 90, 40, 50],
        [140, -5, 40, 30],
        [200, 0, 10, 10],
    ];
    let regions = [[30, 20, 50, 40], [0, 90, 30, 30], [140, 0, 20, 25]];
    let boxes_file = dir.path().join("boxes.json");
    std::fs::write(
        &boxes_file,
        serde_json::json!({ "boxes": boxes }).to_string(),
    )
    .unwrap();
    let intrinsics = "300,310,80,60";
    let out = predict_frame(checkpoint, (&frame_rgb, &frame_depth), &boxes_file, &[]);
    // The box outside the frame fails the command, after every box is answered in order.
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("1 of 4 boxes could not be predicted"), "{err}");
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    for (line, asked) in lines.iter().zip(&boxes) {
        assert_eq!(line["box"], serde_json::json!(asked));
    }
    let error = lines[3]["error"].as_str().unwrap();
    assert!(error.contains("outside the 160×120 frame"), "{error}");

    // Each region cut by hand, with its 1-based corner in a _loc.txt, through predict --depth.
    let rgb = image::open(&frame_rgb).unwrap().to_rgb8();
    let depth = image::open(&frame_depth).unwrap().to_luma16();
    for (i, (line, [x, y, w, h])) in lines.iter().zip(regions).enumerate() {
        assert_eq!(line["region"], serde_json::json!([x, y, w, h]));
        assert_eq!(line["clipped"], i > 0);
        let stem = dir.path().join(format!("box{i}"));
        let crop = format!("{}_crop.png", stem.display());
        let depthcrop = format!("{}_depthcrop.png", stem.display());
        image::imageops::crop_imm(&rgb, x, y, w, h)
            .to_image()
            .save(&crop)
            .unwrap();
        image::imageops::crop_imm(&depth, x, y, w, h)
            .to_image()
            .save(&depthcrop)
            .unwrap();
        std::fs::write(
            format!("{}_loc.txt", stem.display()),
            format!("{},{}", x + 1, y + 1),
        )
        .unwrap();
        let expected = stdout_json(&rcfusion(&[
            "predict",
            "--checkpoint",
            checkpoint,
            "--rgb",
            &crop,
            "--depth",
            &depthcrop,
            "--intrinsics",
            intrinsics,
            "--json",
        ]));
        let expected: Vec<f64> = probabilities(&expected).iter().map(|&p| p as f64).collect();
        let found = probabilities(line);
        assert!(
            max_abs_diff(&found, &expected) < 1e-5,
            "box {i}: {found:?} vs {expected:?}"
        );
    }
    // The location matters: the interior box's crop read as if at the frame's origin differs.
    let at_origin = stdout_json(&rcfusion(&[
        "predict",
        "--checkpoint",
        checkpoint,
        "--rgb",
        &format!("{}_crop.png", dir.path().join("box0").display()),
        "--depth",
        &format!("{}_depthcrop.png", dir.path().join("box0").display()),
        "--loc",
        "1,1",
        "--intrinsics",
        intrinsics,
        "--json",
    ]));
    let origin: Vec<f64> = probabilities(&at_origin)
        .iter()
        .map(|&p| p as f64)
        .collect();
    assert!(max_abs_diff(&probabilities(&lines[0]), &origin) > 1e-4);
}
