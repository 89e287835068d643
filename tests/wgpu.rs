//! The wgpu backend computes what flex computes. Runs where a Vulkan driver is installed
//! (Debian's `mesa-vulkan-drivers` provides a CPU one, which `.ci/run` installs).

mod common;

use std::path::Path;

use burn::tensor::Tensor;
use rcfusion::backend;
use rcfusion::config::BackendKind;
use rcfusion::data::image::input_from_file;
use rcfusion::predict::import_network;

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

#[test]
fn wgpu_forward_matches_flex() {
    if !vulkan_driver_present() {
        eprintln!("skipping: no Vulkan driver (apt-get install mesa-vulkan-drivers libvulkan1)");
        return;
    }
    let case = common::case("gru_all_64");
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    case.write_safetensors(&weights);
    let on_flex = logits(BackendKind::Flex, &weights, &case);
    let on_wgpu = logits(BackendKind::Wgpu, &weights, &case);
    let worst = on_flex
        .iter()
        .zip(&on_wgpu)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-3,
        "wgpu differs from flex by {worst:e}: {on_wgpu:?} vs {on_flex:?}"
    );
    // And both are PyTorch's answer.
    let d = common::max_abs_diff(&on_wgpu, &case.expected.logits[0]);
    assert!(d < 1e-3, "wgpu differs from PyTorch by {d:e}");
}
