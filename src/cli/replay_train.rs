//! `hbl replay-train`: Hybrid Batch Learning — playback of a dataset mixed with live
//! environments at a playback share α, curriculum from state-recorded data into image mode.
//! The flags become typed `Settings`, which `hbl demo` builds in code; `run_settings` checks
//! them before it opens the dataset or creates a directory, then builds the plan and runs it.

use std::ops::Range;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, anyhow, bail};

use super::remote::RemoteArgs;
use super::{Outcome, progress};
use crate::env::{Env, ImageInput, ObsMode};
use crate::hybrid::{self, ReplayTrainPlan, SettingsError};
use crate::rl::{self, DdqnConfig, RunInfo};
use crate::sim::{self, EnvOptions};
use crate::store::Dataset;

/// How playback and live transitions meet in minibatches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Mix {
    /// The paper: one replay ring, α is the share of transitions.
    Transitions,
    /// RLPD: two rings, every minibatch takes --batch-offline-share of it from playback.
    Batch,
}

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Share of training transitions that come from playback: 0 online only, 1 pure batch.
    #[arg(long)]
    alpha: f64,
    /// Dataset to play back (needed when --alpha > 0): a directory, or s3://bucket/prefix (read
    /// through its mirror in the cache directory).
    #[arg(long)]
    data: Option<PathBuf>,
    #[command(flatten)]
    remote: RemoteArgs,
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
    /// Reward version of the dataset to train on (default: the one it was recorded with, which
    /// is v1 for hbl's environments and `live` for a gym: dataset).
    #[arg(long)]
    reward: Option<String>,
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
    /// Hyperparameters, any subset of config.json's fields: inline JSON when it starts with
    /// `{` (e.g. '{"eval_every": 1000}'), else the path of a JSON file.
    #[arg(long)]
    config: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Injected wall-clock latency per live step in ms (emulates a slow simulator).
    #[arg(long, default_value_t = 0)]
    sim_latency_ms: u64,
    /// Evaluation environments.
    #[arg(long, default_value_t = 2)]
    eval_workers: usize,
    /// Play back only successful episodes, and refuse a dataset without one. (By default
    /// playback draws the successful episodes when the dataset holds any, else all of them.)
    #[arg(long, conflicts_with = "all_episodes")]
    only_success: bool,
    /// Play back every stored episode, failed ones too (the default plays back the successful
    /// ones when there are any: a learning recorder's failures hold near-offline learning
    /// back, docs/experiments.md §2.5).
    #[arg(long)]
    all_episodes: bool,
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
    /// How playback and live transitions meet in minibatches.
    #[arg(long, value_enum, default_value_t = Mix::Transitions)]
    mix: Mix,
    /// Share of each minibatch drawn from playback with `--mix batch` (default: α).
    #[arg(long)]
    batch_offline_share: Option<f64>,
    /// A state-mode run whose network the image (or mixed) network distils on every
    /// transition's state, beside the TD loss (`teacher_weight` in the config):
    /// `checkpoint:RUN`.
    #[arg(long, value_parser = super::teacher_arg)]
    teacher: Option<PathBuf>,
    /// An image or mixed run whose pre-trained encoder this run starts from, fixed (or, with
    /// `finetune_encoder` in the config, learning on with Q), instead of pre-training its
    /// own: `checkpoint:RUN` (the same mode, image size, cameras and encoder layout).
    /// Q-learning then starts at `learning_starts`.
    #[arg(long, value_parser = super::encoder_arg)]
    encoder: Option<PathBuf>,
    /// Minibatches of encoder pre-training on the auxiliary state loss (image and mixed
    /// modes; 0: none, the encoder then learns beside Q-learning); overrides the config's
    /// `pretrain_steps` (default 12000; 24000 for the surgery environments).
    #[arg(long)]
    pretrain_steps: Option<u64>,
    /// Where the learner trains and acts: cpu (the default), or cuda / cuda:N for an NVIDIA
    /// GPU (a binary built with the `cuda` feature). Results on a GPU differ from the CPU's.
    #[arg(long, default_value = "cpu")]
    device: crate::rl::backend::DeviceChoice,
}

/// Which stored episodes are played back (`--only-success`, `--all-episodes`,
/// `--only-policy`, `--episode-range`); the default plays back the successful ones of those
/// the other filters pass, or all of them when none succeeded.
#[derive(Debug, Clone, Default)]
pub(crate) struct PlaybackFilter {
    pub(crate) outcome: PlaybackOutcome,
    pub(crate) only_policy: Option<String>,
    /// Episode ids FIRST..END (END exclusive).
    pub(crate) episode_range: Option<Range<u64>>,
}

/// Which outcomes of stored episodes playback draws.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) enum PlaybackOutcome {
    /// The successful episodes, or all when none succeeded (the default). Near-offline
    /// learning over a learning recorder's data does better on its successes alone
    /// (docs/experiments.md §2.5).
    #[default]
    SuccessfulIfAny,
    /// Only successful episodes; none is an error (`--only-success`).
    Successful,
    /// Every episode (`--all-episodes`).
    All,
}

impl PlaybackFilter {
    /// Whether `--only-policy` or `--episode-range` restricts playback.
    fn restricts_ids(&self) -> bool {
        self.only_policy.is_some() || self.episode_range.is_some()
    }

    fn is_empty(&self) -> bool {
        self.outcome == PlaybackOutcome::All && !self.restricts_ids()
    }
}

/// A replay-train run, typed: what `hbl replay-train`'s flags say, or what `hbl demo` builds.
#[derive(Debug, Clone)]
pub(crate) struct Settings {
    pub(crate) alpha: f64,
    pub(crate) data: Option<PathBuf>,
    pub(crate) env: Option<String>,
    pub(crate) mode: ObsMode,
    pub(crate) size: u32,
    pub(crate) cameras: ImageInput,
    /// `None`: the dataset's live reward (`v1` without a dataset).
    pub(crate) reward: Option<String>,
    pub(crate) live: usize,
    pub(crate) playback: usize,
    pub(crate) steps: u64,
    pub(crate) out: PathBuf,
    pub(crate) config: DdqnConfig,
    pub(crate) seed: u64,
    pub(crate) sim_latency_ms: u64,
    pub(crate) eval_workers: usize,
    pub(crate) filter: PlaybackFilter,
    pub(crate) record: bool,
    pub(crate) mix: Mix,
    pub(crate) batch_offline_share: Option<f64>,
    /// `--teacher checkpoint:RUN`: the state-mode run the learner distils.
    pub(crate) teacher: Option<PathBuf>,
    /// `--encoder checkpoint:RUN`: the run whose pre-trained encoder the learner starts from.
    pub(crate) encoder: Option<PathBuf>,
    /// The verb whose run records (`--record`): recorded episodes' policy is `VERB:RUN`.
    pub(crate) verb: &'static str,
    /// `--device`: where the learner runs.
    pub(crate) device: crate::rl::backend::DeviceChoice,
}

/// `--episode-range FIRST..END`.
fn parse_range(text: &str) -> anyhow::Result<Range<u64>> {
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
    Ok(a..b)
}

impl Args {
    /// The environment whose image defaults the config starts from: `--env`, else the
    /// dataset's, read from its manifest (where that cannot be read, opening the dataset
    /// says why).
    fn config_env(&self) -> Option<String> {
        self.env.clone().or_else(|| {
            let dir = self.data.as_deref()?;
            crate::store::manifest::read_manifest(dir)
                .ok()
                .map(|m| m.env.name)
        })
    }

    /// The typed settings the flags say (reads `--config` and the dataset's manifest; opens
    /// nothing else).
    fn settings(&self) -> anyhow::Result<Settings> {
        Ok(Settings {
            alpha: self.alpha,
            data: self.data.clone(),
            env: self.env.clone(),
            mode: self.mode,
            size: self.size,
            cameras: self.cameras,
            reward: self.reward.clone(),
            live: self.live,
            playback: self.playback,
            steps: self.steps,
            out: self.out.clone(),
            config: super::ddqn_config(
                self.config.as_deref(),
                self.pretrain_steps,
                self.config_env().as_deref(),
                self.mode,
            )?,
            seed: self.seed,
            sim_latency_ms: self.sim_latency_ms,
            eval_workers: self.eval_workers,
            filter: PlaybackFilter {
                outcome: if self.only_success {
                    PlaybackOutcome::Successful
                } else if self.all_episodes {
                    PlaybackOutcome::All
                } else {
                    PlaybackOutcome::SuccessfulIfAny
                },
                only_policy: self.only_policy.clone(),
                episode_range: self.episode_range.as_deref().map(parse_range).transpose()?,
            },
            record: self.record,
            mix: self.mix,
            batch_offline_share: self.batch_offline_share,
            teacher: self.teacher.clone(),
            encoder: self.encoder.clone(),
            verb: "replay-train",
            device: self.device,
        })
    }
}

/// The episode ids of `data` that pass the filters, or `None` for all of them.
fn filtered_episodes(filter: &PlaybackFilter, data: &Dataset) -> anyhow::Result<Option<Vec<u64>>> {
    if filter.is_empty() {
        return Ok(None);
    }
    let range = filter.episode_range.clone().unwrap_or(0..u64::MAX);
    let passing: Vec<_> = data
        .episodes()
        .iter()
        .filter(|e| filter.only_policy.as_ref().is_none_or(|p| &e.policy == p))
        .filter(|e| range.contains(&e.episode_id))
        .collect();
    let successful = || passing.iter().filter(|e| e.success).map(|e| e.episode_id);
    let ids: Vec<u64> = match filter.outcome {
        PlaybackOutcome::All => passing.iter().map(|e| e.episode_id).collect(),
        PlaybackOutcome::Successful => successful().collect(),
        PlaybackOutcome::SuccessfulIfAny => {
            let ids: Vec<u64> = successful().collect();
            if !ids.is_empty() {
                tracing::info!(
                    "playing back the {} successful of {} episodes of {} (--all-episodes plays back every one)",
                    ids.len(),
                    passing.len(),
                    data.dir().display()
                );
                ids
            } else if !filter.restricts_ids() {
                if !passing.is_empty() {
                    tracing::warn!(
                        "no episode of {} succeeded: playing back all {} of them",
                        data.dir().display(),
                        passing.len()
                    );
                }
                return Ok(None);
            } else {
                passing.iter().map(|e| e.episode_id).collect()
            }
        }
    };
    if ids.is_empty() && filter.outcome == PlaybackOutcome::Successful && !passing.is_empty() {
        bail!(
            "none of the {} episodes of {} that pass the other filters succeeded (--only-success); --all-episodes plays back failed ones too",
            passing.len(),
            data.dir().display()
        );
    }
    if ids.is_empty() {
        bail!(
            "no episode of {} passes the playback filters",
            data.dir().display()
        );
    }
    Ok(Some(ids))
}

/// The library's settings error with a hint naming the flag to change.
fn with_hint(e: SettingsError) -> anyhow::Error {
    let hint = match e {
        SettingsError::Alpha(_) => {
            "--alpha is the playback share, from 0 (online only) to 1 (pure batch)"
        }
        SettingsError::NoLive(_) => "pass --live 1 or more, or --alpha 1 for pure batch",
        SettingsError::NoData(_) => {
            "pass --data DIR to play back, or --alpha 0 to train online only"
        }
    };
    anyhow!("{e}; hint: {hint}")
}

/// The flag that fixes a `--record` refusal, where one does.
fn record_hint(e: &crate::record::RecordError) -> Option<String> {
    use crate::record::RecordError;
    match e {
        RecordError::LiveCameraSize { stored_px, .. } => Some(format!(
            "pass --size {} to render the live environment as the dataset stores it",
            stored_px.0
        )),
        RecordError::LiveEnvMismatch { .. } => Some(
            "--record adds to --data, which must hold the live environment's episodes (--env)"
                .into(),
        ),
        _ => None,
    }
}

/// Live environments the run builds: none for pure batch.
fn live_count(s: &Settings) -> usize {
    if s.alpha >= 1.0 { 0 } else { s.live }
}

/// Everything that can be refused from the settings alone, checked before the dataset is
/// opened, locked or a directory created; returns the minibatch mix.
fn check_settings(s: &Settings) -> anyhow::Result<hybrid::MixMode> {
    super::select_device(s.device)?;
    ReplayTrainPlan::validate_settings(s.alpha, live_count(s), s.data.is_some())
        .map_err(with_hint)?;
    if s.env.is_none() && s.data.is_none() {
        bail!("--env is required without --data");
    }
    if s.record && s.data.is_none() {
        bail!("--record needs --data (the dataset the live episodes are committed to)");
    }
    if s.batch_offline_share.is_some() && s.mix != Mix::Batch {
        bail!("--batch-offline-share needs --mix batch");
    }
    if !s.mode.has_image() && s.cameras != ImageInput::Mono {
        bail!("--cameras {} needs --mode image or mixed", s.cameras);
    }
    Ok(match s.mix {
        Mix::Batch => {
            let share = s.batch_offline_share.unwrap_or(s.alpha);
            if !(0.0..=1.0).contains(&share) {
                bail!("--batch-offline-share {share} is not in [0, 1]");
            }
            hybrid::MixMode::Batch {
                offline_share: share,
            }
        }
        Mix::Transitions => hybrid::MixMode::Transitions,
    })
}

pub(crate) fn run(mut args: Args) -> anyhow::Result<Outcome> {
    if let Some(data) = &args.data {
        if args.record {
            super::remote::refuse_remote(data, "hbl replay-train --record")?;
        }
        args.data = Some(args.remote.readable_lazily(data)?);
    }
    let settings = args.settings()?;
    let summary = run_settings(&settings)?;
    // An evaluation of no episodes (`eval_episodes: 0`) has no success rate to print.
    let last = summary
        .last
        .as_ref()
        .filter(|r| r.eval_success_rate.is_finite());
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
        last.map_or("-".into(), |r| format!(
            "{:.0}%",
            100.0 * r.eval_success_rate
        )),
        last.map_or("-".into(), |r| format!("{:.3}", r.eval_return_mean)),
        settings.out.display()
    );
    if settings.record {
        println!(
            "recorded {} live episodes into {} ({} joined playback)",
            summary.recorded_episodes,
            settings
                .data
                .as_deref()
                .map_or_else(String::new, |d| d.display().to_string()),
            summary.recorded_joined
        );
    }
    if summary.interrupted {
        tracing::warn!(
            "interrupted after {} of {} transitions: the checkpoint in {} holds the networks as they were then (a replay-train run does not resume; start it again to train on)",
            summary.transitions,
            settings.steps,
            settings.out.display()
        );
        return Ok(Outcome::Interrupted);
    }
    Ok(Outcome::Ok)
}

/// `--record`: the dataset's writer (its lock taken) and which recorded episodes join
/// playback; `None` without `--record`.
fn record_live(s: &Settings) -> anyhow::Result<Option<hybrid::RecordLive>> {
    if !s.record {
        return Ok(None);
    }
    let dir = s.data.as_deref().context("--record needs --data")?;
    let writer = crate::store::DatasetWriter::open(dir)
        .with_context(|| format!("--record: cannot open {} for writing", dir.display()))?;
    let joins = if s.filter.restricts_ids() {
        hybrid::RecordJoin::Never
    } else if s.filter.outcome == PlaybackOutcome::Successful {
        hybrid::RecordJoin::Successful
    } else {
        hybrid::RecordJoin::All
    };
    let run_name = s
        .out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    Ok(Some(hybrid::RecordLive {
        writer: Arc::new(writer),
        joins,
        policy: format!("{}:{run_name}", s.verb),
    }))
}

/// Checks the settings, then opens the dataset, builds the environments and the plan, and
/// runs it; shared with `hbl demo`.
pub(crate) fn run_settings(s: &Settings) -> anyhow::Result<hybrid::ReplayTrainSummary> {
    let mix = check_settings(s)?;
    // With --record, the writer's lock before the dataset is read: an episode another writer
    // commits in between would otherwise miss from playback, or a reward version registered
    // in between from what the live episodes store.
    let mut record = record_live(s)?;
    let data = match &s.data {
        Some(d) => {
            Some(Arc::new(Dataset::open(d).with_context(|| {
                format!("cannot open --data {}", d.display())
            })?))
        }
        None => None,
    };
    // (At α = 0 nothing is played back, so nothing is filtered.)
    let episodes = match &data {
        Some(d) if s.alpha > 0.0 => filtered_episodes(&s.filter, d)?,
        _ => None,
    };
    // By default recorded episodes join playback as the stored ones were drawn: only the
    // successful ones when playback draws those, every one when it fell back to all.
    if let Some(r) = record.as_mut()
        && s.filter.outcome == PlaybackOutcome::SuccessfulIfAny
        && episodes.is_some()
        && r.joins == hybrid::RecordJoin::All
    {
        r.joins = hybrid::RecordJoin::Successful;
    }
    let env = match (&s.env, &data) {
        (Some(e), _) => e.clone(),
        (None, Some(d)) => d.manifest().env.name.clone(),
        (None, None) => bail!("--env is required without --data"),
    };
    let reward_version = s.reward.clone().unwrap_or_else(|| {
        data.as_ref()
            .map_or_else(|| "v1".into(), |d| d.manifest().live_reward.clone())
    });
    let (live_envs, eval_envs, spec) = match offline_spec(s, &env, data.as_deref())? {
        Some(spec) => (Vec::new(), Vec::new(), spec),
        None => live_and_eval_envs(s, &env, data.as_deref())?,
    };
    let live_n = live_envs.len();
    let plan = ReplayTrainPlan {
        config: s.config.clone(),
        info: RunInfo {
            format_version: rl::train::RUN_FORMAT_VERSION,
            env: env.clone(),
            mode: s.mode,
            image_size_px: s.size,
            image_input: s.cameras,
            seed: s.seed,
            workers: live_n,
            spec,
            teacher: s.teacher.clone(),
            encoder: s.encoder.clone(),
        },
        run_dir: s.out.clone(),
        steps: s.steps,
        alpha: s.alpha,
        data,
        reward_version,
        playback_envs: s.playback,
        episodes,
        mix,
        record,
    };
    tracing::info!(
        "replay-train {} in {} mode: alpha {}, {} live + {} playback environments, {} transitions{}",
        env,
        s.mode,
        s.alpha,
        live_n,
        if s.alpha > 0.0 { s.playback } else { 0 },
        s.steps,
        super::device_note()
    );
    let stop = super::stop_flag()?;
    let bar = progress::bar(s.steps, "transitions");
    let summary = hybrid::replay_train(&plan, live_envs, eval_envs, stop, &mut |t, _| {
        bar.set_position(t)
    })
    .map_err(|e| match e {
        hybrid::HybridError::Settings(e) => with_hint(e),
        hybrid::HybridError::Record(e) => {
            let hint = record_hint(&e);
            super::hint::with_hint(e, hint.as_deref())
        }
        hybrid::HybridError::Env(e) => super::env_error(e),
        hybrid::HybridError::Rl(e @ rl::RlError::RunDirNotEmpty { .. }) => {
            super::hint::with_hint(e, Some("choose a new --out"))
        }
        e => anyhow::Error::new(e),
    })
    .with_context(|| format!("replay-train into {} failed", s.out.display()))?;
    bar.finish_and_clear();
    Ok(summary)
}

/// The live environments (none at α = 1), the evaluation environments and the spec they share,
/// built for `env` as the settings say (a dataset's step size and camera size followed).
fn live_and_eval_envs(
    s: &Settings,
    env: &str,
    data: Option<&Dataset>,
) -> anyhow::Result<(Vec<Box<dyn Env>>, Vec<Box<dyn Env>>, crate::spec::EnvSpec)> {
    // Recording renders the dataset's cameras at their stored size; in state mode the live
    // environments are built at that size (their observations carry no image anyway).
    let camera_px = data
        .as_ref()
        .and_then(|d| d.manifest().cameras.first().map(|c| c.spec.width_px));
    let live_px = match (s.record, s.mode.has_image(), camera_px) {
        (true, false, Some(px)) => px,
        _ => s.size,
    };
    let live_options = EnvOptions {
        mode: s.mode,
        image_size_px: live_px,
        image_input: s.cameras,
        sim_latency_ms: s.sim_latency_ms,
        ..EnvOptions::default()
    };
    // Live environments move as the dataset's episodes did (a surgery dataset's step size).
    let live_options = match &data {
        Some(d) if d.manifest().env.name == env => {
            sim::options_for_recorded(&d.manifest().env, live_options)
        }
        _ => live_options,
    };
    let eval_options = EnvOptions {
        sim_latency_ms: 0,
        ..live_options.clone()
    };
    let build = |n: usize, o: &EnvOptions| -> anyhow::Result<Vec<Box<dyn Env>>> {
        (0..n)
            .map(|_| {
                sim::make_env_with(env, o)
                    .map_err(super::env_error)
                    .with_context(|| format!("cannot build environment {env}"))
            })
            .collect()
    };
    let live_n = live_count(s);
    let live_envs = build(live_n, &live_options)?;
    let eval_envs = build(s.eval_workers.max(1), &eval_options)?;
    let spec = eval_envs
        .first()
        .map(|e| e.spec().clone())
        .context("no evaluation environment")?;
    Ok((live_envs, eval_envs, spec))
}

/// A `gym:` dataset (recorded from Python) has no hbl environment to explore in or evaluate
/// on: replay-train learns from it offline, α = 1 in state mode, with no evaluation. Returns
/// its spec then, `None` for an hbl environment; refuses other settings for a `gym:` one.
fn offline_spec(
    s: &Settings,
    env: &str,
    data: Option<&Dataset>,
) -> anyhow::Result<Option<crate::spec::EnvSpec>> {
    if !env.starts_with("gym:") {
        return Ok(None);
    }
    let offline = "replay-train learns from a gym: dataset (recorded from Python with hbl.RecordEpisodes or hbl.DatasetWriter) offline, from its episodes alone: there is no hbl environment to explore in or evaluate on";
    let Some(d) = data.filter(|d| d.manifest().env.name == env) else {
        bail!(
            "{env} is not an hbl environment; {offline}; hint: pass --data DIR of that dataset with --alpha 1 --mode state"
        );
    };
    if s.alpha < 1.0 || s.mode != ObsMode::State || s.record {
        bail!(
            "cannot train on {env} with --alpha {} --mode {}{}: {offline}; hint: pass --alpha 1 --mode state{}, and evaluate the checkpoint in your environment with hbl.Policy(RUN) from Python",
            s.alpha,
            s.mode,
            if s.record { " --record" } else { "" },
            if s.record { " without --record" } else { "" }
        );
    }
    tracing::info!(
        "{env}: training offline on {} (no live environment, no evaluation; evaluate the checkpoint with hbl.Policy from Python)",
        d.dir().display()
    );
    Ok(Some(d.manifest().env.clone()))
}
