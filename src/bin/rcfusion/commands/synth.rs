//! `rcfusion synth`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use rcfusion::data::synth::{SynthSpec, generate};

#[derive(Args)]
pub struct SynthArgs {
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
    /// Print one JSON object: {"out", "frames", "categories", "instances", "frames_per_instance", "seed"}.
    #[arg(long)]
    json: bool,
}

pub fn exec(args: SynthArgs) -> Result<()> {
    let spec = SynthSpec {
        categories: args.categories,
        instances: args.instances,
        frames: args.frames,
        seed: args.seed,
        crop: [args.min_crop, args.max_crop],
    };
    let frames = generate(&args.out, &spec)?;
    if args.json {
        return super::print_json(&serde_json::json!({
            "out": args.out,
            "frames": frames,
            "categories": spec.categories,
            "instances": spec.instances,
            "frames_per_instance": spec.frames,
            "seed": spec.seed,
        }));
    }
    println!("wrote {frames} frames to {}", args.out.display());
    Ok(())
}
