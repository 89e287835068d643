//! Weight files that do not fit the model are errors that list every offending tensor.

use crate::common;

use rcfusion::backend;
use rcfusion::backend::BackendKind;
use rcfusion::config::Config;
use rcfusion::model::{Network, import};
use rcfusion::predict::import_network;

fn import_err(dict: &[(String, Vec<usize>, Vec<f32>)], model_toml: &str) -> String {
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    common::write_safetensors(dict, &path);
    let config = Config::parse(model_toml, "test", dir.path()).unwrap();
    let device = backend::device(BackendKind::Flex);
    let err = import_network(&path, &config.model, case.classes.clone(), &device)
        .expect_err("import must fail");
    format!("{err:#}")
}

const D8: &str = "[model]\nprojection_dim = 8\nmemory = 6\nimage_size = 64\n";

#[test]
fn wrong_projection_dim_lists_every_mismatch_with_both_shapes() {
    let dict = common::case("gru_all_64").state_dict();
    let msg = import_err(
        &dict,
        "[model]\nprojection_dim = 16\nmemory = 6\nimage_size = 64\n",
    );
    assert!(
        msg.contains("proj_rgb.0.spatial.weight expected [16, 64, 7, 7], found [8, 64, 7, 7]"),
        "{msg}"
    );
    assert!(
        msg.contains("proj_depth.8.point_bn.running_var expected [16], found [8]"),
        "{msg}"
    );
    assert!(
        msg.contains("gru.weight_ih expected [18, 32], found [18, 16]"),
        "{msg}"
    );
    // 18 blocks × (2 convs + 2 BNs × 4) + gru.weight_ih = 181 mismatches, all listed.
    assert!(msg.contains("(181 problems)"), "{msg}");
}

#[test]
fn missing_and_unexpected_tensors_are_named() {
    let mut dict = common::case("gru_all_64").state_dict();
    dict.retain(|(n, _, _)| n != "classifier.bias" && n != "rgb.layer2.0.downsample.1.weight");
    dict.push(("head.extra.weight".into(), vec![2, 2], vec![0.0; 4]));
    let msg = import_err(&dict, D8);
    assert!(
        msg.contains("missing: classifier.bias (expected shape [5])"),
        "{msg}"
    );
    assert!(
        msg.contains("missing: rgb.layer2.0.downsample.1.weight (expected shape [128])"),
        "{msg}"
    );
    assert!(
        msg.contains("unexpected: head.extra.weight [2, 2]"),
        "{msg}"
    );
    assert!(msg.contains("w.safetensors"), "{msg}");
}

#[test]
fn wrong_class_count_is_a_shape_error() {
    let mut dict = common::case("gru_all_64").state_dict();
    for (name, shape, values) in dict.iter_mut() {
        if name.starts_with("classifier.") {
            shape[0] = 7;
            *values = vec![0.0; shape.iter().product()];
        }
    }
    let msg = import_err(&dict, D8);
    assert!(
        msg.contains("the state dict's classifier has 7 classes, but the class list has 5 names"),
        "{msg}"
    );
    assert!(
        msg.contains("classifier.weight expected [5, 6], found [7, 6]"),
        "{msg}"
    );
    assert!(
        msg.contains("classifier.bias expected [5], found [7]"),
        "{msg}"
    );
}

#[test]
fn image_size_not_a_multiple_of_32_is_rejected_before_loading() {
    let err = Config::parse(
        "[model]\nimage_size = 200\n",
        "bad.toml",
        std::path::Path::new("."),
    )
    .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("bad.toml") && msg.contains("multiple of 32"),
        "{msg}"
    );
}

#[test]
fn every_parameter_is_written_by_a_complete_import() {
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    case.write_safetensors(&path);
    let device = backend::device(BackendKind::Flex);
    let config = case.model.clone();
    let mut network = rcfusion::model::NetworkConfig::new(config, 5)
        .init(&device)
        .unwrap();
    let Network::Fusion(net) = &mut network else {
        panic!("fusion expected")
    };
    let report = import::load_fusion(net, &path).unwrap();
    assert_eq!(report.applied, case.weights.tensors.len());
    assert!(report.ignored.is_empty());
}

#[test]
fn backbone_import_accepts_prefixes_and_ignores_the_head() {
    // A torchvision-named ResNet-18 (taken from the fixture's RGB stream) under `module.`,
    // with an fc head and BN counters that a backbone load must skip.
    let dict: Vec<_> = common::case("gru_all_64")
        .state_dict()
        .into_iter()
        .filter_map(|(n, s, v)| {
            n.strip_prefix("rgb.")
                .map(|n| (format!("module.{n}"), s, v))
        })
        .chain([
            (
                "module.fc.weight".to_string(),
                vec![10, 512],
                vec![0.0; 5120],
            ),
            ("module.fc.bias".to_string(), vec![10], vec![0.0; 10]),
            (
                "module.bn1.num_batches_tracked".to_string(),
                vec![],
                vec![0.0],
            ),
        ])
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18.safetensors");
    common::write_safetensors(&dict, &path);
    let device = backend::device(BackendKind::Flex);
    let mut stream = rcfusion::model::resnet::ResNet18::new(&device);
    let report = import::load_backbone(&mut stream, &path).unwrap();
    assert_eq!(report.applied, 100);
    assert_eq!(report.ignored.len(), 3);
}
