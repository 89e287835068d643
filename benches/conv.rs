//! `cargo bench --bench conv`: ResNet-18's convolutions at batch 32 (`BATCH=1` for a robot's
//! single image), 224², in GFLOP/s of the definition's multiply-add count: flex's own
//! `conv2d`, then for each pass of `kernels::conv` the default plan, the fastest of the tuner's
//! candidates (and which it is), the fastest Winograd F(2×2, 3×3) and F(4×4, 3×3) where the
//! layer is 3×3 stride 1, the fastest direct convolution (forward passes), and im2col's default
//! cut where no im2col plan is a candidate.
//! Then the projection blocks' convolutions (k×k stride k, and 1×1 into D = 512), which run
//! only forward through these kernels (in inference).
//!
//! `RUNS=n` times each plan n times (default 3) and keeps the fastest; `LAYERS=a,b` times
//! those layers alone; `STREAMS=2` times each plan beside a copy of itself, as the two streams
//! of an inference pass run it (the rates count both); `EVERY_PLAN=1` lists every candidate's
//! rate before a pass's summary line.
//!
//! Each forward call reads a weight that the calls just before it did not, as the network
//! does: timed on one weight again and again, a projection's (up to 51 MB) stays in L3 and
//! the plans that stream it from memory look no better than those that pack it. Each copy
//! keeps its packs, as an inference pass keeps its weights', and a plan that reads its weight
//! packed runs over every copy before it is timed, so that its rate is the network's after
//! its first pass.

#[path = "../src/bin/rcfusion/heap.rs"]
mod heap;

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor};
use rcfusion::kernels::geometry::Geometry;
use rcfusion::kernels::machine::Machine;
use rcfusion::kernels::packing::{Packs, Weight};
use rcfusion::kernels::plan::{Form, Im2col, Pass, Plan};
use rcfusion::kernels::select;
use rcfusion::kernels::tune;

/// The fastest of `RUNS` timed calls (default 3) after a first untimed one.
fn best_of(mut f: impl FnMut()) -> f64 {
    let runs = std::env::var("RUNS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    f();
    (0..runs)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// The default plan's rate, the fastest candidate's rate and plan, the best rates of each
/// Winograd form and of the direct convolution, and im2col's default where no im2col plan is a
/// candidate.
struct Rates {
    default: f64,
    tuned: f64,
    plan: Plan,
    winograd: [Option<f64>; 2],
    direct: Option<f64>,
    im2col: Option<f64>,
}

/// `warm` untimed runs of each plan that reads its weight packed come before its timed ones.
fn rates(
    pass: Pass,
    g: &Geometry,
    flops: f64,
    (streams, warm): (usize, usize),
    run: impl Fn(Plan) + Sync,
) -> Rates {
    let machine = Machine::current();
    let rate = |plan: Plan| {
        if plan.reads_packed_weight() {
            (0..warm).for_each(|_| tune::run_as_streams(streams, &|| run(plan)));
        }
        let seconds = best_of(|| tune::run_as_streams(streams, &|| run(plan)));
        streams as f64 * flops / seconds / 1e9
    };
    let timed: Vec<(Plan, f64)> =
        select::candidates(pass, g, machine, tune::threads_per_stream(streams))
            .into_iter()
            .map(|plan| (plan, rate(plan)))
            .collect();
    if std::env::var_os("EVERY_PLAN").is_some() {
        for (plan, rate) in &timed {
            println!("    {rate:7.1}  {plan}");
        }
    }
    let (plan, tuned) = timed
        .iter()
        .copied()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .expect("the default is a candidate");
    let best = |algorithm: &dyn Fn(&Plan) -> bool| {
        timed
            .iter()
            .filter(|(p, _)| algorithm(p))
            .map(|(_, r)| *r)
            .max_by(f64::total_cmp)
    };
    let winograd =
        Form::ALL.map(|form| best(&|p| matches!(p, Plan::Winograd(t) if t.form == form)));
    let direct = best(&|p| matches!(p, Plan::Direct(_)));
    let im2col = (!timed.iter().any(|(p, _)| matches!(p, Plan::Im2col(_))))
        .then(|| rate(Plan::Im2col(Im2col::default_for(pass, g, machine))));
    Rates {
        default: timed[0].1,
        tuned,
        plan,
        winograd,
        direct,
        im2col,
    }
}

/// (name, channels, height = width, out channels, kernel, stride, padding, with gradients)
type Layer = (&'static str, usize, usize, usize, usize, usize, usize, bool);

fn main() {
    // As `rcfusion` runs: the heap in huge pages where the kernel gives them only on request,
    // and freed buffers reused, not returned and faulted in again; timed otherwise, the
    // projections' weights would stream at another pace than in the binary.
    heap::heap_in_huge_pages();
    heap::keep_freed_memory();
    let batch = std::env::var("BATCH")
        .ok()
        .and_then(|b| b.parse().ok())
        .unwrap_or(32);
    let streams = std::env::var("STREAMS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1usize)
        .max(1);
    let layers: [Layer; 18] = [
        ("conv1", 3, 224, 64, 7, 2, 3, true),
        ("layer1", 64, 56, 64, 3, 1, 1, true),
        ("layer2.0", 64, 56, 128, 3, 2, 1, true),
        ("layer2", 128, 28, 128, 3, 1, 1, true),
        ("layer3.0", 128, 28, 256, 3, 2, 1, true),
        ("layer3", 256, 14, 256, 3, 1, 1, true),
        ("layer4.0", 256, 14, 512, 3, 2, 1, true),
        ("layer4", 512, 7, 512, 3, 1, 1, true),
        ("proj112", 64, 112, 512, 7, 7, 0, false),
        ("proj56", 64, 56, 512, 7, 7, 0, false),
        ("proj28", 128, 28, 512, 7, 7, 0, false),
        ("proj14", 256, 14, 512, 7, 7, 0, false),
        ("proj7", 512, 7, 512, 7, 7, 0, false),
        ("point16", 512, 16, 512, 1, 1, 0, false),
        ("point8", 512, 8, 512, 1, 1, 0, false),
        ("point4", 512, 4, 512, 1, 1, 0, false),
        ("point2", 512, 2, 512, 1, 1, 0, false),
        ("point1", 512, 1, 512, 1, 1, 0, false),
    ];
    let machine = Machine::current();
    println!(
        "{} ({} threads, L2 {} KiB), batch {batch}, {streams} stream(s) at once; GFLOP/s; \
         default / tuned / Winograd F(2×2) / F(4×4) / direct",
        machine.cpu,
        rayon::current_num_threads(),
        machine.l2_bytes >> 10
    );
    let device = Device::flex();
    // `LAYERS=layer1,proj7` times those alone.
    let only = std::env::var("LAYERS").ok();
    let wanted = |name: &str| {
        only.as_ref()
            .is_none_or(|o| o.split(',').any(|l| l == name))
    };
    for (name, c, hw, o, k, s, p, backward) in layers {
        if !wanted(name) {
            continue;
        }
        let g = Geometry::square(batch, c, hw, o, [k, s, p]);
        let flops = 2.0 * (batch * o * g.out_height() * g.out_width() * c * k * k) as f64;
        let x = Tensor::<4>::random([batch, c, hw, hw], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<4>::random([o, c, k, k], Distribution::Normal(0.0, 0.1), &device);
        let options = ConvOptions::new([s, s], [p, p], [1, 1], 1);
        let flex = flops
            / best_of(|| {
                conv2d(x.clone(), w.clone(), None, options.clone()).into_data();
            })
            / 1e9;
        let xs = x.to_data().try_to_vec::<f32>().unwrap();
        let ws = w.to_data().try_to_vec::<f32>().unwrap();
        // Copies enough to be read cold in turn (over 256 MB in all), up to 64 of them.
        let copies = ((256 << 20) / (4 * ws.len())).clamp(2, 64);
        let weights: Vec<Vec<f32>> = (0..copies).map(|_| ws.clone()).collect();
        let packs: Vec<Arc<Packs>> = (0..copies).map(|_| Arc::default()).collect();
        let turn = AtomicUsize::new(0);
        let dy = select::forward_by(
            Plan::default_for(Pass::Forward, &g, machine),
            &xs,
            Weight::of(&ws),
            &g,
            None,
        );
        println!("{name:<9} flex conv2d {flex:.1}");
        let mut passes = vec![(
            Pass::Forward,
            rates(
                Pass::Forward,
                &g,
                flops,
                (streams, copies.div_ceil(streams)),
                |plan| {
                    let copy = turn.fetch_add(1, Ordering::Relaxed) % copies;
                    let kept = || packs[copy].clone();
                    let weight = Weight {
                        values: &weights[copy],
                        kept: Some(&kept),
                    };
                    drop(select::forward_by(plan, &xs, weight, &g, None))
                },
            ),
        )];
        if backward {
            passes.push((
                Pass::InputGrad,
                rates(Pass::InputGrad, &g, flops, (streams, 0), |plan| {
                    drop(select::input_grad_by(plan, &dy, &ws, &g))
                }),
            ));
            passes.push((
                Pass::WeightGrad,
                rates(Pass::WeightGrad, &g, flops, (streams, 0), |plan| {
                    drop(select::weight_grad_by(plan, &xs, &dy, &g))
                }),
            ));
        }
        for (pass, r) in passes {
            println!(
                "  {:<11} {:>6.1} {:>6.1} {:>6} {:>6} {:>6}  ({:.2}×: {}){}",
                format!("{pass:?}"),
                r.default,
                r.tuned,
                r.winograd[0].map_or("-".into(), |w| format!("{w:.1}")),
                r.winograd[1].map_or("-".into(), |w| format!("{w:.1}")),
                r.direct.map_or("-".into(), |d| format!("{d:.1}")),
                r.tuned / r.default,
                r.plan,
                r.im2col
                    .map_or(String::new(), |i| format!("; im2col's default {i:.1}"))
            );
        }
    }
}
