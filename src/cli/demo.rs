//! `hbl demo`: the README's main job on a built-in default — curriculum Hybrid Batch Learning
//! on Needle Master, end to end. Records `needle:two-gates` episodes with an exploring
//! state-mode policy (OU noise around the expert) and camera frames, verifies every file,
//! checks that rewards recomputed from stored simulator state equal the live ones, then trains
//! an image network with α = 0.96 replaying that state-recorded data beside two live
//! environments, evaluates greedily on live environments, and prints a table and its plot;
//! last, the same HBL run on the stored state vectors, for comparison.

use std::path::PathBuf;

use anyhow::{Context, bail};

use super::{Outcome, progress};
use crate::env::ObsMode;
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
    #[arg(long, default_value_t = 300)]
    episodes: u64,
    /// Training transitions of the image network (playback and live together).
    #[arg(long, default_value_t = 20_000)]
    train_steps: u64,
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
        size_px: 64,
        step_size_mm: 1.0,
        sim_latency_ms: 0,
        reset_latency_ms: 0,
        // Exploring but informative: OU noise of σ 0.2 around the expert (σ 0.5, the paper's
        // training noise, almost never passes both gates).
        policy: "ou:expert:sigma=0.2".into(),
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
    // 4. Curriculum HBL: an image network learns from the state-recorded data (α = 0.96).
    let run = out.with_file_name(format!(
        "{}-run",
        out.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "demo".into())
    ));
    let cfg = run.with_extension("config.json");
    std::fs::write(
        &cfg,
        // LayerNorm, the clipped-min target and 3-step returns: the configuration that solved
        // needle:two-gates in state mode (the BatchNorm default diverged there).
        r#"{"net": {"norm": "layer"}, "target": "clipped_min", "n_step": 3, "eval_every": 5000, "eval_episodes": 10, "train_freq": 8, "batch_size": 32, "learning_starts": 1000}"#,
    )
    .with_context(|| format!("cannot write {}", cfg.display()))?;
    let image_args = super::replay_train::Args::demo(
        out.clone(),
        run.clone(),
        ObsMode::Image,
        args.train_steps,
        args.seed,
        Some(cfg.clone()),
    );
    let s = super::replay_train::run_plan(&image_args).context("demo: replay-train failed")?;
    let rows = crate::rl::metrics::read(&run.join(crate::rl::metrics::FILE_NAME))?;
    // The same HBL run from the stored state vectors: the learner and the data at work
    // without the cost of learning to see (an image network needs far more updates than a
    // 2-core machine gives in minutes; see docs/experiments.md).
    let state_run = run.with_file_name(format!(
        "{}-state",
        run.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "demo-run".into())
    ));
    let state_args = super::replay_train::Args::demo(
        out.clone(),
        state_run.clone(),
        ObsMode::State,
        args.train_steps,
        args.seed,
        Some(cfg),
    );
    let state =
        super::replay_train::run_plan(&state_args).context("demo: replay-train (state) failed")?;
    let state_rows = crate::rl::metrics::read(&state_run.join(crate::rl::metrics::FILE_NAME))?;
    let plot = run.join("curves.png");
    crate::rl::plot::plot_runs(
        &[
            ("image, alpha 0.96 (curriculum)".into(), rows.clone()),
            ("state, alpha 0.96".into(), state_rows.clone()),
        ],
        &plot,
        900,
        600,
    )?;
    println!(
        "4. trained   image network (64x64) on playback of the state-recorded data + 2 live envs:"
    );
    println!(
        "   {:>12} {:>10} {:>10} {:>14} {:>12}",
        "transitions", "alpha", "updates", "eval success", "wall s"
    );
    let hybrid = std::fs::read_to_string(run.join("hybrid.csv")).unwrap_or_default();
    for (row, line) in rows.iter().zip(hybrid.lines().skip(1)) {
        let alpha = line.split(',').nth(3).unwrap_or("-");
        println!(
            "   {:>12} {:>10} {:>10} {:>13.0}% {:>12.1}",
            row.env_steps,
            alpha,
            row.updates,
            100.0 * row.eval_success_rate,
            row.wall_s
        );
    }
    println!(
        "   {} transitions ({} playback, {} live), alpha {:.3}, {:.0} s; plot {}",
        s.transitions,
        s.playback_steps,
        s.live_steps,
        s.alpha_realised,
        s.wall_s,
        plot.display()
    );
    let best = state_rows
        .iter()
        .map(|r| r.eval_success_rate)
        .fold(0.0, f64::max);
    println!(
        "5. trained   state network on the same data, alpha {:.3}: best greedy success {:.0}%, last {}, {:.0} s; run {}",
        state.alpha_realised,
        100.0 * best,
        state.last.as_ref().map_or("-".into(), |r| format!(
            "{:.0}%",
            100.0 * r.eval_success_rate
        )),
        state.wall_s,
        state_run.display()
    );
    let ds = Dataset::open(&out)?;
    println!(
        "   dataset {} ({} episodes); run {}",
        out.display(),
        ds.episodes().len(),
        run.display()
    );
    Ok(Outcome::Ok)
}
