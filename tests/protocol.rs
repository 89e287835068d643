//! The paper's protocol as the tool enforces it, through the binary: no stream starts from
//! random weights unless the config says so, weight files are checked against the hash in
//! their name, `check` explains a config check by check, validation can be chosen, and splits
//! train side by side into one folder while a split is never trained twice at once.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{failure, ok, rcfusion};
use rcfusion::backend::{self, BackendKind};
use rcfusion::model::resnet::ResNet18;
use rcfusion::model::{Network, checkpoint, import};

/// A small synthetic set in `dir/raw` and a config `dir/c.toml` over it: `model` and `train`
/// are added to their sections.
fn setup(dir: &Path, model: &str, train: &str) -> String {
    let raw = dir.join("raw");
    ok(rcfusion(&[
        "synth",
        "--out",
        raw.to_str().unwrap(),
        "--categories",
        "2",
        "--instances",
        "4",
        "--frames",
        "4",
        "--seed",
        "5",
    ]));
    let path = dir.join("c.toml");
    std::fs::write(
        &path,
        format!(
            "seed = 2\n[model]\nimage_size = 32\nprojection_dim = 8\nmemory = 4\n{model}\n\
             [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
             [train]\nstages = [\"rgb\"]\nepochs = 2\nbatch_size = 8\noutput = \"runs\"\n{}\n",
            common::in_tuned_regime(train)
        ),
    )
    .unwrap();
    path.to_str().unwrap().to_string()
}

#[test]
fn a_stream_without_weights_is_refused_unless_from_scratch_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let c = setup(dir.path(), "", "");
    ok(rcfusion(&["preprocess", "--config", &c]));
    let err = failure(rcfusion(&["train", "--config", &c]));
    assert!(
        err.contains("from_scratch = true")
            && err.contains("rgb_weights")
            && err.contains("resnet18-f37072fd.pth")
            && err.contains("random weights"),
        "{err}"
    );
    assert!(!dir.path().join("runs/split_1/rgb/best.bpk").exists());

    // The fusion stage needs both streams: from their stages (fusion_init = "stages"), or
    // from weights ("imagenet").
    let fusion = std::fs::read_to_string(&c)
        .unwrap()
        .replace("stages = [\"rgb\"]", "stages = [\"fusion\"]");
    std::fs::write(&c, &fusion).unwrap();
    let err = failure(rcfusion(&["train", "--config", &c]));
    assert!(
        err.contains("split 1 fusion") && err.contains("rgb/best.bpk, which does not exist"),
        "{err}"
    );
    std::fs::write(
        &c,
        fusion.replace("fusion_init = \"stages\"", "fusion_init = \"imagenet\""),
    )
    .unwrap();
    let err = failure(rcfusion(&["train", "--config", &c]));
    assert!(
        err.contains("split 1 fusion") && err.contains("the RGB stream"),
        "{err}"
    );

    let scratch = std::fs::read_to_string(&c)
        .unwrap()
        .replace("stages = [\"fusion\"]", "stages = [\"rgb\"]")
        .replace("memory = 4\n", "memory = 4\nfrom_scratch = true\n");
    std::fs::write(&c, scratch).unwrap();
    ok(rcfusion(&["train", "--config", &c]));
    assert!(dir.path().join("runs/split_1/rgb/best.bpk").is_file());
}

#[test]
fn a_weights_file_whose_contents_miss_the_hash_in_its_name_is_refused_with_both_hashes() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("resnet18-f37072fd.pth");
    std::fs::write(&weights, b"half a download").unwrap();
    let err = rcfusion::model::import::verify_named_hash(&weights).unwrap_err();
    let actual = rcfusion::model::import::sha256(&weights).unwrap();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("f37072fd")
            && msg.contains(&actual)
            && msg.contains("partial or wrong download"),
        "{msg}"
    );
    // A name without a hash is not checked; a name whose hash matches passes.
    let plain = dir.path().join("resnet18.pth");
    std::fs::write(&plain, b"anything").unwrap();
    rcfusion::model::import::verify_named_hash(&plain).unwrap();
    let hash = rcfusion::model::import::sha256(&plain).unwrap();
    let named = dir.path().join(format!("resnet18-{}.pth", &hash[..8]));
    std::fs::copy(&plain, &named).unwrap();
    rcfusion::model::import::verify_named_hash(&named).unwrap();

    // Through train: the stream's weights are checked before anything is read from them.
    let c = setup(
        dir.path(),
        &format!("rgb_weights = {:?}", weights.to_str().unwrap()),
        "",
    );
    ok(rcfusion(&["preprocess", "--config", &c]));
    let err = failure(rcfusion(&["train", "--config", &c]));
    assert!(err.contains("f37072fd") && err.contains(&actual), "{err}");
}

/// `check --json`'s object, with each check's status by name (the worst where a name repeats).
fn checks(out: &str) -> (bool, std::collections::BTreeMap<String, (String, String)>) {
    let report: serde_json::Value = serde_json::from_str(out).unwrap();
    let mut by_name = std::collections::BTreeMap::new();
    for c in report["checks"].as_array().unwrap() {
        let status = c["status"].as_str().unwrap().to_string();
        let message = c["message"].as_str().unwrap().to_string();
        let entry = by_name
            .entry(c["name"].as_str().unwrap().to_string())
            .or_insert((status.clone(), message.clone()));
        if status == "fail" {
            *entry = (status, message);
        }
    }
    (report["ok"].as_bool().unwrap(), by_name)
}

#[test]
fn check_passes_a_runnable_config_and_explains_a_broken_one() {
    let dir = tempfile::tempdir().unwrap();
    let c = setup(dir.path(), "from_scratch = true", "");
    // Before preprocess: runnable, the processed set reported missing.
    let out = rcfusion(&["check", "--config", &c, "--json"]);
    let (can_start, by_name) = checks(&ok(out));
    assert!(can_start);
    for name in [
        "dataset",
        "skips",
        "weights",
        "processed",
        "output",
        "devices",
        "epoch",
    ] {
        assert!(by_name.contains_key(name), "{name}: {by_name:?}");
    }
    assert_eq!(by_name["processed"].0, "warning", "{by_name:?}");
    assert!(
        by_name["processed"].1.contains("no processed set"),
        "{by_name:?}"
    );
    assert!(
        by_name["dataset"].1.contains("32 pairs")
            && by_name["dataset"].1.contains("2 categories")
            && by_name["dataset"].1.contains("8 instances")
            && by_name["dataset"].1.contains("10 trials")
            && by_name["dataset"].1.contains("41877"),
        "{by_name:?}"
    );
    assert!(by_name["epoch"].1.contains("pairs/s"), "{by_name:?}");
    assert_eq!(by_name["devices"].0, "ok");

    ok(rcfusion(&["preprocess", "--config", &c]));
    let (_, by_name) = checks(&ok(rcfusion(&["check", "--config", &c, "--json"])));
    assert_eq!(by_name["processed"].0, "ok", "{by_name:?}");

    // The processed set goes stale when the settings change.
    let stale = std::fs::read_to_string(&c)
        .unwrap()
        .replace("root = \"raw\"", "root = \"raw\"\nuse_mask = true");
    std::fs::write(&c, stale).unwrap();
    let (_, by_name) = checks(&ok(rcfusion(&[
        "check",
        "--config",
        &c,
        "--json",
        "--no-timing",
    ])));
    assert!(by_name["processed"].1.contains("stale"), "{by_name:?}");
    assert!(!by_name.contains_key("epoch"));

    // Broken: no dataset, missing weights, an output folder that is a file.
    std::fs::write(dir.path().join("not-a-folder"), b"").unwrap();
    let broken = dir.path().join("broken.toml");
    std::fs::write(
        &broken,
        "[model]\nimage_size = 32\nprojection_dim = 8\nmemory = 4\nrgb_weights = \"missing.pth\"\n\
         [data]\nroot = \"nowhere\"\nprocessed = \"processed\"\n\
         [train]\nstages = [\"rgb\"]\noutput = \"not-a-folder\"\n",
    )
    .unwrap();
    let out = rcfusion(&["check", "--config", broken.to_str().unwrap(), "--json"]);
    assert!(!out.status.success());
    let (can_start, by_name) = checks(&String::from_utf8(out.stdout).unwrap());
    assert!(!can_start);
    assert_eq!(by_name["dataset"].0, "fail");
    assert!(
        by_name["dataset"].1.contains("nowhere")
            && by_name["dataset"].1.contains("rgbd-dataset_eval")
            && by_name["dataset"].1.contains("testinstance_ids.txt"),
        "{by_name:?}"
    );
    assert_eq!(by_name["weights"].0, "fail");
    assert!(by_name["weights"].1.contains("missing.pth"), "{by_name:?}");
    assert_eq!(by_name["output"].0, "fail");
    assert!(by_name["output"].1.contains("not-a-folder"), "{by_name:?}");

    // The text form says the same, one check a line.
    let out = rcfusion(&["check", "--config", broken.to_str().unwrap(), "--no-timing"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("FAIL") && text.contains("the run cannot start"),
        "{text}"
    );
}

#[test]
fn validation_none_trains_on_every_training_instance_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let c = setup(dir.path(), "from_scratch = true", "validation = \"none\"");
    ok(rcfusion(&["preprocess", "--config", &c]));
    let out = ok(rcfusion(&["train", "--config", &c]));
    assert!(out.contains("trained without validation"), "{out}");
    let stage = dir.path().join("runs/split_1/rgb");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stage.join("state.json")).unwrap()).unwrap();
    assert_eq!(state["validation"], "none");
    assert!(state["best_validation"].is_null());
    // The last epoch is the one kept.
    assert_eq!(
        std::fs::read(stage.join("best.bpk")).unwrap(),
        std::fs::read(stage.join("epoch_2.bpk")).unwrap()
    );
    for line in std::fs::read_to_string(stage.join("metrics.jsonl"))
        .unwrap()
        .lines()
    {
        let m: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(m["validation_accuracy"].is_null(), "{m}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&ok(rcfusion(&["eval", "--config", &c, "--json"]))).unwrap();
    assert_eq!(report["validation"], serde_json::json!(["none"]));
    let table = std::fs::read_to_string(dir.path().join("runs/eval.md")).unwrap();
    assert!(table.contains("no model selection"), "{table}");

    // Resuming under another validation setting is refused.
    let other = std::fs::read_to_string(&c)
        .unwrap()
        .replace("validation = \"none\"", "validation = \"frames\"");
    std::fs::write(&c, other).unwrap();
    let err = failure(rcfusion(&["train", "--config", &c, "--resume"]));
    assert!(
        err.contains("train.validation: \"none\" → \"frames\""),
        "{err}"
    );
}

fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .unwrap()
        .trim()
        .to_string()
}

fn lock(dir: &Path, pid: u32) -> PathBuf {
    let path = dir.join("runs/split_1/train.lock");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, format!("{{\"pid\":{pid},\"host\":{:?}}}", host())).unwrap();
    path
}

#[test]
fn a_split_is_never_trained_twice_at_once_and_a_dead_holder_is_taken_over() {
    let dir = tempfile::tempdir().unwrap();
    let c = setup(dir.path(), "from_scratch = true", "");
    ok(rcfusion(&["preprocess", "--config", &c]));

    // Held by a live process (this test): refused, naming the holder.
    let held = lock(dir.path(), std::process::id());
    let err = failure(rcfusion(&["train", "--config", &c]));
    assert!(
        err.contains(&format!("process {}", std::process::id())) && err.contains("train.lock"),
        "{err}"
    );
    assert!(held.is_file());

    // Held by a process that has exited: taken over with a message, and released at the end.
    let mut gone = Command::new("true").spawn().unwrap();
    let pid = gone.id();
    gone.wait().unwrap();
    lock(dir.path(), pid);
    let out = rcfusion(&["train", "--config", &c]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    ok(out);
    assert!(
        err.contains("taking over") && err.contains(&pid.to_string()),
        "{err}"
    );
    assert!(!held.exists(), "the lock is released when training ends");
}

#[test]
fn a_lock_held_on_another_host_is_broken_only_when_asked_and_never_from_a_live_holder() {
    let dir = tempfile::tempdir().unwrap();
    let c = setup(dir.path(), "from_scratch = true", "");
    ok(rcfusion(&["preprocess", "--config", &c]));
    let held = dir.path().join("runs/split_1/train.lock");
    std::fs::create_dir_all(held.parent().unwrap()).unwrap();

    // A holder on another host sharing the folder cannot be checked for life: refused, and
    // the message says how to break it.
    std::fs::write(&held, "{\"pid\":4242,\"host\":\"node-elsewhere\"}").unwrap();
    let err = failure(rcfusion(&["train", "--config", &c]));
    assert!(
        err.contains("process 4242 on node-elsewhere") && err.contains("--break-lock"),
        "{err}"
    );
    let out = rcfusion(&["train", "--config", &c, "--break-lock"]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    ok(out);
    assert!(
        err.contains("--break-lock: removing") && err.contains("process 4242 on node-elsewhere"),
        "{err}"
    );
    assert!(!held.exists(), "the lock is released when training ends");

    // A holder on this host that still runs keeps its lock.
    lock(dir.path(), std::process::id());
    let err = failure(rcfusion(&[
        "train",
        "--config",
        &c,
        "--overwrite",
        "--break-lock",
    ]));
    assert!(err.contains("still running; stop it first"), "{err}");
    assert!(held.is_file());
}

#[test]
fn two_splits_train_side_by_side_into_one_folder_and_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    let c = setup(dir.path(), "from_scratch = true", "");
    ok(rcfusion(&["preprocess", "--config", &c]));
    let spawn = |split: &str| {
        common::command()
            .args(["train", "--config", &c, "--split", split])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (one, two) = (spawn("1"), spawn("2"));
    for child in [one, two] {
        ok(child.wait_with_output().unwrap());
    }
    for split in [1, 2] {
        let stage = dir.path().join(format!("runs/split_{split}/rgb"));
        assert!(stage.join("best.bpk").is_file(), "split {split}");
        assert!(
            !dir.path()
                .join(format!("runs/split_{split}/train.lock"))
                .exists()
        );
    }
    let report: serde_json::Value = serde_json::from_str(&ok(rcfusion(&[
        "eval", "--config", &c, "--splits", "1-2", "--json",
    ])))
    .unwrap();
    let splits: Vec<u64> = report["splits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["split"].as_u64().unwrap())
        .collect();
    assert_eq!(splits, [1, 2]);
    assert!(report["mean"]["rgb"].is_number());
}

/// A torchvision-layout ResNet-18 state dict (`conv1.weight`, `layer1.0.bn1.running_mean`, …,
/// and its `fc`) written by PyTorch's parity script, as a user's ImageNet file stands.
fn torchvision_file(dir: &Path) -> std::path::PathBuf {
    let case = common::case("rgb_64");
    let dict: Vec<(String, Vec<usize>, Vec<f32>)> = case
        .state_dict()
        .into_iter()
        .filter_map(|(name, shape, values)| {
            let name = name.strip_prefix("backbone.")?.to_string();
            Some((name, shape, values))
        })
        .collect();
    let path = dir.join("resnet18.safetensors");
    common::write_safetensors(&dict, &path);
    path
}

/// `fusion_init = "imagenet"` trains the fusion stage with no stage checkpoint anywhere, its
/// streams started from the torchvision file (kept there by freezing them, so the trained
/// checkpoint shows what the first step started from); `"stages"` without the stages' checkpoints
/// is refused naming the missing one, and a resume under the other setting is refused.
#[test]
fn the_fusion_stage_starts_its_streams_from_imagenet_or_from_the_stages() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("raw");
    common::synth(&raw, 2, 3, 3);
    let weights = torchvision_file(dir.path());
    let config = |init: &str| {
        let path = dir.path().join(format!("{init}.toml"));
        std::fs::write(
            &path,
            format!(
                "seed = 2\n[model]\nimage_size = 32\nprojection_dim = 8\nmemory = 4\n\
                 rgb_weights = {w:?}\ndepth_weights = {w:?}\n\
                 [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
                 [train]\nstages = [\"fusion\"]\nfusion_init = \"{init}\"\nfreeze_backbones = true\n\
                 epochs = 1\nbatch_size = 8\nmulti_start = 1\noutput = \"runs\"\n",
                w = weights.to_str().unwrap()
            ),
        )
        .unwrap();
        path.to_str().unwrap().to_string()
    };
    let (imagenet, stages) = (config("imagenet"), config("stages"));
    ok(rcfusion(&["preprocess", "--config", &imagenet]));

    let err = failure(rcfusion(&["train", "--config", &stages]));
    assert!(
        err.contains("fusion_init = \"stages\"")
            && err.contains("split_1/rgb/best.bpk")
            && err.contains("does not exist"),
        "{err}"
    );

    ok(rcfusion(&["train", "--config", &imagenet]));
    let runs = dir.path().join("runs/split_1");
    assert!(!runs.join("rgb").exists() && !runs.join("depth").exists());
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(runs.join("fusion/state.json")).unwrap())
            .unwrap();
    assert_eq!(state["fusion_init"], "imagenet", "{state}");
    let device = backend::device(BackendKind::Flex);
    let (network, _) = checkpoint::load(&runs.join("fusion/best.bpk"), &device).unwrap();
    let Network::Fusion(net) = network else {
        panic!("a fusion checkpoint holds a fusion network")
    };
    let mut file = ResNet18::new(&device);
    import::load_backbone(&mut file, &weights).unwrap();
    let values = |w: burn::tensor::Tensor<4>| w.into_data().try_to_vec::<f32>().unwrap();
    let want = values(file.conv1.weight.val());
    for (which, stream) in [("rgb", &net.rgb), ("depth", &net.depth)] {
        assert_eq!(values(stream.conv1.weight.val()), want, "{which} conv1");
        assert_eq!(
            values(stream.layer4[1].conv2.weight.val()),
            values(file.layer4[1].conv2.weight.val()),
            "{which} layer4.1.conv2"
        );
    }
    // The trained stage cannot be resumed as if its streams had come from the stages.
    let err = failure(rcfusion(&["train", "--config", &stages, "--resume"]));
    assert!(err.contains("fusion_init"), "{err}");
}
