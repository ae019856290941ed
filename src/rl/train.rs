//! The training driver behind `hbl train`: W environments stepped in lockstep (in parallel
//! with rayon), one batched greedy forward per step, exploration per environment, every
//! transition into the learner, updates every `train_freq` environment steps, greedy
//! evaluation on separate live environments every `eval_every` steps, a metrics row and a
//! checkpoint per evaluation.
//!
//! The driver is a thin loop over `Ddqn` (`act`, `add_transition`, `update`); environments come
//! in as `Box<dyn Env>` (a playback environment can stand for a live one) and the action stored
//! is the one the environment reports it executed.
//!
//! Run directory: `config.json` (the `DdqnConfig`), `run.json` (`RunInfo`: environment name,
//! mode, image size, camera stack, seed, workers, spec), `metrics.csv`, `checkpoint/` (networks, targets,
//! optimisers, replay, counters, per-slot state), `best/` (network 0 at the best evaluation so
//! far: highest success rate, then return). Seeds: slot `i` starts episode `k` with
//! `episode_seed(derive_seed(seed, VEC_SLOT + i), k)` (the `VecEnv` rule) and resets its
//! exploration with `policy_seed` of that; episode ids count episode starts in slot order, and
//! `assign_net(id)` picks the network.
//!
//! Resume: a checkpoint stores, per slot, the current episode's seed and the actions taken so
//! far; environments are functions of (seed, actions), so resuming resets each slot with its
//! seed and replays its actions, checks the state vector it reaches against the saved one, and
//! continues. A resumed run produces the metrics and weights of an uninterrupted one (tested).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::RlError;
use super::config::{DdqnConfig, ExplorationKind};
use super::ddqn::{Ddqn, UpdateStats};
use super::explore::{Explorer, ExplorerState, OuNoise};
use super::metrics::{self, MetricsRow};
use super::nets::{ImageShape, NetKind};
use crate::env::{
    Env, EnvError, ImageInput, ObsMode, Observation, Step, derive_seed, episode_seed, policy_seed,
    streams,
};
use crate::spec::EnvSpec;

/// Version of the run-directory layout.
pub const RUN_FORMAT_VERSION: u32 = 1;
/// Stream of evaluation episode seeds: `derive_seed(derive_seed(seed, EVAL_STREAM), k)`.
pub const EVAL_STREAM: u64 = 0x0400_0000;

/// How a run's environments are built; saved as `run.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub format_version: u32,
    /// Registry name, e.g. `needle:two-gates`.
    pub env: String,
    pub mode: ObsMode,
    /// Side of the square camera the networks read (image and mixed modes).
    pub image_size_px: u32,
    /// Cameras stacked into the image the networks read (image and mixed modes; runs from
    /// before the choice existed read mono).
    #[serde(default)]
    pub image_input: ImageInput,
    pub seed: u64,
    /// Training environments.
    pub workers: usize,
    pub spec: EnvSpec,
}

impl RunInfo {
    /// Shape of the images the networks read: `None` in state mode.
    pub fn image_shape(&self) -> Option<ImageShape> {
        let px = self.image_size_px as usize;
        self.mode.has_image().then_some(ImageShape {
            channels: self.image_input.channels() as usize,
            height_px: px,
            width_px: px,
        })
    }
}

/// What to train and where.
#[derive(Debug, Clone)]
pub struct TrainPlan {
    pub config: DdqnConfig,
    pub info: RunInfo,
    pub run_dir: PathBuf,
    /// Total environment steps of the run (a resumed run continues up to this).
    pub steps: u64,
    /// Continue the run in `run_dir` from its checkpoint.
    pub resume: bool,
}

/// Reported to the caller after every lockstep step.
#[derive(Debug, Clone, Default)]
pub struct TrainProgress {
    pub env_steps: u64,
    pub total_steps: u64,
    pub episodes: u64,
    pub updates: u64,
    /// The last metrics row, when an evaluation has happened.
    pub last: Option<MetricsRow>,
}

/// How a run ended.
#[derive(Debug, Clone, Default)]
pub struct TrainSummary {
    pub env_steps: u64,
    pub episodes: u64,
    pub updates: u64,
    /// Wall time of this invocation.
    pub wall_s: f64,
    pub last: Option<MetricsRow>,
    /// First evaluation row whose greedy success rate reached 0.9.
    pub first_success_90: Option<MetricsRow>,
    pub interrupted: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct SlotState {
    episode_id: u64,
    episode_index: u64,
    episode_seed: u64,
    actions: Vec<u32>,
    episode_return: f64,
    explorer: ExplorerState,
    state_check: Vec<f32>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Accum {
    n: u64,
    loss: f64,
    aux_loss: f64,
    q_mean: f64,
    q_max: Option<f64>,
}

impl Accum {
    fn add(&mut self, s: &UpdateStats) {
        if s.updates == 0 {
            return;
        }
        self.n += 1;
        self.loss += s.loss;
        self.aux_loss += s.aux_loss;
        self.q_mean += s.q_mean;
        self.q_max = Some(self.q_max.map_or(s.q_max, |m| m.max(s.q_max)));
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct DriverState {
    env_steps: u64,
    next_episode_id: u64,
    episodes_finished: u64,
    train_calls: u64,
    next_eval_at: u64,
    eval_rounds: u64,
    eval_episodes_done: u64,
    recent: Vec<(f64, bool)>,
    accum: Accum,
    first_success_90: Option<MetricsRow>,
    last_row: Option<MetricsRow>,
    /// (success rate, return) of the best evaluation so far, whose network 0 is in `best/`.
    #[serde(default)]
    best: Option<(f64, f64)>,
    wall_s: f64,
    slots: Vec<SlotState>,
}

struct Slot {
    env: Box<dyn Env>,
    slot_seed: u64,
    obs: Observation,
    step: Step,
    error: Option<EnvError>,
    explorer: Explorer,
    episode_id: u64,
    episode_index: u64,
    episode_seed: u64,
    actions: Vec<u32>,
    episode_return: f64,
}

pub fn explorer(config: &DdqnConfig, spec: &EnvSpec) -> Explorer {
    match config.exploration {
        ExplorationKind::Ou => {
            Explorer::Ou(OuNoise::new(&spec.action, config.ou_theta, config.ou_sigma))
        }
        ExplorationKind::EpsilonGreedy => Explorer::EpsilonGreedy {
            n_actions: spec.action.n_actions(),
            start: config.epsilon_start,
            end: config.epsilon_end,
            decay_steps: config.epsilon_decay_steps,
            rng: rand::SeedableRng::seed_from_u64(0),
        },
        ExplorationKind::Greedy => Explorer::Greedy,
    }
}

fn run_err(dir: &Path, message: String) -> RlError {
    RlError::Run {
        path: dir.to_path_buf(),
        message,
    }
}

/// Reads `run.json` and `config.json` of a run directory.
pub fn load_run(run_dir: &Path) -> Result<(RunInfo, DdqnConfig), RlError> {
    let p = run_dir.join("run.json");
    let text = std::fs::read_to_string(&p).map_err(|e| RlError::io(&p, e))?;
    let info: RunInfo = serde_json::from_str(&text).map_err(|e| RlError::Format {
        path: p.clone(),
        message: e.to_string(),
    })?;
    if info.format_version > RUN_FORMAT_VERSION {
        return Err(RlError::Format {
            path: p,
            message: format!(
                "run format {} is newer than this hbl ({RUN_FORMAT_VERSION}); upgrade hbl",
                info.format_version
            ),
        });
    }
    let config = DdqnConfig::from_file(&run_dir.join("config.json"))?;
    Ok((info, config))
}

/// The checkpoint directory of a run (falls back to the previous one after an interrupted swap).
pub fn checkpoint_dir(run_dir: &Path) -> PathBuf {
    let dir = run_dir.join("checkpoint");
    if !dir.exists() && run_dir.join("checkpoint.old").exists() {
        return run_dir.join("checkpoint.old");
    }
    dir
}

/// Greedy episodes on `envs`: `episodes` of them, started with seeds of evaluation round
/// `first_episode..`; returns (mean return, success rate).
pub fn evaluate(
    learner: &mut Ddqn,
    envs: &mut [Box<dyn Env>],
    episodes: usize,
    seed: u64,
    first_episode: u64,
) -> Result<(f64, f64), RlError> {
    if envs.is_empty() || episodes == 0 {
        return Ok((f64::NAN, f64::NAN));
    }
    let base = derive_seed(seed, EVAL_STREAM);
    let mut total_return = 0.0;
    let mut successes = 0usize;
    let mut done_episodes = 0usize;
    while done_episodes < episodes {
        let n = envs.len().min(episodes - done_episodes);
        let mut obs: Vec<Observation> = Vec::with_capacity(n);
        for (j, env) in envs.iter_mut().take(n).enumerate() {
            obs.push(env.reset(derive_seed(
                base,
                first_episode + (done_episodes + j) as u64,
            )));
        }
        let mut active: Vec<bool> = vec![true; n];
        let mut returns = vec![0.0; n];
        let mut success = vec![false; n];
        let mut steps: Vec<Step> = vec![Step::default(); n];
        while active.iter().any(|&a| a) {
            let idx: Vec<usize> = (0..n).filter(|&i| active[i]).collect();
            let batch: Vec<&Observation> = idx.iter().map(|&i| &obs[i]).collect();
            let actions = learner.act(&batch)?;
            let mut chosen: Vec<Option<u32>> = vec![None; n];
            for (k, &i) in idx.iter().enumerate() {
                chosen[i] = actions.get(k).copied();
            }
            let results: Vec<Result<(), EnvError>> = envs[..n]
                .par_iter_mut()
                .zip(steps.par_iter_mut())
                .zip(chosen.par_iter())
                .map(|((env, step), a)| match a {
                    Some(a) => env.step_into(*a, step),
                    None => Ok(()),
                })
                .collect();
            if let Some(e) = results.into_iter().find_map(Result::err) {
                return Err(e.into());
            }
            for &i in &idx {
                returns[i] += steps[i].reward;
                if steps[i].done() {
                    active[i] = false;
                    success[i] = steps[i].info.success;
                } else {
                    std::mem::swap(&mut obs[i], &mut steps[i].observation);
                }
            }
        }
        total_return += returns.iter().sum::<f64>();
        successes += success.iter().filter(|&&s| s).count();
        done_episodes += n;
    }
    Ok((
        total_return / episodes as f64,
        successes as f64 / episodes as f64,
    ))
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), RlError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| RlError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    std::fs::write(path, text).map_err(|e| RlError::io(path, e))
}

fn swap_checkpoint(run_dir: &Path, tmp: &Path) -> Result<(), RlError> {
    let dir = run_dir.join("checkpoint");
    let old = run_dir.join("checkpoint.old");
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| RlError::io(&old, e))?;
    }
    if dir.exists() {
        std::fs::rename(&dir, &old).map_err(|e| RlError::io(&dir, e))?;
    }
    std::fs::rename(tmp, &dir).map_err(|e| RlError::io(&dir, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| RlError::io(&old, e))?;
    }
    Ok(())
}

/// Trains as `plan` says on `envs` (training) and `eval_envs` (greedy evaluation), both built
/// by the caller as `plan.info` describes. Stops early, with a checkpoint, when `stop` is set.
pub fn train(
    plan: &TrainPlan,
    envs: Vec<Box<dyn Env>>,
    mut eval_envs: Vec<Box<dyn Env>>,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&TrainProgress),
) -> Result<TrainSummary, RlError> {
    let started = Instant::now();
    let dir = plan.run_dir.as_path();
    let config = &plan.config;
    config.validate()?;
    let info = &plan.info;
    let Some(first) = envs.first() else {
        return Err(run_err(
            dir,
            "training needs at least one environment".into(),
        ));
    };
    let spec = first.spec().clone();
    if spec != info.spec {
        return Err(run_err(
            dir,
            format!(
                "environment spec {:?} differs from the run's {:?}",
                spec.name, info.spec.name
            ),
        ));
    }
    for (i, e) in envs.iter().chain(eval_envs.iter()).enumerate() {
        if e.spec() != &spec || e.mode() != info.mode {
            return Err(run_err(
                dir,
                format!(
                    "environment {i} has spec {:?} in {} mode, unlike the run's {:?} in {} mode",
                    e.spec().name,
                    e.mode(),
                    spec.name,
                    info.mode
                ),
            ));
        }
        if info.mode.has_image()
            && e.cameras().first().is_none_or(|c| {
                c.width_px != info.image_size_px || c.height_px != info.image_size_px
            })
        {
            return Err(run_err(
                dir,
                format!(
                    "environment {i} does not render {0}×{0} images",
                    info.image_size_px
                ),
            ));
        }
    }
    let kind = NetKind::from_mode(info.mode);
    let hw = info.image_shape();
    let metrics_path = dir.join(metrics::FILE_NAME);

    let (mut learner, saved) = if plan.resume {
        let ckpt = checkpoint_dir(dir);
        let learner = Ddqn::load(&ckpt, config, &spec, kind, hw)?;
        let p = ckpt.join("driver.json");
        let text = std::fs::read_to_string(&p).map_err(|e| RlError::io(&p, e))?;
        let state: DriverState = serde_json::from_str(&text).map_err(|e| RlError::Format {
            path: p.clone(),
            message: e.to_string(),
        })?;
        if state.slots.len() != envs.len() {
            return Err(run_err(
                dir,
                format!(
                    "the checkpoint has {} training environments, {} were given",
                    state.slots.len(),
                    envs.len()
                ),
            ));
        }
        metrics::truncate_after(&metrics_path, state.env_steps)?;
        (learner, Some(state))
    } else {
        if dir.exists()
            && std::fs::read_dir(dir)
                .map_err(|e| RlError::io(dir, e))?
                .next()
                .is_some()
        {
            return Err(run_err(
                dir,
                "exists and is not empty (use --resume to continue a run, or a new --out)".into(),
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| RlError::io(dir, e))?;
        std::fs::write(dir.join("config.json"), config.to_json())
            .map_err(|e| RlError::io(&dir.join("config.json"), e))?;
        write_json(&dir.join("run.json"), info)?;
        metrics::create(&metrics_path)?;
        (
            Ddqn::with_image_shape(config, &spec, kind, hw, info.seed)?,
            None,
        )
    };

    // Slots: fresh episodes, or the checkpoint's episodes replayed.
    let mut slots: Vec<Slot> = envs
        .into_iter()
        .enumerate()
        .map(|(i, env)| Slot {
            env,
            slot_seed: derive_seed(info.seed, streams::VEC_SLOT.wrapping_add(i as u64)),
            obs: Observation::default(),
            step: Step::default(),
            error: None,
            explorer: explorer(config, &spec),
            episode_id: 0,
            episode_index: 0,
            episode_seed: 0,
            actions: Vec::new(),
            episode_return: 0.0,
        })
        .collect();
    let mut st = match saved {
        Some(state) => {
            for (i, (slot, s)) in slots.iter_mut().zip(&state.slots).enumerate() {
                slot.episode_id = s.episode_id;
                slot.episode_index = s.episode_index;
                slot.episode_seed = s.episode_seed;
                slot.episode_return = s.episode_return;
                slot.env.reset_into(s.episode_seed, &mut slot.obs);
                for &a in &s.actions {
                    slot.env.step_into(a, &mut slot.step)?;
                    if slot.step.done() {
                        return Err(run_err(
                            dir,
                            format!("slot {i}: replaying the checkpoint's episode ended it early"),
                        ));
                    }
                    std::mem::swap(&mut slot.obs, &mut slot.step.observation);
                }
                if slot.obs.state != s.state_check {
                    return Err(run_err(
                        dir,
                        format!(
                            "slot {i}: replaying the checkpoint's episode does not reach its saved state (the environment is not the one trained on)"
                        ),
                    ));
                }
                slot.actions.clone_from(&s.actions);
                if !slot.explorer.restore(&s.explorer) {
                    return Err(run_err(
                        dir,
                        format!("slot {i}: exploration state does not fit the config"),
                    ));
                }
            }
            state
        }
        None => {
            let mut next_id = 0;
            for slot in &mut slots {
                slot.episode_id = next_id;
                next_id += 1;
                slot.episode_seed = episode_seed(slot.slot_seed, 0);
                slot.env.reset_into(slot.episode_seed, &mut slot.obs);
                slot.explorer.reset(policy_seed(slot.episode_seed));
            }
            DriverState {
                env_steps: 0,
                next_episode_id: next_id,
                episodes_finished: 0,
                train_calls: 0,
                next_eval_at: config.eval_every,
                eval_rounds: 0,
                eval_episodes_done: 0,
                recent: Vec::new(),
                accum: Accum::default(),
                first_success_90: None,
                last_row: None,
                best: None,
                wall_s: 0.0,
                slots: Vec::new(),
            }
        }
    };
    let wall_before = st.wall_s;
    let mut last_row_time = Instant::now();
    let mut last_row_steps = st.env_steps;
    let mut last_row_updates = learner.updates().iter().sum::<u64>();
    let w = slots.len() as u64;
    let mut interrupted = false;

    let checkpoint = |learner: &Ddqn,
                      slots: &[Slot],
                      st: &mut DriverState,
                      wall_s: f64|
     -> Result<(), RlError> {
        let tmp = dir.join("checkpoint.tmp");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| RlError::io(&tmp, e))?;
        }
        learner.save(&tmp)?;
        st.wall_s = wall_s;
        st.slots = slots
            .iter()
            .map(|s| SlotState {
                episode_id: s.episode_id,
                episode_index: s.episode_index,
                episode_seed: s.episode_seed,
                actions: s.actions.clone(),
                episode_return: s.episode_return,
                explorer: s.explorer.state(),
                state_check: s.obs.state.clone(),
            })
            .collect();
        write_json(&tmp.join("driver.json"), st)?;
        st.slots.clear();
        swap_checkpoint(dir, &tmp)
    };

    while st.env_steps < plan.steps {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let greedy = {
            let obs: Vec<&Observation> = slots.iter().map(|s| &s.obs).collect();
            learner.act(&obs)?
        };
        let env_steps = st.env_steps;
        slots
            .par_iter_mut()
            .zip(greedy.par_iter())
            .for_each(|(slot, &g)| {
                let a = slot.explorer.explore(&spec.action, g, env_steps);
                slot.error = slot.env.step_into(a, &mut slot.step).err();
            });
        for (i, slot) in slots.iter_mut().enumerate() {
            if let Some(e) = slot.error.take() {
                return Err(e.into());
            }
            let step = &slot.step;
            learner.add_transition(
                i,
                slot.episode_id,
                &slot.obs,
                step.action_index,
                step.reward,
                &step.observation,
                step.terminated,
                step.truncated,
            )?;
            slot.actions.push(step.action_index);
            slot.episode_return += step.reward;
            if step.done() {
                st.recent.push((slot.episode_return, step.info.success));
                if st.recent.len() > config.train_stats_window.max(1) {
                    st.recent.remove(0);
                }
                st.episodes_finished += 1;
                slot.episode_index += 1;
                slot.episode_id = st.next_episode_id;
                st.next_episode_id += 1;
                slot.episode_seed = episode_seed(slot.slot_seed, slot.episode_index);
                slot.env.reset_into(slot.episode_seed, &mut slot.obs);
                slot.explorer.reset(policy_seed(slot.episode_seed));
                slot.actions.clear();
                slot.episode_return = 0.0;
            } else {
                std::mem::swap(&mut slot.obs, &mut slot.step.observation);
            }
        }
        st.env_steps += w;
        let due = st.env_steps / config.train_freq;
        if st.env_steps < config.learning_starts {
            st.train_calls = due;
        }
        while st.train_calls < due {
            let s = learner.update()?;
            st.accum.add(&s);
            st.train_calls += 1;
        }
        let updates = learner.updates().iter().sum::<u64>();
        let mut wrote_row = false;
        if st.env_steps >= st.next_eval_at || st.env_steps >= plan.steps {
            let (eval_return, eval_success) = evaluate(
                &mut learner,
                &mut eval_envs,
                config.eval_episodes,
                info.seed,
                st.eval_episodes_done,
            )?;
            st.eval_episodes_done += config.eval_episodes as u64;
            st.eval_rounds += 1;
            while st.next_eval_at <= st.env_steps {
                st.next_eval_at += config.eval_every;
            }
            let dt = last_row_time.elapsed().as_secs_f64().max(1e-9);
            let n = st.accum.n.max(1) as f64;
            let recent_n = st.recent.len().max(1) as f64;
            let row = MetricsRow {
                env_steps: st.env_steps,
                episodes: st.episodes_finished,
                updates,
                wall_s: wall_before + started.elapsed().as_secs_f64(),
                eval_episodes: config.eval_episodes as u64,
                eval_return_mean: eval_return,
                eval_success_rate: eval_success,
                train_return_mean: if st.recent.is_empty() {
                    f64::NAN
                } else {
                    st.recent.iter().map(|r| r.0).sum::<f64>() / recent_n
                },
                train_success_rate: if st.recent.is_empty() {
                    f64::NAN
                } else {
                    st.recent.iter().filter(|r| r.1).count() as f64 / recent_n
                },
                loss: if st.accum.n == 0 {
                    f64::NAN
                } else {
                    st.accum.loss / n
                },
                aux_loss: if st.accum.n == 0 {
                    f64::NAN
                } else {
                    st.accum.aux_loss / n
                },
                q_mean: if st.accum.n == 0 {
                    f64::NAN
                } else {
                    st.accum.q_mean / n
                },
                q_max: st.accum.q_max.unwrap_or(f64::NAN),
                env_steps_per_s: (st.env_steps - last_row_steps) as f64 / dt,
                updates_per_s: (updates - last_row_updates) as f64 / dt,
                replay_observations: learner.replay().observations() as u64,
            };
            metrics::append(&metrics_path, &row)?;
            tracing::debug!(
                env_steps = row.env_steps,
                eval_success = row.eval_success_rate,
                eval_return = row.eval_return_mean,
                "evaluation"
            );
            if st.first_success_90.is_none() && row.eval_success_rate >= 0.9 {
                st.first_success_90 = Some(row.clone());
            }
            let score = (row.eval_success_rate, row.eval_return_mean);
            if score.0.is_finite()
                && st
                    .best
                    .is_none_or(|b| score.0 > b.0 || (score.0 == b.0 && score.1 > b.1))
            {
                st.best = Some(score);
                let best = dir.join("best");
                std::fs::create_dir_all(&best).map_err(|e| RlError::io(&best, e))?;
                learner.save_acting_net(&best.join("q0.bpk"))?;
                write_json(&best.join("metrics_row.json"), &row)?;
            }
            st.accum = Accum::default();
            st.last_row = Some(row);
            last_row_time = Instant::now();
            last_row_steps = st.env_steps;
            last_row_updates = updates;
            wrote_row = true;
            let every = config.checkpoint_every_evals;
            if every > 0 && st.eval_rounds % every == 0 && st.env_steps < plan.steps {
                checkpoint(
                    &learner,
                    &slots,
                    &mut st,
                    wall_before + started.elapsed().as_secs_f64(),
                )?;
            }
        }
        let _ = wrote_row;
        progress(&TrainProgress {
            env_steps: st.env_steps,
            total_steps: plan.steps,
            episodes: st.episodes_finished,
            updates,
            last: st.last_row.clone(),
        });
    }
    let wall_s = started.elapsed().as_secs_f64();
    checkpoint(&learner, &slots, &mut st, wall_before + wall_s)?;
    Ok(TrainSummary {
        env_steps: st.env_steps,
        episodes: st.episodes_finished,
        updates: learner.updates().iter().sum(),
        wall_s,
        last: st.last_row.clone(),
        first_success_90: st.first_success_90.clone(),
        interrupted,
    })
}
