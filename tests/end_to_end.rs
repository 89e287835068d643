//! The whole job through the binary on a small synthetic set: synth, preprocess, train all
//! stages, eval, predict — and the errors a user meets on the way.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::{failure, ok, rcfusion};

/// `rcfusion predict --checkpoint <checkpoint>` with the given arguments.
fn predict(checkpoint: &Path, args: &[&str]) -> Output {
    let mut all = vec!["predict", "--checkpoint", checkpoint.to_str().unwrap()];
    all.extend_from_slice(args);
    rcfusion(&all)
}

/// A synthetic raw set in `dir/raw`; returns its path.
fn synth(dir: &Path, options: &[&str]) -> PathBuf {
    let raw = dir.join("raw");
    let mut args = vec!["synth", "--out", raw.to_str().unwrap()];
    args.extend_from_slice(options);
    ok(rcfusion(&args));
    raw
}

fn config(dir: &Path, image_size: usize, train: &str) -> String {
    let path = dir.join("c.toml");
    std::fs::write(
        &path,
        format!(
            "seed = 3\n[model]\nprojection_dim = 32\nmemory = 16\nimage_size = {image_size}\ndropout = 0.2\n\
             from_scratch = true\n\
             [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
             [data.augment]\nflip_horizontal = true\nflip_vertical = true\nrotate90 = true\nscale = [0.8, 1.25]\n\
             [train]\noutput = \"runs\"\n{}",
            common::in_tuned_regime(train)
        ),
    )
    .unwrap();
    path.to_str().unwrap().to_string()
}

#[test]
fn fusion_beats_each_modality_and_predict_answers() {
    let dir = tempfile::tempdir().unwrap();
    let raw = synth(
        dir.path(),
        &[
            "--categories",
            "4",
            "--instances",
            "5",
            "--frames",
            "12",
            "--seed",
            "2",
        ],
    );
    let c = config(
        dir.path(),
        64,
        "epochs = 8\nbatch_size = 16\nlr_decay_at = 0.75\n",
    );
    ok(rcfusion(&["preprocess", "--config", &c, "--json"]));
    ok(rcfusion(&["train", "--config", &c, "--split", "1"]));
    for stage in ["rgb", "depth", "fusion"] {
        let d = dir.path().join("runs/split_1").join(stage);
        assert!(d.join("best.bpk").is_file(), "{stage}");
        let lines = std::fs::read_to_string(d.join("metrics.jsonl")).unwrap();
        assert_eq!(lines.lines().count(), 8, "{stage}");
        assert!(
            std::fs::read_to_string(d.join("metrics.csv"))
                .unwrap()
                .starts_with("epoch,")
        );
    }

    let report: serde_json::Value =
        serde_json::from_str(&ok(rcfusion(&["eval", "--config", &c, "--json"]))).unwrap();
    let split = &report["splits"][0];
    let (rgb, depth, rgbd) = (
        split["rgb"].as_f64().unwrap(),
        split["depth"].as_f64().unwrap(),
        split["rgbd"].as_f64().unwrap(),
    );
    eprintln!("test accuracy: rgb {rgb:.3} depth {depth:.3} rgbd {rgbd:.3}");
    assert!(
        rgbd >= rgb + 0.1 && rgbd >= depth + 0.1,
        "fusion must win clearly: {report}"
    );
    assert!(report["mean"]["rgbd"].is_number() && report["std"]["rgbd"].is_number());
    assert_eq!(report["std_definition"], "population", "{report}");
    // One split: no sample standard deviation.
    assert!(report["sample_std"]["rgbd"].is_null(), "{report}");
    let table = std::fs::read_to_string(dir.path().join("runs/eval.md")).unwrap();
    assert!(
        table.contains("mean ± std (population, ÷ n)") && table.contains("sample std (÷ n − 1)"),
        "{table}"
    );

    // The figures and reports beside the table.
    let runs = dir.path().join("runs");
    let classes: Vec<String> = std::fs::read_to_string(dir.path().join("processed/classes.txt"))
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    for file in [
        "report/per_class.svg",
        "report/confusion_rgb.svg",
        "report/confusion_depth.svg",
        "report/confusion_rgbd.svg",
        "split_1/report/curves.svg",
        "split_1/report/tsne_rgb.svg",
        "split_1/report/tsne_depth.svg",
        "split_1/report/tsne_rgbd.svg",
    ] {
        let svg = std::fs::read_to_string(runs.join(file)).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
            "{file}"
        );
        if !file.contains("curves") {
            for class in &classes {
                assert!(svg.contains(class.as_str()), "{file} lacks {class}");
            }
        }
    }
    let confused = std::fs::read_to_string(runs.join("report/confused.md")).unwrap();
    assert!(
        confused.contains("| class | RGB | Depth | RGB-D |"),
        "{confused}"
    );
    for class in &classes {
        assert!(confused.contains(&format!("| {class} |")), "{confused}");
    }
    let split_report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(runs.join("split_1/report/report.json")).unwrap(),
    )
    .unwrap();
    for (column, accuracy) in [("rgb", rgb), ("depth", depth), ("rgbd", rgbd)] {
        let stage = &split_report["stages"][column];
        assert_eq!(stage["accuracy"].as_f64().unwrap(), accuracy);
        let rows: Vec<Vec<u64>> = serde_json::from_value(stage["confusion"].clone()).unwrap();
        let total: u64 = rows.iter().flatten().sum();
        let right: u64 = (0..rows.len()).map(|i| rows[i][i]).sum();
        assert!(
            (right as f64 / total as f64 - accuracy).abs() < 1e-12,
            "{column}"
        );
        assert_eq!(stage["per_class"].as_array().unwrap().len(), classes.len());
    }

    // predict on a processed test pair with the fusion checkpoint: nothing else needed.
    let manifest: Vec<serde_json::Value> = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("processed/manifest.json")).unwrap(),
    )
    .unwrap();
    let sample = &manifest[0];
    let p = |k: &str| {
        dir.path()
            .join("processed")
            .join(sample[k].as_str().unwrap())
            .to_str()
            .unwrap()
            .to_string()
    };
    let fusion = dir.path().join("runs/split_1/fusion/best.bpk");
    let answer: serde_json::Value = serde_json::from_str(&ok(predict(
        &fusion,
        &["--rgb", &p("rgb"), "--normals", &p("normals"), "--json"],
    )))
    .unwrap();
    let probs: Vec<f64> = answer["probabilities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(probs.len(), 4);
    assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-4);

    // The raw crops of the same sample, encoded by predict with the checkpoint's settings, give
    // the very same answer; so does naming the crop's location by hand.
    let id = sample["id"].as_str().unwrap();
    let (category, instance) = (
        sample["category"].as_str().unwrap(),
        sample["instance"].as_str().unwrap(),
    );
    let raw_file = |suffix: &str| {
        raw.join(category)
            .join(instance)
            .join(format!("{id}_{suffix}"))
    };
    let (crop, depthcrop) = (raw_file("crop.png"), raw_file("depthcrop.png"));
    let raw_args = [
        "--rgb",
        crop.to_str().unwrap(),
        "--depth",
        depthcrop.to_str().unwrap(),
        "--json",
    ];
    let from_raw: serde_json::Value =
        serde_json::from_str(&ok(predict(&fusion, &raw_args))).unwrap();
    assert_eq!(from_raw["probabilities"], answer["probabilities"]);
    let loc = std::fs::read_to_string(raw_file("loc.txt")).unwrap();
    let mut with_loc = raw_args.to_vec();
    with_loc.extend(["--loc", loc.trim()]);
    let located: serde_json::Value =
        serde_json::from_str(&ok(predict(&fusion, &with_loc))).unwrap();
    assert_eq!(located["probabilities"], answer["probabilities"]);

    // Many pairs at once: every Washington-style pair of the sample's folder, one JSON line
    // each, the sample's own line answering as the single-pair call did.
    let folder = raw.join(category).join(instance);
    let out = ok(predict(
        &fusion,
        &[
            "--input-dir",
            folder.to_str().unwrap(),
            "--json",
            "--batch",
            "5",
        ],
    ));
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let crops = std::fs::read_dir(&folder)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with("_crop.png")
        })
        .count();
    assert_eq!(lines.len(), crops);
    let own = lines
        .iter()
        .find(|l| {
            l["rgb"]
                .as_str()
                .unwrap()
                .ends_with(&format!("{id}_crop.png"))
        })
        .unwrap();
    let close = |a: &serde_json::Value, b: &serde_json::Value| {
        let (a, b) = (a.as_array().unwrap(), b.as_array().unwrap());
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-5)
    };
    assert!(
        close(&own["probabilities"], &from_raw["probabilities"]),
        "{own}"
    );
    // A list with one good and one missing pair: an answer, an error line, a failing exit.
    let list = dir.path().join("pairs.csv");
    std::fs::write(
        &list,
        format!(
            "rgb,depth,loc\n{},{},{}\nmissing_crop.png,missing_depthcrop.png,\n",
            crop.display(),
            depthcrop.display(),
            loc.trim().replace(',', " ")
        ),
    )
    .unwrap();
    let out = predict(&fusion, &["--list", list.to_str().unwrap(), "--json"]);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let err = failure(out);
    assert!(err.contains("1 of 2 pairs"), "{err}");
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines[0]["probabilities"], from_raw["probabilities"]);
    assert!(
        lines[1]["error"]
            .as_str()
            .unwrap()
            .contains("missing_crop.png"),
        "{stdout}"
    );

    // A class list that disagrees with the checkpoint's is refused.
    let three = dir.path().join("three.txt");
    std::fs::write(&three, "a\nb\nc\n").unwrap();
    let err = failure(predict(
        &fusion,
        &[
            "--classes",
            three.to_str().unwrap(),
            "--rgb",
            crop.to_str().unwrap(),
            "--depth",
            depthcrop.to_str().unwrap(),
        ],
    ));
    assert!(
        err.contains("3 classes") && err.contains("trained on 4"),
        "{err}"
    );

    // A checkpoint of another network in a stage's place is named as such.
    let depth_ckpt = dir.path().join("runs/split_1/depth/best.bpk");
    let depth_bytes = std::fs::read(&depth_ckpt).unwrap();
    std::fs::copy(&fusion, &depth_ckpt).unwrap();
    let err = failure(rcfusion(&["eval", "--config", &c, "--no-figures"]));
    assert!(
        err.contains("depth/best.bpk") && err.contains("`rgbd` checkpoint"),
        "{err}"
    );
    std::fs::write(&depth_ckpt, depth_bytes).unwrap();

    // A corrupt checkpoint is a clear error naming it.
    let rgb_ckpt = dir.path().join("runs/split_1/rgb/best.bpk");
    let bytes = std::fs::read(&rgb_ckpt).unwrap();
    std::fs::write(&rgb_ckpt, &bytes[..bytes.len() / 3]).unwrap();
    let err = failure(rcfusion(&["eval", "--config", &c]));
    assert!(err.contains("rgb/best.bpk"), "{err}");
    // A split that was never trained.
    let err = failure(rcfusion(&["eval", "--config", &c, "--splits", "2"]));
    assert!(
        err.contains("split 2") && err.contains("no trained stage"),
        "{err}"
    );
}

#[test]
fn ten_split_eval_gives_ten_rows_with_mean_and_std() {
    let dir = tempfile::tempdir().unwrap();
    synth(
        dir.path(),
        &["--categories", "2", "--instances", "2", "--frames", "2"],
    );
    let c = config(
        dir.path(),
        32,
        "stages = [\"rgb\"]\nepochs = 1\nbatch_size = 4\n",
    );
    ok(rcfusion(&["preprocess", "--config", &c]));
    ok(rcfusion(&["train", "--config", &c, "--splits", "1-10"]));
    // Without --splits, every trained split is evaluated, and listed.
    let out = rcfusion(&["eval", "--config", &c, "--json"]);
    let listed = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        listed.contains(
            "evaluating splits 1, 2, 3, 4, 5, 6, 7, 8, 9, 10: every split with a trained stage"
        ),
        "{listed}"
    );
    let report: serde_json::Value = serde_json::from_str(&ok(out)).unwrap();
    let splits = report["splits"].as_array().unwrap();
    assert_eq!(splits.len(), 10);
    assert!(
        splits
            .iter()
            .all(|s| s["rgb"].is_number() && s.get("rgbd").is_none())
    );
    assert!(report["mean"]["rgb"].is_number() && report["std"]["rgb"].is_number());
    assert!(report["mean"].get("depth").is_none());

    // A processed set with other classes does not fit the checkpoints.
    std::fs::write(dir.path().join("processed/classes.txt"), "a\nb\nc\n").unwrap();
    let err = failure(rcfusion(&["eval", "--config", &c]));
    assert!(err.contains("classes"), "{err}");
}

/// Also trains data-parallel over two CPU devices (flex and ndarray).
#[test]
fn a_list_dataset_with_one_split_trains_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let raw = synth(
        dir.path(),
        &["--categories", "2", "--instances", "3", "--frames", "6"],
    );
    // Every synthetic crop, instance 3 of each category held out for testing.
    let mut list = String::from("rgb,depth,label,split\n");
    let mut crops: Vec<_> = walk(&raw)
        .into_iter()
        .filter(|p| p.to_string_lossy().ends_with("_crop.png"))
        .collect();
    crops.sort();
    for crop in crops {
        let rel = crop.strip_prefix(dir.path()).unwrap().to_str().unwrap();
        let name = |p: &Path| p.file_name().unwrap().to_str().unwrap().to_string();
        let instance = name(crop.parent().unwrap());
        let category = name(crop.parent().unwrap().parent().unwrap());
        let split = if instance.ends_with("_3") {
            "test"
        } else {
            "train"
        };
        let depth = rel.replace("_crop.png", "_depthcrop.png");
        list.push_str(&format!("{rel},{depth},{category},{split}\n"));
    }
    std::fs::write(dir.path().join("list.csv"), list).unwrap();
    let path = dir.path().join("c.toml");
    std::fs::write(
        &path,
        "seed = 1\ndevices = [\"flex\", \"ndarray\"]\n\
         [model]\nimage_size = 32\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
         [data]\nformat = \"list\"\nroot = \".\"\nlist = \"list.csv\"\nprocessed = \"processed\"\n\
         [data.augment]\nflip_horizontal = true\nflip_vertical = true\nrotate90 = true\nscale = [0.8, 1.25]\n\
         [train]\nepochs = 1\nbatch_size = 8\nmulti_start = 1\nvalidation = \"instances\"\nfusion_init = \"stages\"\nfreeze_backbones = true\noutput = \"runs\"\n",
    )
    .unwrap();
    let c = path.to_str().unwrap();
    ok(rcfusion(&["preprocess", "--config", c]));
    ok(rcfusion(&["train", "--config", c]));
    let report: serde_json::Value =
        serde_json::from_str(&ok(rcfusion(&["eval", "--config", c, "--json"]))).unwrap();
    let splits = report["splits"].as_array().unwrap();
    assert_eq!(splits.len(), 1, "{report}");
    for column in ["rgb", "depth", "rgbd"] {
        assert!(splits[0][column].is_number(), "{report}");
    }
    // With freeze_backbones the fusion network's streams are the single stages', unchanged.
    use rcfusion::model::{Network, checkpoint};
    let device = rcfusion::backend::device(rcfusion::backend::BackendKind::Flex);
    let load = |stage: &str| {
        checkpoint::load(
            &dir.path().join(format!("runs/split_1/{stage}/best.bpk")),
            &device,
        )
        .unwrap()
        .0
    };
    let values = |t: burn::tensor::Tensor<4>| -> Vec<f32> { t.into_data().try_to_vec().unwrap() };
    let means = |t: burn::tensor::Tensor<1>| -> Vec<f32> { t.into_data().try_to_vec().unwrap() };
    let Network::Fusion(fusion) = load("fusion") else {
        panic!("the fusion stage holds a fusion network")
    };
    for (stage, stream) in [("rgb", &fusion.rgb), ("depth", &fusion.depth)] {
        let Network::Single { net, .. } = load(stage) else {
            panic!("the {stage} stage holds a single stream")
        };
        let (a, b) = (&stream.layer4[1], &net.backbone.layer4[1]);
        assert_eq!(
            values(a.conv2.weight.val()),
            values(b.conv2.weight.val()),
            "{stage}"
        );
        assert_eq!(
            means(a.bn2.running_mean.value()),
            means(b.bn2.running_mean.value()),
            "{stage}: frozen batch norm statistics moved"
        );
    }
    for file in [
        "report/per_class.svg",
        "report/confused.md",
        "split_1/report/tsne_rgb.svg",
    ] {
        assert!(dir.path().join("runs").join(file).is_file(), "{file}");
    }
}

/// Every file under `dir`.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out
}
