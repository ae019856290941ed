//! `RawEnv`: one registered hbl environment behind a small, flat interface that the Python
//! `hbl.HblEnv` (a `gymnasium.Env`) wraps.
//!
//! Results cross as plain Python values: the state vector as a list of floats (exact `f32`
//! values, which numpy turns back into the same `float32`s), the image as a `bytearray` of HWC
//! `u8` pixels, the sim-state record as a flat list in `EnvSpec::sim_state_fields` order. The
//! spec and cameras cross once, as JSON (`spec_json`, `cameras_json`). `reset` and `step` run
//! with the GIL released, so other Python threads go on while a simulator steps.

use std::sync::{Mutex, MutexGuard, TryLockError};

use hbl::env::{Env, ImageInput, ObsMode, Observation, Step};
use hbl::sim::{self, EnvOptions};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyByteArray;

use crate::error::{env_error, internal, value_error};

/// The environment and the buffers it reuses.
struct Inner {
    env: Box<dyn Env>,
    observation: Observation,
    step: Step,
}

/// A built-in hbl environment (see `hbl.make`).
#[pyclass(module = "hbl._hbl")]
pub struct RawEnv {
    inner: Mutex<Inner>,
    spec_json: String,
    cameras_json: String,
    channels: u32,
}

/// What `reset` returns: (state, image or None).
type ResetOut<'py> = (Vec<f32>, Option<Bound<'py, PyByteArray>>);

/// What `step` returns: (state, image or None, reward, terminated, truncated, executed action,
/// success, step index).
type StepOut<'py> = (
    Vec<f32>,
    Option<Bound<'py, PyByteArray>>,
    f64,
    bool,
    bool,
    Vec<f64>,
    bool,
    u32,
);

impl RawEnv {
    /// The state, or an error when another thread is inside a call: waiting for the lock
    /// while holding the GIL would deadlock with that call, which takes the GIL back to
    /// return.
    fn lock(&self) -> PyResult<MutexGuard<'_, Inner>> {
        self.inner.try_lock().map_err(|e| match e {
            TryLockError::WouldBlock => PyRuntimeError::new_err(
                "another thread is inside a call on this environment: use one per thread",
            ),
            TryLockError::Poisoned(_) => {
                internal("env", "a previous call panicked; make a new environment")
            }
        })
    }
}

fn image_bytes<'py>(py: Python<'py>, observation: &Observation) -> Option<Bound<'py, PyByteArray>> {
    observation
        .image
        .as_ref()
        .map(|frame| PyByteArray::new(py, &frame.pixels))
}

#[pymethods]
impl RawEnv {
    /// Builds environment `name` (`needle:two-gates`, `surgery:reach`, …). `obs` is `state`,
    /// `image` or `mixed`; `size` the square camera side in px; `cameras` the stack of image
    /// observations (`mono`, `stereo`, `mono,depth`); the rest as `hbl env run`'s options.
    #[new]
    #[pyo3(signature = (name, obs = "state", size = 64, cameras = "mono", reward = "v1", step_mm = 1.0, sim_latency_ms = 0, reset_latency_ms = 0))]
    #[allow(clippy::too_many_arguments)] // reason: the keyword arguments of `hbl.make`
    fn new(
        py: Python<'_>,
        name: &str,
        obs: &str,
        size: u32,
        cameras: &str,
        reward: &str,
        step_mm: f64,
        sim_latency_ms: u64,
        reset_latency_ms: u64,
    ) -> PyResult<Self> {
        let mode: ObsMode = obs.parse().map_err(|e| env_error("make(obs=...)", &e))?;
        let image_input: ImageInput = cameras
            .parse()
            .map_err(|e| env_error("make(cameras=...)", &e))?;
        let options = EnvOptions {
            mode,
            image_size_px: size,
            image_input,
            reward_version: reward.to_string(),
            step_size_mm: step_mm,
            sim_latency_ms,
            reset_latency_ms,
        };
        let env = py
            .detach(|| sim::make_env_with(name, &options))
            .map_err(|e| env_error(&format!("make({name:?})"), &e))?;
        let spec_json = serde_json::to_string(env.spec()).map_err(|e| internal("make", e))?;
        let cameras_json = serde_json::to_string(env.cameras()).map_err(|e| internal("make", e))?;
        tracing::debug!(env = name, %mode, size, cameras, "made environment");
        Ok(Self {
            inner: Mutex::new(Inner {
                env,
                observation: Observation::default(),
                step: Step::default(),
            }),
            spec_json,
            cameras_json,
            channels: image_input.channels(),
        })
    }

    /// The environment's `EnvSpec`, as JSON.
    #[getter]
    fn spec_json(&self) -> &str {
        &self.spec_json
    }

    /// The cameras `render` can draw (the first is the one image observations use), as JSON.
    #[getter]
    fn cameras_json(&self) -> &str {
        &self.cameras_json
    }

    /// Channels of an image observation (3 mono, 6 stereo, 4 mono+depth).
    #[getter]
    fn image_channels(&self) -> u32 {
        self.channels
    }

    /// `state`, `image` or `mixed`.
    #[getter]
    fn mode(&self) -> PyResult<&'static str> {
        Ok(self.lock()?.env.mode().as_str())
    }

    /// The reward version of `step`'s reward.
    #[getter]
    fn reward_version(&self) -> PyResult<String> {
        Ok(self.lock()?.env.reward_version().to_string())
    }

    /// Starts an episode whose every random draw comes from `seed`.
    fn reset<'py>(&self, py: Python<'py>, seed: u64) -> PyResult<ResetOut<'py>> {
        let mut guard = self.lock()?;
        let inner = &mut *guard;
        py.detach(|| inner.env.reset_into(seed, &mut inner.observation));
        Ok((
            inner.observation.state.clone(),
            image_bytes(py, &inner.observation),
        ))
    }

    /// Advances one step with discrete action index `action`.
    fn step<'py>(&self, py: Python<'py>, action: u32) -> PyResult<StepOut<'py>> {
        let mut guard = self.lock()?;
        let inner = &mut *guard;
        py.detach(|| inner.env.step_into(action, &mut inner.step))
            .map_err(|e| env_error(&format!("step(action={action})"), &e))?;
        let s = &inner.step;
        Ok((
            s.observation.state.clone(),
            image_bytes(py, &s.observation),
            s.reward,
            s.terminated,
            s.truncated,
            s.executed_action.clone(),
            s.info.success,
            s.info.step_index,
        ))
    }

    /// The flat discrete action whose bins are nearest to executed values, one per action
    /// dimension (`ActionDim::nearest_bin`, then `ActionSpec::flatten`, as the store maps them).
    fn action_index(&self, values: Vec<f64>) -> PyResult<u32> {
        let guard = self.lock()?;
        let action = &guard.env.spec().action;
        if values.len() != action.dim() {
            return Err(value_error(
                "action_index(values=...)",
                format!(
                    "{} values for {} action dimensions",
                    values.len(),
                    action.dim()
                ),
            ));
        }
        let bins: Vec<u32> = action
            .dims
            .iter()
            .zip(&values)
            .map(|(d, &v)| d.nearest_bin(v))
            .collect();
        action
            .flatten(&bins)
            .ok_or_else(|| internal("action_index", "a nearest bin is out of range"))
    }

    /// The flat sim-state record of the current state, in `sim_state_fields` order.
    fn sim_state(&self) -> PyResult<Vec<f64>> {
        let mut record = Vec::new();
        self.lock()?.env.sim_state(&mut record);
        Ok(record)
    }

    /// Draws the current state with `camera` (default: the first): RGB24 bytes, or for a depth
    /// camera little-endian `f32` millimetres.
    #[pyo3(signature = (camera = None))]
    fn render<'py>(
        &self,
        py: Python<'py>,
        camera: Option<&str>,
    ) -> PyResult<Bound<'py, PyByteArray>> {
        let mut guard = self.lock()?;
        let inner = &mut *guard;
        let spec = match camera {
            None => inner.env.cameras().first().cloned(),
            Some(name) => inner.env.cameras().iter().find(|c| c.name == name).cloned(),
        };
        let Some(spec) = spec else {
            let known: Vec<&str> = inner
                .env
                .cameras()
                .iter()
                .map(|c| c.name.as_str())
                .collect();
            return Err(value_error(
                "render(camera=...)",
                format!(
                    "no camera {camera:?} (this environment has: {})",
                    known.join(", ")
                ),
            ));
        };
        let mut pixels = vec![0u8; spec.frame_bytes()];
        py.detach(|| inner.env.render(&spec.name, &mut pixels))
            .map_err(|e| env_error("render", &e))?;
        Ok(PyByteArray::new(py, &pixels))
    }
}
