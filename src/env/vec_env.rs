//! A vectorised environment: N independent environments stepped in parallel with rayon, each
//! reset automatically when its episode ends.
//!
//! Results never depend on the number of threads or on scheduling: every slot owns its
//! environment and its random streams, the seed of slot `i`'s `k`-th episode is a pure
//! function of (run seed, `i`, `k`), and errors are reported for the lowest failing slot.
//! It runs in whichever rayon pool the caller installs (`pool.install(|| venv.step(..))`).
//! It does not choose actions; policies are the caller's.

use rayon::prelude::*;

use super::{Env, EnvError, Observation, Step, derive_seed, episode_seed, streams};
use crate::spec::EnvSpec;

/// The seed slot `slot` of a vectorised run draws its episode seeds from (episode `k`:
/// `episode_seed(slot_seed(run_seed, slot), k)`): the rule `VecEnv` and the training loops,
/// which step their slots themselves, share.
pub fn slot_seed(run_seed: u64, slot: usize) -> u64 {
    derive_seed(run_seed, streams::VEC_SLOT.wrapping_add(slot as u64))
}

/// What one slot did in one vectorised step.
#[derive(Debug, Clone, Default)]
pub struct VecStep {
    /// The transition as the environment produced it; `step.observation` is the last
    /// observation of the episode when it ended.
    pub step: Step,
    /// Index of the episode (within this slot) the transition belongs to, from 0.
    pub episode_index: u64,
    /// Seed the transition's episode was reset with.
    pub episode_seed: u64,
    /// Whether the slot was reset after this transition.
    pub was_reset: bool,
    /// The first observation of the new episode when `was_reset`.
    reset_observation: Observation,
}

impl VecStep {
    /// The observation the next action should be chosen from: the new episode's first
    /// observation after an automatic reset, else this step's observation.
    pub fn next_observation(&self) -> &Observation {
        if self.was_reset {
            &self.reset_observation
        } else {
            &self.step.observation
        }
    }
}

struct Slot {
    env: Box<dyn Env>,
    slot_seed: u64,
    episode_index: u64,
    episode_seed: u64,
    observation: Observation,
    result: VecStep,
}

impl Slot {
    fn start_episode(&mut self, episode_index: u64, into_result: bool) {
        self.episode_index = episode_index;
        self.episode_seed = episode_seed(self.slot_seed, episode_index);
        let target = if into_result {
            &mut self.result.reset_observation
        } else {
            &mut self.observation
        };
        self.env.reset_into(self.episode_seed, target);
    }

    fn step(&mut self, action_index: u32) -> Result<(), EnvError> {
        let result = &mut self.result;
        result.episode_index = self.episode_index;
        result.episode_seed = self.episode_seed;
        self.env.step_into(action_index, &mut result.step)?;
        result.was_reset = result.step.done();
        if result.was_reset {
            self.start_episode(self.episode_index + 1, true);
        }
        Ok(())
    }
}

/// N environments of one spec, stepped together.
pub struct VecEnv {
    slots: Vec<Slot>,
    results_valid: bool,
}

impl VecEnv {
    /// Wraps `envs` (at least one, all with the same spec); slot `i` draws its episode
    /// seeds from `derive_seed(run_seed, streams::VEC_SLOT + i)`. Every slot is reset.
    pub fn new(envs: Vec<Box<dyn Env>>, run_seed: u64) -> Result<Self, EnvError> {
        let Some(first) = envs.first() else {
            return Err(EnvError::InvalidOption(
                "a vectorised environment needs at least one environment".into(),
            ));
        };
        let spec = first.spec().clone();
        if let Some(i) = envs.iter().position(|e| e.spec() != &spec) {
            return Err(EnvError::InvalidOption(format!(
                "environment {i} has spec {:?}, unlike environment 0 ({:?})",
                envs[i].spec().name,
                spec.name
            )));
        }
        let slots = envs
            .into_iter()
            .enumerate()
            .map(|(i, env)| Slot {
                env,
                slot_seed: slot_seed(run_seed, i),
                episode_index: 0,
                episode_seed: 0,
                observation: Observation::default(),
                result: VecStep::default(),
            })
            .collect();
        let mut venv = Self {
            slots,
            results_valid: false,
        };
        venv.slots
            .par_iter_mut()
            .for_each(|s| s.start_episode(0, false));
        Ok(venv)
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    pub fn spec(&self) -> &EnvSpec {
        self.slots[0].env.spec()
    }

    /// The observation slot `i`'s next action should be chosen from.
    pub fn observation(&self, i: usize) -> &Observation {
        let slot = &self.slots[i];
        if self.results_valid {
            slot.result.next_observation()
        } else {
            &slot.observation
        }
    }

    /// The environment of slot `i` (for its spec, cameras and sim-state record).
    pub fn env(&self, i: usize) -> &dyn Env {
        self.slots[i].env.as_ref()
    }

    /// Mutable access to slot `i`'s environment (for `render`).
    pub fn env_mut(&mut self, i: usize) -> &mut dyn Env {
        self.slots[i].env.as_mut()
    }

    /// Steps every slot with its action (`actions.len() == len()`), in parallel, and
    /// returns each slot's result in slot order. On error the lowest failing slot's error is
    /// returned and results are unspecified.
    pub fn step(&mut self, actions: &[u32]) -> Result<Vec<&VecStep>, EnvError> {
        if actions.len() != self.slots.len() {
            return Err(EnvError::InvalidOption(format!(
                "{} actions for {} environments",
                actions.len(),
                self.slots.len()
            )));
        }
        // One contiguous run of slots per thread: env steps are short, so finer splitting
        // costs more in stealing than it gains in balance. Each run returns its lowest
        // failing slot's error and the lowest of those is kept, so the error reported is the
        // lowest slot's whatever the scheduling, and a step without error makes no second
        // pass over the slots.
        let chunk = self
            .slots
            .len()
            .div_ceil(rayon::current_num_threads().max(1))
            .max(1);
        let failed = self
            .slots
            .par_chunks_mut(chunk)
            .zip(actions.par_chunks(chunk))
            .enumerate()
            .filter_map(|(run, (slots, actions))| {
                let mut first = None;
                for (k, (slot, &a)) in slots.iter_mut().zip(actions).enumerate() {
                    if let Err(err) = slot.step(a) {
                        first.get_or_insert((run * chunk + k, err));
                    }
                }
                first
            })
            .min_by_key(|(slot, _)| *slot);
        if let Some((_, err)) = failed {
            self.results_valid = false;
            return Err(err);
        }
        self.results_valid = true;
        Ok(self.slots.iter().map(|s| &s.result).collect())
    }
}
