//! `RawPolicy`: a trained run's greedy policy (`hbl::rl::CheckpointPolicy`) acting on state
//! vectors from Python (`hbl.Policy`), so a network `hbl replay-train` learnt offline from a
//! dataset recorded from Python can be evaluated in the user's own environment. State-mode
//! runs only: an image run reads hbl's rendered frames, which a foreign environment has not.
//! Observations arrive as rows of `f32`; the forward pass runs with the GIL released.

use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, TryLockError};

use hbl::env::{ObsMode, Observation};
use hbl::rl::CheckpointPolicy;
use hbl::spec::ActionSpec;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::error::{HblError, internal, value_error};

/// A run's greedy policy (see `hbl.Policy`).
#[pyclass(module = "hbl._hbl")]
pub struct RawPolicy {
    policy: Mutex<CheckpointPolicy>,
    action: ActionSpec,
    state_dim: usize,
    spec_json: String,
}

#[pymethods]
impl RawPolicy {
    /// The policy of the run in `run_dir`: its last checkpoint, or with `best` the network of
    /// its best evaluation (`RUN/best/`).
    #[new]
    #[pyo3(signature = (run_dir, best = false))]
    fn new(run_dir: PathBuf, best: bool) -> PyResult<Self> {
        let context = format!("Policy({:?})", run_dir.display().to_string());
        let (info, _) = hbl::rl::driver::load_run(&run_dir)
            .map_err(|e| HblError::new_err(format!("{context}: {e}")))?;
        if info.mode != ObsMode::State {
            return Err(value_error(
                &context,
                format!(
                    "is a run in {} mode; hbl.Policy acts on state vectors, so only on runs in state mode (--mode state)",
                    info.mode
                ),
            ));
        }
        let loaded = if best {
            CheckpointPolicy::load_best(&run_dir, &info.spec)
        } else {
            CheckpointPolicy::load(&run_dir, &info.spec)
        };
        let policy = loaded.map_err(|e| HblError::new_err(format!("{context}: {e}")))?;
        let spec_json = serde_json::to_string(&info.spec).map_err(|e| internal(&context, e))?;
        Ok(Self {
            policy: Mutex::new(policy),
            action: info.spec.action.clone(),
            state_dim: info.spec.state_dim as usize,
            spec_json,
        })
    }

    /// The `EnvSpec` the run trained on, as JSON.
    #[getter]
    fn spec_json(&self) -> &str {
        &self.spec_json
    }

    /// Greedy action indices for a batch of state vectors (one forward pass).
    fn act(&self, py: Python<'_>, states: Vec<Vec<f32>>) -> PyResult<Vec<u32>> {
        if let Some((i, s)) = states
            .iter()
            .enumerate()
            .find(|(_, s)| s.len() != self.state_dim)
        {
            return Err(value_error(
                "Policy.act",
                format!(
                    "observation {i} has {} values, the run's states have {}",
                    s.len(),
                    self.state_dim
                ),
            ));
        }
        if let Some(i) = states.iter().position(|s| s.iter().any(|v| !v.is_finite())) {
            return Err(value_error(
                "Policy.act",
                format!("observation {i} is not finite"),
            ));
        }
        let obs: Vec<Observation> = states
            .into_iter()
            .map(|state| Observation { state, image: None })
            .collect();
        let mut guard = self.lock()?;
        let policy: &mut CheckpointPolicy = &mut guard;
        py.detach(|| {
            let refs: Vec<&Observation> = obs.iter().collect();
            policy.act_greedy(&refs)
        })
        .map_err(|e| HblError::new_err(format!("Policy.act: {e}")))
    }

    /// The executed action of action index `index` (one value per action dimension).
    fn action_values(&self, index: u32) -> PyResult<Vec<f64>> {
        self.action.values(index).ok_or_else(|| {
            PyValueError::new_err(format!(
                "Policy.action_values({index}): the run has {} actions",
                self.action.n_actions()
            ))
        })
    }
}

impl RawPolicy {
    /// The policy, or an error when another thread is inside a call (waiting for the lock
    /// while holding the GIL would deadlock with a call that releases it).
    fn lock(&self) -> PyResult<MutexGuard<'_, CheckpointPolicy>> {
        self.policy.try_lock().map_err(|e| match e {
            TryLockError::WouldBlock => PyRuntimeError::new_err(
                "another thread is inside a call on this policy: use one per thread",
            ),
            TryLockError::Poisoned(_) => internal("Policy", "a call panicked earlier"),
        })
    }
}
