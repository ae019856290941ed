//! `hbl import`: a LeRobot v3.0 or Minari dataset (one hbl wrote, or one it did not) as a new
//! hbl dataset; prints how each field was mapped and what was kept beside it.

use std::path::PathBuf;

use anyhow::Context;

use super::Outcome;
use crate::export::{self, ImportOptions, MinariImportOptions};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Format {
    /// LeRobot v3.0 dataset directory.
    Lerobot,
    /// A local Minari dataset directory (Arrow or Parquet storage; the directory holding
    /// data/, or data/ itself).
    Minari,
}

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Input format.
    #[arg(long)]
    format: Format,
    /// The LeRobot or Minari dataset directory.
    src: PathBuf,
    /// The new hbl dataset directory.
    out: PathBuf,
    /// Bins per action dimension for continuous actions (fewer when the product would not fit in 32 bits).
    #[arg(long, default_value_t = 21)]
    action_bins: u32,
    /// How far (seconds) a video frame may be from the timestamp a row asks for.
    #[arg(long, default_value_t = 1e-4)]
    tolerance_s: f64,
    /// minari: frames per second (Minari stores no time base).
    #[arg(long, default_value_t = 30)]
    fps: u32,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    if args.format == Format::Minari {
        return minari(&args);
    }
    let opts = ImportOptions {
        action_bins: args.action_bins,
        tolerance_s: args.tolerance_s,
    };
    let s = export::import_lerobot(&args.src, &args.out, &opts).with_context(|| {
        format!(
            "cannot import LeRobot dataset {} into {}",
            args.src.display(),
            args.out.display()
        )
    })?;
    if super::print_json(args.json, &s)? {
        return Ok(Outcome::Ok);
    }
    println!(
        "imported {} episodes ({} steps, {} frames, cameras: {}) from a {} dataset into {} in {:.2} s ({:.0} steps/s)",
        s.episodes,
        s.steps,
        s.frames,
        if s.cameras.is_empty() {
            "none".to_string()
        } else {
            s.cameras.join(", ")
        },
        if s.source == "hbl" {
            "hbl-written"
        } else {
            "LeRobot"
        },
        s.out.display(),
        s.elapsed_s,
        s.steps as f64 / s.elapsed_s.max(1e-9)
    );
    for n in &s.notes {
        println!("mapped   {} -> {}", n.field, n.placement);
    }
    Ok(Outcome::Ok)
}

fn minari(args: &Args) -> anyhow::Result<Outcome> {
    let opts = MinariImportOptions {
        action_bins: args.action_bins,
        fps: args.fps,
    };
    let s = export::import_minari(&args.src, &args.out, &opts).with_context(|| {
        format!(
            "cannot import Minari dataset {} into {}",
            args.src.display(),
            args.out.display()
        )
    })?;
    if super::print_json(args.json, &s)? {
        return Ok(Outcome::Ok);
    }
    println!(
        "imported {} episodes ({} steps, cameras: {}) from {} Minari dataset {} into {} in {:.2} s ({:.0} steps/s)",
        s.episodes,
        s.steps,
        if s.cameras.is_empty() {
            "none".to_string()
        } else {
            s.cameras.join(", ")
        },
        if s.source == "hbl" {
            "the hbl-written"
        } else {
            "the"
        },
        s.dataset_id,
        s.out.display(),
        s.elapsed_s,
        s.steps as f64 / s.elapsed_s.max(1e-9)
    );
    for n in &s.notes {
        println!("mapped   {} -> {}", n.field, n.placement);
    }
    if !s.kept_infos.is_empty() {
        println!(
            "kept beside the dataset (no place in hbl): infos {}",
            s.kept_infos.join(", ")
        );
    }
    Ok(Outcome::Ok)
}
