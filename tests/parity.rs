//! Numerical parity with PyTorch: the fixtures of `scripts/make_parity_fixtures.py` imported
//! through the real import path must give PyTorch's outputs.

use crate::common;

use std::path::Path;

use burn::module::Param;
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use common::{Case, flat2, flat3, max_abs_diff, max_rel_diff};
use rcfusion::backend;
use rcfusion::backend::BackendKind;
use rcfusion::data::image::{batch, normalised_chw, read_rgb};
use rcfusion::kernels::plan::{Form, Pass};
use rcfusion::kernels::tune::{self, Policy};
use rcfusion::model::Network;
use rcfusion::predict::import_network;
use rcfusion::train::{NormAxes, max_norm};

const TOLERANCE: f64 = 1e-4;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn inputs(case: &Case, paths: &[String], device: &Device) -> Tensor<4> {
    let size = case.model.image_size;
    let images: Vec<Vec<f32>> = paths
        .iter()
        .map(|p| normalised_chw(&read_rgb(&case.image(p)).unwrap(), size))
        .collect();
    batch(&images, size, device)
}

/// Imports the case's state dict and checks every output PyTorch recorded.
fn check_case(name: &str, kind: BackendKind, dir: &Path) {
    let case = common::case(name);
    let weights = dir.join(format!("{name}.safetensors"));
    case.write_safetensors(&weights);
    let device = backend::device(kind);
    let (network, _) =
        import_network(&weights, &case.model, case.classes.clone(), &device).unwrap();
    let rgb = inputs(&case, &case.images.rgb, &device);
    let normals = inputs(&case, &case.images.normals, &device);
    let expected = &case.expected;

    let logits = match &network {
        Network::Fusion(net) => {
            let trace = net.trace(rgb, normals);
            for (which, found, want) in [
                ("rgb", &trace.rgb, expected.rgb_levels.as_ref().unwrap()),
                (
                    "depth",
                    &trace.depth,
                    expected.depth_levels.as_ref().unwrap(),
                ),
            ] {
                assert_eq!(found.len(), want.len(), "{name}: level count");
                for (l, (f, w)) in found.iter().zip(want).enumerate() {
                    let d = max_rel_diff(&values(f.clone()), &flat2(w));
                    assert!(
                        d < TOLERANCE,
                        "{name} {kind:?}: {which} level {l} off by {d:e}"
                    );
                }
            }
            if let Some(want) = &expected.states {
                let d = max_abs_diff(&values(trace.states.unwrap()), &flat3(want));
                assert!(d < TOLERANCE, "{name} {kind:?}: GRU states off by {d:e}");
            }
            trace.logits
        }
        Network::Single { .. } => network.forward(rgb, normals),
    };
    let d = max_abs_diff(&values(logits.clone()), &flat2(&expected.logits));
    assert!(d < TOLERANCE, "{name} {kind:?}: logits off by {d:e}");
    let d = max_abs_diff(&values(softmax(logits, 1)), &flat2(&expected.probabilities));
    assert!(d < TOLERANCE, "{name} {kind:?}: probabilities off by {d:e}");
}

#[test]
fn gru_fusion_224_matches_pytorch_on_flex() {
    check_case(
        "gru_all_224",
        BackendKind::Flex,
        tempfile::tempdir().unwrap().path(),
    );
}

/// The same network with every 3×3 stride-1 convolution run as Winograd, in each form, at the
/// same tolerance.
#[test]
fn gru_fusion_224_matches_pytorch_on_flex_with_winograd() {
    for form in Form::ALL {
        let before = tune::winograd_runs(Pass::Forward);
        tune::with_policy(Policy::Winograd(form), || {
            check_case(
                "gru_all_224",
                BackendKind::Flex,
                tempfile::tempdir().unwrap().path(),
            )
        });
        assert!(
            tune::winograd_runs(Pass::Forward) > before,
            "no convolution ran as Winograd {form}"
        );
    }
}

#[test]
fn gru_fusion_64_matches_pytorch_on_flex() {
    check_case(
        "gru_all_64",
        BackendKind::Flex,
        tempfile::tempdir().unwrap().path(),
    );
}

#[test]
fn fc_fusion_matches_pytorch_on_flex() {
    check_case(
        "fc_all_64",
        BackendKind::Flex,
        tempfile::tempdir().unwrap().path(),
    );
}

#[test]
fn res5_only_fusion_matches_pytorch_on_flex() {
    check_case(
        "gru_last_64",
        BackendKind::Flex,
        tempfile::tempdir().unwrap().path(),
    );
}

/// The authors' released Washington network: the eight residual levels (no conv1) and Keras'
/// hard-sigmoid gates.
#[test]
fn authors_residual_levels_and_hard_sigmoid_gates_match_pytorch_on_flex() {
    check_case(
        "authors_64",
        BackendKind::Flex,
        tempfile::tempdir().unwrap().path(),
    );
}

#[test]
fn single_modality_matches_pytorch_on_flex() {
    check_case(
        "rgb_64",
        BackendKind::Flex,
        tempfile::tempdir().unwrap().path(),
    );
}

#[test]
fn gru_fusion_224_matches_pytorch_on_ndarray() {
    check_case(
        "gru_all_224",
        BackendKind::Ndarray,
        tempfile::tempdir().unwrap().path(),
    );
}

#[test]
fn gru_fusion_64_matches_pytorch_on_ndarray() {
    check_case(
        "gru_all_64",
        BackendKind::Ndarray,
        tempfile::tempdir().unwrap().path(),
    );
}

/// A perturbed weight must break parity: the comparison is not blind.
#[test]
fn a_changed_weight_breaks_parity() {
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    let mut dict = case.state_dict();
    let (_, _, v) = dict
        .iter_mut()
        .find(|(n, _, _)| n == "gru.weight_hh")
        .unwrap();
    v[0] += 0.5;
    common::write_safetensors(&dict, &weights);
    let device = backend::device(BackendKind::Flex);
    let (network, _) =
        import_network(&weights, &case.model, case.classes.clone(), &device).unwrap();
    let logits = network.forward(
        inputs(&case, &case.images.rgb, &device),
        inputs(&case, &case.images.normals, &device),
    );
    let d = max_abs_diff(&values(logits), &flat2(&case.expected.logits));
    assert!(d > 1e-3, "perturbation went unnoticed ({d:e})");
}

/// The max-norm constraint over each set of axes the authors' code uses, against Keras'
/// `MaxNorm` as PyTorch computes it (`scripts/make_parity_fixtures.py`).
#[test]
fn the_max_norm_axes_match_keras_max_norm() {
    #[derive(serde::Deserialize)]
    struct MaxNormCase {
        shape: [usize; 2],
        seed: u64,
        offset: f64,
        scale: f64,
        max: f64,
        whole_max: f64,
        columns: Vec<Vec<f64>>,
        rows: Vec<Vec<f64>>,
        whole: Vec<Vec<f64>>,
    }
    let path = common::fixtures().join("parity/max_norm.json");
    let case: MaxNormCase = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let [inputs, outputs] = case.shape;
    let weights = common::generated(case.seed, 0, inputs * outputs, case.offset, case.scale);
    // The constraint runs on a training step's (autodiff) weights.
    let device = backend::device(BackendKind::Flex).autodiff();
    for (axes, max, expected) in [
        (NormAxes::Columns, case.max, &case.columns),
        (NormAxes::Rows, case.max, &case.rows),
        (NormAxes::Whole, case.whole_max, &case.whole),
    ] {
        let weight =
            Tensor::<2>::from_data(TensorData::new(weights.clone(), [inputs, outputs]), &device);
        let found = values(max_norm(Param::from_tensor(weight), max, axes).val());
        let d = max_abs_diff(&found, &flat2(expected));
        assert!(d < TOLERANCE, "{axes:?}: off by {d:e}");
        // The bound bites: the comparison is not of an untouched matrix.
        let moved = found
            .iter()
            .zip(&weights)
            .any(|(a, b)| (a - b).abs() > 1e-3);
        assert!(moved, "{axes:?} left every weight as it was");
    }
}
