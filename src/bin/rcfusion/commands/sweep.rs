//! `rcfusion sweep`.

use anyhow::{Context, Result};
use clap::Args;
use rcfusion::runs::parse_splits;
use rcfusion::sweep::{self, Axis, Options};
use rcfusion::train;

use super::{ConfigArgs, ExistingArgs};

#[derive(Args)]
pub struct SweepArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// One axis of the grid, as key=value,value: any [model] or [train] key (dotted for a
    /// sub-table, as train.max_norm_axes.classifier), values as TOML literals. Repeat it for
    /// more axes.
    #[arg(long, value_name = "KEY=VALUES", required = true)]
    grid: Vec<String>,
    /// Splits every point trains on: 3, 1-10 or 1,4,7.
    #[arg(long, alias = "split", default_value = "1")]
    splits: String,
    /// Print sweep.json.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    existing: ExistingArgs,
    /// Train only grid point N (1-based, the first axis varying slowest): one task of the
    /// array job --slurm writes.
    #[arg(long, value_name = "N")]
    point: Option<usize>,
    /// Write <output>/sweep/sweep.sbatch, a Slurm array job with one grid point per task and
    /// the report after them, instead of training.
    #[arg(long, conflicts_with_all = ["point", "json"])]
    slurm: bool,
}

pub fn exec(args: SweepArgs) -> Result<()> {
    let config = args.config.load()?;
    let axes: Vec<Axis> = args
        .grid
        .iter()
        .map(|g| Axis::parse(g))
        .collect::<Result<_>>()?;
    let splits = parse_splits(&args.splits)?;
    let points = sweep::points(&axes);
    // Every point's config is checked before anything is trained or written.
    for point in &points {
        sweep::point_config(&config, point)
            .with_context(|| format!("config {}", args.config.config.display()))?;
    }
    if args.slurm {
        let mut sweep_args = vec!["--config".to_string(), absolute(&args.config.config)?];
        sweep_args.extend(args.config.backend_args());
        for g in &args.grid {
            sweep_args.extend(["--grid".to_string(), g.clone()]);
        }
        sweep_args.extend(["--splits".to_string(), args.splits.clone()]);
        let binary = std::env::current_exe().context("cannot find this program's path")?;
        let path = sweep::write_slurm(&config, points.len(), &binary, &sweep_args)?;
        println!(
            "wrote {}: {} grid points, one array task each; submit it with sbatch",
            path.display(),
            points.len()
        );
        return Ok(());
    }
    train::install_interrupt_handler()?;
    let options = Options {
        axes,
        splits,
        existing: args.existing.existing(),
        break_lock: args.existing.break_lock,
        only_point: args.point,
        argv: std::env::args().collect(),
    };
    let Some(report) = sweep::run(&config, &options)? else {
        return Ok(());
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let best = report
            .points
            .iter()
            .find(|p| p.point == report.best)
            .expect("the best point is one of the points");
        println!(
            "best grid point: {} (validation accuracy {:.1} ± {:.1}%); sweep.md, sweep.json and sweep.svg in {}",
            report.best,
            100.0 * best.mean,
            100.0 * best.std,
            sweep::root(&config).display()
        );
    }
    Ok(())
}

/// `path` from the filesystem's root, as a job that starts elsewhere must name it.
fn absolute(path: &std::path::Path) -> Result<String> {
    let path =
        std::path::absolute(path).with_context(|| format!("cannot resolve {}", path.display()))?;
    Ok(path.display().to_string())
}
