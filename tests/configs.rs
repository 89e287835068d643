//! Every shipped config parses.

use crate::common;

use rcfusion::config::Config;

#[test]
fn shipped_configs_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            Config::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            seen += 1;
        }
    }
    assert!(seen >= 4, "configs found: {seen}");
}

/// Every bad configuration stops `train` before any work, naming the file and the problem.
#[test]
fn every_bad_config_is_refused_with_its_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    let cases: &[(&str, &str)] = &[
        ("[model\nmemory = 4\n", "TOML parse error"),
        ("[train]\nepoch = 3\n", "unknown field `epoch`"),
        ("[model]\nmemroy = 50\n", "unknown field `memroy`"),
        (
            "[train]\nepochs = \"ten\"\n",
            "invalid type: string \"ten\"",
        ),
        ("[train]\nbatch_size = -1\n", "invalid value: integer `-1`"),
        (
            "[train]\nbatch_size = 0\n",
            "train.batch_size must be at least 1",
        ),
        ("[train]\nepochs = 0\n", "train.epochs must be at least 1"),
        (
            "[train]\nmulti_start = 0\n",
            "train.multi_start must be at least 1",
        ),
        ("[train]\nstages = []\n", "train.stages is empty"),
        (
            "[train]\nstages = [\"rgb\", \"rgb\"]\n",
            "train.stages lists \"rgb\" twice",
        ),
        (
            "[train]\nstages = [\"colour\"]\n",
            "unknown variant `colour`",
        ),
        (
            "[train]\nlearning_rate = 0.0\n",
            "train.learning_rate must be a positive number",
        ),
        (
            "[train]\nlearning_rate = -0.1\n",
            "train.learning_rate must be a positive number",
        ),
        (
            "[train]\nmax_norm = 0.0\n",
            "train.max_norm must be a positive number",
        ),
        (
            "[train]\nmomentum = 1.0\n",
            "train.momentum must be in [0, 1)",
        ),
        (
            "[train]\nlr_decay_at = 2.0\n",
            "train.lr_decay_at must be in [0, 1]",
        ),
        (
            "[train]\nweight_decay = -1.0\n",
            "train.weight_decay must be zero or positive",
        ),
        (
            "[model]\nimage_size = 100\n",
            "model.image_size must be a multiple of 32",
        ),
        (
            "[model]\nimage_size = 0\n",
            "model.image_size must be a multiple of 32",
        ),
        (
            "[model]\nprojection_dim = 0\n",
            "model.projection_dim must be at least 1",
        ),
        ("[model]\nmemory = 0\n", "model.memory must be at least 1"),
        (
            "[model]\ndropout = 1.5\n",
            "model.dropout must be in [0, 1)",
        ),
        (
            "[data]\nevery_nth = 0\n",
            "data.every_nth must be at least 1",
        ),
        (
            "backend = \"cuda\"\n",
            "built without CUDA: build it with `cargo build --release --features cuda`",
        ),
        (
            "backend = \"tpu\"\n",
            "unknown backend `tpu`: expected flex, ndarray",
        ),
        ("[model]\nmodality = \"rgb\"\n", "modality"),
    ];
    // A CUDA build takes the first: `backend::tests` hold what it says without a driver.
    let cuda_built = cfg!(feature = "cuda");
    for (text, message) in cases {
        if cuda_built && text.contains("cuda") {
            continue;
        }
        std::fs::write(&path, text).unwrap();
        let out = common::command()
            .args(["train", "--config", path.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{text:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{text:?}: {err}");
        assert!(err.contains(message), "{text:?}: {err:?} lacks {message:?}");
        assert!(
            err.contains("bad.toml"),
            "{text:?}: {err:?} does not name the file"
        );
        assert!(
            !dir.path().join("runs").exists(),
            "{text:?} left output behind"
        );
    }
}

/// A config that sets nothing trains the paper's run: the crate's `[train]` and `[model]`
/// defaults are `configs/wrgbd.toml`'s, where its run folder and weight paths aside.
#[test]
fn the_crate_defaults_are_the_paper_run_of_wrgbd_toml() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/wrgbd.toml");
    let paper = Config::load(&path).unwrap();
    let defaults = Config::default();
    let train = rcfusion::train::TrainConfig {
        output: paper.train.output.clone(),
        ..defaults.train
    };
    assert_eq!(train, paper.train);
    let model = rcfusion::model::ModelConfig {
        rgb_weights: paper.model.rgb_weights.clone(),
        depth_weights: paper.model.depth_weights.clone(),
        ..defaults.model
    };
    assert_eq!(model, paper.model);
}
