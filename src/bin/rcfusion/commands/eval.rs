//! `rcfusion eval`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use rcfusion::config::Config;
use rcfusion::eval;
use rcfusion::runs::RunDir;
use rcfusion::runs::parse_splits;

#[derive(Args)]
pub struct EvalArgs {
    /// TOML config ([data] processed, [train] output).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Splits to evaluate: 3, 1-10 or 1,4,7.
    #[arg(long, default_value = "1")]
    splits: String,
    /// Print {"splits": [{"split", "rgb", "depth", "rgbd"}], "mean": {...}, "std": {...} (population), "std_definition", "sample_std": {...}}.
    #[arg(long)]
    json: bool,
    /// Write only the table (eval.md, eval.json), none of the figures.
    #[arg(long)]
    no_figures: bool,
    /// Test samples per stage and split embedded by t-SNE (class-stratified); 0 skips t-SNE.
    #[arg(long, default_value_t = 2000, value_name = "N")]
    tsne_points: usize,
}

pub fn exec(args: EvalArgs) -> Result<()> {
    let config = Config::load(&args.config)?;
    let figures = eval::Figures {
        enabled: !args.no_figures,
        tsne_points: args.tsne_points,
    };
    let report = eval::evaluate(&config.evaluation(), &parse_splits(&args.splits)?, &figures)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", eval::table(&report));
        if figures.enabled {
            let runs = RunDir::new(&config.train.output);
            println!("\nfigures: {}", runs.report_dir().display());
        }
    }
    Ok(())
}
