//! Exploration around the greedy action: the paper's quantized Ornstein–Uhlenbeck process,
//! ε-greedy as the alternative, and greedy (evaluation).
//!
//! `OuNoise` follows `env::OuNoisePolicy` exactly (same recurrence, same seed derivation, noise
//! in units of half the action range, clip, then the *nearest* bin), so the executed action is
//! the bin the learner trains on; one process per environment and action dimension, reset to
//! rest at each episode start. Its state (noise and random-stream position) is saved in
//! checkpoints so a resumed run draws what an uninterrupted one would.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::env::derive_seed;
use crate::spec::ActionSpec;

/// The quantized OU process is the environment module's (one implementation for behaviour
/// policies and for the learner).
pub use crate::env::OuNoise;

/// Serialisable position of a ChaCha stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    /// Word position as a decimal string (a `u128`).
    pub word_pos: String,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub fn restore(&self) -> Option<ChaCha8Rng> {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos.parse().ok()?);
        Some(rng)
    }
}

/// The exploration of one training environment.
#[derive(Debug, Clone)]
pub enum Explorer {
    Ou(OuNoise),
    /// Uniform random with probability ε (decayed by the caller's step count).
    EpsilonGreedy {
        n_actions: u32,
        start: f64,
        end: f64,
        decay_steps: u64,
        rng: ChaCha8Rng,
    },
    Greedy,
}

/// Saved state of an `Explorer`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExplorerState {
    pub noise: Vec<f64>,
    pub rng: Option<RngState>,
}

impl Explorer {
    /// ε at global environment step `step` (linear from `start` to `end` over `decay_steps`).
    pub fn epsilon(start: f64, end: f64, decay_steps: u64, step: u64) -> f64 {
        if decay_steps == 0 {
            return end;
        }
        if step >= decay_steps {
            return end;
        }
        let t = step as f64 / decay_steps as f64;
        start + (end - start) * t
    }

    /// Starts an episode: OU back to rest, streams reseeded from `seed`.
    pub fn reset(&mut self, seed: u64) {
        match self {
            Explorer::Ou(ou) => ou.reset(seed),
            Explorer::EpsilonGreedy { rng, .. } => {
                *rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, 1))
            }
            Explorer::Greedy => {}
        }
    }

    /// The executed action for `greedy` at global environment step `step`.
    pub fn explore(&mut self, action: &ActionSpec, greedy: u32, step: u64) -> u32 {
        match self {
            Explorer::Ou(ou) => ou.apply(action, greedy),
            Explorer::EpsilonGreedy {
                n_actions,
                start,
                end,
                decay_steps,
                rng,
            } => {
                let eps = Self::epsilon(*start, *end, *decay_steps, step);
                if rng.random::<f64>() < eps {
                    rng.random_range(0..(*n_actions).max(1))
                } else {
                    greedy
                }
            }
            Explorer::Greedy => greedy,
        }
    }

    pub fn state(&self) -> ExplorerState {
        match self {
            Explorer::Ou(ou) => ExplorerState {
                noise: ou.noise().to_vec(),
                rng: Some(RngState::of(ou.rng())),
            },
            Explorer::EpsilonGreedy { rng, .. } => ExplorerState {
                noise: vec![],
                rng: Some(RngState::of(rng)),
            },
            Explorer::Greedy => ExplorerState {
                noise: vec![],
                rng: None,
            },
        }
    }

    /// Restores a saved state; false when it does not fit this explorer.
    pub fn restore(&mut self, state: &ExplorerState) -> bool {
        match self {
            Explorer::Ou(ou) => {
                let Some(rng) = state.rng.as_ref().and_then(RngState::restore) else {
                    return false;
                };
                ou.restore(&state.noise, rng)
            }
            Explorer::EpsilonGreedy { rng, .. } => {
                match state.rng.as_ref().and_then(RngState::restore) {
                    Some(r) => {
                        *rng = r;
                        true
                    }
                    None => false,
                }
            }
            Explorer::Greedy => true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{ConstantPolicy, Observation, OuConfig, OuNoisePolicy, Policy};
    use crate::spec::ActionDim;

    fn steer() -> ActionSpec {
        ActionSpec {
            dims: vec![ActionDim {
                name: "steer".into(),
                bins: 51,
                low: -1.0,
                high: 1.0,
            }],
        }
    }

    #[test]
    fn ou_noise_equals_the_env_policy_around_a_constant() {
        let spec = steer();
        let base = ConstantPolicy::neutral(&spec);
        let greedy = ConstantPolicy::neutral(&spec).act(&Observation::default());
        let mut policy =
            OuNoisePolicy::new(Box::new(base), &spec, OuConfig::default()).expect("ou");
        let mut ou = OuNoise::new(&spec, 0.15, 0.5);
        policy.reset(42);
        ou.reset(42);
        for _ in 0..300 {
            assert_eq!(ou.apply(&spec, greedy), policy.act(&Observation::default()));
            assert_eq!(ou.noise(), policy.noise());
        }
    }

    #[test]
    fn rng_state_round_trips_mid_stream() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..17 {
            let _: u32 = rng.random();
        }
        let mut back = RngState::of(&rng).restore().expect("restore");
        for _ in 0..10 {
            assert_eq!(rng.random::<u64>(), back.random::<u64>());
        }
    }

    #[test]
    fn epsilon_decays_linearly() {
        assert_eq!(Explorer::epsilon(1.0, 0.1, 100, 0), 1.0);
        assert!((Explorer::epsilon(1.0, 0.1, 100, 50) - 0.55).abs() < 1e-12);
        assert_eq!(Explorer::epsilon(1.0, 0.1, 100, 1000), 0.1);
    }
}
