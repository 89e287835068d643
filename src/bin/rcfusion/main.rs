//! The `rcfusion` command line: parses the arguments and hands each subcommand to its file in
//! `commands/`, which calls the library.

#![warn(clippy::undocumented_unsafe_blocks)]

mod commands;
mod heap;

use std::io::IsTerminal;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{ArgAction, Parser, Subcommand};
use rcfusion::kernels::tune;
use rcfusion::progress::{self, Level};

/// RCFusion: RGB-D object recognition with recurrent convolutional fusion.
///
/// Two ResNet-18 streams (RGB, and depth as a surface-normal image) are read at nine levels;
/// each level is projected to a vector, the RGB and depth vectors are concatenated, and the
/// nine-step sequence goes through a GRU whose last state is classified.
#[derive(Parser)]
#[command(name = "rcfusion", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Say only errors and warnings on stderr: no progress bars, no per-epoch or per-job lines.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
    /// Say more on stderr: a line per training step (loss, learning rate, pairs/s) and per
    /// convolution shape the tuner times.
    #[arg(short, long, global = true, action = ArgAction::Count)]
    verbose: u8,
}

#[derive(Subcommand)]
enum Command {
    /// Classify an RGB image and its surface-normal image.
    ///
    /// With a native checkpoint (.bpk) nothing else is needed. With a PyTorch state dict
    /// (.pth or .safetensors, names as in docs/network.md) pass --config for the [model] settings
    /// and --classes for the class names.
    ///
    /// Example: rcfusion predict --checkpoint model.bpk --rgb mug_crop.png --normals mug_normals.png
    Predict(commands::predict::PredictArgs),
    /// Convert a PyTorch RCFusion state dict into a native checkpoint.
    ///
    /// Every tensor is checked: a missing, unexpected or wrongly shaped one is an error that
    /// lists them all.
    ///
    /// Example: rcfusion import --checkpoint rcfusion.pth --config configs/wrgbd.toml
    /// --classes classes.txt --out rcfusion.bpk
    Import(commands::import::ImportArgs),
    /// Keep a trained model loaded and answer requests: HTTP (Open Inference Protocol) or
    /// JSON lines.
    ///
    /// HTTP routes: GET /v2/health/live, /v2/health/ready (200 once the model is warmed up),
    /// /v2/models/rcfusion (inputs, outputs, classes, preprocessing), /metrics (Prometheus);
    /// POST /v2/models/rcfusion/infer with base64 PNG inputs `rgb` and `depth` (raw 16-bit)
    /// or `normals`, optional `loc`, and parameters.top_k and parameters.intrinsics
    /// ([fx, fy, cx, cy] for raw depth). Pairs are squared as the checkpoint's preprocessing
    /// squared the training images. Requests that arrive together run
    /// as one batch. SIGTERM or Ctrl-C stops accepting, answers what was accepted, exits 0.
    ///
    /// --stdio reads one request per line, {"id", "rgb", "depth" | "normals", "loc",
    /// "intrinsics"} with
    /// paths (or "rgb_png", "depth_png", "normals_png" with base64), and writes one answer
    /// per line in the same order: predict --json's object with the id, or {"id", "error"}.
    ///
    /// Example: rcfusion serve --checkpoint runs/wrgbd/split_1/fusion/best.bpk --max-batch 16
    Serve(commands::serve::ServeArgs),
    /// Run the model as a ROS 2 node: camera frames and regions in, labelled detections out.
    ///
    /// Subscribes to a colour sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8), the depth image registered to
    /// it (16UC1 millimetres, 32FC1 metres), the colour camera's CameraInfo and, optionally,
    /// a detector's vision_msgs/Detection2DArray; pairs them by header stamp (within
    /// --slop-ms); classifies each region as `predict --frame-rgb --frame-depth --boxes`
    /// does; publishes a vision_msgs/Detection2DArray with the colour image's header, each
    /// detection with its region's box and id and the top-k classes (class_id, score).
    /// Inputs use sensor-data QoS; ROS_DOMAIN_ID picks the domain. A bad message is logged
    /// and skipped; a frame arriving while the node is behind drops the oldest waiting.
    /// SIGINT or SIGTERM answers the frames already paired and exits 0.
    ///
    /// Example: rcfusion ros2 --checkpoint best.bpk --regions-topic /detector/detections
    #[cfg(feature = "ros2")]
    Ros2(commands::ros2::Ros2Args),
    /// Write a trained model as ONNX (for ONNX Runtime, TensorRT) or as a PyTorch state dict.
    ///
    /// ONNX: inputs `rgb` and `depth` (the surface-normal image; a single-modality model has
    /// its stream's one), float32 [N, 3, S, S] with pixel values in [0, 1], the ImageNet
    /// normalisation inside the graph; outputs `logits` and `probabilities`. safetensors: the
    /// PyTorch names of docs/network.md, read by scripts/rcfusion_torch.py. Both carry the
    /// class names and the model and preprocessing settings as metadata.
    ///
    /// Example: rcfusion export --checkpoint runs/wrgbd/split_1/fusion/best.bpk --format onnx
    /// --out rcfusion.onnx
    Export(commands::export::ExportArgs),
    /// Generate the built-in synthetic RGB-D dataset in the Washington RGB-D layout.
    ///
    /// Categories cross colours with surface profiles under one silhouette, so RGB alone and
    /// depth alone cannot tell them apart and both together can.
    ///
    /// Example: rcfusion synth --out data/synthetic --categories 4 --instances 4 --frames 12
    Synth(commands::synth::SynthArgs),
    /// Encode depth, square and resize a dataset into a training-ready processed set.
    ///
    /// Writes [data] processed: image pairs, manifest.json, classes.txt, splits.json, stats.json
    /// and report.json (every skipped sample with the reason). A sample whose inputs cannot be
    /// read is skipped; an output that cannot be written (a full disk) stops the run. A second
    /// run only redoes what is missing or changed.
    ///
    /// Example: rcfusion preprocess --config configs/wrgbd.toml --json
    Preprocess(commands::preprocess::PreprocessArgs),
    /// Train the configured stages (rgb, depth, fusion) on one or more splits.
    ///
    /// Each stage keeps its validation-selected checkpoint, its per-epoch metrics
    /// (metrics.jsonl, metrics.csv) and TensorBoard event files (per-step loss, learning rate
    /// and pairs/s; `tensorboard --logdir <output>`) in [train] output/split_<N>/<stage>/. With
    /// `devices = ["wgpu:0", "wgpu:1"]` (top level of the config) every batch is shared over the
    /// listed devices, data-parallel; the first keeps the model.
    ///
    /// A stage that already holds a run is refused unless --resume (continue from its last
    /// checkpoint) or --overwrite (train it again). Step checkpoints inside an epoch ([train]
    /// checkpoint_every_steps, default every 10 minutes) bound what a kill costs; every
    /// invocation is recorded in <output>/run.json.
    ///
    /// Example: rcfusion train --config configs/wrgbd.toml --splits 1-10
    Train(commands::train::TrainArgs),
    /// The paper's grid search: train the fusion network at every point of a grid over
    /// [model] / [train] keys and rank the points by validation accuracy.
    ///
    /// Every point trains with validation = "instances" (one training instance per category
    /// held out for model selection; the test instances are never read) in its own folder,
    /// [train] output/sweep/<key=value,...>/, on every split given. sweep.json, sweep.md
    /// (validation accuracy per point, mean ± std over the splits) and sweep.svg (a heat map
    /// over the first two axes) go into [train] output/sweep/, and the best point is printed.
    /// An unknown key or a value its key does not take is refused before anything trains.
    /// --resume keeps finished points; --overwrite trains them again; without either, a
    /// point that holds a run is refused. --slurm writes an array job, one point per task.
    ///
    /// Example: rcfusion sweep --config configs/wrgbd.toml --grid
    /// model.projection_dim=128,256,512,1024 --grid model.memory=25,50,100 --splits 1
    Sweep(commands::sweep::SweepArgs),
    /// Test accuracy of every trained stage per split, with mean ± std (the paper's Table I).
    ///
    /// Evaluates --splits, or every split with a trained stage. Prints the table and writes
    /// eval.md and eval.json into [train] output, with figures: report/ there holds
    /// index.html (all of it on one self-contained page: Table I, per-class accuracies, the
    /// most-confused pairs, the figures, and how the run was made), the per-class accuracy
    /// chart (Fig. 4), a confusion matrix per stage and confused.md (Table III: each class's
    /// most confused class); split_<N>/report/ holds report.json (per-class accuracy and
    /// confusion counts), curves.svg (training curves) and tsne_<stage>.svg (Fig. 5: the
    /// test features embedded by t-SNE).
    ///
    /// Example: rcfusion eval --config configs/wrgbd.toml --splits 1-10 --json
    Eval(commands::eval::EvalArgs),
    /// Run the main job on the built-in synthetic dataset: synth, preprocess, train the three
    /// stages on split 1, evaluate, and print the RGB / Depth / RGB-D table.
    Demo(commands::demo::DemoArgs),
    /// Check a config before a long run: dataset, skips, weights, processed set, output
    /// folder, devices, and the time an epoch will take.
    ///
    /// Reads everything preprocess, train and eval will need, without training; exits 0 only
    /// when the run can start. The epoch estimate comes from one timed training step at the
    /// configured batch (--no-timing skips it).
    ///
    /// Example: rcfusion check --config configs/wrgbd.toml
    Check(commands::check::CheckArgs),
    /// Time the real code paths: inference, training steps, preprocessing, loading, serving;
    /// or tune the convolution plans.
    ///
    /// Reports the median and spread of pairs/s (crops/s for preprocess) after one warm-up
    /// step, every step's rate, the page faults the steps took, GFLOP/s from the analytic FLOP
    /// count, and peak resident memory. infer, train and train-frozen need no dataset: they run
    /// on random inputs of the configured size.
    ///
    /// Convolution plans are timed the first time each shape is met (at most
    /// RCFUSION_TUNE_BUDGET_S seconds a run, default 5) and kept in the plan cache
    /// (RCFUSION_CACHE_DIR, else ~/.cache/rcfusion); --mode tune times every shape of a batch
    /// size at once. RCFUSION_TUNE=off runs the default plans.
    ///
    /// Example: rcfusion bench --config configs/wrgbd.toml --mode infer --batch 8 --steps 5
    ///
    /// Example: rcfusion bench --config configs/wrgbd.toml --mode tune --batch 1
    Bench(commands::bench::BenchArgs),
    /// Print a shell completion script for rcfusion.
    ///
    /// Example (bash): rcfusion completions bash > ~/.local/share/bash-completion/completions/rcfusion
    ///
    /// Example (zsh): rcfusion completions zsh > "${fpath[1]}/_rcfusion"
    ///
    /// Example (fish): rcfusion completions fish > ~/.config/fish/completions/rcfusion.fish
    Completions(commands::completions::CompletionsArgs),
}

/// Prints what the convolution-plan tuner reports on stderr (nothing with `-q`); where someone
/// watches, the count of shapes tuned goes on in place on one line, and with `-v` each shape
/// timed gets its line.
fn print_tuning(event: &tune::Event) {
    static COUNTING: AtomicBool = AtomicBool::new(false);
    if !progress::talking() {
        return;
    }
    match event {
        tune::Event::Timed { .. } if progress::verbose() => eprintln!("{event}"),
        tune::Event::Timed { .. } => {
            if std::io::stderr().is_terminal() {
                eprint!("\r{event} ");
                COUNTING.store(true, Ordering::Relaxed);
            }
        }
        _ => {
            if COUNTING.swap(false, Ordering::Relaxed) {
                eprintln!();
            }
            eprintln!("{event}");
        }
    }
}

fn main() -> ExitCode {
    heap::heap_in_huge_pages();
    heap::keep_freed_memory();
    let cli = Cli::parse();
    progress::set_level(match (cli.quiet, cli.verbose) {
        (true, _) => Level::Quiet,
        (false, 0) => Level::Normal,
        (false, _) => Level::Verbose,
    });
    let command = cli.command;
    tune::set_reporter(print_tuning);
    tune::configure_from_env();
    let result = match command {
        Command::Predict(args) => commands::predict::exec(args),
        Command::Import(args) => commands::import::exec(args),
        Command::Serve(args) => commands::serve::exec(args),
        #[cfg(feature = "ros2")]
        Command::Ros2(args) => commands::ros2::exec(args),
        Command::Export(args) => commands::export::exec(args),
        Command::Synth(args) => commands::synth::exec(args),
        Command::Preprocess(args) => commands::preprocess::exec(args),
        Command::Train(args) => commands::train::exec(args),
        Command::Sweep(args) => commands::sweep::exec(args),
        Command::Eval(args) => commands::eval::exec(args),
        Command::Demo(args) => commands::demo::exec(args),
        Command::Check(args) => commands::check::exec(args),
        Command::Bench(args) => commands::bench::exec(args),
        Command::Completions(args) => commands::completions::exec::<Cli>(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
