//! `hbl replay-train`: Hybrid Batch Learning — playback of a dataset mixed with live
//! environments at a playback share α, curriculum from state-recorded data into image mode.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};

use super::{Outcome, progress};
use crate::env::{Env, ImageInput, ObsMode};
use crate::hybrid::{self, ReplayTrainPlan};
use crate::rl::{self, DdqnConfig, RunInfo};
use crate::sim::{self, EnvOptions};
use crate::store::Dataset;

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Share of training transitions that come from playback: 0 online only, 1 pure batch.
    #[arg(long)]
    alpha: f64,
    /// Dataset to play back (needed when --alpha > 0).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Live environment (default: the dataset's).
    #[arg(long)]
    env: Option<String>,
    /// What the networks read: state, image or mixed (image works on state-recorded data).
    #[arg(long, default_value = "state")]
    mode: ObsMode,
    /// Camera side in pixels in image and mixed modes (stored frames are resized to it).
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Cameras the image networks read: mono (3 channels), stereo (left + right, 6) or
    /// mono,depth (RGB + depth, 4); the dataset must store them (hbl record --cameras).
    #[arg(long, default_value = "mono")]
    cameras: ImageInput,
    /// Reward version of the dataset to train on.
    #[arg(long, default_value = "v1")]
    reward: String,
    /// Live environments, each stepping in its own thread.
    #[arg(long, default_value_t = 2)]
    live: usize,
    /// Playback environments.
    #[arg(long, default_value_t = 4)]
    playback: usize,
    /// Training transitions (playback and live together).
    #[arg(long)]
    steps: u64,
    /// New run directory.
    #[arg(long)]
    out: PathBuf,
    /// JSON file of hyperparameters (any subset of config.json's fields).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Injected wall-clock latency per live step in ms (emulates a slow simulator).
    #[arg(long, default_value_t = 0)]
    sim_latency_ms: u64,
    /// Evaluation environments.
    #[arg(long, default_value_t = 2)]
    eval_workers: usize,
    /// Play back only successful episodes.
    #[arg(long)]
    only_success: bool,
    /// Play back only episodes recorded by this policy (as `hbl store info --json` names it).
    #[arg(long)]
    only_policy: Option<String>,
    /// Play back only episode ids in FIRST..END (END exclusive).
    #[arg(long)]
    episode_range: Option<String>,
    /// Commit the live environments' episodes to --data as they finish (frames and every
    /// reward version included); they join playback at once.
    #[arg(long)]
    record: bool,
    /// How playback and live transitions meet in minibatches: `transitions` (the paper: one
    /// replay ring, α is the share of transitions) or `batch` (RLPD: two rings, every
    /// minibatch takes --batch-offline-share of it from playback).
    #[arg(long, default_value = "transitions", value_parser = ["transitions", "batch"])]
    mix: String,
    /// Share of each minibatch drawn from playback with `--mix batch` (default: α).
    #[arg(long)]
    batch_offline_share: Option<f64>,
}

/// The episode ids of `data` that pass the filters, or `None` when no filter is given.
fn filtered_episodes(args: &Args, data: &Dataset) -> anyhow::Result<Option<Vec<u64>>> {
    if !args.only_success && args.only_policy.is_none() && args.episode_range.is_none() {
        return Ok(None);
    }
    let range = match &args.episode_range {
        None => 0..u64::MAX,
        Some(text) => {
            let (a, b) = text
                .split_once("..")
                .with_context(|| format!("--episode-range {text:?} is not FIRST..END"))?;
            let a: u64 = a
                .trim()
                .parse()
                .with_context(|| format!("--episode-range {text:?}: {a:?} is not an id"))?;
            let b: u64 = b
                .trim()
                .parse()
                .with_context(|| format!("--episode-range {text:?}: {b:?} is not an id"))?;
            a..b
        }
    };
    let ids: Vec<u64> = data
        .episodes()
        .iter()
        .filter(|e| !args.only_success || e.success)
        .filter(|e| args.only_policy.as_ref().is_none_or(|p| &e.policy == p))
        .filter(|e| range.contains(&e.episode_id))
        .map(|e| e.episode_id)
        .collect();
    if ids.is_empty() {
        bail!(
            "no episode of {} passes the playback filters",
            data.dir().display()
        );
    }
    Ok(Some(ids))
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    let summary = run_plan(&args)?;
    println!(
        "replay-train: {} transitions ({} playback, {} live, alpha {:.3}), {} updates in {:.1} s (updates {:.1} s, live wait {:.1} s, playback {:.1} s, eval {:.1} s); last eval success {}, return {}; run in {}",
        summary.transitions,
        summary.playback_steps,
        summary.live_steps,
        summary.alpha_realised,
        summary.updates,
        summary.wall_s,
        summary.update_s,
        summary.live_wait_s,
        summary.playback_s,
        summary.eval_s,
        summary.last.as_ref().map_or("-".into(), |r| format!(
            "{:.0}%",
            100.0 * r.eval_success_rate
        )),
        summary
            .last
            .as_ref()
            .map_or("-".into(), |r| format!("{:.3}", r.eval_return_mean)),
        args.out.display()
    );
    if args.record {
        println!(
            "recorded {} live episodes into {} ({} joined playback)",
            summary.recorded_episodes,
            args.data
                .as_deref()
                .map_or_else(String::new, |d| d.display().to_string()),
            summary.recorded_joined
        );
    }
    Ok(if summary.interrupted {
        Outcome::Interrupted
    } else {
        Outcome::Ok
    })
}

/// Builds and runs the plan; shared with `hbl demo`.
pub(crate) fn run_plan(args: &Args) -> anyhow::Result<hybrid::ReplayTrainSummary> {
    let data = match &args.data {
        Some(d) => {
            Some(Arc::new(Dataset::open(d).with_context(|| {
                format!("cannot open --data {}", d.display())
            })?))
        }
        None => None,
    };
    let episodes = match &data {
        Some(d) => filtered_episodes(args, d)?,
        None => None,
    };
    let env = match (&args.env, &data) {
        (Some(e), _) => e.clone(),
        (None, Some(d)) => d.manifest().env.name.clone(),
        (None, None) => bail!("--env is required without --data"),
    };
    let config = match &args.config {
        Some(p) => DdqnConfig::from_file(p)
            .with_context(|| format!("cannot read config {}", p.display()))?,
        None => DdqnConfig::default(),
    };
    if args.record && args.data.is_none() {
        bail!("--record needs --data (the dataset the live episodes are committed to)");
    }
    if args.batch_offline_share.is_some() && args.mix != "batch" {
        bail!("--batch-offline-share needs --mix batch");
    }
    let mix = match args.mix.as_str() {
        "batch" => {
            let share = args.batch_offline_share.unwrap_or(args.alpha);
            if !(0.0..=1.0).contains(&share) {
                bail!("--batch-offline-share {share} is not in [0, 1]");
            }
            hybrid::MixMode::Batch {
                offline_share: share,
            }
        }
        _ => hybrid::MixMode::Transitions,
    };
    // Recording renders the dataset's cameras at their stored size; in state mode the live
    // environments are built at that size (their observations carry no image anyway).
    let camera_px = data
        .as_ref()
        .and_then(|d| d.manifest().cameras.first().map(|c| c.spec.width_px));
    let live_px = match (args.record, args.mode.has_image(), camera_px) {
        (true, false, Some(px)) => px,
        _ => args.size,
    };
    let record = if args.record {
        let dir = args.data.as_deref().context("--record needs --data")?;
        let writer = crate::store::DatasetWriter::open(dir)
            .with_context(|| format!("--record: cannot open {} for writing", dir.display()))?;
        let joins = if args.only_policy.is_some() || args.episode_range.is_some() {
            hybrid::RecordJoin::Never
        } else if args.only_success {
            hybrid::RecordJoin::Successful
        } else {
            hybrid::RecordJoin::All
        };
        let run_name = args
            .out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        Some(hybrid::RecordLive {
            writer: Arc::new(writer),
            joins,
            policy: format!("replay-train:{run_name}"),
        })
    } else {
        None
    };
    if !args.mode.has_image() && args.cameras != ImageInput::Mono {
        bail!("--cameras {} needs --mode image or mixed", args.cameras);
    }
    let live_options = EnvOptions {
        mode: args.mode,
        image_size_px: live_px,
        image_input: args.cameras,
        sim_latency_ms: args.sim_latency_ms,
        ..EnvOptions::default()
    };
    let eval_options = EnvOptions {
        sim_latency_ms: 0,
        ..live_options.clone()
    };
    let build = |n: usize, o: &EnvOptions| -> anyhow::Result<Vec<Box<dyn Env>>> {
        (0..n)
            .map(|_| {
                sim::make_env_with(&env, o)
                    .with_context(|| format!("cannot build environment {env}"))
            })
            .collect()
    };
    let live_n = if args.alpha >= 1.0 { 0 } else { args.live };
    let live_envs = build(live_n, &live_options)?;
    let eval_envs = build(args.eval_workers.max(1), &eval_options)?;
    let spec = eval_envs
        .first()
        .map(|e| e.spec().clone())
        .context("no evaluation environment")?;
    let plan = ReplayTrainPlan {
        config,
        info: RunInfo {
            format_version: rl::train::RUN_FORMAT_VERSION,
            env: env.clone(),
            mode: args.mode,
            image_size_px: args.size,
            image_input: args.cameras,
            seed: args.seed,
            workers: live_n,
            spec,
        },
        run_dir: args.out.clone(),
        steps: args.steps,
        alpha: args.alpha,
        data,
        reward_version: args.reward.clone(),
        playback_envs: args.playback,
        episodes,
        mix,
        record,
    };
    tracing::info!(
        "replay-train {} in {} mode: alpha {}, {} live + {} playback environments, {} transitions",
        env,
        args.mode,
        args.alpha,
        live_n,
        if args.alpha > 0.0 { args.playback } else { 0 },
        args.steps
    );
    let stop = super::stop_flag()?;
    let bar = progress::bar(args.steps, "transitions");
    let summary = hybrid::replay_train(&plan, live_envs, eval_envs, stop, &mut |t, _| {
        bar.set_position(t)
    })
    .with_context(|| format!("replay-train into {} failed", args.out.display()))?;
    bar.finish_and_clear();
    Ok(summary)
}

impl Args {
    /// The arguments `hbl demo` uses for its curriculum run.
    #[allow(clippy::too_many_arguments)] // reason: one field per CLI flag
    pub(crate) fn demo(
        data: PathBuf,
        out: PathBuf,
        mode: ObsMode,
        steps: u64,
        seed: u64,
        config: Option<PathBuf>,
    ) -> Self {
        Args {
            alpha: 0.96,
            data: Some(data),
            env: None,
            mode,
            size: 64,
            cameras: ImageInput::Mono,
            reward: "v1".into(),
            live: 2,
            playback: 4,
            steps,
            out,
            config,
            seed,
            sim_latency_ms: 0,
            eval_workers: 2,
            only_success: false,
            only_policy: None,
            episode_range: None,
            record: false,
            mix: "transitions".into(),
            batch_offline_share: None,
        }
    }
}
