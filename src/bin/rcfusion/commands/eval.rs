//! `rcfusion eval`.

use anyhow::{Result, bail};
use clap::Args;
use rcfusion::eval;
use rcfusion::progress;
use rcfusion::runs::RunDir;
use rcfusion::runs::parse_splits;

use super::ConfigArgs;

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Splits to evaluate: 3, 1-10 or 1,4,7. Default: every split with a trained stage in
    /// [train] output (they are listed).
    #[arg(long, alias = "split")]
    splits: Option<String>,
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
    let config = args.config.load()?;
    let runs = RunDir::new(&config.train.output);
    let splits = match &args.splits {
        Some(text) => parse_splits(text)?,
        None => {
            let found = runs.trained_splits()?;
            if found.is_empty() {
                bail!(
                    "{}: no split has a trained stage (split_<N>/<stage>/best.bpk); train first, or point [train] output at a run",
                    runs.root().display()
                );
            }
            let list: Vec<String> = found.iter().map(u32::to_string).collect();
            progress::say(format_args!(
                "evaluating split{} {}: every split with a trained stage in {}",
                if found.len() == 1 { "" } else { "s" },
                list.join(", "),
                runs.root().display()
            ));
            found
        }
    };
    let figures = eval::Figures {
        enabled: !args.no_figures,
        tsne_points: args.tsne_points,
    };
    let report = eval::evaluate(&config.evaluation(), &splits, &figures)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", eval::table(&report));
        if figures.enabled {
            println!(
                "\nreport: {}",
                runs.report_dir().join("index.html").display()
            );
        }
    }
    Ok(())
}
