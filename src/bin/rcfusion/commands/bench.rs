//! `rcfusion bench`.

use anyhow::Result;
use clap::Args;
use rcfusion::bench;

use super::ConfigArgs;

#[derive(Args)]
pub struct BenchArgs {
    #[command(flatten)]
    config: ConfigArgs,
    #[arg(long, value_enum, default_value = "infer")]
    mode: bench::Mode,
    /// Pairs per step (infer, load); crops per run (preprocess).
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Timed steps after the warm-up.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Class count of the benchmarked network.
    #[arg(long, default_value_t = 51, value_name = "N")]
    num_classes: usize,
    /// Also time each convolution of the timed steps: its pass, shape and plan, its calls
    /// and their summed wall time (infer, tune, train and train-frozen on flex); for
    /// inference, also when each of the two streams of every timed pass ended.
    #[arg(long)]
    profile: bool,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn exec(args: BenchArgs) -> Result<()> {
    let config = args.config.load()?;
    let report = bench::run(
        &config,
        args.mode,
        args.batch,
        args.steps,
        args.num_classes,
        args.profile,
    )?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{report}");
    }
    Ok(())
}
