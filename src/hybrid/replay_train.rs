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
//! recorded one.
//!
//! What it shares with `hbl train` is `rl::driver`'s: the run directory (`config.json`,
//! `run.json`, `metrics.csv` — whose `episodes` counts finished live episodes — and `best/`),
//! one training call every `train_freq` transitions, greedy evaluation on separate live
//! environments every `eval_every` transitions, the metrics rows. What is its own: the α
//! mixer, playback, the live threads, `--record`, and `hybrid.csv`, which records the paper's
//! wall-clock terms (time in updates, waiting for live simulation, in playback, in
//! evaluation), the step counts and the realised α.

use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use super::mix::{AlphaMixer, MixMode, Source};
use super::playback::{PlaybackEnv, PlaybackOptions};
use crate::env::{
    Env, EnvError, Observation, Step, derive_seed, episode_seed, policy_seed, slot_seed,
};
use crate::record::{LiveRecorder, RecordError};
use crate::rl::config::DdqnConfig;
use crate::rl::driver::{Driver, RunInfo, checkpoint_dir, create_run_dir, explorer};
use crate::rl::{Ddqn, Explorer, MetricsRow, NetKind, RlError};
use crate::store::{CommitRecord, Dataset, DatasetWriter, EpisodeWriter, StoreError};

/// Errors of a replay-train run.
#[derive(Debug, thiserror::Error)]
pub enum HybridError {
    #[error("{0}")]
    Plan(String),
    #[error(transparent)]
    Settings(#[from] SettingsError),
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

/// A plan's settings that cannot work, found by `ReplayTrainPlan::validate_settings` before
/// a dataset is opened or a directory created. Messages name the setting, not how a caller
/// spells it; a command line maps each to its own flag.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SettingsError {
    #[error("α {0} is not a share in [0, 1]")]
    Alpha(f64),
    #[error("α {0} < 1 needs at least one live environment")]
    NoLive(f64),
    #[error("α {0} > 0 needs a dataset to play back")]
    NoData(f64),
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

impl ReplayTrainPlan {
    /// Checks the settings a plan is made of before anything is opened: α a finite share in
    /// [0, 1], at least one live environment when α < 1 (`live_envs`: how many the caller
    /// will build), and a dataset when α > 0. `replay_train` checks them again.
    pub fn validate_settings(
        alpha: f64,
        live_envs: usize,
        has_data: bool,
    ) -> Result<(), SettingsError> {
        if !alpha.is_finite() || !(0.0..=1.0).contains(&alpha) {
            return Err(SettingsError::Alpha(alpha));
        }
        if alpha < 1.0 && live_envs == 0 {
            return Err(SettingsError::NoLive(alpha));
        }
        if alpha > 0.0 && !has_data {
            return Err(SettingsError::NoData(alpha));
        }
        Ok(())
    }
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
    /// Only successful ones (when playback draws the successful stored ones).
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
    /// Stored episodes playback drew from at the start (the plan's `episodes`, or the whole
    /// dataset); 0 without playback.
    pub playback_pool: u64,
    pub mix: Option<MixMode>,
    pub interrupted: bool,
    /// Every evaluation of the run, in order, with the playback share at that point (what
    /// `metrics.csv` and `hybrid.csv` hold; not repeated in `summary.json`).
    #[serde(skip)]
    pub evaluations: Vec<HybridEvaluation>,
}

/// One evaluation of a hybrid run: its metrics row and the realised playback share.
#[derive(Debug, Clone)]
pub struct HybridEvaluation {
    pub row: MetricsRow,
    /// Playback share of the last `ALPHA_WINDOW` (1000) transitions.
    pub alpha_window: f64,
    /// Playback share of the run so far.
    pub alpha_total: f64,
}

/// Episode ids of live episodes in the replay ring start here (playback keeps the dataset's).
const LIVE_IDS: u64 = 1 << 40;
/// Stream of playback slot seeds: slot `i` draws from `derive_seed(seed, PLAYBACK_STREAM + i)`.
const PLAYBACK_STREAM: u64 = 0x0500_0000;
/// Transitions the `alpha_window` column of `hybrid.csv` is measured over.
const ALPHA_WINDOW: usize = 1000;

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

/// A live thread's command sender, result receiver and handle.
type LiveThread = (
    mpsc::Sender<Command>,
    mpsc::Receiver<LiveResult>,
    std::thread::JoinHandle<()>,
);

fn spawn_live(
    env: Box<dyn Env>,
    slot_seed: u64,
    recording: Option<LiveRecording>,
) -> Result<LiveThread, HybridError> {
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

/// Refuses live (and evaluation) environments the run cannot train on.
fn check_live_envs(
    plan: &ReplayTrainPlan,
    live_envs: &[Box<dyn Env>],
    eval_envs: &[Box<dyn Env>],
) -> Result<(), HybridError> {
    let (info, spec) = (&plan.info, &plan.info.spec);
    ReplayTrainPlan::validate_settings(plan.alpha, live_envs.len(), plan.data.is_some())?;
    for (i, e) in live_envs.iter().chain(eval_envs.iter()).enumerate() {
        if e.spec() != spec || e.mode() != info.mode {
            return Err(HybridError::Plan(format!(
                "live environment {i} is not {} in {} mode",
                spec.name, info.mode
            )));
        }
    }
    Ok(())
}

/// An action space in words: `dx[-1, 1]×3 dy[-1, 1]×3` (each dimension's range and bins).
fn describe_actions(a: &crate::spec::ActionSpec) -> String {
    a.dims
        .iter()
        .map(|d| format!("{}[{}, {}]×{}", d.name, d.low, d.high, d.bins))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The playback environments (none when α = 0); refused, before anything is written, when
/// the dataset cannot serve the run.
fn playback_slots(plan: &ReplayTrainPlan) -> Result<Vec<PlaySlot>, HybridError> {
    if plan.alpha <= 0.0 {
        return Ok(Vec::new());
    }
    let (info, spec) = (&plan.info, &plan.info.spec);
    let data = plan.data.clone().ok_or(SettingsError::NoData(plan.alpha))?;
    let m = &data.manifest().env;
    if m.name != spec.name || m.state_dim != spec.state_dim || m.action != spec.action {
        return Err(HybridError::Plan(format!(
            "dataset {} holds {} ({} states, actions {}), the run trains {} ({} states, actions {})",
            data.dir().display(),
            m.name,
            m.state_dim,
            describe_actions(&m.action),
            spec.name,
            spec.state_dim,
            describe_actions(&spec.action)
        )));
    }
    (0..plan.playback_envs.max(1))
        .map(|i| {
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
            Ok(PlaySlot {
                env,
                slot_seed: derive_seed(info.seed, PLAYBACK_STREAM + i as u64),
                episode_index: 0,
                obs: Observation::default(),
                step: Step::default(),
            })
        })
        .collect()
}

/// `--record`: one recording per live environment, into the dataset played back (cameras
/// and reward versions as it stores them), and that dataset's reader to add episodes to;
/// refused before anything is written. Without `--record`, nothing.
fn live_recorders(
    plan: &ReplayTrainPlan,
    live_envs: &[Box<dyn Env>],
) -> Result<(Vec<Option<LiveRecording>>, Option<Dataset>), HybridError> {
    let Some(rec) = &plan.record else {
        return Ok((live_envs.iter().map(|_| None).collect(), None));
    };
    let data = plan.data.as_ref().ok_or_else(|| {
        HybridError::Plan("recording live episodes needs the dataset to record into".into())
    })?;
    if rec.writer.dir() != data.dir() {
        return Err(HybridError::Plan(format!(
            "live episodes would be recorded into {}, but playback reads {}",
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
    let recorders = live_envs
        .iter()
        .enumerate()
        .map(|(i, env)| {
            Ok(Some(LiveRecording {
                writer: rec.writer.clone(),
                recorder: LiveRecorder::new(&rec.writer, env.as_ref(), &rec.policy)?,
                ids: LiveIds {
                    slot: i as u64,
                    ..ids
                },
            }))
        })
        .collect::<Result<Vec<_>, HybridError>>()?;
    Ok((recorders, Some((**data).clone())))
}

/// Starts every live environment's first episode in its thread, then sends each its first
/// action; returns the slots and the next live episode id.
fn start_live(
    learner: &mut Ddqn,
    envs: Vec<Box<dyn Env>>,
    recorders: Vec<Option<LiveRecording>>,
    config: &DdqnConfig,
    info: &RunInfo,
) -> Result<(Vec<LiveSlot>, u64), HybridError> {
    let spec = &info.spec;
    let mut live: Vec<LiveSlot> = Vec::with_capacity(envs.len());
    let mut next_live_id = LIVE_IDS;
    for (i, (env, recording)) in envs.into_iter().zip(recorders).enumerate() {
        let slot_seed = slot_seed(info.seed, i);
        let (commands, results, thread) = spawn_live(env, slot_seed, recording)?;
        let mut slot = LiveSlot {
            commands,
            results,
            thread: Some(thread),
            slot_seed,
            episode_index: 0,
            episode_id: next_live_id,
            obs: Observation::default(),
            explorer: explorer(config, spec),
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
    for slot in &mut live {
        choose_and_send(learner, slot, spec, 0)?;
    }
    Ok((live, next_live_id))
}

/// `hybrid.csv`: one row per evaluation with the paper's wall-clock terms.
struct HybridCsv {
    path: PathBuf,
    file: std::fs::File,
}

impl HybridCsv {
    fn create(dir: &Path) -> Result<Self, HybridError> {
        let path = dir.join("hybrid.csv");
        let mut file =
            std::fs::File::create(&path).map_err(|e| io("creating hybrid.csv", &path, e))?;
        writeln!(file, "{HYBRID_CSV_HEADER}").map_err(|e| io("writing hybrid.csv", &path, e))?;
        Ok(Self { path, file })
    }

    fn append(
        &mut self,
        row: &MetricsRow,
        s: &ReplayTrainSummary,
        alpha_window: f64,
        alpha_total: f64,
    ) -> Result<(), HybridError> {
        writeln!(
            self.file,
            "{},{},{},{alpha_window},{alpha_total},{},{},{},{},{},{},{},{}",
            row.env_steps,
            s.playback_steps,
            s.live_steps,
            row.updates,
            row.wall_s,
            s.update_s,
            s.live_wait_s,
            s.playback_s,
            s.eval_s,
            row.eval_return_mean,
            row.eval_success_rate
        )
        .map_err(|e| io("writing hybrid.csv", &self.path, e))
    }
}

/// A hybrid run between two transitions.
struct HybridRun<'p> {
    plan: &'p ReplayTrainPlan,
    learner: Ddqn,
    driver: Driver,
    mixer: AlphaMixer,
    live: Vec<LiveSlot>,
    play: Vec<PlaySlot>,
    /// Sources of the last `ALPHA_WINDOW` transitions (true: playback).
    window: VecDeque<bool>,
    live_rr: usize,
    play_rr: usize,
    next_live_id: u64,
    /// The dataset as it grows with recorded episodes (`--record`).
    master: Option<Dataset>,
    csv: HybridCsv,
    summary: ReplayTrainSummary,
}

impl HybridRun<'_> {
    /// Which kind the next transition comes from.
    fn next_source(&mut self) -> Source {
        if self.live.is_empty() {
            Source::Playback
        } else if self.play.is_empty() {
            Source::Live
        } else {
            self.mixer.next()
        }
    }

    /// One transition of the next playback environment in turn.
    fn playback_step(&mut self) -> Result<(), HybridError> {
        let t = Instant::now();
        let index = self.play_rr % self.play.len();
        let p = &mut self.play[index];
        self.play_rr += 1;
        p.env.step_into(0, &mut p.step)?;
        let id = p.env.episode_id().unwrap_or(0);
        // Playback transitions are offline: the second ring's under `--mix batch`, and what
        // the conservative term (`cql_weight`) applies to either way.
        self.learner
            .add_step(self.live.len() + index, id, &p.obs, &p.step, true)?;
        if p.step.done() {
            p.episode_index += 1;
            p.env
                .reset_into(episode_seed(p.slot_seed, p.episode_index), &mut p.obs);
        } else {
            std::mem::swap(&mut p.obs, &mut p.step.observation);
        }
        self.summary.playback_steps += 1;
        self.summary.playback_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// An episode a live thread committed (`--record`) joins playback if the run says so.
    fn recorded(&mut self, record: CommitRecord) -> Result<(), HybridError> {
        self.summary.recorded_episodes += 1;
        let joins = match self.plan.record.as_ref().map(|r| r.joins) {
            Some(RecordJoin::All) => true,
            Some(RecordJoin::Successful) => record.success,
            Some(RecordJoin::Never) | None => false,
        };
        if let (true, Some(m)) = (joins, self.master.as_mut()) {
            let id = record.episode_id;
            m.add_committed(record);
            let snapshot = Arc::new(m.clone());
            for p in self.play.iter_mut() {
                p.env.add_episode(snapshot.clone(), id)?;
            }
            self.summary.recorded_joined += 1;
        }
        Ok(())
    }

    /// Consumes the next live environment's step (in round-robin order) and sends it its
    /// next action.
    fn live_step(&mut self) -> Result<(), HybridError> {
        let t = Instant::now();
        let index = self.live_rr % self.live.len();
        self.live_rr += 1;
        let r = receive(&self.live[index])?;
        self.summary.live_wait_s += t.elapsed().as_secs_f64();
        let step = r.step?;
        if let Some(record) = r.committed {
            self.recorded(record)?;
        }
        let slot = &mut self.live[index];
        self.learner
            .add_step(index, slot.episode_id, &slot.obs, &step, false)?;
        slot.episode_return += step.reward;
        if step.done() {
            self.driver
                .finish_episode(slot.episode_return, step.info.success);
            slot.episode_return = 0.0;
            slot.episode_index += 1;
            slot.episode_id = self.next_live_id;
            self.next_live_id += 1;
            slot.explorer.reset(policy_seed(episode_seed(
                slot.slot_seed,
                slot.episode_index,
            )));
            slot.obs = r.reset_observation.unwrap_or_default();
        } else {
            slot.obs = step.observation;
        }
        let spec = &self.plan.info.spec;
        choose_and_send(&mut self.learner, slot, spec, self.driver.env_steps())?;
        self.summary.live_steps += 1;
        Ok(())
    }

    /// Counts a transition of `source`.
    fn count(&mut self, source: Source) {
        self.mixer.record(source);
        if self.window.len() == ALPHA_WINDOW {
            self.window.pop_front();
        }
        self.window.push_back(source == Source::Playback);
        self.driver.advance(1);
    }

    /// The training calls due (one every `train_freq` transitions, as in online training);
    /// stopped when `stop` is set during pre-training (`Driver::training_stopped`).
    fn train(&mut self, stop: &AtomicBool) -> Result<(), HybridError> {
        let t = Instant::now();
        self.driver.train(&mut self.learner, stop)?;
        self.summary.update_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// An evaluation round: greedy episodes, a row of `metrics.csv` and one of `hybrid.csv`.
    /// With no evaluation environment (an offline run), the rows alone, their evaluation
    /// columns empty (NaN), so the training figures are still logged.
    fn evaluate(&mut self, eval_envs: &mut [Box<dyn Env>]) -> Result<(), HybridError> {
        let alpha_window =
            self.window.iter().filter(|p| **p).count() as f64 / self.window.len().max(1) as f64;
        let alpha_total = self.mixer.realised();
        if eval_envs.is_empty() {
            let row = self.driver.record_training(&self.learner)?;
            self.csv
                .append(&row, &self.summary, alpha_window, alpha_total)?;
            return Ok(());
        }
        let t = Instant::now();
        let eval = self.driver.evaluate(&mut self.learner, eval_envs)?;
        self.summary.eval_s += t.elapsed().as_secs_f64();
        let row = self.driver.record_evaluation(&self.learner, eval)?;
        self.csv
            .append(&row, &self.summary, alpha_window, alpha_total)?;
        self.summary.evaluations.push(HybridEvaluation {
            row: row.clone(),
            alpha_window,
            alpha_total,
        });
        self.summary.last = Some(row);
        Ok(())
    }

    /// Stops the live threads, finishes `--record`, saves the networks and `summary.json`.
    fn finish(mut self, started: Instant) -> Result<ReplayTrainSummary, HybridError> {
        // Dropping the command senders ends the live threads' loops (an episode being
        // recorded is discarded); waiting for them means nothing is written after the run.
        let threads: Vec<_> = self
            .live
            .iter_mut()
            .filter_map(|s| s.thread.take())
            .collect();
        drop(self.live);
        for t in threads {
            if t.join().is_err() {
                tracing::error!("a live environment thread panicked");
            }
        }
        let mut summary = self.summary;
        if let Some(rec) = &self.plan.record {
            if summary.recorded_episodes > 0 {
                rec.writer.note_provenance()?;
            }
            crate::store::write_card(rec.writer.dir())?;
        }
        let dir = self.plan.run_dir.as_path();
        summary.mix = Some(self.plan.mix);
        summary.playback_pool = match (&self.plan.episodes, &self.plan.data) {
            _ if self.plan.alpha <= 0.0 => 0,
            (Some(ids), _) => ids.len() as u64,
            (None, Some(data)) => data.episodes().len() as u64,
            (None, None) => 0,
        };
        self.learner.save(&checkpoint_dir(dir))?;
        summary.transitions = self.driver.env_steps();
        summary.alpha_realised = self.mixer.realised();
        summary.updates = self.learner.updates().iter().sum();
        summary.first_success_90 = self
            .driver
            .progress()
            .first_success_90
            .as_ref()
            .map(|r| (r.env_steps, r.wall_s));
        summary.wall_s = started.elapsed().as_secs_f64();
        let json =
            serde_json::to_vec_pretty(&summary).map_err(|e| HybridError::Plan(e.to_string()))?;
        std::fs::write(dir.join("summary.json"), json)
            .map_err(|e| io("writing summary.json", dir, e))?;
        Ok(summary)
    }
}

/// Runs Hybrid Batch Learning as `plan` says, with `live_envs` exploring and `eval_envs`
/// evaluating (both built by the caller as `plan.info` describes). With no evaluation
/// environment (a dataset of an environment hbl cannot simulate, learnt from offline at
/// α = 1) the run evaluates nothing: its metrics rows have no evaluation, and it keeps its last
/// checkpoint.
pub fn replay_train(
    plan: &ReplayTrainPlan,
    live_envs: Vec<Box<dyn Env>>,
    mut eval_envs: Vec<Box<dyn Env>>,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<ReplayTrainSummary, HybridError> {
    let started = Instant::now();
    let (config, info) = (&plan.config, &plan.info);
    config.validate()?;
    check_live_envs(plan, &live_envs, &eval_envs)?;
    let mixer = AlphaMixer::new(plan.alpha).map_err(HybridError::Plan)?;
    let mut play = playback_slots(plan)?;
    let (recorders, master) = live_recorders(plan, &live_envs)?;
    let dir = plan.run_dir.as_path();
    let kind = NetKind::from_mode(info.mode);
    let mut learner =
        Ddqn::with_image_shape(config, &info.spec, kind, info.image_shape(), info.seed)?;
    // The teacher and the encoder are read first: a run refused for them leaves no directory.
    crate::rl::policy::attach_teacher(&mut learner, info)?;
    crate::rl::policy::attach_encoder(&mut learner, info)?;
    create_run_dir(dir, config, info)?;
    let csv = HybridCsv::create(dir)?;
    if let MixMode::Batch { offline_share } = plan.mix {
        learner.enable_offline_buffer(offline_share)?;
    }
    let (live, next_live_id) = start_live(&mut learner, live_envs, recorders, config, info)?;
    for p in play.iter_mut() {
        p.env.reset_into(episode_seed(p.slot_seed, 0), &mut p.obs);
    }
    let driver = Driver::new(config, dir, plan.steps, info.seed, started);
    let mut run = HybridRun {
        plan,
        learner,
        driver,
        mixer,
        live,
        play,
        window: VecDeque::with_capacity(ALPHA_WINDOW),
        live_rr: 0,
        play_rr: 0,
        next_live_id,
        master,
        csv,
        summary: ReplayTrainSummary::default(),
    };
    while !run.driver.finished() {
        if stop.load(Ordering::Relaxed) {
            run.summary.interrupted = true;
            break;
        }
        let source = run.next_source();
        match source {
            Source::Playback => run.playback_step()?,
            Source::Live => run.live_step()?,
        }
        run.count(source);
        run.train(stop)?;
        if run.driver.training_stopped() {
            run.summary.interrupted = true;
            break;
        }
        if run.driver.evaluation_due() {
            run.evaluate(&mut eval_envs)?;
        }
        progress(run.driver.env_steps(), plan.steps);
    }
    run.finish(started)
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
