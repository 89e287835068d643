//! `cargo bench --bench conv`: ResNet-18's convolutions at batch 32, 224², on flex's own
//! `conv2d` and on `kernels::conv` (forward and both gradients), in GFLOP/s.

use std::time::Instant;

use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor};
use rcfusion::kernels::conv::{self, Geometry};

fn best_of(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..runs)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    // As `rcfusion` runs: freed buffers are reused, not returned and faulted in again.
    rcfusion::backend::keep_freed_memory();
    let batch = std::env::var("BATCH")
        .ok()
        .and_then(|b| b.parse().ok())
        .unwrap_or(32);
    let layers: [(&str, usize, usize, usize, usize, usize, usize); 8] = [
        ("conv1", 3, 224, 64, 7, 2, 3),
        ("layer1", 64, 56, 64, 3, 1, 1),
        ("layer2.0", 64, 56, 128, 3, 2, 1),
        ("layer2", 128, 28, 128, 3, 1, 1),
        ("layer3.0", 128, 28, 256, 3, 2, 1),
        ("layer3", 256, 14, 256, 3, 1, 1),
        ("layer4.0", 256, 14, 512, 3, 2, 1),
        ("layer4", 512, 7, 512, 3, 1, 1),
    ];
    let device = Device::flex();
    println!(
        "{:<10} {:>9} {:>9} {:>9} {:>9}  (GFLOP/s, batch {batch})",
        "layer", "flex", "kernels", "kernels dx", "kernels dw"
    );
    for (name, c, hw, o, k, s, p) in layers {
        let g = Geometry {
            batch,
            channels: c,
            height: hw,
            width: hw,
            out_channels: o,
            kernel: [k, k],
            stride: [s, s],
            padding: [p, p],
        };
        let flops = 2.0 * (batch * o * g.out_height() * g.out_width() * c * k * k) as f64;
        let x = Tensor::<4>::random([batch, c, hw, hw], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<4>::random([o, c, k, k], Distribution::Normal(0.0, 0.1), &device);
        let options = ConvOptions::new([s, s], [p, p], [1, 1], 1);
        let flex = best_of(3, || {
            conv2d(x.clone(), w.clone(), None, options.clone()).into_data();
        });
        let xs = x.to_data().try_to_vec::<f32>().unwrap();
        let ws = w.to_data().try_to_vec::<f32>().unwrap();
        let dy = conv::forward(&xs, &ws, &g, None);
        let ours = best_of(3, || drop(conv::forward(&xs, &ws, &g, None)));
        let dx = best_of(3, || drop(conv::input_grad(&dy, &ws, &g)));
        let dw = best_of(3, || drop(conv::weight_grad(&xs, &dy, &g)));
        let rate = |t: f64| flops / t / 1e9;
        println!(
            "{name:<10} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            rate(flex),
            rate(ours),
            rate(dx),
            rate(dw)
        );
    }
}
