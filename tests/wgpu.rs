//! The wgpu backend computes what flex computes, forward and in a training step. Runs where a
//! Vulkan driver is installed (Debian's `mesa-vulkan-drivers` provides a CPU one, which
//! `.ci/run` installs).

use crate::common;

use std::path::Path;

use burn::tensor::{Tensor, TensorData};
use rcfusion::backend;
use rcfusion::backend::BackendKind;
use rcfusion::data::image::input_from_file;
use rcfusion::data::loader::Batch;
use rcfusion::model::ModelConfig;
use rcfusion::model::Network;
use rcfusion::predict::import_network;
use rcfusion::train::{Stepper, TrainConfig};

fn vulkan_driver_present() -> bool {
    ["/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d"]
        .iter()
        .any(|d| std::fs::read_dir(Path::new(d)).is_ok_and(|mut e| e.next().is_some()))
}

fn logits(kind: BackendKind, weights: &Path, case: &common::Case) -> Vec<f32> {
    let device = backend::device(kind);
    let (network, _) = import_network(weights, &case.model, case.classes.clone(), &device).unwrap();
    let size = case.model.image_size;
    let rgb = input_from_file(&case.image(&case.images.rgb[0]), size, &device).unwrap();
    let normals = input_from_file(&case.image(&case.images.normals[0]), size, &device).unwrap();
    let out: Tensor<2> = network.forward(rgb, normals);
    out.into_data().try_to_vec().unwrap()
}

/// The fixture model and its weights, or `None` (with the reason said) without a driver.
fn fixture() -> Option<(common::Case, tempfile::TempDir, std::path::PathBuf)> {
    if !vulkan_driver_present() {
        common::missing_input("no Vulkan driver (apt-get install mesa-vulkan-drivers libvulkan1)");
        return None;
    }
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    case.write_safetensors(&weights);
    Some((case, dir, weights))
}

#[test]
fn wgpu_forward_matches_flex() {
    let Some((case, _dir, weights)) = fixture() else {
        return;
    };
    let on_flex = logits(BackendKind::Flex, &weights, &case);
    let on_wgpu = logits(BackendKind::Wgpu, &weights, &case);
    let worst = worst_difference(&on_flex, &on_wgpu);
    assert!(
        worst < 1e-3,
        "wgpu differs from flex by {worst:e}: {on_wgpu:?} vs {on_flex:?}"
    );
    // And both are PyTorch's answer.
    let d = common::max_abs_diff(&on_wgpu, &case.expected.logits[0]);
    assert!(d < 1e-3, "wgpu differs from PyTorch by {d:e}");
}

/// The loss of one RMSprop step on the fixture pairs, and the logits before and after it.
fn one_step(kind: BackendKind, weights: &Path, case: &common::Case) -> (f64, Vec<f32>, Vec<f32>) {
    let device = backend::device(kind).autodiff();
    // No dropout: its draws differ between backends.
    let model = ModelConfig {
        dropout: 0.0,
        ..case.model.clone()
    };
    let (network, _) = import_network(weights, &model, case.classes.clone(), &device).unwrap();
    let Network::Fusion(net) = network else {
        panic!("the fixture is a fusion model")
    };
    let size = model.image_size;
    let images = |names: &[String]| {
        Tensor::cat(
            names
                .iter()
                .map(|n| input_from_file(&case.image(n), size, &device).unwrap())
                .collect(),
            0,
        )
    };
    let n = case.images.rgb.len();
    let batch = Batch {
        rgb: images(&case.images.rgb),
        normals: images(&case.images.normals),
        labels: Tensor::from_data(TensorData::new((0..n as i64).collect(), [n]), &device),
        indices: (0..n).collect(),
    };
    let values = |t: Tensor<2>| -> Vec<f32> { t.into_data().try_to_vec().unwrap() };
    let before = values(net.forward(batch.rgb.clone(), batch.normals.clone()));
    let mut stepper = Stepper::new(&TrainConfig::default(), vec![device.clone()]);
    let (net, loss, _) = stepper.step(net, &batch, 1e-3).unwrap();
    let after = values(net.forward(batch.rgb, batch.normals));
    (loss, before, after)
}

fn worst_difference(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn wgpu_training_step_matches_flex() {
    let Some((case, _dir, weights)) = fixture() else {
        return;
    };
    let (flex_loss, flex_before, flex_after) = one_step(BackendKind::Flex, &weights, &case);
    let (wgpu_loss, _, wgpu_after) = one_step(BackendKind::Wgpu, &weights, &case);
    assert!(
        (flex_loss - wgpu_loss).abs() < 1e-4 * flex_loss.abs().max(1.0),
        "loss: flex {flex_loss}, wgpu {wgpu_loss}"
    );
    let moved = worst_difference(&flex_before, &flex_after);
    assert!(moved > 1e-3, "the step did not move the logits ({moved:e})");
    let d = worst_difference(&wgpu_after, &flex_after);
    assert!(
        d < 1e-2 * moved,
        "after one step wgpu differs from flex by {d:e} (the step moved them by {moved:e})"
    );
}
