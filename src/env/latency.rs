//! A wrapper that makes any environment as slow as a real simulator: it sleeps a fixed
//! wall-clock time in every step and reset, for Hybrid Batch Learning experiments (the paper's
//! simulator took 600 ms a step and 1,500 ms a reset). Results are unchanged; only time passes.

use std::time::Duration;

use super::{Env, EnvError, ObsMode, Observation, Step};
use crate::spec::{CameraSpec, EnvSpec};

/// `inner`, slowed down.
pub struct Latency {
    inner: Box<dyn Env>,
    step: Duration,
    reset: Duration,
}

impl Latency {
    pub fn new(inner: Box<dyn Env>, step_latency_ms: u64, reset_latency_ms: u64) -> Self {
        Latency {
            inner,
            step: Duration::from_millis(step_latency_ms),
            reset: Duration::from_millis(reset_latency_ms),
        }
    }
}

impl Env for Latency {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }

    fn cameras(&self) -> &[CameraSpec] {
        self.inner.cameras()
    }

    fn mode(&self) -> ObsMode {
        self.inner.mode()
    }

    fn reward_version(&self) -> &str {
        self.inner.reward_version()
    }

    fn reset_into(&mut self, seed: u64, observation: &mut Observation) {
        std::thread::sleep(self.reset);
        self.inner.reset_into(seed, observation);
    }

    fn step_into(&mut self, action_index: u32, out: &mut Step) -> Result<(), EnvError> {
        std::thread::sleep(self.step);
        self.inner.step_into(action_index, out)
    }

    fn sim_state(&self, out: &mut Vec<f64>) {
        self.inner.sim_state(out);
    }

    fn render(&mut self, camera: &str, out: &mut [u8]) -> Result<(), EnvError> {
        self.inner.render(camera, out)
    }

    fn aux_target(&self) -> Option<Vec<f32>> {
        self.inner.aux_target()
    }
}
