use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use rcfusion::backend;
use rcfusion::config::{BackendKind, Config};
use rcfusion::model::checkpoint;
use rcfusion::predict::{Predictor, import_network, read_classes};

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
    #[arg(long, value_name = "PNG")]
    normals: Option<PathBuf>,
    /// How many of the most probable classes to list.
    #[arg(long, default_value_t = 5, value_name = "N")]
    top_k: usize,
    /// Print one JSON object: {"top": [{"label", "probability"}], "probabilities": [...]}.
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
        config.as_ref().map(|c| &c.model),
        args.classes.as_deref(),
        backend::device(kind),
    )?;
    let prediction = predictor.predict(args.rgb.as_deref(), args.normals.as_deref(), args.top_k)?;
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
    Ok(())
}

fn import(args: ImportArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let classes = read_classes(&args.classes)?;
    let device = backend::device(BackendKind::Flex);
    let (network, info) = import_network(&args.weights, &config.model, classes, &device)?;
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Predict(args) => predict(args),
        Command::Import(args) => import(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
