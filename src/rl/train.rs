//! The lockstep loop behind `hbl train`: W environments stepped in lockstep (in parallel
//! with rayon), one batched greedy forward per step, exploration per environment, every
//! transition into the learner; checkpoints with exact resume. What it shares with
//! `hbl replay-train` — the run directory, the update and evaluation schedules, the metrics
//! rows, `best/` — is `rl::driver`'s.
//!
//! The loop is thin over `Ddqn` (`act`, `add_step`) and `Driver`; environments come in
//! as `Box<dyn Env>` (a playback environment can stand for a live one) and the action stored
//! is the one the environment reports it executed.
//!
//! Run directory: `config.json` (the `DdqnConfig`), `run.json` (`RunInfo`: environment name,
//! mode, image size, camera stack, seed, workers, spec), `metrics.csv`, `checkpoint/` (networks,
//! targets, optimisers, replay, counters, per-slot state), `best/` (the acting network at the best
//! evaluation so far: highest success rate, then return). Seeds: slot `i` starts episode `k`
//! with `episode_seed(slot_seed(seed, i), k)` (the `VecEnv` rule) and resets its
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
use super::config::DdqnConfig;
use super::ddqn::Ddqn;
use super::driver::{Driver, DriverProgress, create_run_dir, run_err, write_json};
pub use super::driver::{
    EVAL_STREAM, RUN_FORMAT_VERSION, RunInfo, checkpoint_dir, evaluate, explorer, load_run,
};
use super::explore::{Explorer, ExplorerState};
use super::metrics::{self, MetricsRow};
use super::nets::NetKind;
use super::policy::{attach_encoder, attach_teacher};
use crate::env::{Env, EnvError, Observation, Step, episode_seed, policy_seed, slot_seed};
use crate::spec::EnvSpec;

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

/// What `checkpoint/driver.json` holds: the driver's counters (at the top level, under the
/// names they have always had), the next episode id, the wall time so far and the slots.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct DriverState {
    #[serde(flatten)]
    progress: DriverProgress,
    next_episode_id: u64,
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

impl Slot {
    fn new(env: Box<dyn Env>, i: usize, seed: u64, config: &DdqnConfig, spec: &EnvSpec) -> Self {
        Self {
            env,
            slot_seed: slot_seed(seed, i),
            obs: Observation::default(),
            step: Step::default(),
            error: None,
            explorer: explorer(config, spec),
            episode_id: 0,
            episode_index: 0,
            episode_seed: 0,
            actions: Vec::new(),
            episode_return: 0.0,
        }
    }

    /// Starts the slot's episode `episode_index` under dataset-wide id `episode_id`.
    fn start_episode(&mut self, episode_id: u64, episode_index: u64) {
        self.episode_id = episode_id;
        self.episode_index = episode_index;
        self.episode_seed = episode_seed(self.slot_seed, episode_index);
        self.env.reset_into(self.episode_seed, &mut self.obs);
        self.explorer.reset(policy_seed(self.episode_seed));
        self.actions.clear();
        self.episode_return = 0.0;
    }

    /// Puts slot `i` back where the checkpoint left it, replaying its episode's actions.
    fn resume(&mut self, i: usize, s: &SlotState, dir: &Path) -> Result<(), RlError> {
        self.episode_id = s.episode_id;
        self.episode_index = s.episode_index;
        self.episode_seed = s.episode_seed;
        self.episode_return = s.episode_return;
        self.env.reset_into(s.episode_seed, &mut self.obs);
        for &a in &s.actions {
            self.env.step_into(a, &mut self.step)?;
            if self.step.done() {
                return Err(run_err(
                    dir,
                    format!("slot {i}: replaying the checkpoint's episode ended it early"),
                ));
            }
            std::mem::swap(&mut self.obs, &mut self.step.observation);
        }
        if self.obs.state != s.state_check {
            return Err(run_err(
                dir,
                format!(
                    "slot {i}: replaying the checkpoint's episode does not reach its saved state (the environment is not the one trained on)"
                ),
            ));
        }
        self.actions.clone_from(&s.actions);
        if !self.explorer.restore(&s.explorer) {
            return Err(run_err(
                dir,
                format!("slot {i}: exploration state does not fit the config"),
            ));
        }
        Ok(())
    }

    fn state(&self) -> SlotState {
        SlotState {
            episode_id: self.episode_id,
            episode_index: self.episode_index,
            episode_seed: self.episode_seed,
            actions: self.actions.clone(),
            episode_return: self.episode_return,
            explorer: self.explorer.state(),
            state_check: self.obs.state.clone(),
        }
    }
}

/// Checks that every environment is of the run's spec, mode and image size; returns the spec.
fn check_envs(
    dir: &Path,
    info: &RunInfo,
    envs: &[Box<dyn Env>],
    eval_envs: &[Box<dyn Env>],
) -> Result<EnvSpec, RlError> {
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
    Ok(spec)
}

/// The learner of the run, and the checkpoint's driver state when resuming; a new run's
/// directory is created.
fn open_run(
    plan: &TrainPlan,
    spec: &EnvSpec,
    slots: usize,
) -> Result<(Ddqn, Option<DriverState>), RlError> {
    let dir = plan.run_dir.as_path();
    let (config, info) = (&plan.config, &plan.info);
    let kind = NetKind::from_mode(info.mode);
    let hw = info.image_shape();
    if !plan.resume {
        // The teacher and the encoder are read first: a run refused for them leaves no directory.
        let mut learner = Ddqn::with_image_shape(config, spec, kind, hw, info.seed)?;
        attach_teacher(&mut learner, info)?;
        attach_encoder(&mut learner, info)?;
        create_run_dir(dir, config, info)?;
        return Ok((learner, None));
    }
    let ckpt = checkpoint_dir(dir);
    let mut learner = Ddqn::load(&ckpt, config, spec, kind, hw)?;
    attach_teacher(&mut learner, info)?;
    attach_encoder(&mut learner, info)?;
    let p = ckpt.join("driver.json");
    let text = std::fs::read_to_string(&p).map_err(|e| RlError::io(&p, e))?;
    let state: DriverState = serde_json::from_str(&text).map_err(|e| RlError::Format {
        path: p.clone(),
        message: e.to_string(),
    })?;
    if state.slots.len() != slots {
        return Err(run_err(
            dir,
            format!(
                "the checkpoint has {} training environments, {slots} were given",
                state.slots.len(),
            ),
        ));
    }
    metrics::truncate_after(&dir.join(metrics::FILE_NAME), state.progress.env_steps)?;
    Ok((learner, Some(state)))
}

/// Writes `checkpoint/` (learner and driver state) through a temporary directory.
fn save_checkpoint(
    dir: &Path,
    learner: &Ddqn,
    slots: &[Slot],
    driver: &Driver,
    next_episode_id: u64,
) -> Result<(), RlError> {
    let tmp = dir.join("checkpoint.tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| RlError::io(&tmp, e))?;
    }
    learner.save(&tmp)?;
    let state = DriverState {
        progress: driver.progress().clone(),
        next_episode_id,
        wall_s: driver.wall_s(),
        slots: slots.iter().map(Slot::state).collect(),
    };
    write_json(&tmp.join("driver.json"), &state)?;
    swap_checkpoint(dir, &tmp)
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

/// One lockstep step: a batched greedy forward, every slot explores and steps (in parallel),
/// every transition goes to the learner, finished episodes restart.
fn lockstep(
    learner: &mut Ddqn,
    slots: &mut [Slot],
    spec: &EnvSpec,
    driver: &mut Driver,
    next_episode_id: &mut u64,
) -> Result<(), RlError> {
    let greedy = {
        let obs: Vec<&Observation> = slots.iter().map(|s| &s.obs).collect();
        learner.act(&obs)?
    };
    let env_steps = driver.env_steps();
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
        learner.add_step(i, slot.episode_id, &slot.obs, step, false)?;
        slot.actions.push(step.action_index);
        slot.episode_return += step.reward;
        if step.done() {
            driver.finish_episode(slot.episode_return, step.info.success);
            slot.start_episode(*next_episode_id, slot.episode_index + 1);
            *next_episode_id += 1;
        } else {
            std::mem::swap(&mut slot.obs, &mut slot.step.observation);
        }
    }
    driver.advance(slots.len() as u64);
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
    let (config, info) = (&plan.config, &plan.info);
    config.validate()?;
    let spec = check_envs(dir, info, &envs, &eval_envs)?;
    let (mut learner, saved) = open_run(plan, &spec, envs.len())?;
    // Slots: fresh episodes, or the checkpoint's episodes replayed.
    let mut slots: Vec<Slot> = envs
        .into_iter()
        .enumerate()
        .map(|(i, env)| Slot::new(env, i, info.seed, config, &spec))
        .collect();
    let mut driver = Driver::new(config, dir, plan.steps, info.seed, started);
    let mut next_episode_id = 0;
    match saved {
        Some(state) => {
            for (i, (slot, s)) in slots.iter_mut().zip(&state.slots).enumerate() {
                slot.resume(i, s, dir)?;
            }
            next_episode_id = state.next_episode_id;
            let updates = learner.updates().iter().sum();
            driver = driver.resumed(state.progress, state.wall_s, updates);
        }
        None => {
            for slot in &mut slots {
                slot.start_episode(next_episode_id, 0);
                next_episode_id += 1;
            }
        }
    }
    let mut interrupted = false;
    // A run stopped during its last step's training (pre-training) makes that training first.
    let mut step_made = driver.training_stopped();
    while !driver.finished() || step_made {
        if !step_made {
            if stop.load(Ordering::Relaxed) {
                interrupted = true;
                break;
            }
            lockstep(
                &mut learner,
                &mut slots,
                &spec,
                &mut driver,
                &mut next_episode_id,
            )?;
        }
        step_made = false;
        driver.train(&mut learner, stop)?;
        if driver.training_stopped() {
            interrupted = true;
            break;
        }
        if driver.evaluation_due() {
            let eval = driver.evaluate(&mut learner, &mut eval_envs)?;
            driver.record_evaluation(&learner, eval)?;
            let every = config.checkpoint_every_evals;
            if every > 0
                && driver.progress().eval_rounds.is_multiple_of(every)
                && !driver.finished()
            {
                save_checkpoint(dir, &learner, &slots, &driver, next_episode_id)?;
            }
        }
        let p = driver.progress();
        progress(&TrainProgress {
            env_steps: p.env_steps,
            total_steps: plan.steps,
            episodes: p.episodes_finished,
            updates: learner.updates().iter().sum(),
            last: p.last_row.clone(),
        });
    }
    let wall_s = started.elapsed().as_secs_f64();
    save_checkpoint(dir, &learner, &slots, &driver, next_episode_id)?;
    let p = driver.progress();
    Ok(TrainSummary {
        env_steps: p.env_steps,
        episodes: p.episodes_finished,
        updates: learner.updates().iter().sum(),
        wall_s,
        last: p.last_row.clone(),
        first_success_90: p.first_success_90.clone(),
        interrupted,
    })
}
