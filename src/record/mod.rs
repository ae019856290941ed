//! Filling the store from the simulators (`record`) and re-deriving rewards from stored
//! simulator state (`reshape`).
//!
//! Recording runs W environments in parallel (rayon) with a behaviour policy and commits every
//! finished episode. Episode `id` is always reset with `episode_seed(seed, id)` and its policy
//! with `policy_seed` of that, so a run's episodes — and their step tables, byte for byte — are
//! the same whatever the worker count, and shard K/N of a run holds exactly the ids `≡ K mod N`
//! of the unsharded run. Camera frames are rendered and stored whatever the policy observes.
//! This module glues `sim`, `env` and `store`; it prints nothing (progress goes through a
//! callback) and knows nothing of the command line.

pub mod live;
pub mod reshape;

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use rayon::prelude::*;

use crate::env::{Env, EnvError, Observation, Policy, Step, episode_seed, policy_seed};
use crate::sim::{self, EnvOptions};
use crate::spec::{CameraKind, CameraSpec};
use crate::store::video::{CodecProfile, ProfileError, VideoCodec};
use crate::store::{
    self, CameraConfig, DatasetConfig, DatasetWriter, RewardVersion, Shard, StoreError,
};

pub use live::LiveRecorder;

/// Which camera streams to store.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CameraChoice {
    pub mono: bool,
    pub stereo: bool,
    pub depth: bool,
}

impl CameraChoice {
    /// The first RGB camera alone.
    pub const MONO: CameraChoice = CameraChoice {
        mono: true,
        stereo: false,
        depth: false,
    };

    /// Parses `mono,stereo,depth` (any subset) or `none`.
    pub fn parse(text: &str) -> Result<Self, RecordError> {
        let mut c = CameraChoice::default();
        if text.trim() == "none" {
            return Ok(c);
        }
        for part in text.split(',').map(str::trim) {
            match part {
                "mono" => c.mono = true,
                "stereo" => c.stereo = true,
                "depth" => c.depth = true,
                other => {
                    return Err(RecordError::BadCameraChoice {
                        word: other.to_string(),
                    });
                }
            }
        }
        Ok(c)
    }
}

/// Everything `record` needs, validated by `RecordPlan::check`.
#[derive(Debug, Clone)]
pub struct RecordPlan {
    pub env: String,
    /// Camera side in px (square), also the image observation size.
    pub size_px: u32,
    /// Surgery: translation per unit action in mm (needle ignores it).
    pub step_size_mm: f64,
    /// Injected wall-clock latency per live step and per reset in ms, to emulate a slow
    /// simulator (the paper's took 600 ms and 1,500 ms).
    pub sim_latency_ms: u64,
    pub reset_latency_ms: u64,
    pub policy: String,
    pub episodes: u64,
    pub workers: usize,
    pub seed: u64,
    pub cameras: CameraChoice,
    pub codec: VideoCodec,
    pub shard: Shard,
    pub append: bool,
    pub out: PathBuf,
}

/// What a recording run did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecordSummary {
    pub episodes: u64,
    pub steps: u64,
    pub successes: u64,
    pub mean_return: f64,
    pub bytes_written: u64,
    pub elapsed_s: f64,
    /// Stopped by a signal before every episode was recorded.
    pub interrupted: bool,
    /// Ids recorded by this run, in order.
    pub episode_ids: Vec<u64>,
}

/// What can go wrong recording or reshaping. Messages name the setting of the plan (the
/// episode count, the camera choice, the policy), never how a caller spells it, and put paths
/// last; a command line maps the variants to hints with its own flags.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{0}")]
    Plan(String),
    /// Recording live episodes into a dataset of another environment.
    #[error("the live environment ({live}) is not the one the dataset holds ({stored}): {}", dataset.display())]
    LiveEnvMismatch {
        live: String,
        stored: String,
        dataset: PathBuf,
    },
    /// The live environment renders a stored camera at another size.
    #[error("the dataset stores camera {camera} at {}×{} px, the live environment renders it at {}×{}: {}", stored_px.0, stored_px.1, live_px.0, live_px.1, dataset.display())]
    LiveCameraSize {
        camera: String,
        stored_px: (u32, u32),
        live_px: (u32, u32),
        dataset: PathBuf,
    },
    /// The live environment does not render a stored camera.
    #[error("the dataset stores camera {camera}, which the live environment does not render: {}", dataset.display())]
    LiveCameraMissing { camera: String, dataset: PathBuf },
    /// A stored reward version resolves to other parameters in this hbl.
    #[error("reward version {version} of the dataset ({stored}) cannot be recomputed by this hbl (it resolves to {resolved}): {}", dataset.display())]
    RewardNotRecomputable {
        version: String,
        stored: String,
        resolved: String,
        dataset: PathBuf,
    },
    #[error("a recording needs at least one episode")]
    NoEpisodes,
    /// The run's episode ids (`base` and on) would pass the largest id the store names.
    #[error("{episodes} episodes from id {base} run past the largest episode id, {max_id}")]
    TooManyEpisodes {
        episodes: u64,
        base: u64,
        max_id: u64,
    },
    #[error("a recording needs at least one worker")]
    NoWorkers,
    #[error("camera choice {word:?} is not one of mono, stereo, depth (or none)")]
    BadCameraChoice { word: String },
    #[error("{text:?} is not a shard K/N with 0 <= K < N (e.g. 0/4)")]
    BadShard { text: String },
    /// The camera choice asks for a camera the environment does not render.
    #[error("{env} has no {camera} camera to record (it renders: {available})")]
    CameraMissing {
        env: String,
        camera: &'static str,
        available: String,
    },
    #[error(transparent)]
    Codec(#[from] ProfileError),
    /// The behaviour policy cannot be made (a checkpoint that does not load, bad noise).
    #[error("policy {policy}: {source}")]
    Policy {
        policy: String,
        #[source]
        source: crate::rl::RlError,
    },
    /// A checkpoint policy's network reads observations the environment cannot produce.
    #[error(
        "policy {policy}: the network reads {mode} mode{stack}, which {env} cannot serve: {source}"
    )]
    PolicyInput {
        policy: String,
        mode: crate::env::ObsMode,
        /// Empty or ` with camera stack S`.
        stack: String,
        env: String,
        #[source]
        source: EnvError,
    },
    /// A checkpoint policy reads frames of another size than the dataset would store: one
    /// camera size serves both.
    #[error(
        "policy {policy}: the network reads {policy_px} px frames, the dataset would store its cameras at {size_px} px, and the environment renders one size for both"
    )]
    PolicySize {
        policy: String,
        policy_px: u32,
        size_px: u32,
    },
    /// Appending to a dataset recorded with another environment, cameras, shard or reward.
    #[error("cannot append: the {what} differs from that of the dataset at {path}")]
    AppendMismatch { what: String, path: PathBuf },
    /// The output directory holds files but no dataset.
    #[error("the output directory holds something that is not a dataset: {path}")]
    NotADataset { path: PathBuf },
    /// `create_dataset` over an existing dataset.
    #[error("a learner records into a new dataset, and a dataset already exists at {path}")]
    LearnerNeedsNewDataset { path: PathBuf },
    /// `reshape`: a reward version name that is not valid.
    #[error("{source}")]
    RewardName {
        #[source]
        source: StoreError,
    },
    /// `reshape`: the name holds a version made with other parameters, and `force` is off.
    #[error(
        "reward version {name:?} already exists with other parameters ({existing}, here {here})"
    )]
    RewardParamsDiffer {
        name: String,
        existing: String,
        here: String,
    },
    /// `reshape`: the name is the live reward's, whose rewards were recorded with the steps.
    #[error("{name:?} is the live reward recorded with the episodes and cannot be replaced")]
    LiveRewardFixed { name: String },
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Progress reported after each committed episode: (episodes done, steps done).
pub type ProgressFn<'a> = &'a (dyn Fn(u64, u64) + Sync);

fn env_options(plan: &RecordPlan) -> EnvOptions {
    EnvOptions {
        image_size_px: plan.size_px,
        step_size_mm: plan.step_size_mm,
        sim_latency_ms: plan.sim_latency_ms,
        reset_latency_ms: plan.reset_latency_ms,
        ..EnvOptions::default()
    }
}

/// The camera streams of the plan, checked against what the environment renders.
fn camera_configs(plan: &RecordPlan, env: &dyn Env) -> Result<Vec<CameraConfig>, RecordError> {
    let available = env.cameras();
    let find = |kind: CameraKind, names: &[&str]| -> Vec<CameraSpec> {
        available
            .iter()
            .filter(|c| c.kind == kind && names.contains(&c.name.as_str()))
            .cloned()
            .collect()
    };
    let mut out = Vec::new();
    let missing = |camera: &'static str| RecordError::CameraMissing {
        env: plan.env.clone(),
        camera,
        available: available
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
    };
    if plan.cameras.mono {
        let mono: Vec<CameraSpec> = available
            .iter()
            .filter(|c| c.kind == CameraKind::Rgb)
            .take(1)
            .cloned()
            .collect();
        if mono.is_empty() {
            return Err(missing("mono"));
        }
        out.extend(mono);
    }
    if plan.cameras.stereo {
        let stereo = find(CameraKind::Rgb, &["left", "right"]);
        if stereo.len() != 2 {
            return Err(missing("stereo"));
        }
        out.extend(
            stereo
                .into_iter()
                .filter(|c| !out.iter().any(|o: &CameraSpec| o.name == c.name))
                .collect::<Vec<_>>(),
        );
    }
    if plan.cameras.depth {
        let depth: Vec<CameraSpec> = available
            .iter()
            .filter(|c| c.kind == CameraKind::Depth)
            .take(1)
            .cloned()
            .collect();
        if depth.is_empty() {
            return Err(missing("depth"));
        }
        out.extend(depth);
    }
    out.into_iter()
        .map(|spec| {
            let profile = CodecProfile::for_camera(spec.kind, plan.codec);
            profile.probe()?;
            Ok(CameraConfig { spec, profile })
        })
        .collect()
}

/// Opens (with `plan.append`) or creates the output dataset, refusing anything that would
/// change or mix what is already there.
fn open_output(plan: &RecordPlan, config: DatasetConfig) -> Result<DatasetWriter, RecordError> {
    let out = &plan.out;
    let has_manifest = out.join(store::manifest::MANIFEST_FILE).exists();
    if has_manifest {
        if !plan.append {
            return Err(StoreError::AlreadyExists { path: out.clone() }.into());
        }
        let writer = DatasetWriter::open(out)?;
        let m = writer.manifest();
        let mismatch = |what: &str| RecordError::AppendMismatch {
            what: what.to_string(),
            path: out.clone(),
        };
        if m.env != config.env {
            return Err(mismatch(&format!(
                "environment spec ({} v{} here, {} v{} there)",
                config.env.name, config.env.version, m.env.name, m.env.version
            )));
        }
        let same_cameras = m.cameras.len() == config.cameras.len()
            && m.cameras
                .iter()
                .zip(&config.cameras)
                .all(|(a, b)| a.spec.same_frames(&b.spec) && a.profile == b.profile);
        if !same_cameras {
            return Err(mismatch("camera set or codec"));
        }
        if m.shard != config.shard {
            return Err(mismatch(&format!(
                "shard ({}/{} there)",
                m.shard.index, m.shard.count
            )));
        }
        if m.live_reward != config.live_reward.name {
            return Err(mismatch("live reward version"));
        }
        return Ok(writer);
    }
    if out.exists()
        && std::fs::read_dir(out)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
    {
        return Err(RecordError::NotADataset { path: out.clone() });
    }
    Ok(DatasetWriter::create(out, config)?)
}

/// The dataset `plan` records into: the environment's spec, the chosen cameras and codec, its
/// frame rate and live reward version.
fn dataset_config(plan: &RecordPlan, env: &dyn Env) -> Result<DatasetConfig, RecordError> {
    let spec = env.spec();
    let reward = env.reward_version().to_string();
    let fps_num = u32::try_from(1_000_000_000 / spec.control_period_ns.max(1))
        .unwrap_or(1)
        .max(1);
    Ok(DatasetConfig {
        env: spec.clone(),
        cameras: camera_configs(plan, env)?,
        fps: (fps_num, 1),
        shard: plan.shard,
        live_reward: {
            // Recorded exactly as `reshape` resolves it, so reshaping the live version again is
            // recognised as the same function with the same parameters.
            let resolved = sim::resolve_reward(&plan.env, &reward, None)?;
            RewardVersion::new(&reward, &resolved.function, resolved.params)
        },
    })
}

/// Creates the empty dataset `record` would record into (environment, cameras, codec, live
/// reward; `policy`, `episodes` and `workers` are not used), for a learner that commits its own
/// episodes to it (`hbl train --record`). Refuses an existing dataset and a directory that is
/// not empty.
pub fn create_dataset(plan: &RecordPlan) -> Result<(), RecordError> {
    if plan.out.join(store::manifest::MANIFEST_FILE).exists() {
        return Err(RecordError::LearnerNeedsNewDataset {
            path: plan.out.clone(),
        });
    }
    let env = sim::make_env_with(&plan.env, &env_options(plan))?;
    let config = dataset_config(plan, env.as_ref())?;
    let plan = RecordPlan {
        append: false,
        ..plan.clone()
    };
    open_output(&plan, config)?;
    Ok(())
}

impl RecordPlan {
    /// The plan of a dataset a learner records into (`create_dataset`): `env`'s `cameras`
    /// at `size_px` in `codec`, at `out`.
    pub fn for_learner(
        env: &str,
        (cameras, size_px): (CameraChoice, u32),
        codec: VideoCodec,
        out: &Path,
    ) -> Self {
        Self {
            env: env.to_string(),
            size_px,
            step_size_mm: 1.0,
            sim_latency_ms: 0,
            reset_latency_ms: 0,
            policy: "learner".into(),
            episodes: 0,
            workers: 1,
            seed: 0,
            cameras,
            codec,
            shard: Shard::default(),
            append: false,
            out: out.to_path_buf(),
        }
    }
}

/// The ids a run records: `base + j` for `j in 0..episodes`, those of its shard only, kept as
/// arithmetic (`first + i·step` for `i < count`) so that a huge episode count costs nothing
/// until episodes are recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct RunIds {
    first: u64,
    step: u64,
    count: u64,
}

impl RunIds {
    /// Refuses a run whose ids would pass the store's largest episode id.
    fn new(base: u64, episodes: u64, shard: Shard) -> Result<Self, RecordError> {
        let end = base
            .checked_add(episodes)
            .filter(|&end| end <= store::manifest::MAX_EPISODE_ID + 1)
            .ok_or(RecordError::TooManyEpisodes {
                episodes,
                base,
                max_id: store::manifest::MAX_EPISODE_ID,
            })?;
        let step = u64::from(shard.count);
        let k = u64::from(shard.index);
        // The first id ≥ base that is ≡ k mod step (no overflow: base < 10^12).
        let first = base + (k + step - base % step) % step;
        let count = if first >= end {
            0
        } else {
            (end - first).div_ceil(step)
        };
        Ok(RunIds { first, step, count })
    }

    fn id(&self, i: u64) -> u64 {
        self.first + i * self.step
    }

    /// The count as an index range's end (ids are below 10^12, so it fits a 64-bit usize;
    /// elsewhere the run is cut at `usize::MAX` episodes).
    fn len(&self) -> usize {
        usize::try_from(self.count).unwrap_or(usize::MAX)
    }
}

/// Records `plan.episodes` episodes. Stops early, cleanly, when `stop` becomes true: committed
/// episodes stay, in-flight ones are discarded, and the summary says `interrupted`.
pub fn record(
    plan: &RecordPlan,
    stop: &AtomicBool,
    progress: ProgressFn<'_>,
) -> Result<RecordSummary, RecordError> {
    if plan.episodes == 0 {
        return Err(RecordError::NoEpisodes);
    }
    if plan.workers == 0 {
        return Err(RecordError::NoWorkers);
    }
    // Everything that can be refused is checked before the output is touched (an append's
    // ids, which start past the dataset's, once its writer says where: opening it changes
    // nothing).
    if !plan.append {
        RunIds::new(0, plan.episodes, plan.shard)?;
    }
    let mut options = env_options(plan);
    let probe_env = sim::make_env_with(&plan.env, &options)?;
    let spec = probe_env.spec().clone();
    let probe_policy = make_policy(&plan.policy, &plan.env, &spec)?;
    let policy_px = probe_policy.1.as_ref().and_then(|fed| fed.image_size_px);
    if let Some(fed) = probe_policy.1 {
        // A trained network acts on what it was trained on: its mode, image size and camera
        // stack; an environment that cannot show it those is refused here.
        options.mode = fed.mode;
        if let Some(size) = fed.image_size_px {
            options.image_size_px = size;
        }
        if let Some(input) = fed.image_input {
            options.image_input = input;
        }
        sim::make_env_with(&plan.env, &options).map_err(|source| RecordError::PolicyInput {
            policy: plan.policy.clone(),
            mode: fed.mode,
            stack: fed
                .image_input
                .map(|i| format!(" with camera stack {i}"))
                .unwrap_or_default(),
            env: plan.env.clone(),
            source,
        })?;
    }
    let probe_policy = probe_policy.0;
    let config = dataset_config(plan, probe_env.as_ref())?;
    if let Some(policy_px) = policy_px
        && policy_px != plan.size_px
        && !config.cameras.is_empty()
    {
        return Err(RecordError::PolicySize {
            policy: plan.policy.clone(),
            policy_px,
            size_px: plan.size_px,
        });
    }
    drop(probe_policy);
    let writer = open_output(plan, config)?;
    let base = if plan.append {
        writer.append_base_id()
    } else {
        0
    };
    let ids = RunIds::new(base, plan.episodes, plan.shard)?;
    if ids.count == 0 {
        return Err(RecordError::Plan(format!(
            "shard {}/{} gets none of the {} episodes; hint: record more episodes than shards",
            plan.shard.index, plan.shard.count, plan.episodes
        )));
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(plan.workers)
        .thread_name(|i| format!("hbl-record-{i}"))
        .build()
        .map_err(|e| RecordError::Plan(format!("cannot start {} workers: {e}", plan.workers)))?;
    let started = Instant::now();
    let done_episodes = AtomicU64::new(0);
    let done_steps = AtomicU64::new(0);
    let first_error: Mutex<Option<RecordError>> = Mutex::new(None);
    let results: Mutex<Vec<(u64, u64, bool, f64, u64)>> = Mutex::new(Vec::new());
    let halt = AtomicBool::new(false);
    pool.install(|| {
        (0..ids.len())
            .into_par_iter()
            .with_max_len(1)
            .for_each_init(
                || Worker::new(plan, &options, &writer),
                |worker, i| {
                    let id = ids.id(i as u64);
                    if stop.load(Ordering::Relaxed) || halt.load(Ordering::Relaxed) {
                        return;
                    }
                    let worker = match worker {
                        Ok(w) => w,
                        Err(e) => {
                            set_error(&first_error, &halt, RecordError::Plan(e.to_string()));
                            return;
                        }
                    };
                    match worker.episode(&writer, plan.seed, id, stop, &halt) {
                        Ok(Some(outcome)) => {
                            lock(&results).push((
                                id,
                                outcome.steps,
                                outcome.success,
                                outcome.ret,
                                outcome.bytes,
                            ));
                            let e = done_episodes.fetch_add(1, Ordering::Relaxed) + 1;
                            let s = done_steps.fetch_add(outcome.steps, Ordering::Relaxed)
                                + outcome.steps;
                            progress(e, s);
                        }
                        Ok(None) => {}
                        Err(e) => set_error(&first_error, &halt, e),
                    }
                },
            );
    });
    if let Some(e) = lock(&first_error).take() {
        return Err(e);
    }
    // The dataset card follows the data (also after an interrupted run: it lists what is there).
    store::write_card(&plan.out)?;
    let mut results = std::mem::take(&mut *lock(&results));
    results.sort_by_key(|r| r.0);
    let n = results.len() as u64;
    Ok(RecordSummary {
        episodes: n,
        steps: results.iter().map(|r| r.1).sum(),
        successes: results.iter().filter(|r| r.2).count() as u64,
        mean_return: if n == 0 {
            0.0
        } else {
            results.iter().map(|r| r.3).sum::<f64>() / n as f64
        },
        bytes_written: results.iter().map(|r| r.4).sum(),
        elapsed_s: started.elapsed().as_secs_f64(),
        interrupted: n < ids.count,
        episode_ids: results.iter().map(|r| r.0).collect(),
    })
}

fn set_error(slot: &Mutex<Option<RecordError>>, halt: &AtomicBool, e: RecordError) {
    halt.store(true, Ordering::Relaxed);
    let mut g = lock(slot);
    if g.is_none() {
        *g = Some(e);
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

struct EpisodeOutcome {
    steps: u64,
    success: bool,
    ret: f64,
    bytes: u64,
}

/// One worker thread's environment, policy and recorder, reused across its episodes.
struct Worker {
    env: Box<dyn Env>,
    policy: Box<dyn Policy>,
    recorder: LiveRecorder,
    observation: Observation,
    step: Step,
}

impl Worker {
    fn new(
        plan: &RecordPlan,
        options: &EnvOptions,
        writer: &DatasetWriter,
    ) -> Result<Worker, RecordError> {
        let env = sim::make_env_with(&plan.env, options)?;
        let policy = make_policy(&plan.policy, &plan.env, env.spec())?.0;
        let recorder = LiveRecorder::new(writer, env.as_ref(), &policy.name())?;
        Ok(Worker {
            env,
            policy,
            recorder,
            observation: Observation::default(),
            step: Step::default(),
        })
    }

    fn episode(
        &mut self,
        writer: &DatasetWriter,
        run_seed: u64,
        id: u64,
        stop: &AtomicBool,
        halt: &AtomicBool,
    ) -> Result<Option<EpisodeOutcome>, RecordError> {
        let seed = episode_seed(run_seed, id);
        self.env.reset_into(seed, &mut self.observation);
        self.policy.reset(policy_seed(seed));
        let mut ep =
            self.recorder
                .begin(writer, self.env.as_mut(), id, seed, &self.observation.state)?;
        let mut ret = 0.0;
        loop {
            if stop.load(Ordering::Relaxed) || halt.load(Ordering::Relaxed) {
                // Dropping `ep` discards the episode in flight.
                return Ok(None);
            }
            let action = self.policy.act(&self.observation);
            self.env.step_into(action, &mut self.step)?;
            self.recorder.step(&mut ep, self.env.as_mut(), &self.step)?;
            ret += self.step.reward;
            if self.step.done() {
                break;
            }
            std::mem::swap(&mut self.observation, &mut self.step.observation);
        }
        let record = self.recorder.finish(writer, ep, self.step.info.success)?;
        Ok(Some(EpisodeOutcome {
            steps: u64::from(record.length),
            success: record.success,
            ret,
            bytes: record.files.iter().map(|f| f.size_bytes).sum(),
        }))
    }
}

/// What a checkpoint policy must be fed: its run's observation mode, image size and camera
/// stack (the last two in image and mixed modes).
struct PolicyInput {
    mode: crate::env::ObsMode,
    image_size_px: Option<u32>,
    image_input: Option<crate::env::ImageInput>,
}

/// A behaviour policy by name: the simulators' registry, plus `checkpoint:RUN` (a trained
/// network acting greedily), `ou:checkpoint:RUN` (with the paper's OU noise) and
/// `epsilon=E:checkpoint:RUN` (ε-greedy: a random action with probability E). For a
/// checkpoint, also what it must be fed.
fn make_policy(
    name: &str,
    env: &str,
    spec: &crate::spec::EnvSpec,
) -> Result<(Box<dyn Policy>, Option<PolicyInput>), RecordError> {
    let bad = |source| RecordError::Policy {
        policy: name.to_string(),
        source,
    };
    let (noise, run) = if let Some(run) = name.strip_prefix("ou:checkpoint:") {
        (CheckpointNoise::Ou, run)
    } else if let Some(run) = name.strip_prefix("checkpoint:") {
        (CheckpointNoise::None, run)
    } else if let Some((eps, run)) = name
        .strip_prefix("epsilon=")
        .and_then(|rest| rest.split_once(":checkpoint:"))
    {
        let epsilon = eps.parse::<f64>().map_err(|_| {
            bad(crate::rl::RlError::Config(format!(
                "epsilon `{eps}` is not a number"
            )))
        })?;
        (CheckpointNoise::Epsilon(epsilon), run)
    } else {
        return Ok((sim::make_policy(name, env, spec)?, None));
    };
    let policy = crate::rl::CheckpointPolicy::load(std::path::Path::new(run), spec).map_err(bad)?;
    let policy = match noise {
        CheckpointNoise::None => policy,
        CheckpointNoise::Ou => policy
            .with_ou(crate::env::OuConfig::default())
            .map_err(bad)?,
        CheckpointNoise::Epsilon(epsilon) => policy.with_epsilon(epsilon).map_err(bad)?,
    };
    let fed = PolicyInput {
        mode: policy.mode(),
        image_size_px: policy.image_size_px(),
        image_input: policy.image_input(),
    };
    Ok((Box::new(policy), Some(fed)))
}

/// What `make_policy` adds to a checkpoint's greedy action.
enum CheckpointNoise {
    None,
    Ou,
    Epsilon(f64),
}

/// Parses `K/N` (0-based K < N).
pub fn parse_shard(text: &str) -> Result<Shard, RecordError> {
    let bad = || RecordError::BadShard {
        text: text.to_string(),
    };
    let (k, n) = text.split_once('/').ok_or_else(bad)?;
    let index: u32 = k.trim().parse().map_err(|_| bad())?;
    let count: u32 = n.trim().parse().map_err(|_| bad())?;
    if count == 0 || index >= count {
        return Err(bad());
    }
    Ok(Shard { index, count })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_partition_ids() {
        assert_eq!(parse_shard("1/4").unwrap(), Shard { index: 1, count: 4 });
        assert!(parse_shard("3/2").is_err());
        assert!(parse_shard("0/0").is_err());
        assert!(parse_shard("x").is_err());
        for base in [0, 4, 7] {
            let mut all: Vec<u64> = (0..3)
                .flat_map(|k| {
                    let ids = RunIds::new(base, 10, Shard { index: k, count: 3 }).unwrap();
                    (0..ids.count).map(move |i| ids.id(i))
                })
                .collect();
            assert!(all.iter().all(|id| (base..base + 10).contains(id)));
            all.sort_unstable();
            assert_eq!(all, (base..base + 10).collect::<Vec<_>>());
        }
    }

    #[test]
    fn a_run_past_the_largest_episode_id_is_refused_before_anything_is_allocated() {
        let max = store::manifest::MAX_EPISODE_ID;
        for (base, episodes) in [(0, u64::MAX), (5, u64::MAX - 4), (max, 2), (1, max + 1)] {
            match RunIds::new(base, episodes, Shard::default()) {
                Err(RecordError::TooManyEpisodes {
                    episodes: e,
                    base: b,
                    max_id,
                }) => assert_eq!((e, b, max_id), (episodes, base, max)),
                other => panic!("{base}+{episodes}: {other:?}"),
            }
        }
        let last = RunIds::new(max, 1, Shard::default()).unwrap();
        assert_eq!((last.count, last.id(0)), (1, max));
        let huge = RunIds::new(0, 100_000_000_000, Shard { index: 1, count: 2 }).unwrap();
        assert_eq!(
            (huge.count, huge.id(huge.count - 1)),
            (50_000_000_000, 99_999_999_999)
        );
    }

    #[test]
    fn camera_choice_parses() {
        assert_eq!(
            CameraChoice::parse("none").unwrap(),
            CameraChoice::default()
        );
        let c = CameraChoice::parse("mono,depth").unwrap();
        assert!(c.mono && c.depth && !c.stereo);
        assert!(CameraChoice::parse("thermal").is_err());
    }
}
