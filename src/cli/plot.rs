//! `hbl plot`: learning curves of one or several runs (their `metrics.csv`) into one PNG.

use std::path::PathBuf;

use anyhow::{Context, bail};

use super::Outcome;
use crate::rl;

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Run directories (each holds metrics.csv), or metrics CSV files.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 1200)]
    width: u32,
    #[arg(long, default_value_t = 900)]
    height: u32,
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    if args.width < 200 || args.height < 150 || args.width > 8000 || args.height > 8000 {
        bail!(
            "--width/--height {}×{} outside 200×150..8000×8000",
            args.width,
            args.height
        );
    }
    let mut runs = Vec::new();
    for run in &args.runs {
        let csv = if run.is_dir() {
            run.join(rl::metrics::FILE_NAME)
        } else {
            run.clone()
        };
        let rows =
            rl::metrics::read(&csv).with_context(|| format!("cannot read {}", csv.display()))?;
        let label = if run.is_dir() {
            run.file_name()
        } else {
            run.file_stem()
        }
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| run.display().to_string());
        runs.push((label, rows));
    }
    rl::plot::plot_runs(&runs, &args.out, args.width, args.height)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!("plotted {} runs into {}", runs.len(), args.out.display());
    Ok(Outcome::Ok)
}
