use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use rcfusion::config::{BackendKind, Config};
use rcfusion::data::dataset::read_classes;
use rcfusion::data::preprocess;
use rcfusion::data::synth::{SynthSpec, generate};
use rcfusion::eval::{self, parse_splits};
use rcfusion::model::checkpoint;
use rcfusion::predict::{DepthInput, Pair, Predictor, import_network, pairs_in_dir, pairs_in_list};
use rcfusion::{backend, bench, train};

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
}

#[derive(Subcommand)]
enum Command {
    /// Classify an RGB image and its surface-normal image.
    ///
    /// With a native checkpoint (.bpk) nothing else is needed. With a PyTorch state dict
    /// (.pth or .safetensors, names as in the README) pass --config for the [model] settings
    /// and --classes for the class names.
    ///
    /// Example: rcfusion predict --checkpoint model.bpk --rgb mug_crop.png --normals mug_normals.png
    Predict(PredictArgs),
    /// Convert a PyTorch RCFusion state dict into a native checkpoint.
    ///
    /// Every tensor is checked: a missing, unexpected or wrongly shaped one is an error that
    /// lists them all.
    ///
    /// Example: rcfusion import --weights rcfusion.pth --config configs/wrgbd.toml
    /// --classes classes.txt --out rcfusion.bpk
    Import(ImportArgs),
    /// Generate the built-in synthetic RGB-D dataset in the Washington RGB-D layout.
    ///
    /// Categories cross colours with surface profiles under one silhouette, so RGB alone and
    /// depth alone cannot tell them apart and both together can.
    ///
    /// Example: rcfusion synth --out data/synthetic --categories 4 --instances 4 --frames 12
    Synth(SynthArgs),
    /// Encode depth, square and resize a dataset into a training-ready processed set.
    ///
    /// Writes [data] processed: image pairs, manifest.json, classes.txt, splits.json, stats.json
    /// and report.json (every skipped sample with the reason). A second run only redoes what is
    /// missing or changed.
    ///
    /// Example: rcfusion preprocess --config configs/wrgbd.toml --json
    Preprocess(PreprocessArgs),
    /// Train the configured stages (rgb, depth, fusion) on one or more splits.
    ///
    /// Each stage keeps its validation-selected checkpoint and its per-epoch metrics
    /// (metrics.jsonl, metrics.csv) in [train] output/split_<N>/<stage>/. With
    /// `devices = ["wgpu:0", "wgpu:1"]` (top level of the config) every batch is shared over the
    /// listed devices, data-parallel; the first keeps the model.
    ///
    /// Example: rcfusion train --config configs/wrgbd.toml --splits 1-10
    Train(TrainArgs),
    /// Test accuracy of every trained stage per split, with mean ± std (the paper's Table I).
    ///
    /// Prints the table and writes eval.md and eval.json into [train] output, with figures:
    /// report/ there holds the per-class accuracy chart (Fig. 4), a confusion matrix per
    /// stage and confused.md (Table III: each class's most confused class); split_<N>/report/
    /// holds report.json (per-class accuracy and confusion counts), curves.svg (training
    /// curves) and tsne_<stage>.svg (Fig. 5: the test features embedded by t-SNE).
    ///
    /// Example: rcfusion eval --config configs/wrgbd.toml --splits 1-10 --json
    Eval(EvalArgs),
    /// Run the main job on the built-in synthetic dataset: synth, preprocess, train the three
    /// stages on split 1, evaluate, and print the RGB / Depth / RGB-D table.
    Demo(DemoArgs),
    /// Time the real code paths: inference, training steps, preprocessing, loading.
    ///
    /// Reports the median and spread of pairs/s (crops/s for preprocess) after one warm-up
    /// step, GFLOP/s from the analytic FLOP count, and peak resident memory. infer, train and
    /// train-frozen need no dataset: they run on random inputs of the configured size.
    ///
    /// Example: rcfusion bench --config configs/wrgbd.toml --mode infer --batch 8 --steps 5
    Bench(BenchArgs),
}

#[derive(Args)]
struct BenchArgs {
    /// TOML config (backend, [model], [data]).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    #[arg(long, value_enum, default_value = "infer")]
    mode: bench::Mode,
    /// Pairs per step (infer, load); crops per run (preprocess).
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Timed steps after the warm-up.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Class count of the benchmarked network.
    #[arg(long, default_value_t = 51)]
    classes: usize,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct SynthArgs {
    /// Output folder (the dataset root).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Number of categories (2 to 24).
    #[arg(long, default_value_t = SynthSpec::default().categories)]
    categories: usize,
    /// Instances per category (at least 2; one is held out per trial).
    #[arg(long, default_value_t = SynthSpec::default().instances)]
    instances: usize,
    /// Frames per instance.
    #[arg(long, default_value_t = SynthSpec::default().frames)]
    frames: usize,
    #[arg(long, default_value_t = SynthSpec::default().seed)]
    seed: u64,
    /// Smallest crop side in pixels.
    #[arg(long, default_value_t = SynthSpec::default().crop[0])]
    min_crop: u32,
    /// Largest crop side in pixels.
    #[arg(long, default_value_t = SynthSpec::default().crop[1])]
    max_crop: u32,
}

#[derive(Args)]
struct PreprocessArgs {
    /// TOML config with a [data] section.
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Print one JSON object: {"samples", "classes", "skipped", "splits", "processed"}.
    #[arg(long)]
    json: bool,
    /// Fail if anything is skipped.
    #[arg(long)]
    strict: bool,
}

#[derive(Args)]
struct TrainArgs {
    /// TOML config ([model], [data], [train]).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Splits to train: 3, 1-10 or 1,4,7.
    #[arg(long, alias = "split", default_value = "1")]
    splits: String,
    /// Continue an interrupted run from its last finished epoch (finished stages are kept).
    #[arg(long)]
    resume: bool,
}

#[derive(Args)]
struct EvalArgs {
    /// TOML config ([data] processed, [train] output).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Splits to evaluate: 3, 1-10 or 1,4,7.
    #[arg(long, default_value = "1")]
    splits: String,
    /// Print {"splits": [{"split", "rgb", "depth", "rgbd"}], "mean": {...}, "std": {...}}.
    #[arg(long)]
    json: bool,
    /// Write only the table (eval.md, eval.json), none of the figures.
    #[arg(long)]
    no_figures: bool,
    /// Test samples per stage and split embedded by t-SNE (class-stratified); 0 skips t-SNE.
    #[arg(long, default_value_t = 2000, value_name = "N")]
    tsne_points: usize,
}

#[derive(Args)]
struct DemoArgs {
    /// Folder for the generated dataset and everything derived from it.
    #[arg(long, value_name = "DIR", default_value = "runs/demo")]
    out: PathBuf,
}

#[derive(Args)]
struct PredictArgs {
    /// Native checkpoint (.bpk), or a PyTorch state dict (.pth, .safetensors).
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// TOML config: its [model] section describes a PyTorch state dict, and its backend is used.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Class names, one per line in class-index order (for a PyTorch state dict).
    #[arg(long, value_name = "FILE")]
    classes: Option<PathBuf>,
    /// The RGB image (any size; resized to the model's input size).
    #[arg(long, value_name = "PNG")]
    rgb: Option<PathBuf>,
    /// The surface-normal image of the same crop.
    #[arg(long, value_name = "PNG", conflicts_with = "depth")]
    normals: Option<PathBuf>,
    /// Or the raw 16-bit millimetre depth crop: encoded, squared and resized as `preprocess`
    /// does, with the checkpoint's settings.
    #[arg(long, value_name = "PNG")]
    depth: Option<PathBuf>,
    /// With --depth: the crop's 1-based top-left corner x,y in the full frame (default: the
    /// _loc.txt beside a _depthcrop.png).
    #[arg(long, value_name = "X,Y", requires = "depth")]
    loc: Option<String>,
    /// Or every pair in a folder (recursively): X_crop.png + X_depthcrop.png (+ X_loc.txt),
    /// or X_rgb.png + X_normals.png / X_depth.png. 16-bit depth is taken as raw.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["rgb", "normals", "depth", "list"])]
    input_dir: Option<PathBuf>,
    /// Or the pairs of a list file: one `rgb,depth[,x y]` line per pair, paths relative to
    /// the list (tab-separated works too).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["rgb", "normals", "depth"])]
    list: Option<PathBuf>,
    /// Pairs per forward pass with --input-dir / --list.
    #[arg(long, default_value_t = 16, value_name = "N")]
    batch: usize,
    /// How many of the most probable classes to list.
    #[arg(long, default_value_t = 5, value_name = "N")]
    top_k: usize,
    /// Print JSON: {"top": [{"label", "probability"}], "probabilities": [...]}; with
    /// --input-dir / --list one line per pair, with "rgb" and "depth" (or "error").
    #[arg(long)]
    json: bool,
    /// Backend, overriding the config's: flex, ndarray or wgpu.
    #[arg(long, value_enum)]
    backend: Option<BackendArg>,
}

#[derive(Args)]
struct ImportArgs {
    /// PyTorch state dict (.pth, .pt or .safetensors).
    #[arg(long, value_name = "FILE")]
    weights: PathBuf,
    /// TOML config whose [model] section describes the state dict.
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Class names, one per line in class-index order.
    #[arg(long, value_name = "FILE")]
    classes: PathBuf,
    /// Where to write the native checkpoint (.bpk).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum BackendArg {
    Flex,
    Ndarray,
    Wgpu,
}

impl From<BackendArg> for BackendKind {
    fn from(b: BackendArg) -> Self {
        match b {
            BackendArg::Flex => BackendKind::Flex,
            BackendArg::Ndarray => BackendKind::Ndarray,
            BackendArg::Wgpu => BackendKind::Wgpu,
        }
    }
}

fn predict(args: PredictArgs) -> Result<()> {
    let config = args.config.as_deref().map(Config::load).transpose()?;
    let kind = args
        .backend
        .map(BackendKind::from)
        .or(config.as_ref().map(|c| c.backend))
        .unwrap_or_default();
    let predictor = Predictor::open(
        &args.checkpoint,
        config.as_ref(),
        args.classes.as_deref(),
        backend::device(kind),
    )?;
    let many = match (&args.input_dir, &args.list) {
        (Some(dir), _) => Some(pairs_in_dir(dir)?),
        (None, Some(list)) => Some(pairs_in_list(list)?),
        (None, None) => None,
    };
    let Some(pairs) = many else {
        let depth = match (&args.depth, &args.normals) {
            (Some(d), _) => Some(DepthInput::raw(d, args.loc.as_deref())?),
            (None, Some(n)) => Some(DepthInput::Encoded(n.clone())),
            (None, None) => None,
        };
        let pair = Pair {
            rgb: args.rgb.clone(),
            depth,
        };
        let prediction = predictor.predict(&pair, args.top_k)?;
        if args.json {
            println!("{}", serde_json::to_string(&prediction)?);
        } else {
            let width = prediction
                .top
                .iter()
                .map(|r| r.label.len())
                .max()
                .unwrap_or(5);
            for (i, r) in prediction.top.iter().enumerate() {
                println!(
                    "{:>2}. {:<width$}  {:6.2}%",
                    i + 1,
                    r.label,
                    100.0 * r.probability
                );
            }
        }
        return Ok(());
    };
    /// One line of `--input-dir`/`--list` JSON output.
    #[derive(serde::Serialize)]
    struct Line<'a> {
        rgb: Option<String>,
        depth: Option<String>,
        #[serde(flatten)]
        prediction: Option<&'a rcfusion::predict::Prediction>,
        #[serde(skip_serializing_if = "Option::is_none")]
        error: Option<String>,
    }
    let answers = predictor.predict_many(&pairs, args.top_k, args.batch);
    let mut failed = 0;
    for (pair, answer) in pairs.iter().zip(answers) {
        let (rgb, depth) = pair.describe();
        let name = |p: Option<&std::path::Path>| p.map(|p| p.display().to_string());
        let line = |prediction, error| Line {
            rgb: name(rgb),
            depth: name(depth),
            prediction,
            error,
        };
        match (answer, args.json) {
            (Ok(p), true) => println!("{}", serde_json::to_string(&line(Some(&p), None))?),
            (Ok(p), false) => println!(
                "{}: {} ({:.2}%)",
                name(rgb).unwrap_or_default(),
                p.top.first().map_or("", |r| r.label.as_str()),
                100.0 * p.top.first().map_or(0.0, |r| r.probability)
            ),
            (Err(e), json) => {
                failed += 1;
                if json {
                    println!(
                        "{}",
                        serde_json::to_string(&line(None, Some(format!("{e:#}"))))?
                    );
                } else {
                    eprintln!("skipped {}: {e:#}", name(rgb).unwrap_or_default());
                }
            }
        }
    }
    if failed > 0 {
        anyhow::bail!("{failed} of {} pairs could not be predicted", pairs.len());
    }
    Ok(())
}

fn import(args: ImportArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let classes = read_classes(&args.classes)?;
    let device = backend::device(BackendKind::Flex);
    let (network, mut info) = import_network(&args.weights, &config.model, classes, &device)?;
    info.preprocessing = Some(preprocess::Settings::new(
        &config.data,
        config.model.image_size,
    ));
    checkpoint::save(&network, &info, &args.out)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!(
        "wrote {} ({} model, {} classes)",
        args.out.display(),
        info.network.model.modality.name(),
        info.classes.len()
    );
    Ok(())
}

fn synth(args: SynthArgs) -> Result<()> {
    let spec = SynthSpec {
        categories: args.categories,
        instances: args.instances,
        frames: args.frames,
        seed: args.seed,
        crop: [args.min_crop, args.max_crop],
    };
    let frames = generate(&args.out, &spec)?;
    println!("wrote {frames} frames to {}", args.out.display());
    Ok(())
}

fn print_summary(summary: &preprocess::Summary, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(summary)?);
    } else {
        println!(
            "{} pairs in {} classes, {} trials, {} skipped ({} written now) -> {}",
            summary.samples,
            summary.classes,
            summary.splits,
            summary.skipped,
            summary.written,
            summary.processed
        );
    }
    Ok(())
}

fn run_preprocess(args: PreprocessArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let options = preprocess::Options {
        strict: args.strict,
        progress: !args.json,
    };
    let summary = preprocess::run(&config.data, config.model.image_size, options)?;
    print_summary(&summary, args.json)
}

fn run_train(args: TrainArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    train::install_interrupt_handler()?;
    for split in parse_splits(&args.splits)? {
        for (stage, best) in train::train_split(&config, split, true, args.resume)? {
            println!(
                "split {split} {}: best validation accuracy {:.1}%",
                stage.name(),
                100.0 * best
            );
        }
    }
    Ok(())
}

fn run_eval(args: EvalArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let figures = eval::Figures {
        enabled: !args.no_figures,
        tsne_points: args.tsne_points,
    };
    let report = eval::evaluate(&config, &parse_splits(&args.splits)?, &figures)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", eval::table(&report));
        if figures.enabled {
            println!(
                "\nfigures: {}",
                config.train.output.join("report").display()
            );
        }
    }
    Ok(())
}

const SYNTHETIC_CONFIG: &str = include_str!("../configs/synthetic.toml");

fn demo(args: DemoArgs) -> Result<()> {
    let mut config = Config::parse(SYNTHETIC_CONFIG, "configs/synthetic.toml", &args.out)?;
    config.data.root = args.out.join("dataset");
    config.data.processed = args.out.join("processed");
    let spec = SynthSpec::default();
    if config.data.root.join("testinstance_ids.txt").is_file() {
        println!("synth: reusing {}", config.data.root.display());
    } else {
        let frames = generate(&config.data.root, &spec)?;
        println!("synth: {frames} frames -> {}", config.data.root.display());
    }
    let options = preprocess::Options {
        strict: true,
        progress: true,
    };
    let summary = preprocess::run(&config.data, config.model.image_size, options)?;
    print!("preprocess: ");
    print_summary(&summary, false)?;
    config.train.output = args.out.join("runs");
    train::install_interrupt_handler()?;
    train::train_split(&config, 1, true, true)?;
    let report = eval::evaluate(&config, &[1], &eval::Figures::default())?;
    demo_predict(&config)?;
    println!(
        "figures: {} and {}",
        config.train.output.join("report").display(),
        config.train.output.join("split_1").join("report").display()
    );
    println!("\ntest accuracy (%), split 1:\n{}", eval::table(&report));
    Ok(())
}

/// `predict` on the raw crops of the first test pair of split 1, as a user would call it.
fn demo_predict(config: &Config) -> Result<()> {
    use rcfusion::data::dataset::{self, DepthSource};
    use rcfusion::data::loader::{ProcessedSet, Subset};
    let set = ProcessedSet::open(&config.data.processed)?;
    let Some(&first) = set.subset(1, Subset::Test, config.seed)?.first() else {
        return Ok(());
    };
    let sample = &set.samples[first];
    let raw = dataset::read(&config.data)?;
    let Some(crops) = raw.samples.iter().find(|r| r.id == sample.id) else {
        return Ok(());
    };
    let DepthSource::Raw { depth, .. } = &crops.depth else {
        return Ok(());
    };
    let checkpoint = train::best_checkpoint(&config.train.output, 1, train::Stage::Fusion);
    let predictor = Predictor::open(&checkpoint, None, None, backend::device(config.backend))?;
    let pair = Pair {
        rgb: Some(crops.rgb.clone()),
        depth: Some(DepthInput::raw(depth, None)?),
    };
    let answer = predictor.predict(&pair, 1)?;
    println!(
        "predict: rcfusion predict --checkpoint {} --rgb {} --depth {}\n  → {} ({:.1}%; the pair is a {})",
        checkpoint.display(),
        crops.rgb.display(),
        depth.display(),
        answer.top[0].label,
        100.0 * answer.top[0].probability,
        sample.category
    );
    Ok(())
}

fn run_bench(args: BenchArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let report = bench::run(&config, args.mode, args.batch, args.steps, args.classes)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let unit = if args.mode == bench::Mode::Preprocess {
            "crops/s"
        } else {
            "pairs/s"
        };
        println!(
            "{:?} on {}, batch {}: {:.2} {unit} (min {:.2}, max {:.2}){}, peak RSS {:.0} MB",
            report.mode,
            report.devices.join(" + "),
            report.batch,
            report.pairs_per_s,
            report.min_pairs_per_s,
            report.max_pairs_per_s,
            report
                .gflops
                .map(|g| format!(", {g:.1} GFLOP/s"))
                .unwrap_or_default(),
            report.peak_rss_mb
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    backend::keep_freed_memory();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Predict(args) => predict(args),
        Command::Import(args) => import(args),
        Command::Synth(args) => synth(args),
        Command::Preprocess(args) => run_preprocess(args),
        Command::Train(args) => run_train(args),
        Command::Eval(args) => run_eval(args),
        Command::Demo(args) => demo(args),
        Command::Bench(args) => run_bench(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
