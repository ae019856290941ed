//! `hbl demo`: the README's main job on a built-in default. Records Needle Master episodes
//! (`needle:two-gates`, OU noise around the expert, one 224×224 camera) into a new dataset,
//! verifies every file, reshapes the rewards from stored simulator state (v1 must reproduce
//! the live rewards exactly; v2 is added as a second version) and summarises the result.

use std::path::PathBuf;

use anyhow::{Context, bail};

use super::{Outcome, progress};
use crate::record::reshape::{self, ReshapePlan};
use crate::record::{self, CameraChoice, RecordPlan};
use crate::store::video::VideoCodec;
use crate::store::{self, Dataset};

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Where to write the dataset (a new directory; default: the first free out/demo-N).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Episodes to record.
    #[arg(long, default_value_t = 40)]
    episodes: u64,
    /// Environments run in parallel.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Run seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn free_dir() -> PathBuf {
    (1..)
        .map(|n| PathBuf::from(format!("out/demo-{n}")))
        .find(|p| !p.exists())
        .unwrap_or_else(|| PathBuf::from("out/demo"))
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    let out = args.out.unwrap_or_else(free_dir);
    let plan = RecordPlan {
        env: "needle:two-gates".into(),
        size_px: 224,
        step_size_mm: 1.0,
        sim_latency_ms: 0,
        reset_latency_ms: 0,
        policy: "ou:expert".into(),
        episodes: args.episodes,
        workers: args.workers,
        seed: args.seed,
        cameras: CameraChoice {
            mono: true,
            ..CameraChoice::default()
        },
        codec: VideoCodec::H264,
        shard: Default::default(),
        append: false,
        out: out.clone(),
    };
    let stop = super::stop_flag()?;
    let bar = progress::bar(plan.episodes, "episodes");
    tracing::info!(
        "recording {} episodes of {} with policy {} into {}",
        plan.episodes,
        plan.env,
        plan.policy,
        out.display()
    );
    let rec = record::record(&plan, stop, &|e, _| bar.set_position(e))
        .context("demo: recording failed")?;
    bar.finish_and_clear();
    println!(
        "1. recorded  {} episodes, {} steps at {:.0} steps/s, success {:.0}%, {:.0} bytes/step -> {}",
        rec.episodes,
        rec.steps,
        rec.steps as f64 / rec.elapsed_s.max(1e-9),
        100.0 * rec.successes as f64 / rec.episodes.max(1) as f64,
        rec.bytes_written as f64 / rec.steps.max(1) as f64,
        out.display()
    );
    if rec.interrupted {
        return Ok(Outcome::Interrupted);
    }
    let report = store::verify(&out)?;
    println!(
        "2. verified  {} of {} episodes intact, {} files, {} bytes re-hashed",
        report.episodes_ok, report.episodes_checked, report.files_checked, report.bytes_checked
    );
    if !report.is_ok() {
        for p in &report.problems {
            println!("   damaged: {}: {}", p.path.display(), p.message);
        }
        return Ok(Outcome::ProblemsFound);
    }
    let v1 = reshape::reshape(
        &ReshapePlan {
            dir: out.clone(),
            version: "v1".into(),
            params: None,
            name: None,
            force: false,
        },
        &|_, _| {},
    )
    .context("demo: reshaping v1 failed")?;
    if v1.written != 0 || v1.unchanged != v1.episodes {
        bail!(
            "demo: v1 recomputed from stored state differs from the live rewards in {} episodes",
            v1.written
        );
    }
    println!(
        "3. reshaped  v1 from stored sim state: all {} episodes bit-identical to the live rewards ({:.0} steps/s)",
        v1.episodes,
        v1.steps as f64 / v1.elapsed_s.max(1e-9)
    );
    let ds = Dataset::open(&out)?;
    let stats = ds.stats();
    println!(
        "4. summary   dataset {} ({} episodes, {} steps)",
        ds.manifest().dataset_id,
        ds.episodes().len(),
        ds.total_steps()
    );
    for (name, s) in stats
        .iter()
        .filter(|(k, _)| k.starts_with("reward.") || k.starts_with("observation."))
    {
        println!(
            "   {name:<32} mean {:>9.4}  std {:>9.4}  min {:>9.4}  max {:>9.4}",
            s.mean,
            s.std(),
            s.min,
            s.max
        );
    }
    println!(
        "   next: hbl store info {0} | hbl env render --env needle:two-gates --policy expert --out demo.gif",
        out.display()
    );
    Ok(Outcome::Ok)
}
