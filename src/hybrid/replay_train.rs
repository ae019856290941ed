//! `replay_train`: the paper's Hybrid Batch Learning loop. Playback environments over a
//! dataset and a few live environments feed one DDQN learner; `AlphaMixer` decides, transition
//! by transition, which kind the next one comes from, so the playback share α is held to its
//! target whatever the speed ratio between the two.
//!
//! Live environments step in their own threads, concurrently with learning: right after a live
//! transition is consumed, the next action is chosen and sent, and the learner goes on with
//! playback transitions and updates while the (slow) simulator works. Live results are
//! consumed in a fixed round-robin order, so a run is a function of its seed alone, however
//! long each live step takes. Playback steps need no forward pass: their action is the
//! recorded one. Evaluation runs greedy episodes on separate live environments. Besides the
//! learner's `metrics.csv`, `hybrid.csv` records the paper's wall-clock terms (time in
//! updates, waiting for live simulation, in playback, in evaluation), the step counts and the
//! realised α.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use super::mix::{AlphaMixer, MixMode, Source};
use super::playback::{PlaybackEnv, PlaybackOptions};
use crate::env::{
    Env, EnvError, Observation, Step, derive_seed, episode_seed, policy_seed, streams,
};
use crate::record::{LiveRecorder, RecordError};
use crate::rl::config::DdqnConfig;
use crate::rl::train::{RunInfo, checkpoint_dir, evaluate, explorer};
use crate::rl::{Ddqn, Explorer, MetricsRow, NetKind, RlError};
use crate::store::{CommitRecord, Dataset, DatasetWriter, EpisodeWriter, StoreError};

/// Errors of a replay-train run.
#[derive(Debug, thiserror::Error)]
pub enum HybridError {
    #[error("{0}")]
    Plan(String),
    #[error(transparent)]
    Rl(#[from] RlError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{context}: {source} ({path})")]
    Io {
        context: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// What to train, from what, where.
#[derive(Debug, Clone)]
pub struct ReplayTrainPlan {
    pub config: DdqnConfig,
    /// How the live environments (and the networks' inputs) are made; `workers` is the number
    /// of live environments.
    pub info: RunInfo,
    pub run_dir: PathBuf,
    /// Training transitions (playback and live together).
    pub steps: u64,
    /// Share of transitions from playback, in [0, 1].
    pub alpha: f64,
    /// The dataset played back (needed when α > 0).
    pub data: Option<Arc<Dataset>>,
    pub reward_version: String,
    /// Playback environments (each plays one stored episode at a time).
    pub playback_envs: usize,
    /// Episodes to play back (`None`: all of the dataset).
    pub episodes: Option<Vec<u64>>,
    /// How playback and live transitions are mixed into minibatches.
    pub mix: MixMode,
    /// `--record`: the live environments' episodes are committed to the dataset as they
    /// finish and join playback.
    pub record: Option<RecordLive>,
}

/// Where and how `--record` stores live episodes.
#[derive(Debug, Clone)]
pub struct RecordLive {
    /// Writer of the dataset played back (`ReplayTrainPlan::data`'s directory).
    pub writer: Arc<DatasetWriter>,
    /// Which recorded episodes playback may draw (the run's playback filters).
    pub joins: RecordJoin,
    /// Policy name stored with the episodes.
    pub policy: String,
}

/// Which of the episodes recorded during a run join playback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordJoin {
    All,
    /// Only successful ones (`--only-success`).
    Successful,
    /// None (playback is restricted to listed episodes).
    Never,
}

/// Wall-clock and step accounting of a run.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReplayTrainSummary {
    pub transitions: u64,
    pub playback_steps: u64,
    pub live_steps: u64,
    pub alpha_realised: f64,
    pub updates: u64,
    pub wall_s: f64,
    pub update_s: f64,
    pub live_wait_s: f64,
    pub playback_s: f64,
    pub eval_s: f64,
    pub last: Option<MetricsRow>,
    /// First evaluation that reached 90% greedy success: (transitions, wall seconds).
    pub first_success_90: Option<(u64, f64)>,
    /// Live episodes committed to the dataset (`--record`), and how many joined playback.
    pub recorded_episodes: u64,
    pub recorded_joined: u64,
    pub mix: Option<MixMode>,
    pub interrupted: bool,
}

/// Header of `hybrid.csv`.
pub const HYBRID_CSV_HEADER: &str = "transitions,playback_steps,live_steps,alpha_window,alpha_total,updates,wall_s,update_s,live_wait_s,playback_s,eval_s,eval_return_mean,eval_success_rate";

enum Command {
    Step(u32),
    Reset(u64),
}

struct LiveResult {
    step: Result<Step, HybridError>,
    /// The first observation of the next episode, when the step ended one (or after `Reset`).
    reset_observation: Option<Observation>,
    /// The episode this step ended, as committed to the dataset (`--record`).
    committed: Option<CommitRecord>,
}

/// A live environment running in its own thread.
struct LiveSlot {
    commands: mpsc::Sender<Command>,
    results: mpsc::Receiver<LiveResult>,
    thread: Option<std::thread::JoinHandle<()>>,
    slot_seed: u64,
    episode_index: u64,
    episode_id: u64,
    obs: Observation,
    explorer: Explorer,
    episode_return: f64,
}

/// What a live thread needs to record its episodes (`--record`).
struct LiveRecording {
    writer: Arc<DatasetWriter>,
    recorder: LiveRecorder,
    ids: LiveIds,
}

/// Dataset ids of one live slot's episodes, fixed in advance so that they do not depend on
/// which thread finishes first: episode k of slot i is `base + (k·slots + i)·stride`.
#[derive(Debug, Clone, Copy)]
struct LiveIds {
    base: u64,
    stride: u64,
    slot: u64,
    slots: u64,
}

impl LiveIds {
    fn id(&self, episode_index: u64) -> u64 {
        self.base + (episode_index * self.slots + self.slot) * self.stride
    }
}

fn spawn_live(
    env: Box<dyn Env>,
    slot_seed: u64,
    recording: Option<LiveRecording>,
) -> Result<
    (
        mpsc::Sender<Command>,
        mpsc::Receiver<LiveResult>,
        std::thread::JoinHandle<()>,
    ),
    HybridError,
> {
    let (ctx, crx) = mpsc::channel::<Command>();
    let (rtx, rrx) = mpsc::channel::<LiveResult>();
    let handle = std::thread::Builder::new()
        .name("hbl-live".into())
        .spawn(move || live_loop(env, slot_seed, recording, crx, rtx))
        .map_err(|e| HybridError::Plan(format!("cannot start a live environment thread: {e}")))?;
    Ok((ctx, rrx, handle))
}

/// Starts recording the episode the environment was just reset into (no-op without
/// `--record`).
fn begin_recording<'w>(
    writer: Option<&'w DatasetWriter>,
    rec: &mut Option<(LiveRecorder, LiveIds)>,
    ep: &mut Option<EpisodeWriter<'w>>,
    env: &mut dyn Env,
    episode_index: u64,
    seed: u64,
    obs: &Observation,
) -> Result<(), HybridError> {
    if let (Some(w), Some((recorder, ids))) = (writer, rec.as_mut()) {
        *ep = Some(recorder.begin(w, env, ids.id(episode_index), seed, &obs.state)?);
    }
    Ok(())
}

/// The body of a live thread: executes commands in order and answers each.
fn live_loop(
    mut env: Box<dyn Env>,
    slot_seed: u64,
    recording: Option<LiveRecording>,
    commands: mpsc::Receiver<Command>,
    results: mpsc::Sender<LiveResult>,
) {
    let (writer, mut rec) = match recording {
        Some(r) => (Some(r.writer), Some((r.recorder, r.ids))),
        None => (None, None),
    };
    let writer = writer.as_deref();
    // The episode being recorded; dropping it (a stopped run) discards it.
    let mut ep: Option<EpisodeWriter<'_>> = None;
    let mut episode_index = 0u64;
    let mut step = Step::default();
    for cmd in commands {
        let result = match cmd {
            Command::Reset(seed) => {
                let mut obs = Observation::default();
                env.reset_into(seed, &mut obs);
                let r = begin_recording(
                    writer,
                    &mut rec,
                    &mut ep,
                    env.as_mut(),
                    episode_index,
                    seed,
                    &obs,
                );
                LiveResult {
                    step: r.map(|()| Step::default()),
                    reset_observation: Some(obs),
                    committed: None,
                }
            }
            Command::Step(a) => match env.step_into(a, &mut step) {
                Err(e) => LiveResult {
                    step: Err(e.into()),
                    reset_observation: None,
                    committed: None,
                },
                Ok(()) => {
                    let mut outcome: Result<Option<CommitRecord>, HybridError> = Ok(None);
                    if let (Some(w), Some((recorder, _)), Some(e)) =
                        (writer, rec.as_mut(), ep.as_mut())
                    {
                        outcome = recorder
                            .step(e, env.as_mut(), &step)
                            .map_err(HybridError::from)
                            .map(|()| None);
                        if step.done()
                            && outcome.is_ok()
                            && let Some(e) = ep.take()
                        {
                            outcome = recorder
                                .finish(w, e, step.info.success)
                                .map(Some)
                                .map_err(HybridError::from);
                        }
                    }
                    let mut reset_observation = None;
                    if step.done() {
                        episode_index += 1;
                        let seed = episode_seed(slot_seed, episode_index);
                        let mut obs = Observation::default();
                        env.reset_into(seed, &mut obs);
                        if outcome.is_ok() {
                            let r = begin_recording(
                                writer,
                                &mut rec,
                                &mut ep,
                                env.as_mut(),
                                episode_index,
                                seed,
                                &obs,
                            );
                            if let Err(e) = r {
                                outcome = Err(e);
                            }
                        }
                        reset_observation = Some(obs);
                    }
                    match outcome {
                        Ok(committed) => LiveResult {
                            step: Ok(step.clone()),
                            reset_observation,
                            committed,
                        },
                        Err(e) => LiveResult {
                            step: Err(e),
                            reset_observation,
                            committed: None,
                        },
                    }
                }
            },
        };
        if results.send(result).is_err() {
            break;
        }
    }
}

struct PlaySlot {
    env: PlaybackEnv,
    slot_seed: u64,
    episode_index: u64,
    obs: Observation,
    step: Step,
}

fn io(context: &'static str, path: &Path, source: std::io::Error) -> HybridError {
    HybridError::Io {
        context,
        path: path.to_path_buf(),
        source,
    }
}

/// Runs Hybrid Batch Learning as `plan` says, with `live_envs` exploring and `eval_envs`
/// evaluating (both built by the caller as `plan.info` describes).
pub fn replay_train(
    plan: &ReplayTrainPlan,
    live_envs: Vec<Box<dyn Env>>,
    mut eval_envs: Vec<Box<dyn Env>>,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<ReplayTrainSummary, HybridError> {
    let started = Instant::now();
    let config = &plan.config;
    config.validate()?;
    let mut mixer = AlphaMixer::new(plan.alpha).map_err(HybridError::Plan)?;
    let info = &plan.info;
    let spec = info.spec.clone();
    if plan.alpha < 1.0 && live_envs.is_empty() {
        return Err(HybridError::Plan(format!(
            "--alpha {} needs live environments (--live at least 1)",
            plan.alpha
        )));
    }
    for (i, e) in live_envs.iter().chain(eval_envs.iter()).enumerate() {
        if e.spec() != &spec || e.mode() != info.mode {
            return Err(HybridError::Plan(format!(
                "live environment {i} is not {} in {} mode",
                spec.name, info.mode
            )));
        }
    }
    // Playback: refused before anything is written when the dataset cannot serve the run.
    let mut play: Vec<PlaySlot> = Vec::new();
    if plan.alpha > 0.0 {
        let data = plan
            .data
            .clone()
            .ok_or_else(|| HybridError::Plan(format!("--alpha {} needs --data", plan.alpha)))?;
        let m = &data.manifest().env;
        if m.name != spec.name || m.state_dim != spec.state_dim || m.action != spec.action {
            return Err(HybridError::Plan(format!(
                "dataset {} holds {} ({} states, {} actions), the run trains {} ({} states, {} actions)",
                data.dir().display(),
                m.name,
                m.state_dim,
                m.action.n_actions(),
                spec.name,
                spec.state_dim,
                spec.action.n_actions()
            )));
        }
        for i in 0..plan.playback_envs.max(1) {
            let env = PlaybackEnv::new(
                data.clone(),
                PlaybackOptions {
                    reward_version: plan.reward_version.clone(),
                    mode: info.mode,
                    image_size_px: info.image_size_px,
                    image_input: info.image_input,
                    episodes: plan.episodes.clone(),
                },
            )?;
            play.push(PlaySlot {
                env,
                slot_seed: derive_seed(info.seed, 0x0500_0000 + i as u64),
                episode_index: 0,
                obs: Observation::default(),
                step: Step::default(),
            });
        }
    }
    // --record: the live episodes go into the dataset played back, cameras and reward
    // versions as it stores them; refused before anything is written.
    let mut recorders: Vec<Option<LiveRecording>> = Vec::new();
    let mut master: Option<Dataset> = None;
    if let Some(rec) = &plan.record {
        let data = plan.data.as_ref().ok_or_else(|| {
            HybridError::Plan("--record needs --data (the dataset to record into)".into())
        })?;
        if rec.writer.dir() != data.dir() {
            return Err(HybridError::Plan(format!(
                "--record writes into {}, but playback reads {}",
                rec.writer.dir().display(),
                data.dir().display()
            )));
        }
        let shard = rec.writer.manifest().shard;
        let ids = LiveIds {
            // A multiple of the shard count, plus this shard's residue: every id is owned.
            base: rec.writer.append_base_id() + u64::from(shard.index),
            stride: u64::from(shard.count.max(1)),
            slot: 0,
            slots: live_envs.len() as u64,
        };
        for (i, env) in live_envs.iter().enumerate() {
            recorders.push(Some(LiveRecording {
                writer: rec.writer.clone(),
                recorder: LiveRecorder::new(&rec.writer, env.as_ref(), &rec.policy)?,
                ids: LiveIds {
                    slot: i as u64,
                    ..ids
                },
            }));
        }
        master = Some((**data).clone());
    }
    let dir = plan.run_dir.as_path();
    if dir.exists()
        && std::fs::read_dir(dir)
            .map_err(|e| io("listing the run directory", dir, e))?
            .next()
            .is_some()
    {
        return Err(HybridError::Plan(format!(
            "{} exists and is not empty; hint: choose a new --out",
            dir.display()
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| io("creating the run directory", dir, e))?;
    std::fs::write(dir.join("config.json"), config.to_json())
        .map_err(|e| io("writing config.json", dir, e))?;
    let run_json = serde_json::to_vec_pretty(info).map_err(|e| HybridError::Plan(e.to_string()))?;
    std::fs::write(dir.join("run.json"), run_json).map_err(|e| io("writing run.json", dir, e))?;
    let metrics_path = dir.join(crate::rl::metrics::FILE_NAME);
    crate::rl::metrics::create(&metrics_path)?;
    let hybrid_path = dir.join("hybrid.csv");
    let mut hybrid_csv = std::fs::File::create(&hybrid_path)
        .map_err(|e| io("creating hybrid.csv", &hybrid_path, e))?;
    writeln!(hybrid_csv, "{HYBRID_CSV_HEADER}")
        .map_err(|e| io("writing hybrid.csv", &hybrid_path, e))?;

    let kind = NetKind::from_mode(info.mode);
    let mut learner = Ddqn::with_image_shape(config, &spec, kind, info.image_shape(), info.seed)?;
    if let MixMode::Batch { offline_share } = plan.mix {
        learner.enable_offline_buffer(offline_share)?;
    }

    // Live slots: start every env's first episode, then send each its first action.
    const LIVE_IDS: u64 = 1 << 40;
    let mut live: Vec<LiveSlot> = Vec::with_capacity(live_envs.len());
    let mut next_live_id = LIVE_IDS;
    recorders.resize_with(live_envs.len(), || None);
    for (i, (env, recording)) in live_envs.into_iter().zip(recorders).enumerate() {
        let slot_seed = derive_seed(info.seed, streams::VEC_SLOT.wrapping_add(i as u64));
        let (commands, results, thread) = spawn_live(env, slot_seed, recording)?;
        let mut slot = LiveSlot {
            commands,
            results,
            thread: Some(thread),
            slot_seed,
            episode_index: 0,
            episode_id: next_live_id,
            obs: Observation::default(),
            explorer: explorer(config, &spec),
            episode_return: 0.0,
        };
        next_live_id += 1;
        let seed = episode_seed(slot_seed, 0);
        slot.explorer.reset(policy_seed(seed));
        send(&slot, Command::Reset(seed))?;
        let r = receive(&slot)?;
        r.step?;
        slot.obs = r.reset_observation.unwrap_or_default();
        live.push(slot);
    }
    let mut transitions = 0u64;
    for slot in &mut live {
        choose_and_send(&mut learner, slot, &spec, transitions)?;
    }
    for p in play.iter_mut() {
        p.env.reset_into(episode_seed(p.slot_seed, 0), &mut p.obs);
    }

    let mut summary = ReplayTrainSummary::default();
    let mut window: std::collections::VecDeque<bool> =
        std::collections::VecDeque::with_capacity(1000);
    let (mut live_rr, mut play_rr) = (0usize, 0usize);
    let mut next_eval = config.eval_every.max(1);
    let mut eval_round = 0u64;
    let mut train_calls = 0u64;
    let mut recent: Vec<(f64, bool)> = Vec::new();
    // Updates, loss sum, Q mean sum, auxiliary loss sum and Q max since the last row.
    let mut accum = (0u64, 0.0f64, 0.0f64, 0.0f64, f64::NEG_INFINITY);
    let mut last_row_t = Instant::now();
    let (mut last_row_steps, mut last_row_updates) = (0u64, 0u64);
    while transitions < plan.steps {
        if stop.load(Ordering::Relaxed) {
            summary.interrupted = true;
            break;
        }
        let source = if live.is_empty() {
            Source::Playback
        } else if play.is_empty() {
            Source::Live
        } else {
            mixer.next()
        };
        match source {
            Source::Playback => {
                let t = Instant::now();
                let n_play = play.len();
                let index = play_rr % n_play;
                let p = &mut play[index];
                play_rr += 1;
                p.env.step_into(0, &mut p.step)?;
                let id = p.env.episode_id().unwrap_or(0);
                let add = match plan.mix {
                    MixMode::Transitions => Ddqn::add_transition,
                    MixMode::Batch { .. } => Ddqn::add_offline_transition,
                };
                add(
                    &mut learner,
                    live.len() + index,
                    id,
                    &p.obs,
                    p.step.action_index,
                    p.step.reward,
                    &p.step.observation,
                    p.step.terminated,
                    p.step.truncated,
                )?;
                if p.step.done() {
                    p.episode_index += 1;
                    p.env
                        .reset_into(episode_seed(p.slot_seed, p.episode_index), &mut p.obs);
                } else {
                    std::mem::swap(&mut p.obs, &mut p.step.observation);
                }
                summary.playback_steps += 1;
                summary.playback_s += t.elapsed().as_secs_f64();
            }
            Source::Live => {
                let t = Instant::now();
                let n = live.len();
                let slot = &mut live[live_rr % n];
                live_rr += 1;
                let r = receive(slot)?;
                summary.live_wait_s += t.elapsed().as_secs_f64();
                let step = r.step?;
                if let Some(record) = r.committed {
                    summary.recorded_episodes += 1;
                    let joins = match plan.record.as_ref().map(|r| r.joins) {
                        Some(RecordJoin::All) => true,
                        Some(RecordJoin::Successful) => record.success,
                        Some(RecordJoin::Never) | None => false,
                    };
                    if let (true, Some(m)) = (joins, master.as_mut()) {
                        let id = record.episode_id;
                        m.add_committed(record);
                        let snapshot = Arc::new(m.clone());
                        for p in play.iter_mut() {
                            p.env.add_episode(snapshot.clone(), id)?;
                        }
                        summary.recorded_joined += 1;
                    }
                }
                learner.add_transition(
                    (live_rr - 1) % n,
                    slot.episode_id,
                    &slot.obs,
                    step.action_index,
                    step.reward,
                    &step.observation,
                    step.terminated,
                    step.truncated,
                )?;
                slot.episode_return += step.reward;
                if step.done() {
                    recent.push((slot.episode_return, step.info.success));
                    if recent.len() > config.train_stats_window.max(1) {
                        recent.remove(0);
                    }
                    slot.episode_return = 0.0;
                    slot.episode_index += 1;
                    slot.episode_id = next_live_id;
                    next_live_id += 1;
                    slot.explorer.reset(policy_seed(episode_seed(
                        slot.slot_seed,
                        slot.episode_index,
                    )));
                    slot.obs = r.reset_observation.unwrap_or_default();
                } else {
                    slot.obs = step.observation;
                }
                choose_and_send(&mut learner, slot, &spec, transitions)?;
                summary.live_steps += 1;
            }
        }
        mixer.record(source);
        if window.len() == 1000 {
            window.pop_front();
        }
        window.push_back(source == Source::Playback);
        transitions += 1;
        // Updates: one train call every train_freq transitions, as in online training.
        let due = transitions / config.train_freq.max(1);
        if transitions < config.learning_starts {
            train_calls = due;
        }
        while train_calls < due {
            let t = Instant::now();
            let s = learner.update()?;
            summary.update_s += t.elapsed().as_secs_f64();
            if s.updates > 0 {
                accum.0 += 1;
                accum.1 += s.loss;
                accum.2 += s.q_mean;
                accum.3 += s.aux_loss;
                accum.4 = accum.4.max(s.q_max);
            }
            train_calls += 1;
        }
        if transitions >= next_eval || transitions >= plan.steps {
            let t = Instant::now();
            let (ret, success) = evaluate(
                &mut learner,
                &mut eval_envs,
                config.eval_episodes,
                info.seed,
                eval_round * config.eval_episodes as u64,
            )?;
            summary.eval_s += t.elapsed().as_secs_f64();
            eval_round += 1;
            while next_eval <= transitions {
                next_eval += config.eval_every.max(1);
            }
            let wall = started.elapsed().as_secs_f64();
            let updates: u64 = learner.updates().iter().sum();
            let dt = last_row_t.elapsed().as_secs_f64().max(1e-9);
            let n = accum.0.max(1) as f64;
            let row = MetricsRow {
                env_steps: transitions,
                episodes: eval_round,
                updates,
                wall_s: wall,
                eval_episodes: config.eval_episodes as u64,
                eval_return_mean: ret,
                eval_success_rate: success,
                train_return_mean: if recent.is_empty() {
                    f64::NAN
                } else {
                    recent.iter().map(|r| r.0).sum::<f64>() / recent.len() as f64
                },
                train_success_rate: if recent.is_empty() {
                    f64::NAN
                } else {
                    recent.iter().filter(|r| r.1).count() as f64 / recent.len() as f64
                },
                loss: if accum.0 == 0 { f64::NAN } else { accum.1 / n },
                aux_loss: if accum.0 == 0 || !learner.kind().has_image() {
                    f64::NAN
                } else {
                    accum.3 / n
                },
                q_mean: if accum.0 == 0 { f64::NAN } else { accum.2 / n },
                q_max: if accum.0 == 0 { f64::NAN } else { accum.4 },
                env_steps_per_s: (transitions - last_row_steps) as f64 / dt,
                updates_per_s: (updates - last_row_updates) as f64 / dt,
                replay_observations: learner.replay().observations() as u64,
            };
            crate::rl::metrics::append(&metrics_path, &row)?;
            let alpha_window =
                window.iter().filter(|p| **p).count() as f64 / window.len().max(1) as f64;
            writeln!(
                hybrid_csv,
                "{transitions},{},{},{alpha_window},{},{updates},{wall},{},{},{},{},{ret},{success}",
                summary.playback_steps,
                summary.live_steps,
                mixer.realised(),
                summary.update_s,
                summary.live_wait_s,
                summary.playback_s,
                summary.eval_s
            )
            .map_err(|e| io("writing hybrid.csv", &hybrid_path, e))?;
            if summary.first_success_90.is_none() && success >= 0.9 {
                summary.first_success_90 = Some((transitions, wall));
            }
            summary.last = Some(row);
            accum = (0, 0.0, 0.0, 0.0, f64::NEG_INFINITY);
            last_row_t = Instant::now();
            last_row_steps = transitions;
            last_row_updates = updates;
        }
        progress(transitions, plan.steps);
    }
    // Stop the live threads (dropping the command senders ends their loops; an episode being
    // recorded is discarded) and wait for them, so nothing is written after the run.
    let threads: Vec<_> = live.iter_mut().filter_map(|s| s.thread.take()).collect();
    drop(live);
    for t in threads {
        if t.join().is_err() {
            tracing::error!("a live environment thread panicked");
        }
    }
    if let Some(rec) = &plan.record {
        if summary.recorded_episodes > 0 {
            rec.writer.note_provenance()?;
        }
        crate::store::write_card(rec.writer.dir())?;
    }
    summary.mix = Some(plan.mix);
    learner.save(&checkpoint_dir(dir))?;
    summary.transitions = transitions;
    summary.alpha_realised = mixer.realised();
    summary.updates = learner.updates().iter().sum();
    summary.wall_s = started.elapsed().as_secs_f64();
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| HybridError::Plan(e.to_string()))?;
    std::fs::write(dir.join("summary.json"), json)
        .map_err(|e| io("writing summary.json", dir, e))?;
    Ok(summary)
}

fn send(slot: &LiveSlot, cmd: Command) -> Result<(), HybridError> {
    slot.commands
        .send(cmd)
        .map_err(|_| HybridError::Plan("a live environment thread stopped".into()))
}

fn receive(slot: &LiveSlot) -> Result<LiveResult, HybridError> {
    slot.results
        .recv()
        .map_err(|_| HybridError::Plan("a live environment thread stopped".into()))
}

/// Chooses the slot's next action (greedy + exploration) and sends it to its thread.
fn choose_and_send(
    learner: &mut Ddqn,
    slot: &mut LiveSlot,
    spec: &crate::spec::EnvSpec,
    step: u64,
) -> Result<(), HybridError> {
    let greedy = learner.act(&[&slot.obs])?.first().copied().unwrap_or(0);
    let a = slot.explorer.explore(&spec.action, greedy, step);
    send(slot, Command::Step(a))
}
