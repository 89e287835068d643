//! `rcfusion train`.

use anyhow::{Context, Result};
use clap::Args;
use rcfusion::recorded;
use rcfusion::runs::parse_splits;
use rcfusion::train::{self, Event};
use serde_json::json;

use super::{ConfigArgs, ExistingArgs};

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Splits to train: 3, 1-10 or 1,4,7.
    #[arg(long, alias = "split", default_value = "1")]
    splits: String,
    #[command(flatten)]
    existing: ExistingArgs,
    /// Print one JSON object per line on stdout: each epoch as metrics.jsonl records it, with
    /// "split", "stage" and "epochs" ({"split", "stage", "epochs", "epoch", "learning_rate",
    /// "train_loss", "train_accuracy", "validation_accuracy", "validation_loss",
    /// "pairs_per_s"}), then {"summary": {"output", "splits": [{"split", "stage",
    /// "best_validation", "checkpoint"}]}}.
    #[arg(long)]
    json: bool,
}

/// The `--json` line of a finished epoch (the stages are in the summary); steps go to stderr
/// as lines.
fn print_epoch_json(event: &Event) {
    match event {
        Event::Epoch {
            split,
            stage,
            epochs,
            metrics,
        } => {
            let mut line = serde_json::to_value(metrics).expect("epoch metrics serialise");
            line["split"] = json!(split);
            line["stage"] = json!(stage.name());
            line["epochs"] = json!(epochs);
            println!("{line}");
        }
        Event::Stage { .. } => {}
        Event::Step { .. } => train::say(event),
    }
}

/// Each finished stage's result on stdout, the other events as progress lines on stderr.
fn print_text(event: &Event) {
    match event {
        Event::Stage { split, stage, best } => {
            println!("split {split} {}: {}", stage.name(), train::outcome(*best))
        }
        _ => train::say(event),
    }
}

pub fn exec(args: TrainArgs) -> Result<()> {
    let config = args.config.load()?;
    config
        .training()
        .check()
        .with_context(|| format!("config {}", args.config.config.display()))?;
    let splits = parse_splits(&args.splits)?;
    train::install_interrupt_handler()?;
    let observer: train::Observer = if args.json {
        &print_epoch_json
    } else {
        &print_text
    };
    let trained = recorded::train(
        &config,
        &splits,
        args.existing.existing(),
        args.existing.break_lock,
        std::env::args().collect(),
        observer,
    )?;
    if args.json {
        let runs = rcfusion::runs::RunDir::new(&config.train.output);
        let stages: Vec<_> = trained
            .iter()
            .map(|&(split, stage, best)| {
                json!({
                    "split": split,
                    "stage": stage.name(),
                    "best_validation": best,
                    "checkpoint": runs.best_checkpoint(split, stage),
                })
            })
            .collect();
        super::print_json(&json!({
            "summary": {"output": config.train.output, "splits": stages}
        }))?;
    }
    Ok(())
}
