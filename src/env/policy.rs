//! Task-independent behaviour policies that pick discrete action indices: uniform random, a
//! constant action, and quantized Ornstein–Uhlenbeck exploration noise around any base policy
//! (spec §5, with the executed action snapped to the *nearest* bin, §9.1 item 2).
//!
//! Policies here know only an `ActionSpec` and observations; task-specific controllers (the
//! needle expert) live with their simulator in `crate::sim`, and learned policies with the
//! learner. Each policy draws from its own seeded stream, reset per episode.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::{EnvError, Observation};
use crate::spec::ActionSpec;

/// Chooses a flat action index from an observation.
pub trait Policy: Send {
    /// A short description, e.g. `ou(theta=0.15,sigma=0.5):expert`.
    fn name(&self) -> String;

    /// Starts a new episode: internal state (noise) back to rest, random stream reseeded.
    fn reset(&mut self, seed: u64);

    /// The action index to take in the state `observation` shows.
    fn act(&mut self, observation: &Observation) -> u32;
}

/// Every action index equally likely, independently each step.
#[derive(Debug, Clone)]
pub struct UniformRandomPolicy {
    n_actions: u32,
    rng: ChaCha8Rng,
}

impl UniformRandomPolicy {
    pub fn new(action: &ActionSpec) -> Self {
        Self {
            n_actions: action.n_actions().max(1),
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }
}

impl Policy for UniformRandomPolicy {
    fn name(&self) -> String {
        "random".into()
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    fn act(&mut self, _observation: &Observation) -> u32 {
        self.rng.random_range(0..self.n_actions)
    }
}

/// Always the same action index.
#[derive(Debug, Clone)]
pub struct ConstantPolicy {
    index: u32,
    label: String,
}

impl ConstantPolicy {
    /// The action whose every dimension is the bin nearest to 0 (for needle: steer straight).
    pub fn neutral(action: &ActionSpec) -> Self {
        let bins: Vec<u32> = action.dims.iter().map(|d| d.nearest_bin(0.0)).collect();
        Self {
            index: action.flatten(&bins).unwrap_or(0),
            label: "straight".into(),
        }
    }

    /// A fixed action index; fails when out of range.
    pub fn index(action: &ActionSpec, index: u32) -> Result<Self, EnvError> {
        if index >= action.n_actions() {
            return Err(EnvError::ActionOutOfRange {
                index,
                n_actions: action.n_actions(),
            });
        }
        Ok(Self {
            index,
            label: format!("constant={index}"),
        })
    }
}

impl Policy for ConstantPolicy {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, _observation: &Observation) -> u32 {
        self.index
    }
}

/// Parameters of the Ornstein–Uhlenbeck process, in units of half an action range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OuConfig {
    /// Mean reversion per step (reference default 0.15).
    pub theta: f64,
    /// Standard deviation of the per-step Gaussian increment (reference default 0.5).
    pub sigma: f64,
}

impl Default for OuConfig {
    fn default() -> Self {
        Self {
            theta: 0.15,
            sigma: 0.5,
        }
    }
}

impl OuConfig {
    pub fn validate(&self) -> Result<(), EnvError> {
        if !(self.theta.is_finite() && (0.0..=1.0).contains(&self.theta)) {
            return Err(EnvError::InvalidOption(format!(
                "OU theta {} is outside [0, 1]",
                self.theta
            )));
        }
        if !(self.sigma.is_finite() && self.sigma >= 0.0) {
            return Err(EnvError::InvalidOption(format!(
                "OU sigma {} is negative or not finite",
                self.sigma
            )));
        }
        Ok(())
    }
}

/// The quantized Ornstein–Uhlenbeck process of the paper, one per environment: per action
/// dimension `x ← x + θ(0 − x) + σ·ε` (ε standard normal, noise in units of half the range),
/// the executed action is `clip(value(base bin) + x·half_range)` snapped to the *nearest* bin,
/// so the executed action is the bin a learner trains on. It rests at 0 after each reset; there
/// is no decay. The one implementation: `OuNoisePolicy` and the learner's exploration use it.
#[derive(Debug, Clone)]
pub struct OuNoise {
    theta: f64,
    sigma: f64,
    noise: Vec<f64>,
    bins: Vec<u32>,
    rng: ChaCha8Rng,
}

impl OuNoise {
    pub fn new(action: &ActionSpec, theta: f64, sigma: f64) -> Self {
        Self {
            theta,
            sigma,
            noise: vec![0.0; action.dim()],
            bins: vec![0; action.dim()],
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    /// Back to rest, random stream reseeded from `derive_seed(seed, 1)`.
    pub fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(super::derive_seed(seed, 1));
        self.noise.iter_mut().for_each(|x| *x = 0.0);
    }

    /// Current noise per dimension, in units of half the action range.
    pub fn noise(&self) -> &[f64] {
        &self.noise
    }

    /// The random stream (for checkpoints).
    pub fn rng(&self) -> &ChaCha8Rng {
        &self.rng
    }

    /// Restores a saved state; false when `noise` does not fit the action space.
    pub fn restore(&mut self, noise: &[f64], rng: ChaCha8Rng) -> bool {
        if noise.len() != self.noise.len() {
            return false;
        }
        self.noise.copy_from_slice(noise);
        self.rng = rng;
        true
    }

    /// Advances the process one step and returns the executed action index around `base`.
    pub fn apply(&mut self, action: &ActionSpec, base: u32) -> u32 {
        let Some(base_bins) = action.unflatten(base) else {
            return base;
        };
        for (((x, dim), slot), &k) in self
            .noise
            .iter_mut()
            .zip(&action.dims)
            .zip(&mut self.bins)
            .zip(&base_bins)
        {
            let epsilon: f64 = self.rng.sample(StandardNormal);
            *x += self.theta * (0.0 - *x) + self.sigma * epsilon;
            let half_range = 0.5 * (dim.high - dim.low);
            let value = (dim.value(k) + *x * half_range).clamp(dim.low, dim.high);
            *slot = dim.nearest_bin(value);
        }
        action.flatten(&self.bins).unwrap_or(base)
    }
}

/// A base policy with quantized OU noise (`OuNoise`) around its actions.
pub struct OuNoisePolicy {
    base: Box<dyn Policy>,
    action: ActionSpec,
    config: OuConfig,
    ou: OuNoise,
}

impl OuNoisePolicy {
    pub fn new(
        base: Box<dyn Policy>,
        action: &ActionSpec,
        config: OuConfig,
    ) -> Result<Self, EnvError> {
        config.validate()?;
        Ok(Self {
            base,
            action: action.clone(),
            config,
            ou: OuNoise::new(action, config.theta, config.sigma),
        })
    }

    /// The current noise values, one per action dimension (for tests and diagnostics).
    pub fn noise(&self) -> &[f64] {
        self.ou.noise()
    }
}

impl Policy for OuNoisePolicy {
    fn name(&self) -> String {
        format!(
            "ou(theta={},sigma={}):{}",
            self.config.theta,
            self.config.sigma,
            self.base.name()
        )
    }

    fn reset(&mut self, seed: u64) {
        self.ou.reset(seed);
        self.base.reset(super::derive_seed(seed, 2));
    }

    fn act(&mut self, observation: &Observation) -> u32 {
        let base_index = self.base.act(observation);
        self.ou.apply(&self.action, base_index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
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
    fn uniform_random_is_seeded_and_in_range() {
        let mut a = UniformRandomPolicy::new(&steer());
        let mut b = UniformRandomPolicy::new(&steer());
        a.reset(3);
        b.reset(3);
        let obs = Observation::default();
        let xs: Vec<u32> = (0..200).map(|_| a.act(&obs)).collect();
        let ys: Vec<u32> = (0..200).map(|_| b.act(&obs)).collect();
        assert_eq!(xs, ys);
        assert!(xs.iter().all(|&x| x < 51));
        assert!(xs.iter().any(|&x| x != xs[0]));
    }

    #[test]
    fn ou_noise_snaps_to_nearest_bin_and_rests_after_reset() {
        let spec = steer();
        let base = Box::new(ConstantPolicy::neutral(&spec));
        let mut ou = OuNoisePolicy::new(base, &spec, OuConfig::default()).expect("valid");
        ou.reset(11);
        let obs = Observation::default();
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..500 {
            let k = ou.act(&obs);
            let x = ou.noise()[0];
            // The executed bin is the nearest to the clipped noisy value.
            assert_eq!(k, spec.dims[0].nearest_bin(x.clamp(-1.0, 1.0)));
            seen.insert(k);
        }
        assert!(seen.len() > 10, "OU noise should explore many bins");
        ou.reset(11);
        assert_eq!(ou.noise(), &[0.0]);
    }

    #[test]
    fn ou_process_matches_its_recurrence() {
        let spec = steer();
        let base = Box::new(ConstantPolicy::neutral(&spec));
        let config = OuConfig {
            theta: 0.15,
            sigma: 0.5,
        };
        let mut ou = OuNoisePolicy::new(base, &spec, config).expect("valid");
        ou.reset(5);
        let mut rng = ChaCha8Rng::seed_from_u64(crate::env::derive_seed(5, 1));
        let mut x = 0.0f64;
        for _ in 0..50 {
            ou.act(&Observation::default());
            let e: f64 = rng.sample(StandardNormal);
            x += 0.15 * (0.0 - x) + 0.5 * e;
            assert_eq!(ou.noise()[0].to_bits(), x.to_bits());
        }
    }

    #[test]
    fn bad_ou_config_is_rejected() {
        let spec = steer();
        let base = Box::new(ConstantPolicy::neutral(&spec));
        assert!(
            OuNoisePolicy::new(
                base,
                &spec,
                OuConfig {
                    theta: 2.0,
                    sigma: 0.5
                }
            )
            .is_err()
        );
        assert!(ConstantPolicy::index(&spec, 51).is_err());
    }
}
