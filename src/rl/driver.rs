//! What every training loop over a `Ddqn` shares, whoever steps the environments (`hbl train`'s
//! lockstep loop, `hbl replay-train`'s hybrid loop): the run directory (`config.json`,
//! `run.json`, `metrics.csv`, `best/`; `RunInfo`, `create_run_dir`, `load_run`), the update
//! schedule (one training call per `train_freq` environment steps once `learning_starts` is
//! reached), the evaluation schedule (a round every `eval_every` steps and at the end, greedy
//! episodes seeded from `EVAL_STREAM` round after round), the window of recent finished
//! training episodes, the mean of the update statistics between metrics rows, building and
//! appending the `MetricsRow`, the first row at 90% greedy success, and the acting networks
//! (`Ddqn::acting_nets`) of the best evaluation so far (highest success rate, then return) in
//! `best/`. `Driver` holds it all;
//! its counters (`DriverProgress`) are what a checkpoint keeps. The loops keep only how they
//! step their environments.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::RlError;
use super::config::{DdqnConfig, ExplorationKind};
use super::ddqn::{Ddqn, UpdateStats};
use super::explore::{Explorer, OuNoise};
use super::metrics::{self, MetricsRow};
use super::nets::ImageShape;
use crate::env::{Env, EnvError, ImageInput, ObsMode, Observation, Step, derive_seed};
use crate::spec::EnvSpec;

/// Version of the run-directory layout.
pub const RUN_FORMAT_VERSION: u32 = 1;
/// Stream of evaluation episode seeds: `derive_seed(derive_seed(seed, EVAL_STREAM), k)`.
pub const EVAL_STREAM: u64 = 0x0400_0000;
/// Success rate at which an evaluation row becomes `first_success_90`.
pub const SUCCESS_90: f64 = 0.9;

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
    /// The state-mode run whose network the learner distils (`--teacher checkpoint:RUN`,
    /// `policy::attach_teacher`); a resumed run reloads it from here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<PathBuf>,
    /// The image or mixed run whose pre-trained, fixed encoder the learner starts from
    /// instead of pre-training its own (`--encoder checkpoint:RUN`, `policy::attach_encoder`);
    /// the encoder is fixed from the first step, so every checkpoint holds it and a resumed
    /// run does not read this run again.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder: Option<PathBuf>,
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

pub(crate) fn run_err(dir: &Path, message: String) -> RlError {
    RlError::Run {
        path: dir.to_path_buf(),
        message,
    }
}

pub(crate) fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), RlError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| RlError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    std::fs::write(path, text).map_err(|e| RlError::io(path, e))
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
    let config = DdqnConfig::from_saved_file(&run_dir.join("config.json"))?;
    Ok((info, config))
}

/// Creates a new run directory holding `config.json`, `run.json` and an empty `metrics.csv`;
/// refuses a directory that exists and is not empty (`RlError::RunDirNotEmpty`).
pub fn create_run_dir(dir: &Path, config: &DdqnConfig, info: &RunInfo) -> Result<(), RlError> {
    if dir.exists()
        && std::fs::read_dir(dir)
            .map_err(|e| RlError::io(dir, e))?
            .next()
            .is_some()
    {
        return Err(RlError::RunDirNotEmpty {
            path: dir.to_path_buf(),
        });
    }
    std::fs::create_dir_all(dir).map_err(|e| RlError::io(dir, e))?;
    let config_path = dir.join("config.json");
    std::fs::write(&config_path, config.to_json()).map_err(|e| RlError::io(&config_path, e))?;
    write_json(&dir.join("run.json"), info)?;
    metrics::create(&dir.join(metrics::FILE_NAME))
}

/// The checkpoint directory of a run (falls back to the previous one after an interrupted swap).
pub fn checkpoint_dir(run_dir: &Path) -> PathBuf {
    let dir = run_dir.join("checkpoint");
    if !dir.exists() && run_dir.join("checkpoint.old").exists() {
        return run_dir.join("checkpoint.old");
    }
    dir
}

/// The exploration a config asks for, before its first `reset`.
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
        let first = first_episode + done_episodes as u64;
        let (returns, success) = evaluate_batch(learner, &mut envs[..n], base, first)?;
        total_return += returns;
        successes += success;
        done_episodes += n;
    }
    Ok((
        total_return / episodes as f64,
        successes as f64 / episodes as f64,
    ))
}

/// One greedy episode on each of `envs`, episode `first + j` on env `j`; returns (sum of
/// returns, successes).
fn evaluate_batch(
    learner: &mut Ddqn,
    envs: &mut [Box<dyn Env>],
    base_seed: u64,
    first: u64,
) -> Result<(f64, usize), RlError> {
    let n = envs.len();
    let mut obs: Vec<Observation> = envs
        .iter_mut()
        .enumerate()
        .map(|(j, env)| env.reset(derive_seed(base_seed, first + j as u64)))
        .collect();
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
        let results: Vec<Result<(), EnvError>> = envs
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
    Ok((
        returns.iter().sum::<f64>(),
        success.iter().filter(|&&s| s).count(),
    ))
}

/// Sums of the statistics of the training calls since the last metrics row (kept in
/// checkpoints).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct UpdateAccum {
    /// Training calls that updated a network.
    pub n: u64,
    pub loss: f64,
    pub aux_loss: f64,
    pub q_mean: f64,
    pub q_max: Option<f64>,
}

impl UpdateAccum {
    pub fn add(&mut self, s: &UpdateStats) {
        if s.updates == 0 {
            return;
        }
        self.n += 1;
        self.loss += s.loss;
        self.aux_loss += s.aux_loss;
        self.q_mean += s.q_mean;
        self.q_max = Some(self.q_max.map_or(s.q_max, |m| m.max(s.q_max)));
    }

    fn mean(&self, sum: f64) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            sum / self.n as f64
        }
    }
}

/// The counters of a run: what a checkpoint keeps of the driver (field names are those of
/// `driver.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DriverProgress {
    pub env_steps: u64,
    /// Finished training episodes (the `episodes` column of `metrics.csv`).
    pub episodes_finished: u64,
    pub train_calls: u64,
    pub next_eval_at: u64,
    pub eval_rounds: u64,
    pub eval_episodes_done: u64,
    /// (return, success) of the last `train_stats_window` finished training episodes.
    pub recent: VecDeque<(f64, bool)>,
    pub accum: UpdateAccum,
    pub first_success_90: Option<MetricsRow>,
    pub last_row: Option<MetricsRow>,
    /// (success rate, return) of the best evaluation so far, whose acting networks are in
    /// `best/`.
    #[serde(default)]
    pub best: Option<(f64, f64)>,
    /// The run was stopped during the training of its last environment step (pre-training):
    /// that step's training calls are still to be made.
    #[serde(default)]
    pub training_stopped: bool,
}

impl DriverProgress {
    /// A run that has not started.
    pub fn new(config: &DdqnConfig) -> Self {
        Self {
            env_steps: 0,
            episodes_finished: 0,
            train_calls: 0,
            next_eval_at: config.eval_every,
            eval_rounds: 0,
            eval_episodes_done: 0,
            recent: VecDeque::new(),
            accum: UpdateAccum::default(),
            first_success_90: None,
            last_row: None,
            best: None,
            training_stopped: false,
        }
    }
}

/// One evaluation round's result.
#[derive(Debug, Clone, Copy)]
pub struct Evaluation {
    pub return_mean: f64,
    pub success_rate: f64,
}

/// Where the previous metrics row was, for the rate columns.
struct RowClock {
    at: Instant,
    env_steps: u64,
    updates: u64,
}

/// The shared part of a training loop; see the module documentation.
pub struct Driver {
    run_dir: PathBuf,
    metrics_path: PathBuf,
    train_freq: u64,
    learning_starts: u64,
    eval_every: u64,
    eval_episodes: usize,
    stats_window: usize,
    total_steps: u64,
    seed: u64,
    started: Instant,
    wall_before_s: f64,
    clock: RowClock,
    progress: DriverProgress,
}

impl Driver {
    /// The driver of a new run in `run_dir` (created with `create_run_dir`), `total_steps`
    /// long; `started` is when this invocation began.
    pub fn new(
        config: &DdqnConfig,
        run_dir: &Path,
        total_steps: u64,
        seed: u64,
        started: Instant,
    ) -> Self {
        Self {
            run_dir: run_dir.to_path_buf(),
            metrics_path: run_dir.join(metrics::FILE_NAME),
            train_freq: config.train_freq.max(1),
            learning_starts: config.learning_starts,
            eval_every: config.eval_every.max(1),
            eval_episodes: config.eval_episodes,
            stats_window: config.train_stats_window.max(1),
            total_steps,
            seed,
            started,
            wall_before_s: 0.0,
            clock: RowClock {
                at: Instant::now(),
                env_steps: 0,
                updates: 0,
            },
            progress: DriverProgress::new(config),
        }
    }

    /// Continues a checkpointed run from `progress`, after `wall_before_s` seconds of earlier
    /// invocations and `updates` gradient steps.
    pub fn resumed(mut self, progress: DriverProgress, wall_before_s: f64, updates: u64) -> Self {
        self.clock = RowClock {
            at: Instant::now(),
            env_steps: progress.env_steps,
            updates,
        };
        self.progress = progress;
        self.wall_before_s = wall_before_s;
        self
    }

    pub fn progress(&self) -> &DriverProgress {
        &self.progress
    }

    pub fn env_steps(&self) -> u64 {
        self.progress.env_steps
    }

    /// Whether the run has made all its steps.
    pub fn finished(&self) -> bool {
        self.progress.env_steps >= self.total_steps
    }

    /// Seconds of training over every invocation of the run.
    pub fn wall_s(&self) -> f64 {
        self.wall_before_s + self.started.elapsed().as_secs_f64()
    }

    /// A training episode ended with `return_sum` and `success`.
    pub fn finish_episode(&mut self, return_sum: f64, success: bool) {
        let p = &mut self.progress;
        if p.recent.len() >= self.stats_window {
            p.recent.pop_front();
        }
        p.recent.push_back((return_sum, success));
        p.episodes_finished += 1;
    }

    /// `steps` more environment steps were made.
    pub fn advance(&mut self, steps: u64) {
        self.progress.env_steps += steps;
    }

    /// Training calls due now (one per `train_freq` steps; none before `learning_starts`,
    /// whose skipped calls are never made up), counted as made.
    pub fn take_due_train_calls(&mut self) -> u64 {
        let p = &mut self.progress;
        let due = p.env_steps / self.train_freq;
        if p.env_steps < self.learning_starts {
            p.train_calls = due;
        }
        let n = due.saturating_sub(p.train_calls);
        p.train_calls = p.train_calls.max(due);
        n
    }

    /// Makes the training calls due now, accumulating their statistics. A learner that is to
    /// pre-train its encoder (`Ddqn::needs_pretraining`) makes none before `pretrain_after`
    /// steps (they are not made up), then pre-trains first. Pre-training checks `stop` between
    /// its updates: when it is set, it returns with the learner and the due calls as they were
    /// before, and `training_stopped` says so (the loop stops; a resumed run makes them first,
    /// so it goes on exactly as the uninterrupted run).
    pub fn train(&mut self, learner: &mut Ddqn, stop: &AtomicBool) -> Result<(), RlError> {
        let calls_before = self.progress.train_calls;
        let due = self.take_due_train_calls();
        self.progress.training_stopped = false;
        if learner.needs_pretraining() {
            if self.progress.env_steps < learner.config().pretrain_after {
                return Ok(());
            }
            let Some(s) = learner.pretrain(stop)? else {
                self.progress.train_calls = calls_before;
                self.progress.training_stopped = true;
                return Ok(());
            };
            tracing::info!(
                "pre-trained the encoder: {} updates over {} observations in {:.1} s, auxiliary L2 {:.5} → {:.5}; RMS error per state field {:.3?}",
                s.steps,
                s.observations,
                s.wall_s,
                s.aux_loss_first,
                s.aux_loss_last,
                s.aux_rms_last
            );
            if s.holdout_observations > 0 {
                tracing::info!(
                    "held out {} of the newest observations from pre-training: RMS error per state field on them {:.3?}",
                    s.holdout_observations,
                    s.holdout_rms
                );
            }
        }
        for _ in 0..due {
            let s = learner.update()?;
            self.progress.accum.add(&s);
        }
        Ok(())
    }

    /// Whether the last `train` was stopped (during pre-training): the loop stops, and a
    /// resumed run makes that training before its next environment step, as the
    /// uninterrupted run did.
    pub fn training_stopped(&self) -> bool {
        self.progress.training_stopped
    }

    /// Whether an evaluation round is due (every `eval_every` steps, and at the end).
    pub fn evaluation_due(&self) -> bool {
        self.progress.env_steps >= self.progress.next_eval_at || self.finished()
    }

    /// Counts an evaluation round as done.
    fn count_evaluation(&mut self) {
        let p = &mut self.progress;
        p.eval_episodes_done += self.eval_episodes as u64;
        p.eval_rounds += 1;
        while p.next_eval_at <= p.env_steps {
            p.next_eval_at += self.eval_every;
        }
    }

    /// Runs the evaluation round due now on `envs`.
    pub fn evaluate(
        &mut self,
        learner: &mut Ddqn,
        envs: &mut [Box<dyn Env>],
    ) -> Result<Evaluation, RlError> {
        let first = self.progress.eval_episodes_done;
        let (return_mean, success_rate) =
            evaluate(learner, envs, self.eval_episodes, self.seed, first)?;
        self.count_evaluation();
        Ok(Evaluation {
            return_mean,
            success_rate,
        })
    }

    fn row(&self, learner: &Ddqn, eval: Evaluation) -> MetricsRow {
        let p = &self.progress;
        let updates: u64 = learner.updates().iter().sum();
        let dt = self.clock.at.elapsed().as_secs_f64().max(1e-9);
        let recent_n = p.recent.len().max(1) as f64;
        let recent_mean = |f: &dyn Fn(&(f64, bool)) -> f64| {
            if p.recent.is_empty() {
                f64::NAN
            } else {
                p.recent.iter().map(f).sum::<f64>() / recent_n
            }
        };
        let a = &p.accum;
        // A network without an auxiliary head has no auxiliary loss to average (NaN, as the
        // metrics table documents), not a mean of zeros.
        let no_head = !learner.online(0).has_aux_head();
        MetricsRow {
            env_steps: p.env_steps,
            episodes: p.episodes_finished,
            updates,
            wall_s: self.wall_s(),
            eval_episodes: self.eval_episodes as u64,
            eval_return_mean: eval.return_mean,
            eval_success_rate: eval.success_rate,
            train_return_mean: recent_mean(&|r| r.0),
            train_success_rate: recent_mean(&|r| f64::from(u8::from(r.1))),
            loss: a.mean(a.loss),
            aux_loss: if no_head {
                f64::NAN
            } else {
                a.mean(a.aux_loss)
            },
            q_mean: a.mean(a.q_mean),
            q_max: a.q_max.unwrap_or(f64::NAN),
            env_steps_per_s: (p.env_steps - self.clock.env_steps) as f64 / dt,
            updates_per_s: (updates - self.clock.updates) as f64 / dt,
            replay_observations: learner.replay().observations() as u64,
        }
    }

    /// Whether `row` beats the best evaluation so far (success rate, then return); if so it
    /// becomes the best.
    fn take_if_best(&mut self, row: &MetricsRow) -> bool {
        let score = (row.eval_success_rate, row.eval_return_mean);
        let better = score.0.is_finite()
            && self
                .progress
                .best
                .is_none_or(|b| score.0 > b.0 || (score.0 == b.0 && score.1 > b.1));
        if better {
            self.progress.best = Some(score);
        }
        better
    }

    /// Appends the metrics row of evaluation `eval` to `metrics.csv`, keeps it as the first
    /// row at 90% success and the acting network in `best/` where it qualifies, and starts the next
    /// row's sums; returns the row.
    pub fn record_evaluation(
        &mut self,
        learner: &Ddqn,
        eval: Evaluation,
    ) -> Result<MetricsRow, RlError> {
        let row = self.row(learner, eval);
        metrics::append(&self.metrics_path, &row)?;
        self.take_row(learner, &row)?;
        Ok(row)
    }

    /// Appends a metrics row without an evaluation, for a run with no environment to evaluate
    /// on (offline, on a dataset hbl cannot simulate): the training columns as usual, the
    /// evaluation columns NaN and `eval_episodes` 0. It is never a best or a first success;
    /// the next row is due `eval_every` steps on, as after an evaluation.
    pub fn record_training(&mut self, learner: &Ddqn) -> Result<MetricsRow, RlError> {
        let none = Evaluation {
            return_mean: f64::NAN,
            success_rate: f64::NAN,
        };
        let mut row = self.row(learner, none);
        row.eval_episodes = 0;
        metrics::append(&self.metrics_path, &row)?;
        let p = &mut self.progress;
        while p.next_eval_at <= p.env_steps {
            p.next_eval_at += self.eval_every;
        }
        self.take_row(learner, &row)?;
        Ok(row)
    }

    /// After a row is written: keeps it as the first at 90% success and the acting network in
    /// `best/` where it qualifies, and starts the next row's sums.
    fn take_row(&mut self, learner: &Ddqn, row: &MetricsRow) -> Result<(), RlError> {
        tracing::debug!(
            env_steps = row.env_steps,
            eval_success = row.eval_success_rate,
            eval_return = row.eval_return_mean,
            "evaluation"
        );
        if self.progress.first_success_90.is_none() && row.eval_success_rate >= SUCCESS_90 {
            self.progress.first_success_90 = Some(row.clone());
        }
        if self.take_if_best(row) {
            let best = self.run_dir.join("best");
            std::fs::create_dir_all(&best).map_err(|e| RlError::io(&best, e))?;
            learner.save_acting_nets(&best)?;
            write_json(&best.join("metrics_row.json"), row)?;
        }
        self.progress.accum = UpdateAccum::default();
        self.progress.last_row = Some(row.clone());
        self.clock = RowClock {
            at: Instant::now(),
            env_steps: row.env_steps,
            updates: row.updates,
        };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(train_freq: u64, learning_starts: u64, eval_every: u64) -> DdqnConfig {
        let mut c = DdqnConfig::new();
        c.train_freq = train_freq;
        c.learning_starts = learning_starts;
        c.eval_every = eval_every;
        c.eval_episodes = 3;
        c.train_stats_window = 2;
        c
    }

    fn driver(c: &DdqnConfig, total_steps: u64) -> Driver {
        Driver::new(c, Path::new("unused"), total_steps, 0, Instant::now())
    }

    #[test]
    fn no_training_calls_before_learning_starts_and_none_made_up_after() {
        let c = config(4, 10, 100);
        let mut d = driver(&c, 1000);
        let mut calls = Vec::new();
        for _ in 0..8 {
            d.advance(2);
            calls.push(d.take_due_train_calls());
        }
        // Steps 2..=16: due at 4, 8 (skipped, before 10), 12, 16.
        assert_eq!(calls, [0, 0, 0, 0, 0, 1, 0, 1]);
        // A lockstep of 8 steps makes two calls at once.
        d.advance(8);
        assert_eq!(d.take_due_train_calls(), 2);
        assert_eq!(d.progress().train_calls, 6);
    }

    #[test]
    fn the_stats_window_keeps_the_last_episodes() {
        let c = config(4, 0, 100);
        let mut d = driver(&c, 1000);
        for (r, s) in [(1.0, false), (2.0, true), (3.0, true)] {
            d.finish_episode(r, s);
        }
        let recent: Vec<_> = d.progress().recent.iter().copied().collect();
        assert_eq!(recent, [(2.0, true), (3.0, true)]);
        assert_eq!(d.progress().episodes_finished, 3);
    }

    #[test]
    fn evaluations_come_every_eval_every_steps_and_at_the_end() {
        let c = config(4, 0, 10);
        let mut d = driver(&c, 25);
        let mut rounds = Vec::new();
        while !d.finished() {
            d.advance(4);
            if d.evaluation_due() {
                rounds.push((d.env_steps(), d.progress().eval_episodes_done));
                d.count_evaluation();
            }
        }
        // Steps 4, 8, ..., 28: due at 12 (≥ 10), 20 (≥ 20), 28 (the end); seeds continue.
        assert_eq!(rounds, [(12, 0), (20, 3), (28, 6)]);
        assert_eq!(d.progress().next_eval_at, 30);
    }

    #[test]
    fn the_best_evaluation_is_by_success_then_return() {
        let c = config(4, 0, 10);
        let mut d = driver(&c, 25);
        let row = |s: f64, r: f64| MetricsRow {
            eval_success_rate: s,
            eval_return_mean: r,
            ..MetricsRow::default()
        };
        assert!(!d.take_if_best(&row(f64::NAN, 1.0)));
        assert!(d.take_if_best(&row(0.5, -3.0)));
        assert!(!d.take_if_best(&row(0.5, -3.0)));
        assert!(d.take_if_best(&row(0.5, -1.0)));
        assert!(!d.take_if_best(&row(0.25, 9.0)));
        assert!(d.take_if_best(&row(1.0, -9.0)));
        assert_eq!(d.progress().best, Some((1.0, -9.0)));
    }
}
