//! `hbl train`: online DDQN training on W live environments (α = 0 in HBL terms), with
//! evaluation, metrics, checkpoints, `--resume`, and learning curves drawn at the end.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, bail};

use super::{Outcome, progress};
use crate::env::{Env, ImageInput, ObsMode};
use crate::rl::{self, RunInfo, TrainPlan};
use crate::sim::{self, EnvOptions};

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Environment: needle:two-gates, needle:random, needle:file=PATH (see `hbl env list`).
    #[arg(long)]
    env: Option<String>,
    /// What the networks read: state, image or mixed.
    #[arg(long, default_value = "state")]
    mode: ObsMode,
    /// Camera side in pixels (square) in image and mixed modes (the paper: 224).
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Cameras the image networks read: mono (3 channels, the default), stereo (left + right,
    /// 6) or mono,depth (RGB + depth, 4). Needle Master has only mono.
    #[arg(long)]
    cameras: Option<ImageInput>,
    /// Total environment steps of the run (summed over the training environments).
    #[arg(long)]
    steps: u64,
    /// New run directory (config.json, run.json, metrics.csv, checkpoint/, curves.png).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Hyperparameters, any subset of config.json's fields: inline JSON when it starts with
    /// `{` (e.g. '{"eval_every": 1000}'), else the path of a JSON file.
    #[arg(long)]
    config: Option<String>,
    /// Run seed: weights, exploration, episode seeds and minibatches all derive from it.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Training environments stepped in parallel.
    #[arg(long, default_value_t = 4)]
    workers: usize,
    /// Evaluation environments (default: as many as the config's eval_episodes, at most workers).
    #[arg(long)]
    eval_workers: Option<usize>,
    /// Continue the run in this directory from its last checkpoint, up to --steps.
    #[arg(long, conflicts_with_all = ["out", "config"])]
    resume: Option<PathBuf>,
    /// Record every training episode, with the frames of the environment's cameras
    /// (--record-cameras) at --record-size px, into this new dataset (the curriculum's data: a
    /// state learner's episodes for an image learner to replay). The run then steps its
    /// environments as `hbl replay-train --alpha 0 --record` does, each in its own thread, so
    /// its numbers differ from a run without --record of the same seed.
    #[arg(long, conflicts_with = "resume")]
    record: Option<PathBuf>,
    /// Cameras of the recorded frames (--record): mono, stereo, depth, a list of them or none,
    /// as `hbl record --cameras` (stereo and depth: surgery tasks only).
    #[arg(long, default_value = "mono", requires = "record")]
    record_cameras: String,
    /// Camera side in pixels of the recorded frames (--record).
    #[arg(long, default_value_t = 64, requires = "record")]
    record_size: u32,
    /// Video codec of the recorded frames (--record): ffv1 (lossless, the default: playback
    /// then shows an image learner exactly what live environments render), h264 or av1.
    #[arg(long, default_value = "ffv1", requires = "record")]
    record_codec: crate::store::video::VideoCodec,
    /// A state-mode run whose network the image (or mixed) network distils on every
    /// transition's state, beside the TD loss (`teacher_weight` in the config):
    /// `checkpoint:RUN`. A resumed run keeps its teacher.
    #[arg(long, value_parser = super::teacher_arg, conflicts_with = "resume")]
    teacher: Option<PathBuf>,
    /// An image or mixed run whose pre-trained encoder this run starts from, fixed (or, with
    /// `finetune_encoder` in the config, learning on with Q), instead of pre-training its
    /// own: `checkpoint:RUN` (the same mode, image size, cameras and encoder layout).
    /// Q-learning then starts at `learning_starts`. A resumed run keeps it
    /// (its checkpoints hold the encoder).
    #[arg(long, value_parser = super::encoder_arg, conflicts_with = "resume")]
    encoder: Option<PathBuf>,
    /// Minibatches of encoder pre-training on the auxiliary state loss (image and mixed
    /// modes; 0: none, the encoder then learns beside Q-learning); overrides the config's
    /// `pretrain_steps` (default 12000; 24000 for the surgery environments).
    #[arg(long, conflicts_with = "resume")]
    pretrain_steps: Option<u64>,
    /// Where the learner trains and acts: cpu (the default), or cuda / cuda:N for an NVIDIA
    /// GPU (a binary built with the `cuda` feature). Results on a GPU differ from the CPU's.
    #[arg(long, default_value = "cpu")]
    device: crate::rl::backend::DeviceChoice,
}

impl Args {
    /// `--config` and `--pretrain-steps` over the defaults of `env` in `--mode`.
    fn ddqn_config(&self, env: &str) -> anyhow::Result<rl::DdqnConfig> {
        super::ddqn_config(
            self.config.as_deref(),
            self.pretrain_steps,
            Some(env),
            self.mode,
        )
    }
}

fn build_envs(info: &RunInfo, n: usize) -> anyhow::Result<Vec<Box<dyn Env>>> {
    let options = EnvOptions {
        mode: info.mode,
        image_size_px: info.image_size_px,
        image_input: info.image_input,
        ..EnvOptions::default()
    };
    (0..n)
        .map(|_| {
            sim::make_env_with(&info.env, &options)
                .map_err(super::env_error)
                .with_context(|| format!("cannot build environment {}", info.env))
        })
        .collect()
}

/// `--record DIR`: creates the dataset, then trains through the hybrid loop at α = 0 with every
/// live episode committed to it.
fn run_recording(args: &Args, dir: &std::path::Path) -> anyhow::Result<Outcome> {
    let (Some(env), Some(out)) = (args.env.clone(), args.out.clone()) else {
        bail!("--record needs --env and --out");
    };
    if args.workers == 0 {
        bail!("--workers must be at least 1");
    }
    let config = args.ddqn_config(&env)?;
    let cameras = args.cameras.unwrap_or_default();
    // Refused before the dataset is created, so that a refused run leaves nothing behind.
    if std::fs::read_dir(&out).is_ok_and(|mut d| d.next().is_some()) {
        bail!(
            "--out {} exists and is not empty; hint: choose a new run directory",
            out.display()
        );
    }
    let record_cameras =
        crate::record::CameraChoice::parse(&args.record_cameras).context("--record-cameras")?;
    let dataset = crate::record::RecordPlan::for_learner(
        &env,
        (record_cameras, args.record_size),
        args.record_codec,
        dir,
    );
    let existed = dir.exists();
    crate::record::create_dataset(&dataset)
        .with_context(|| format!("--record: cannot create {}", dir.display()))?;
    let settings = super::replay_train::Settings {
        alpha: 0.0,
        data: Some(dir.to_path_buf()),
        env: Some(env),
        mode: args.mode,
        size: args.size,
        cameras,
        reward: Some("v1".into()),
        live: args.workers,
        playback: 0,
        steps: args.steps,
        out,
        eval_workers: args
            .eval_workers
            .unwrap_or(config.eval_episodes.clamp(1, args.workers)),
        config,
        seed: args.seed,
        sim_latency_ms: 0,
        filter: Default::default(),
        record: true,
        mix: super::replay_train::Mix::Transitions,
        batch_offline_share: None,
        teacher: args.teacher.clone(),
        encoder: args.encoder.clone(),
        verb: "train",
        device: args.device,
    };
    let summary = super::replay_train::run_settings(&settings).inspect_err(|_| {
        discard_unused_dataset(dir, existed);
    })?;
    print_trained(
        &settings.out,
        (summary.transitions, None, summary.updates, summary.wall_s),
        summary.last.as_ref(),
        summary.first_success_90,
    );
    println!(
        "recorded {} training episodes into {}",
        summary.recorded_episodes,
        dir.display()
    );
    Ok(if summary.interrupted {
        Outcome::Interrupted
    } else {
        Outcome::Ok
    })
}

/// Removes the dataset `create_dataset` made in `dir` when the run failed or was refused
/// before committing an episode to it, so that a refused `--record` run leaves nothing behind;
/// `existed`: `dir` was there before (empty: `create_dataset` refuses anything else), and is
/// kept, emptied.
fn discard_unused_dataset(dir: &std::path::Path, existed: bool) {
    let unused = crate::store::Dataset::open(dir).is_ok_and(|d| d.episodes().is_empty());
    if !unused {
        return;
    }
    let removed = if existed {
        std::fs::read_dir(dir).and_then(|entries| {
            entries.into_iter().try_for_each(|entry| {
                let path = entry?.path();
                if path.is_dir() {
                    std::fs::remove_dir_all(path)
                } else {
                    std::fs::remove_file(path)
                }
            })
        })
    } else {
        std::fs::remove_dir_all(dir)
    };
    if let Err(e) = removed {
        tracing::warn!("cannot remove the unused dataset {}: {e}", dir.display());
    }
}

/// The line a training run ends with: steps, (episodes,) updates, wall time, the last
/// evaluation and the first at 90%.
fn print_trained(
    run_dir: &std::path::Path,
    (steps, episodes, updates, wall_s): (u64, Option<u64>, u64, f64),
    last: Option<&rl::MetricsRow>,
    first_90: Option<(u64, f64)>,
) {
    let last = last.cloned().unwrap_or_default();
    let episodes = episodes.map_or(String::new(), |e| format!("{e} episodes, "));
    println!(
        "trained {} to {steps} env steps ({episodes}{updates} updates) in {wall_s:.1} s; last evaluation: success {:.0}%, return {:.3}; {}",
        run_dir.display(),
        100.0 * last.eval_success_rate,
        last.eval_return_mean,
        match first_90 {
            Some((at, wall_s)) =>
                format!("≥90% greedy success first at {at} env steps ({wall_s:.1} s of training)"),
            None => "greedy success never reached 90%".into(),
        }
    );
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    super::select_device(args.device)?;
    if let Some(dir) = &args.record {
        return run_recording(&args, dir);
    }
    let (plan, resumed) = match &args.resume {
        Some(dir) => {
            let (info, config) = rl::train::load_run(dir)
                .with_context(|| format!("cannot resume {}", dir.display()))?;
            if let Some(env) = &args.env
                && env != &info.env
            {
                bail!("--env {env} differs from the run's {}", info.env);
            }
            if let Some(cameras) = args.cameras
                && cameras != info.image_input
            {
                bail!(
                    "--cameras {cameras} differs from the run's {}",
                    info.image_input
                );
            }
            (
                TrainPlan {
                    config,
                    info,
                    run_dir: dir.clone(),
                    steps: args.steps,
                    resume: true,
                },
                true,
            )
        }
        None => {
            let Some(env) = args.env.clone() else {
                bail!("--env is required (unless --resume)")
            };
            let Some(out) = args.out.clone() else {
                bail!("--out is required (unless --resume)")
            };
            if args.workers == 0 {
                bail!("--workers must be at least 1");
            }
            let config = args.ddqn_config(&env)?;
            let image_input = args.cameras.unwrap_or_default();
            if !args.mode.has_image() && image_input != ImageInput::Mono {
                bail!("--cameras {image_input} needs --mode image or mixed");
            }
            let probe = sim::make_env_with(
                &env,
                &EnvOptions {
                    mode: args.mode,
                    image_size_px: args.size,
                    image_input,
                    ..EnvOptions::default()
                },
            )
            .map_err(super::env_error)
            .with_context(|| format!("cannot build environment {env}"))?;
            let info = RunInfo {
                format_version: rl::train::RUN_FORMAT_VERSION,
                env,
                mode: args.mode,
                image_size_px: args.size,
                image_input,
                seed: args.seed,
                workers: args.workers,
                spec: probe.spec().clone(),
                teacher: args.teacher.clone(),
                encoder: args.encoder.clone(),
            };
            (
                TrainPlan {
                    config,
                    info,
                    run_dir: out,
                    steps: args.steps,
                    resume: false,
                },
                false,
            )
        }
    };
    let workers = plan.info.workers;
    let eval_workers = args
        .eval_workers
        .unwrap_or(plan.config.eval_episodes.clamp(1, workers.max(1)));
    let envs = build_envs(&plan.info, workers)?;
    let eval_envs = build_envs(&plan.info, eval_workers)?;
    tracing::info!(
        "{} {} on {} in {} mode: {} training and {} evaluation environments, up to {} env steps{}",
        if resumed { "resuming" } else { "training" },
        plan.run_dir.display(),
        plan.info.env,
        plan.info.mode,
        workers,
        eval_workers,
        plan.steps,
        super::device_note()
    );
    let stop: &'static AtomicBool = super::stop_flag()?;
    let bar = progress::bar(plan.steps, "steps");
    let summary = rl::train(&plan, envs, eval_envs, stop, &mut |p| {
        bar.set_position(p.env_steps);
        if let Some(row) = &p.last {
            bar.set_message(format!(
                "{} updates, eval success {:.0}%, return {:.2}",
                p.updates,
                100.0 * row.eval_success_rate,
                row.eval_return_mean
            ));
        }
    })
    .map_err(|e| {
        let hint = matches!(e, rl::RlError::RunDirNotEmpty { .. })
            .then_some("use --resume to continue a run, or a new --out");
        super::hint::with_hint(e, hint)
    })
    .with_context(|| format!("training {} failed", plan.run_dir.display()))?;
    bar.finish_and_clear();
    let rows = rl::metrics::read(&plan.run_dir.join(rl::metrics::FILE_NAME))?;
    let label = plan
        .run_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let curves = plan.run_dir.join("curves.png");
    if let Err(e) = rl::plot::plot_runs(&[(label, rows)], &curves, 1200, 900) {
        tracing::warn!("cannot draw {}: {e}", curves.display());
    }
    let rate = summary.env_steps as f64 / summary.wall_s.max(1e-9);
    print_trained(
        &plan.run_dir,
        (
            summary.env_steps,
            Some(summary.episodes),
            summary.updates,
            summary.wall_s,
        ),
        summary.last.as_ref(),
        summary
            .first_success_90
            .as_ref()
            .map(|r| (r.env_steps, r.wall_s)),
    );
    tracing::debug!("{rate:.0} env steps/s in this invocation");
    if summary.interrupted {
        tracing::warn!(
            "interrupted: checkpoint written; continue with hbl train --resume {} --steps {}",
            plan.run_dir.display(),
            plan.steps
        );
        return Ok(Outcome::Interrupted);
    }
    Ok(Outcome::Ok)
}
